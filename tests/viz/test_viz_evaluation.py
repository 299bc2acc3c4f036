"""The `lamp evaluate` figures: each one is written as a PNG that really shows something.

The data is a synthetic run: a curving, climbing 3D path with a slowly growing drift (the
original estimate is truth + drift), map points scattered around both, and 4 landmarks.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest

from openlamp.core.geometry import FloatArray
from openlamp.viz.evaluation_figures import (
    plot_error_histogram,
    plot_error_profile,
    plot_kfold,
    plot_map_overlay,
    plot_trajectory_overlay,
)

N_POSES = 600


def _truth(n: int = N_POSES, phase: float = 0.0) -> FloatArray:
    s = np.linspace(0.0, 1.0, n)
    return np.column_stack(
        [
            120.0 * s + 15.0 * np.sin(6.0 * s + phase),
            40.0 * np.sin(3.0 * s + phase),
            8.0 * s + 2.0 * np.sin(9.0 * s),
        ]
    )


def _drift(n: int = N_POSES) -> FloatArray:
    s = np.linspace(0.0, 1.0, n)[:, None]
    return s**2 * np.array([3.0, -2.0, 0.8]) + 0.05 * np.sin(40.0 * s)


def _distance(positions: FloatArray) -> FloatArray:
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def _map_around(positions: FloatArray, n_points: int, seed: int) -> FloatArray:
    rng = np.random.default_rng(seed)
    anchor = positions[rng.integers(0, len(positions), n_points)]
    return anchor + rng.normal(scale=[3.0, 3.0, 1.5], size=(n_points, 3))


@pytest.fixture(scope="module")
def run() -> dict[str, FloatArray]:
    truth = _truth()
    drift = _drift()
    return {"truth": truth, "original": truth + drift, "error": drift}


@pytest.fixture(scope="module")
def landmarks(run: dict[str, FloatArray]) -> list[tuple[str, FloatArray]]:
    return [(f"L{i}", run["truth"][k] + np.array([1.0, -1.0, 0.0])) for i, k in enumerate((0, 200, 400, 599))]


def _assert_drawn(path: Path) -> tuple[int, int]:
    assert path.is_file()
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    image = mpimg.imread(path)
    height, width = image.shape[:2]
    assert height > 100 and width > 100
    assert (image != image[0, 0]).any(), "the figure is a single colour"
    return height, width


def test_map_overlay(
    tmp_path: Path, run: dict[str, FloatArray], landmarks: list[tuple[str, FloatArray]]
) -> None:
    shift = run["original"] - run["truth"]
    corrected = _map_around(run["truth"], 50_000, seed=1)
    original = corrected + shift[np.random.default_rng(2).integers(0, N_POSES, len(corrected))]
    out = plot_map_overlay(tmp_path / "map.png", original, corrected, landmarks, title="map overlay")
    assert out == tmp_path / "map.png"
    _assert_drawn(out)


def test_map_overlay_subsamples_a_large_map_quickly(
    tmp_path: Path, run: dict[str, FloatArray], landmarks: list[tuple[str, FloatArray]]
) -> None:
    import time

    corrected = _map_around(run["truth"], 500_000, seed=3)
    start = time.perf_counter()
    out = plot_map_overlay(tmp_path / "big.png", corrected + 0.5, corrected, landmarks)
    assert time.perf_counter() - start < 10.0
    _assert_drawn(out)


def test_map_overlay_with_empty_maps(tmp_path: Path, landmarks: list[tuple[str, FloatArray]]) -> None:
    empty = np.empty((0, 3))
    _assert_drawn(plot_map_overlay(tmp_path / "nested" / "empty.png", empty, empty, landmarks))
    _assert_drawn(plot_map_overlay(tmp_path / "nothing.png", empty, empty, []))


def test_trajectory_overlay(
    tmp_path: Path, run: dict[str, FloatArray], landmarks: list[tuple[str, FloatArray]]
) -> None:
    beta_truth = _truth(400, phase=1.0)
    original = {"alpha": run["original"], "beta": beta_truth + _drift(400)}
    corrected = {"alpha": run["truth"], "beta": beta_truth}
    _assert_drawn(
        plot_trajectory_overlay(tmp_path / "traj.png", original, corrected, landmarks, "trajectories")
    )


def test_trajectory_overlay_with_a_robot_in_one_estimate_only(
    tmp_path: Path, run: dict[str, FloatArray], landmarks: list[tuple[str, FloatArray]]
) -> None:
    original = {"alpha": run["original"], "beta": _truth(300, phase=2.0)}
    corrected = {"alpha": run["truth"], "gamma": _truth(200, phase=-1.0), "delta": np.empty((0, 3))}
    _assert_drawn(plot_trajectory_overlay(tmp_path / "partial.png", original, corrected, landmarks))
    _assert_drawn(plot_trajectory_overlay(tmp_path / "none.png", {}, {}, []))


def test_error_profile_grows_with_overlays(tmp_path: Path, run: dict[str, FloatArray]) -> None:
    truth = run["truth"]
    distance = _distance(truth)
    heading = np.unwrap(np.arctan2(np.gradient(truth[:, 1]), np.gradient(truth[:, 0])))
    overlays = {
        "yaw rate (deg/s)": np.degrees(np.gradient(heading)) * 10.0,
        "pitch rate (deg/s)": np.degrees(np.gradient(np.gradient(truth[:, 2]))) * 10.0,
        "speed (m/s)": np.gradient(distance) * 10.0,
    }
    plain = plot_error_profile(tmp_path / "plain.png", distance, run["error"], truth[:, 2], title="profile")
    one = plot_error_profile(
        tmp_path / "one.png", distance, run["error"], truth[:, 2], {"speed (m/s)": overlays["speed (m/s)"]}
    )
    three = plot_error_profile(tmp_path / "three.png", distance, run["error"], truth[:, 2], overlays)
    heights = [_assert_drawn(p)[0] for p in (plain, one, three)]
    assert heights[0] < heights[1] < heights[2]


@pytest.mark.parametrize("n", [0, 1])
def test_error_profile_without_nodes(tmp_path: Path, n: int) -> None:
    out = plot_error_profile(
        tmp_path / f"n{n}.png", np.zeros(n), np.zeros((n, 3)), np.zeros(n), {"speed (m/s)": np.zeros(n)}
    )
    _assert_drawn(out)


def test_error_profile_with_nan_values(tmp_path: Path, run: dict[str, FloatArray]) -> None:
    error = run["error"].copy()
    error[100:150] = np.nan
    error[300, 2] = np.nan
    elevation = run["truth"][:, 2].copy()
    elevation[500:520] = np.nan
    speed = np.full(N_POSES, 1.2)
    speed[::7] = np.nan
    out = plot_error_profile(
        tmp_path / "nan.png", _distance(run["truth"]), error, elevation, {"speed (m/s)": speed}
    )
    _assert_drawn(out)
    all_nan = plot_error_profile(
        tmp_path / "all_nan.png",
        _distance(run["truth"]),
        np.full((N_POSES, 3), np.nan),
        np.full(N_POSES, np.nan),
    )
    _assert_drawn(all_nan)


def test_error_profile_rejects_misaligned_inputs(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="equal lengths"):
        plot_error_profile(tmp_path / "bad.png", np.zeros(5), np.zeros((4, 3)), np.zeros(5))
    with pytest.raises(ValueError, match="equal lengths"):
        plot_error_profile(
            tmp_path / "bad.png", np.zeros(5), np.zeros((5, 3)), np.zeros(5), {"speed": np.zeros(3)}
        )


def test_error_histogram(tmp_path: Path, run: dict[str, FloatArray]) -> None:
    rng = np.random.default_rng(4)
    errors = {
        "alpha": np.linalg.norm(run["error"], axis=1),
        "beta": np.abs(rng.normal(0.4, 0.2, 400)),
        "gamma": rng.normal(0.0, 0.3, (250, 3)),
    }
    _assert_drawn(plot_error_histogram(tmp_path / "hist.png", errors, "error histogram"))


def test_error_histogram_edge_cases(tmp_path: Path) -> None:
    _assert_drawn(plot_error_histogram(tmp_path / "empty.png", {}))
    with_gaps = {"alpha": np.array([0.1, np.nan, 0.3, 0.2]), "beta": np.empty(0), "gamma": np.full(3, np.nan)}
    _assert_drawn(plot_error_histogram(tmp_path / "gaps.png", with_gaps))


def test_kfold(tmp_path: Path) -> None:
    ids = ["L0", "L1", "L2", "L3"]
    heldout = np.array([0.42, 0.81, 0.3, 1.1])
    _assert_drawn(plot_kfold(tmp_path / "kfold.png", ids, heldout, title="leave-one-out"))
    _assert_drawn(plot_kfold(tmp_path / "kfold_truth.png", ids, heldout, np.array([0.1, 0.2, 0.15, 0.3])))


def test_kfold_edge_cases(tmp_path: Path) -> None:
    _assert_drawn(plot_kfold(tmp_path / "none.png", [], np.empty(0)))
    many = [f"landmark_{i}" for i in range(12)]
    errors = np.linspace(0.1, 1.0, 12)
    errors[3] = np.nan
    _assert_drawn(plot_kfold(tmp_path / "many.png", many, errors, errors / 3))
    with pytest.raises(ValueError, match="ids"):
        plot_kfold(tmp_path / "bad.png", ["L0", "L1"], np.array([0.1]))
