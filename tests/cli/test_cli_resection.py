"""lamp resection: resect from prisms, convert measurements, reuse a saved station, calibrate a map."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation
from typer.testing import CliRunner

from openlamp.cli.main import app

runner = CliRunner()
# A wide terminal, so that rich does not wrap a long error line (tmp paths are long).
WIDE = {"COLUMNS": "500"}

GATE = np.array([[0.0, -1.25, 0.0], [0.0, 1.25, 0.0], [0.0, -1.25, 2.0], [0.0, 1.25, 2.0], [0.3, 0.0, 2.2]])
TAGS_MAP = np.array([[2.0, 3.0, 0.0], [12.0, -4.0, 1.0], [25.0, 5.0, 3.0], [-5.0, 8.0, 2.0]])


def pose(yaw: float, xyz: list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [yaw, 0.004, -0.006]).as_matrix()
    T[:3, 3] = xyz
    return T


T_WS = pose(2.4, [14.0, 5.0, 1.5])
T_WM = pose(0.7, [-3.0, 8.0, 0.5])


def station_frame(world: np.ndarray, noise: float, seed: int) -> np.ndarray:
    station = (world - T_WS[:3, 3]) @ T_WS[:3, :3]
    return station + np.random.default_rng(seed).normal(0.0, noise, station.shape)


def polar(xyz: np.ndarray) -> list[float]:
    r = float(np.linalg.norm(xyz))
    return [r, float(np.degrees(np.arctan2(xyz[1], xyz[0]))), float(np.degrees(np.arcsin(xyz[2] / r)))]


def write_rows(path: Path, header: list[str], rows: list[list[object]]) -> Path:
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(rows)
    return path


def prisms_csv(tmp_path: Path, world: np.ndarray = GATE) -> Path:
    measured = station_frame(world, 0.001, 1)
    rows = [[f"p{i}", *w, *m] for i, (w, m) in enumerate(zip(world, measured, strict=True))]
    return write_rows(tmp_path / "prisms.csv", ["id", "x", "y", "z", "sx", "sy", "sz"], rows)


def measurements_csv(tmp_path: Path, world: np.ndarray) -> Path:
    measured = station_frame(world, 0.0, 0)
    rows = [[f"{10 + i}.5", f"m{i}", f"husky{i % 2}", *polar(m)] for i, m in enumerate(measured)]
    header = ["stamp", "id", "robot", "range_m", "horizontal_deg", "vertical_deg"]
    return write_rows(tmp_path / "m.csv", header, rows)


def tags_csv(tmp_path: Path) -> Path:
    measured = station_frame(TAGS_MAP @ T_WM[:3, :3].T + T_WM[:3, 3], 0.001, 2)
    rows = [[f"t{i}", *p, *m] for i, (p, m) in enumerate(zip(TAGS_MAP, measured, strict=True))]
    return write_rows(tmp_path / "tags.csv", ["id", "mx", "my", "mz", "sx", "sy", "sz"], rows)


def invoke(args: list[str]) -> str:
    result = runner.invoke(app, ["resection", *args], env=WIDE)
    assert result.exit_code == 0, result.output
    return result.output


def read_converted(path: Path) -> list[dict[str, str]]:
    with path.open() as f:
        return list(csv.DictReader(f))


FAR = np.array([[60.0, -20.0, 2.0], [-40.0, 90.0, -5.0], [20.0, 10.0, 1.0]])  # world points to convert


def test_prisms_give_the_station_file(tmp_path: Path) -> None:
    out = tmp_path / "station.yaml"
    output = invoke([str(prisms_csv(tmp_path)), "-o", str(out)])
    assert "5 prisms" in output and "wrote" in output
    data = yaml.safe_load(out.read_text())
    np.testing.assert_allclose(np.array(data["T_world_station"]["matrix"]), T_WS, atol=0.01)
    assert np.array(data["covariance"]).shape == (6, 6) and data["sigma_m"] == 0.003
    assert set(data["residuals_m"]) == {f"p{i}" for i in range(len(GATE))}


def check_converted(path: Path) -> None:
    rows = read_converted(path)
    assert list(rows[0]) == ["id", "stamp", "robot", "x", "y", "z", "sigma_m"]
    assert [(r["id"], r["stamp"], r["robot"]) for r in rows] == [
        ("m0", "10.5", "husky0"),
        ("m1", "11.5", "husky1"),
        ("m2", "12.5", "husky0"),
    ]
    world = np.array([[float(r[c]) for c in "xyz"] for r in rows])
    sigmas = np.array([float(r["sigma_m"]) for r in rows])
    errors = np.linalg.norm(world - FAR, axis=1)
    assert np.all(errors < 4 * sigmas) and np.all(sigmas >= 0.003)
    assert sigmas[1] > sigmas[2]  # the point 100 m away is less certain than the one 10 m away


def test_prisms_and_convert_write_world_coordinates_with_sigmas(tmp_path: Path) -> None:
    out, converted = tmp_path / "station.yaml", tmp_path / "world.csv"
    measurements = measurements_csv(tmp_path, FAR)
    output = invoke(
        [
            str(prisms_csv(tmp_path)),
            "-o",
            str(out),
            "--convert",
            str(measurements),
            "--converted",
            str(converted),
        ]
    )
    assert "converted 3 measurements" in output
    check_converted(converted)


def test_a_saved_station_converts_later_measurements(tmp_path: Path) -> None:
    out, converted = tmp_path / "station.yaml", tmp_path / "world.csv"
    invoke([str(prisms_csv(tmp_path)), "-o", str(out), "-q"])
    measurements = measurements_csv(tmp_path, FAR)
    output = invoke(["--station", str(out), "--convert", str(measurements), "--converted", str(converted)])
    assert "from" in output and "converted 3 measurements" in output
    check_converted(converted)
    # --sigma overrides the station file's accuracy of one measurement.
    invoke(
        [
            "--station",
            str(out),
            "--convert",
            str(measurements),
            "--converted",
            str(converted),
            "--sigma",
            "0.05",
            "-q",
        ]
    )
    assert all(float(r["sigma_m"]) >= 0.05 for r in read_converted(converted))


def test_map_tags_give_the_map_to_world_file(tmp_path: Path) -> None:
    out, calibrated = tmp_path / "station.yaml", tmp_path / "map_to_world.yaml"
    output = invoke(
        [
            str(prisms_csv(tmp_path)),
            "-o",
            str(out),
            "--map-tags",
            str(tags_csv(tmp_path)),
            "--map-output",
            str(calibrated),
        ]
    )
    assert "4 map tags" in output and "map origin" in output
    data = yaml.safe_load(calibrated.read_text())
    T = np.array(data["T_world_map"]["matrix"])
    np.testing.assert_allclose(T, T_WM, atol=0.01)
    assert set(data["residuals_m"]) == {f"t{i}" for i in range(len(TAGS_MAP))}
    assert data["rms_m"] < 0.005 and len(data["sigma_translation_m"]) == 3
    # The same from the saved station.
    again = tmp_path / "again.yaml"
    invoke(["--station", str(out), "--map-tags", str(tags_csv(tmp_path)), "--map-output", str(again), "-q"])
    np.testing.assert_allclose(
        np.array(yaml.safe_load(again.read_text())["T_world_map"]["matrix"]), T, atol=1e-9
    )


def bad_cases(tmp_path: Path) -> list[tuple[list[str], str]]:
    prisms, station = prisms_csv(tmp_path), tmp_path / "station.yaml"
    invoke([str(prisms), "-o", str(station), "-q"])
    m, w = str(measurements_csv(tmp_path, FAR)), str(tmp_path / "w.csv")
    bad_columns = write_rows(tmp_path / "bad.csv", ["id", "a", "b"], [["x", 1, 2]])
    collinear = prisms_csv(tmp_path, np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0]]))
    not_station = tmp_path / "not_station.yaml"
    not_station.write_text("hello: 1\n")
    return [
        ([], "one of the two"),
        ([str(prisms), "--station", str(station), "--convert", m, "--converted", w], "one of the two"),
        ([str(prisms)], "needs -o station.yaml"),
        (
            ["--station", str(station), "-o", str(tmp_path / "x.yaml"), "--convert", m, "--converted", w],
            "-o writes",
        ),
        (["--station", str(station)], "does nothing"),
        (["--station", str(station), "--convert", m], "--convert and --converted go together"),
        (["--station", str(station), "--map-output", w], "--map-tags and --map-output go together"),
        (
            ["--station", str(station), "--convert", m, "--converted", w, "--sigma", "-1"],
            "--sigma must be a positive number",
        ),
        (
            ["--station", str(station), "--convert", str(bad_columns), "--converted", w],
            "expected columns id and either",
        ),
        (
            ["--station", str(station), "--convert", str(tmp_path / "missing.csv"), "--converted", w],
            "cannot read",
        ),
        (["--station", str(not_station), "--convert", m, "--converted", w], "not a station file"),
        (["--station", str(station), "--map-tags", m, "--map-output", w], "expected columns id,mx,my,mz"),
        ([str(collinear), "-o", str(tmp_path / "c.yaml")], "collinear"),
    ]


def test_bad_input_is_a_one_line_error_and_never_a_traceback(tmp_path: Path) -> None:
    for args, message in bad_cases(tmp_path):
        result = runner.invoke(app, ["resection", *args], env=WIDE)
        assert result.exit_code == 1, (args, result.output)
        assert "error:" in result.output and message in result.output, (args, result.output)
        assert "Traceback" not in result.output and isinstance(result.exception, SystemExit), args


def test_the_help_names_every_path() -> None:
    result = runner.invoke(app, ["resection", "--help"], env={"COLUMNS": "200"})
    assert result.exit_code == 0
    for option in ("--station", "--convert", "--converted", "--map-tags", "--map-output", "--sigma"):
        assert option in result.output
