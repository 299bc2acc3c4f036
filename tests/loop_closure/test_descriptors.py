"""Place recognition: real scans turned and moved, KITTI frames, simulated revisits, the index, bad input."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from openlamp.errors import DataError
from openlamp.frontend.scan_filter import filter_scan
from openlamp.io.pointcloud import read_ply, xyz
from openlamp.loop_closure.descriptors import (
    DescriptorConfig,
    DescriptorIndex,
    PlaceMatch,
    ScanDescriptor,
    descriptor_distances,
    initial_guess,
    scan_descriptor,
)
from openlamp.loop_closure.verify import prepare_scan, verify
from openlamp.sim.lidar import LidarConfig, simulate_scan
from openlamp.sim.routes import RouteConfig, plan_routes, route_trajectory
from openlamp.sim.world import TunnelConfig, World, near_featureless, procedural_tunnels

CONFIG = DescriptorConfig()
STEP_DEG = 180.0 / CONFIG.angles  # the yaw resolution of the descriptor before its refinement
LIDAR = LidarConfig(azimuth_resolution_deg=0.4)


def _pose(yaw_deg: float, xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    T = np.eye(4)
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = xyz_m
    return T


def _moved(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T + T[:3, 3]


def _yaw_deg(T: np.ndarray) -> float:
    return float(np.degrees(np.arctan2(T[1, 0], T[0, 0])))


def _angle_deg(T: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1.0, 1.0))))


def _wrapped_deg(angle: float) -> float:
    return abs((angle + 180.0) % 360.0 - 180.0)


# --- real scans -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def scans(shared_data: Path) -> Path:
    folder = shared_data / "scans"
    if not (folder / "target.ply").is_file() or not (folder / "kitti00").is_dir():
        pytest.skip(f"{folder} lacks target.ply or kitti00/: the real-scan tests need them")
    return folder


def _kitti(scans: Path, frame: int) -> np.ndarray:
    raw = np.fromfile(scans / "kitti00" / f"{frame:06d}.bin", dtype=np.float32).reshape(-1, 4)
    return raw[:, :3].astype(np.float64)


@pytest.mark.parametrize("name", ["target.ply", "kitti 0"])
@pytest.mark.parametrize("yaw_deg", [37.0, 150.0, -100.0])
def test_a_real_scan_turned_and_moved_matches_itself_with_its_yaw(
    scans: Path, name: str, yaw_deg: float
) -> None:
    scan = xyz(read_ply(scans / "target.ply")) if name == "target.ply" else _kitti(scans, 0)
    # No-return zeros sit at the sensor, where a keyed scan's range crop drops them; moved, they would not.
    scan = scan[np.linalg.norm(scan, axis=1) > 0.5]
    T = _pose(yaw_deg, (0.8, -0.6, 0.0))
    query = _moved(scan, T)
    index = DescriptorIndex()
    index.add(0, scan_descriptor(scan), "alpha")
    other = _kitti(scans, 0) if name == "target.ply" else xyz(read_ply(scans / "source.ply"))
    index.add(1, scan_descriptor(other), "beta")
    matches = index.query(scan_descriptor(query))
    assert matches and matches[0].key == 0
    # The query is the scan turned by yaw_deg: turning it back by -yaw_deg matches the stored one.
    assert _wrapped_deg(np.degrees(matches[0].yaw_rad) + yaw_deg) < STEP_DEG
    guess = initial_guess(matches[0], query, scan)
    error = guess @ T  # the guess should be T's inverse
    assert np.linalg.norm(error[:3, 3]) < 0.2 and _angle_deg(error) < 1.0


def test_consecutive_kitti_frames_match_and_farther_frames_rank_worse(scans: Path) -> None:
    frames = [scan_descriptor(_kitti(scans, i)) for i in range(6)]
    distances, _ = descriptor_distances(frames[0], frames[1:])
    # The car drives about 0.8 m a frame: the distance grows with the gap.
    assert np.all(np.diff(distances) > 0), distances
    index = DescriptorIndex()
    for i in range(1, 6):
        index.add(i, frames[i], "kitti")
    index.add(10, scan_descriptor(xyz(read_ply(scans / "source.ply"))), "elsewhere")
    matches = index.query(frames[0])
    assert matches[0].key == 1 and matches[0].distance < CONFIG.max_distance
    assert 10 not in {m.key for m in matches}


def test_the_real_pair_is_found_and_registered_from_the_guess(scans: Path) -> None:
    source, target = xyz(read_ply(scans / "source.ply")), xyz(read_ply(scans / "target.ply"))
    reference = np.loadtxt(scans / "T_target_source.txt")
    index = DescriptorIndex()
    index.add(5, scan_descriptor(target), "alpha")
    index.add(6, scan_descriptor(_kitti(scans, 3)), "beta")
    matches = index.query(scan_descriptor(source))
    assert [m.key for m in matches] == [5]
    guess = initial_guess(matches[0], source, target)
    off = np.linalg.inv(reference) @ guess
    assert np.linalg.norm(off[:3, 3]) < 0.3 and _angle_deg(off) < 2.0
    result = verify(prepare_scan(target), prepare_scan(source), guess)
    assert result.accepted, result.reason
    error = np.linalg.inv(reference) @ result.T_target_source
    assert np.linalg.norm(error[:3, 3]) < 0.02 and _angle_deg(error) < 0.3


def test_levelling_on_the_floor_makes_the_descriptor_ignore_tilt_and_sensor_height(scans: Path) -> None:
    scan = xyz(read_ply(scans / "target.ply"))
    lower_sensor = _moved(scan, _pose(0.0, (0.0, 0.0, 0.5)))
    c, s = np.cos(np.radians(6.0)), np.sin(np.radians(6.0))
    pitch = np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])
    distances, yaws = descriptor_distances(
        scan_descriptor(scan), [scan_descriptor(lower_sensor), scan_descriptor(_moved(scan, pitch))]
    )
    assert np.all(distances < 0.005), distances
    assert np.all(np.abs(np.degrees(yaws)) < 1.0)


# --- simulated tunnels ----------------------------------------------------------------------------


@dataclass
class Places:
    """Keyed scans of places along one route, and poses of the robot there."""

    world: World
    poses: list[np.ndarray]
    scans: list[np.ndarray]


def _keyed_scan(world: World, pose: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return filter_scan(simulate_scan(world, pose, LIDAR, rng).points.astype(np.float64))


def _route_places(seed: int, count: int) -> Places:
    """Places 10 m apart along a robot's route (not in the featureless entrance), each seen once."""
    world = procedural_tunnels(TunnelConfig(), seed)
    route = route_trajectory(
        world, plan_routes(world, 1, RouteConfig(targets_per_robot=6), seed)[0], RouteConfig()
    )
    positions = route.positions
    travel = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))]
    smooth = near_featureless(positions[:, :2], world.segments)
    chosen: list[int] = []
    for i in range(len(positions)):
        if smooth[i] or (chosen and travel[i] < travel[chosen[-1]] + 10.0):
            continue
        if all(np.linalg.norm(positions[i] - positions[j]) > 6.0 for j in chosen):
            chosen.append(i)
    rng = np.random.default_rng(seed)
    poses = [route.poses[i] for i in chosen[:count]]
    return Places(world, poses, [_keyed_scan(world, p, rng) for p in poses])


def _revisit(place: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Another robot at the same place driving the other way, a metre or so off the first one's path."""
    return place @ _pose(rng.uniform(150.0, 210.0), (rng.uniform(-1.2, 1.2), rng.uniform(-0.6, 0.6), 0.0))


@pytest.fixture(scope="module")
def tunnel() -> tuple[Places, DescriptorIndex]:
    places = _route_places(0, 30)
    index = DescriptorIndex()
    for i, scan in enumerate(places.scans):
        index.add(i, scan_descriptor(scan), "alpha")
    return places, index


def test_a_revisit_the_other_way_round_is_found_and_registered(
    tunnel: tuple[Places, DescriptorIndex],
) -> None:
    places, index = tunnel
    place = 12
    pose = places.poses[place] @ _pose(150.0, (0.8, 0.5, 0.0))
    scan = _keyed_scan(places.world, pose, np.random.default_rng(1))
    matches = index.query(scan_descriptor(scan))
    assert matches and matches[0].key == place
    truth = np.linalg.inv(places.poses[place]) @ pose  # T_target_source
    guess = initial_guess(matches[0], scan, places.scans[place])
    off = np.linalg.inv(truth) @ guess
    assert np.linalg.norm(off[:3, 3]) < 1.5 and _angle_deg(off) < 10.0
    result = verify(prepare_scan(places.scans[place]), prepare_scan(scan), guess)
    error = np.linalg.inv(truth) @ result.T_target_source
    assert np.linalg.norm(error[:3, 3]) < 0.2, result.reason


@pytest.mark.slow
def test_revisits_along_a_route_are_recalled_and_unseen_places_rarely_match(
    tunnel: tuple[Places, DescriptorIndex],
) -> None:
    places, index = tunnel
    rng = np.random.default_rng(2)
    right = wrong = 0
    yaw_errors, guess_errors = [], []
    for i, place in enumerate(places.poses):
        pose = _revisit(place, rng)
        scan = _keyed_scan(places.world, pose, rng)
        matches = index.query(scan_descriptor(scan))
        if not matches:
            continue
        best = matches[0]
        if np.linalg.norm(places.poses[best.key][:3, 3] - pose[:3, 3]) > 4.0:
            wrong += 1
            continue
        right += best.key == i
        truth = np.linalg.inv(places.poses[best.key]) @ pose
        yaw_errors.append(_wrapped_deg(np.degrees(best.yaw_rad) - _yaw_deg(truth)))
        guess = initial_guess(best, scan, places.scans[best.key])
        guess_errors.append(np.linalg.norm((np.linalg.inv(truth) @ guess)[:3, 3]))
    # Places of another tunnel network: never visited, so any match is a false one.
    unseen = _route_places(7, 30)
    false = sum(bool(index.query(scan_descriptor(scan))) for scan in unseen.scans)
    assert len(places.poses) == 30
    # Measured here (route of world 0, unseen places of world 7, keyed scans of about 3000 points,
    # revisits turned by 150-210 degrees and up to 1.3 m off): top-1 recall 28/30 (the other two
    # returned nothing), no wrong top-1, none of the 30 unseen places matched anything, every yaw
    # within 1 degree, every guess within 0.1 m. Over worlds 0-3 and two revisit seeds: recall
    # 28-30/30, at most 1 wrong top-1, 0-3 unseen places matched, guesses within 0.16 m. Scan
    # Context (20 rings x 60 sectors) ranked the right place first for 57 % of such revisits.
    assert right >= 26 and wrong <= 1, (right, wrong)
    assert false <= 3, false
    assert sum(e < STEP_DEG for e in yaw_errors) >= len(yaw_errors) - 1, yaw_errors
    assert max(guess_errors) < 0.3, guess_errors


# --- the index ------------------------------------------------------------------------------------


def _random_descriptor(rng: np.random.Generator) -> ScanDescriptor:
    return ScanDescriptor.from_arrays(
        rng.random((CONFIG.angles, CONFIG.frequencies)), rng.random((4, 2 * CONFIG.angles))
    )


def test_the_index_agrees_with_a_brute_force_comparison_before_and_after_its_tree_is_rebuilt() -> None:
    rng = np.random.default_rng(3)
    everything = DescriptorIndex(DescriptorConfig(max_distance=1.0, candidates=10))
    stored = [_random_descriptor(rng) for _ in range(700)]
    query = _random_descriptor(rng)
    # 100: all searched by brute force; 600: the trees are built; 700: trees and 50 recent per group.
    for count in (100, 600, 700):
        for key in range(len(everything), count):
            everything.add(key, stored[key], "even" if key % 2 == 0 else "odd")
        matches = everything.query(query)
        keys = np.array([d.key for d in stored[:count]])
        nearest = np.argsort(np.linalg.norm(keys - query.key, axis=1))[:10]
        assert {m.key for m in matches} == set(nearest.tolist())
        distances, _ = descriptor_distances(query, [stored[m.key] for m in matches])
        np.testing.assert_allclose([m.distance for m in matches], distances, atol=2e-3)  # float16 storage
        assert [m.distance for m in matches] == sorted(m.distance for m in matches)
    assert len(everything) == 700


def test_groups_exclusions_k_and_the_threshold_select_what_is_returned() -> None:
    rng = np.random.default_rng(4)
    same, other = _random_descriptor(rng), _random_descriptor(rng)
    index = DescriptorIndex(DescriptorConfig(max_distance=0.01))
    index.add(1, same, "alpha")
    index.add(2, same, "beta")
    index.add(3, same, "alpha")
    index.add(4, other, "alpha")
    assert {m.key for m in index.query(same)} == {1, 2, 3}  # 4 is unrelated: over the threshold
    assert [m.key for m in index.query(same, groups={"beta"})] == [2]
    assert {m.key for m in index.query(same, groups={"alpha"}, exclude={1})} == {3}
    assert index.query(same, groups={"gamma"}) == []
    assert len(index.query(same, k=1)) == 1
    assert index.query(same, exclude={1, 2, 3}) == []
    match = index.query(same, groups={"beta"})[0]
    assert match.distance < 1e-3 and abs(match.yaw_rad) < 1e-6  # float16 storage


# --- bad input ------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("points", "message"),
    [
        (np.zeros((0, 3)), "no finite point"),
        (np.full((50, 3), np.nan), "no finite point"),
        (np.zeros((50, 2)), r"\(N, 3\)"),
        (np.zeros((50, 4)), r"\(N, 3\)"),
        (np.zeros(30), r"\(N, 3\)"),
        ([["a", "b", "c"]], "numeric"),
    ],
)
def test_bad_clouds_are_refused_with_the_reason(points: object, message: str) -> None:
    with pytest.raises(ValueError, match=message) as caught:
        scan_descriptor(points)  # type: ignore[arg-type]
    assert isinstance(caught.value, DataError)  # the CLI prints openlamp's errors as one line
    for source, target in ((points, np.ones((10, 3))), (np.ones((10, 3)), points)):
        with pytest.raises(ValueError, match=message):
            initial_guess(PlaceMatch(0, 0.0, 0.0), source, target)  # type: ignore[arg-type]


def test_a_bare_floor_has_nothing_to_describe() -> None:
    floor = np.c_[np.random.default_rng(0).uniform(-20, 20, (500, 2)), np.full(500, -0.8)]
    with pytest.raises(ValueError, match="nothing to describe"):
        scan_descriptor(floor)
    # initial_guess still answers, from the yaw alone: there are no walls to overlap.
    guess = initial_guess(PlaceMatch(0, 0.0, np.pi / 2), floor, floor)
    np.testing.assert_allclose(guess[:2, :2], [[0.0, -1.0], [1.0, 0.0]], atol=1e-9)
    np.testing.assert_allclose(guess[:3, 3], 0.0, atol=1e-9)


def test_non_finite_points_are_dropped_and_the_rest_described() -> None:
    rng = np.random.default_rng(5)
    clutter = np.c_[rng.uniform(-15, 15, (3000, 2)), rng.uniform(-0.8, 2.2, 3000)]
    floor = np.c_[rng.uniform(-15, 15, (3000, 2)), np.full(3000, -0.8)]
    scan = np.vstack([clutter, floor])
    dirty = np.vstack([scan, np.full((20, 3), np.nan), [[np.inf, 0.0, 0.0]]])
    np.testing.assert_array_equal(scan_descriptor(dirty).spectra, scan_descriptor(scan).spectra)


def test_bad_descriptors_queries_and_settings_are_refused() -> None:
    rng = np.random.default_rng(6)
    index = DescriptorIndex()
    descriptor = _random_descriptor(rng)
    index.add(1, descriptor, "alpha")
    with pytest.raises(ValueError, match="already in the index"):
        index.add(1, descriptor, "beta")
    small = ScanDescriptor.from_arrays(rng.random((30, 20)), rng.random((4, 60)))
    with pytest.raises(ValueError, match="configuration wants"):
        index.add(2, small, "alpha")
    with pytest.raises(ValueError, match="configuration wants"):
        index.query(small)
    with pytest.raises(ValueError, match="ScanDescriptor"):
        index.query(np.zeros((60, 20)))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="k must be"):
        index.query(descriptor, k=0)
    with pytest.raises(ValueError, match="non-negative"):
        ScanDescriptor.from_arrays(-rng.random((60, 20)), rng.random((4, 120)))
    with pytest.raises(ValueError, match="shapes"):
        ScanDescriptor.from_arrays(rng.random((60, 20)), rng.random((4, 60)))
    with pytest.raises(ValueError, match="not finite"):
        initial_guess(PlaceMatch(1, 0.0, float("nan")), np.ones((10, 3)), np.ones((10, 3)))
    for bad in ({"min_range_m": 40.0}, {"wall_band_m": (2.0, 1.0)}, {"frequencies": 100}, {"rings": 20}):
        with pytest.raises(ValidationError):
            DescriptorConfig(**bad)  # type: ignore[arg-type]
    assert descriptor_distances(descriptor, [])[0].size == 0
