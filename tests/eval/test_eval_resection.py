"""Total-station resection: known poses recovered, honest uncertainty, degenerate input refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from openlamp.cli.main import app
from openlamp.core.surveying import polar_to_xyz
from openlamp.errors import DataError
from openlamp.eval.resection import calibrate_map, convert_measurements, resect
from openlamp.io.survey import (
    read_map_tags,
    read_measurements,
    read_prisms,
    read_station,
    write_converted,
    write_station,
)

# Prisms on a fiducial gate: the corners and the top of a 3 m x 2.5 m frame, plus one on the floor.
GATE = np.array(
    [[0.0, -1.5, 0.0], [0.0, 1.5, 0.0], [0.0, -1.5, 2.5], [0.0, 1.5, 2.5], [0.0, 0.0, 2.8], [1.0, 0.0, 0.0]]
)


def true_pose(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [rng.uniform(-np.pi, np.pi), 0.01, -0.02]).as_matrix()
    T[:3, 3] = [6.0, -2.0, 1.4]
    return T


def measure(T: np.ndarray, world: np.ndarray, noise: float, seed: int = 1) -> np.ndarray:
    station = (world - T[:3, 3]) @ T[:3, :3]
    return station + np.random.default_rng(seed).normal(0.0, noise, station.shape)


def test_a_noise_free_survey_gives_the_exact_pose() -> None:
    T = true_pose()
    result = resect(measure(T, GATE, 0.0), GATE)
    np.testing.assert_allclose(result.T_world_station, T, atol=1e-10)
    assert result.rms_m < 1e-10
    np.testing.assert_allclose(result.to_world(measure(T, GATE, 0.0)), GATE, atol=1e-10)


def test_the_uncertainty_matches_the_scatter_of_repeated_surveys() -> None:
    T = true_pose(3)
    noise = 0.003
    errors = []
    for seed in range(300):
        result = resect(measure(T, GATE, noise, seed), GATE, sigma_m=noise)
        errors.append(result.T_world_station[:3, 3] - T[:3, 3])
    spread = np.std(np.array(errors), axis=0)
    predicted = resect(measure(T, GATE, noise, 999), GATE, sigma_m=noise).sigmas[3:]
    # The Jacobian's translation is in the station frame; compare the norms, within a factor 1.5.
    assert np.linalg.norm(spread) == pytest.approx(np.linalg.norm(predicted), rel=0.5)


def test_a_bad_prism_shows_in_its_residual_and_inflates_the_uncertainty() -> None:
    T = true_pose(4)
    measured = measure(T, GATE, 0.002)
    good = resect(measured, GATE)
    measured[2] += [0.0, 0.0, 0.10]  # a prism knocked 10 cm
    bad = resect(measured, GATE)
    assert int(np.argmax(np.linalg.norm(bad.residuals, axis=1))) in range(len(GATE))
    assert bad.rms_m > 5 * good.rms_m
    assert np.all(bad.sigmas > good.sigmas)


def test_polar_measurements_are_the_same_points() -> None:
    xyz = np.array([[3.0, 4.0, 1.0], [-2.0, 0.5, -0.3]])
    r = np.linalg.norm(xyz, axis=1)
    h = np.arctan2(xyz[:, 1], xyz[:, 0])
    v = np.arcsin(xyz[:, 2] / r)
    np.testing.assert_allclose(polar_to_xyz(r, h, v), xyz, atol=1e-12)


@pytest.mark.parametrize(
    ("station", "world", "message"),
    [
        (GATE[:2], GATE[:2], "at least 3 prisms"),
        (
            np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]),
            np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]),
            "collinear",
        ),
        (GATE[:3], GATE[:4], r"two \(N, 3\) point sets"),
        (np.full((3, 3), np.nan), GATE[:3], "NaN"),
    ],
)
def test_degenerate_or_bad_input_is_a_clear_error(station, world, message) -> None:
    with pytest.raises(DataError, match=message):
        resect(np.asarray(station, float), np.asarray(world, float))


def write_csv(path: Path, T: np.ndarray, polar: bool) -> None:
    measured = measure(T, GATE, 0.001)
    lines = ["id,x,y,z," + ("range_m,horizontal_deg,vertical_deg" if polar else "sx,sy,sz")]
    for i, (w, m) in enumerate(zip(GATE, measured, strict=True)):
        if polar:
            r = np.linalg.norm(m)
            values = [r, np.degrees(np.arctan2(m[1], m[0])), np.degrees(np.arcsin(m[2] / r))]
        else:
            values = list(m)
        lines.append(",".join([f"p{i}", *(repr(float(v)) for v in (*w, *values))]))
    path.write_text("\n".join(lines) + "\n")


@pytest.mark.parametrize("polar", [False, True])
def test_lamp_resection_writes_the_station_pose(tmp_path: Path, polar: bool) -> None:
    T = true_pose(5)
    prisms = tmp_path / "prisms.csv"
    write_csv(prisms, T, polar)
    out = tmp_path / "station.yaml"
    result = CliRunner().invoke(app, ["resection", str(prisms), "-o", str(out)], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    data = yaml.safe_load(out.read_text())
    np.testing.assert_allclose(np.array(data["T_world_station"]["matrix"]), T, atol=0.01)
    assert set(data["residuals_m"]) == {f"p{i}" for i in range(len(GATE))}
    assert data["rms_m"] < 0.005


def test_bad_prism_files_are_one_line_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("id,x,y\np0,1,2\n")
    result = CliRunner().invoke(
        app, ["resection", str(bad), "-o", str(tmp_path / "s.yaml")], env={"COLUMNS": "200"}
    )
    assert result.exit_code == 1 and "expected columns" in result.output
    bad.write_text("id,x,y,z,sx,sy,sz\np0,1,2,3,1,2,x\n")
    with pytest.raises(DataError, match=":2: a coordinate"):
        read_prisms(bad)


# ---------------------------------------------------------------------------------------------------
# Conversion of later measurements, the map calibration and the saved station.

# Tags of a reference map, spread over a few tens of metres of tunnel (map frame).
TAGS_MAP = np.array(
    [[2.0, 3.0, 0.0], [12.0, -4.0, 1.0], [25.0, 5.0, 3.0], [-5.0, 8.0, 2.0], [18.0, 1.0, -1.0]]
)
TAGS = tuple(f"tag{i}" for i in range(len(TAGS_MAP)))


def map_pose() -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [0.7, 0.02, -0.01]).as_matrix()
    T[:3, 3] = [-3.0, 8.0, 0.5]
    return T


def tags_from_station(T_ws: np.ndarray, T_wm: np.ndarray, noise: float, seed: int) -> np.ndarray:
    world = TAGS_MAP @ T_wm[:3, :3].T + T_wm[:3, 3]
    return measure(T_ws, world, noise, seed)


def rotation_error_deg(T: np.ndarray, truth: np.ndarray) -> float:
    return float(np.degrees(Rotation.from_matrix(truth[:3, :3].T @ T[:3, :3]).magnitude()))


def test_a_noise_free_station_converts_exactly_and_the_sigma_is_at_least_the_measurement_noise() -> None:
    T = true_pose(6)
    station = resect(measure(T, GATE, 0.0), GATE, sigma_m=0.002)
    points = np.array([[10.0, 2.0, 0.5], [50.0, -3.0, 1.0], [100.0, 5.0, -2.0]])
    conversion = convert_measurements(station, points)
    np.testing.assert_allclose(conversion.world, points @ T[:3, :3].T + T[:3, 3], atol=1e-9)
    assert conversion.covariance.shape == (3, 3, 3)
    sigmas = conversion.sigma_m
    assert np.all(sigmas >= 0.002) and np.all(np.diff(sigmas) > 0)  # farther is less certain
    assert convert_measurements(station, points, sigma_m=0.01).sigma_m[0] > sigmas[0]


def test_the_propagated_sigma_of_a_far_point_matches_the_scatter_of_repeated_surveys() -> None:
    T = true_pose(7)
    noise = 0.002
    target = np.array([45.0, -20.0, 3.0])  # about 50 m from the station, in its frame
    truth = T[:3, :3] @ target + T[:3, 3]
    rng = np.random.default_rng(11)
    errors, sigmas = [], []
    for seed in range(400):
        station = resect(measure(T, GATE, noise, seed), GATE, sigma_m=noise)
        conversion = convert_measurements(station, (target + rng.normal(0.0, noise, 3))[None])
        errors.append(conversion.world[0] - truth)
        sigmas.append(conversion.sigma_m[0])
    empirical = float(np.sqrt(np.linalg.eigvalsh(np.cov(np.array(errors).T))[-1]))
    assert np.mean(sigmas) == pytest.approx(empirical, rel=0.25)


def test_conversion_refuses_bad_measurements() -> None:
    station = resect(measure(true_pose(), GATE, 0.0), GATE)
    with pytest.raises(DataError, match=r"\(N, 3\)"):
        convert_measurements(station, np.zeros((2, 2)))
    with pytest.raises(DataError, match="NaN"):
        convert_measurements(station, np.array([[1.0, np.nan, 0.0]]))
    with pytest.raises(DataError, match="positive"):
        convert_measurements(station, np.zeros((1, 3)), sigma_m=-1.0)


def test_calibrate_map_recovers_the_map_to_world_transform() -> None:
    T_ws, T_wm = true_pose(8), map_pose()
    station = resect(measure(T_ws, GATE, 0.001, 1), GATE, sigma_m=0.001)
    result = calibrate_map(station, tags_from_station(T_ws, T_wm, 0.001, 2), TAGS_MAP, TAGS)
    assert result.ids == TAGS
    assert rotation_error_deg(result.T_world_map, T_wm) < 0.05
    np.testing.assert_allclose(result.T_world_map[:3, 3], T_wm[:3, 3], atol=0.02)
    assert result.rms_m < 0.005 and result.residuals.shape == (len(TAGS), 3)
    np.testing.assert_allclose(
        result.to_world(TAGS_MAP[:1]), station.to_world(tags_from_station(T_ws, T_wm, 0.0, 0)[:1]), atol=0.01
    )
    # The station's own uncertainty is carried in: a perfect station gives a smaller covariance.
    perfect = resect(measure(T_ws, GATE, 0.0), GATE, sigma_m=1e-9)
    alone = calibrate_map(perfect, tags_from_station(T_ws, T_wm, 0.001, 2), TAGS_MAP, TAGS, sigma_m=0.001)
    assert np.all(result.sigmas > alone.sigmas)


def test_the_map_calibration_uncertainty_matches_the_scatter_of_repeated_surveys() -> None:
    T_ws, T_wm = true_pose(9), map_pose()
    noise = 0.002
    errors, covariances = [], []
    for seed in range(300):
        station = resect(measure(T_ws, GATE, noise, seed), GATE, sigma_m=noise)
        result = calibrate_map(station, tags_from_station(T_ws, T_wm, noise, 1000 + seed), TAGS_MAP, TAGS)
        errors.append(result.T_world_map[:3, 3] - T_wm[:3, 3])
        covariances.append(result.covariance[3:, 3:])
    # The translation block is in the map frame; its trace (the mean squared error) does not care.
    predicted = float(np.sqrt(np.trace(np.mean(covariances, axis=0))))
    actual = float(np.sqrt(np.mean(np.sum(np.array(errors) ** 2, axis=1))))
    assert predicted == pytest.approx(actual, rel=0.25)


@pytest.mark.parametrize(
    ("map_xyz", "ids", "spoil", "message"),
    [
        (TAGS_MAP[:2], None, None, "at least 3 tags"),
        (np.array([[0, 0, 0], [5, 0, 0], [10, 0, 0.0]]), None, None, "tags are collinear"),
        (TAGS_MAP[:3], None, "nan", "NaN"),
        (TAGS_MAP[:3], ("a", "b", "a"), None, "tag id.* a appear more than once"),
        (TAGS_MAP[:3], None, "short", r"map calibration needs two \(N, 3\)"),
    ],
)
def test_calibrate_map_refuses_degenerate_or_bad_tags(map_xyz, ids, spoil, message) -> None:
    T = true_pose()
    station = resect(measure(T, GATE, 0.0), GATE)
    station_xyz = measure(T, map_xyz, 0.0)  # the map frame is the world frame here
    if spoil == "nan":
        station_xyz[0, 1] = np.nan
    elif spoil == "short":
        station_xyz = station_xyz[:2]
    with pytest.raises(DataError, match=message):
        calibrate_map(station, station_xyz, map_xyz, ids)


def test_tag_files_with_an_unknown_layout_or_bad_rows_are_refused(tmp_path: Path) -> None:
    tags = tmp_path / "tags.csv"
    tags.write_text("id,x,y,z,sx,sy,sz\nt0,1,2,3,1,2,3\n")
    with pytest.raises(DataError, match="expected columns id,mx,my,mz and either sx,sy,sz or range_m"):
        read_map_tags(tags)
    tags.write_text("id,mx,my,mz,sx,sy,sz\nt0,1,2,3,1,2,3\nt0,4,5,6,4,5,6\n")
    with pytest.raises(DataError, match="t0 appear more than once"):
        read_map_tags(tags)
    tags.write_text("id,mx,my,mz,range_m,horizontal_deg,vertical_deg\nt0,1,2,3,nan,2,3\n")
    with pytest.raises(DataError, match=":2: a coordinate or angle is NaN"):
        read_map_tags(tags)
    tags.write_text("id,mx,my,mz,sx,sy,sz\n")
    with pytest.raises(DataError, match="no rows"):
        read_map_tags(tags)


def test_a_saved_station_reads_back_the_same(tmp_path: Path) -> None:
    station = resect(
        measure(true_pose(10), GATE, 0.002), GATE, tuple(f"p{i}" for i in range(len(GATE))), 0.002
    )
    path = tmp_path / "station.yaml"
    write_station(station, path)
    back = read_station(path)
    np.testing.assert_allclose(back.T_world_station, station.T_world_station, atol=1e-12)
    np.testing.assert_allclose(back.covariance, station.covariance, rtol=1e-12)
    np.testing.assert_allclose(back.residuals, station.residuals, atol=1e-15)
    assert back.ids == station.ids and back.rms_m == station.rms_m and back.sigma_m == 0.002
    # A file without the full covariance (an older one) falls back on its sigmas.
    data = yaml.safe_load(path.read_text())
    del data["covariance"], data["sigma_m"]
    path.write_text(yaml.safe_dump(data))
    old = read_station(path)
    np.testing.assert_allclose(old.sigmas, station.sigmas, rtol=1e-9)
    assert old.sigma_m == 0.003


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("a: [1, 2", "not a YAML file"),
        ("rms_m: 0.1\n", "not a station file"),
        ("T_world_station: {matrix: [[1, 0], [0, 1]]}\n", r"must be 4 x 4 finite numbers"),
        (
            "T_world_station: {matrix: [[2, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}\n",
            "not a rigid transform",
        ),
    ],
)
def test_bad_station_files_are_clear_errors(tmp_path: Path, text: str, message: str) -> None:
    path = tmp_path / "station.yaml"
    path.write_text(text)
    with pytest.raises(DataError, match=message):
        read_station(path)


def test_measurements_carry_their_stamp_and_robot_through(tmp_path: Path) -> None:
    source = tmp_path / "m.csv"
    source.write_text("stamp,id,robot,sx,sy,sz\n12.5,a,husky1,1,2,3\n13.0,a,spot2,4,5,6\n")
    measurements = read_measurements(source)
    assert measurements.ids == ("a", "a")  # the same point measured again is kept
    assert measurements.carried == {"stamp": ("12.5", "13.0"), "robot": ("husky1", "spot2")}
    station = resect(measure(true_pose(), GATE, 0.0), GATE)
    target = tmp_path / "w.csv"
    write_converted(measurements, convert_measurements(station, measurements.station_xyz), target)
    lines = target.read_text().splitlines()
    assert lines[0] == "id,stamp,robot,x,y,z,sigma_m"
    assert lines[1].startswith("a,12.5,husky1,") and lines[2].startswith("a,13.0,spot2,")
