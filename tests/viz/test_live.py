"""The rerun live view: LiveView over a real base station, `lamp run --viz-save` and `lamp view`.

Every check logs to an .rrd file and reads it back with rerun's chunk reader: entity paths, how
many points each entity holds, their positions, colours and labels, and on which mission times
the throttled entities (the map) were sent.
"""

from __future__ import annotations

import csv
import importlib
import importlib.util
import json
import sys
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from openlamp.cli.main import app
from openlamp.core.geometry import pose_from_matrix
from openlamp.core.graph import PoseGraph
from openlamp.core.keys import make_key
from openlamp.core.records import Trajectory
from openlamp.errors import OpenLampError
from openlamp.io.g2o import write_g2o
from openlamp.io.pointcloud import read_ply, write_ply
from openlamp.io.trajectory import read_tum, write_tum
from openlamp.nodes.base_station import BaseOutput, BaseStationLamp
from openlamp.runtime.replay import replay_mission
from openlamp.sim.mission import Mission
from openlamp.sim.recording import write_mission
from openlamp.viz import live
from openlamp.viz.live import LiveView, default_sink, require_rerun, robot_colour, view_run

runner = CliRunner()
HAS_RERUN = importlib.util.find_spec("rerun") is not None
needs_rerun = pytest.mark.skipif(
    not HAS_RERUN,
    reason="rerun-sdk is not installed: the live view is the optional extra (pip install 'openlamp[viz]')",
)
Rows = dict[str, list[dict[str, Any]]]


def read_rrd(path: Path) -> Rows:
    """Entity path -> logged rows in log order: mission time (s, None when static) and components."""
    chunk = pytest.importorskip("rerun.chunk", reason="this rerun has no rerun.chunk to read .rrd files")
    pa: Any = importlib.import_module("pyarrow")  # installed with rerun; it ships no type hints

    found: list[tuple[bytes, str, dict[str, Any]]] = []
    for piece in chunk.RrdReader(path).stream():
        batch = piece.to_record_batch()
        names = batch.schema.names
        times: list[int | None] = (
            batch.column(live.TIMELINE).cast(pa.int64()).to_pylist()
            if live.TIMELINE in names
            else [None] * batch.num_rows
        )
        row_ids = batch.column("rerun.controls.RowId").to_pylist()
        for i in range(batch.num_rows):
            stamp_ns = times[i]
            row: dict[str, Any] = {"time": None if stamp_ns is None else stamp_ns / 1e9}
            for name in names:
                if ":" in name:  # archetype:component columns; the rest are controls and timelines
                    row[name.split(":", 1)[1]] = batch.column(name)[i].as_py()
            found.append((row_ids[i], piece.entity_path, row))
    rows: Rows = defaultdict(list)
    for _, entity, row in sorted(found, key=lambda item: item[0]):  # row ids increase with log order
        rows[entity].append(row)
    return rows


def rgba(colour: tuple[int, int, int]) -> int:
    """A colour as rerun stores it: 0xRRGGBBAA."""
    r, g, b = colour
    return (r << 24) | (g << 16) | (b << 8) | 0xFF


def strips(row: dict[str, Any]) -> list[np.ndarray]:
    return [np.array(strip, dtype=float).reshape(-1, 3) for strip in row["strips"]]


def segments_match(logged: list[np.ndarray], expected: list[tuple[Any, Any]]) -> bool:
    """The logged two-point strips are the expected segments, in order."""
    if len(logged) != len(expected):
        return False
    return all(
        np.allclose(s, np.array([a, b]), atol=1e-3) for s, (a, b) in zip(logged, expected, strict=True)
    )


# ------------------------------------------------------------------------------------ no rerun


def test_missing_rerun_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setitem(sys.modules, "rerun", None)  # makes `import rerun` raise ImportError
    with pytest.raises(OpenLampError, match=r"pip install 'openlamp\[viz\]'"):
        require_rerun()
    with pytest.raises(OpenLampError, match=r"pip install 'openlamp\[viz\]'"):
        LiveView("save", tmp_path / "x.rrd")
    (tmp_path / "trajectories").mkdir()
    result = runner.invoke(app, ["view", str(tmp_path), "--save", str(tmp_path / "x.rrd")])
    assert result.exit_code == 1
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "openlamp[viz]" in lines[0]


def test_view_of_a_missing_folder_is_a_one_line_error(tmp_path: Path) -> None:
    missing = tmp_path / "no_run"
    result = runner.invoke(app, ["view", str(missing), "--save", str(tmp_path / "x.rrd")])
    assert result.exit_code == 1
    assert isinstance(result.exception, SystemExit)
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "no such run folder" in lines[0]
    assert not missing.exists()  # nothing was created on the way


def test_viz_with_robots_only_is_a_one_line_error(tmp_path: Path) -> None:
    result = runner.invoke(app, ["run", str(tmp_path), "-o", str(tmp_path / "o"), "--robots-only", "--viz"])
    assert result.exit_code == 1
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "--robots-only" in lines[0]


def test_the_cli_saves_where_there_is_no_display(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert default_sink(None, tmp_path / "live.rrd") == ("save", tmp_path / "live.rrd")
    assert default_sink(tmp_path / "mine.rrd", tmp_path / "live.rrd") == ("save", tmp_path / "mine.rrd")
    monkeypatch.setenv("DISPLAY", ":0")
    assert default_sink(None, tmp_path / "live.rrd") == ("spawn", None)
    assert default_sink(tmp_path / "mine.rrd", tmp_path / "live.rrd") == ("save", tmp_path / "mine.rrd")


def test_robot_colours_follow_matplotlib_tab10() -> None:
    from matplotlib import colormaps

    tab10 = colormaps["tab10"]
    for i in range(12):
        expected = tuple(round(255 * c) for c in tab10(i % 10)[:3])
        assert robot_colour(i) == expected


# ------------------------------------------------------------------------------------ lamp view


def _pose(x: float, y: float, z: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = (x, y, z)
    return T


@pytest.fixture
def run_folder(tmp_path: Path) -> Path:
    """A hand-made lamp run folder: two robots, a six-point map, three artifacts, three closures."""
    out = tmp_path / "run"
    paths = {
        "alpha": [_pose(float(i), 0.0) for i in range(5)],
        "bravo": [_pose(float(i), 5.0, 1.0) for i in range(4)],
    }
    graph = PoseGraph()
    for name, poses in paths.items():
        write_tum(
            Trajectory(np.arange(len(poses), dtype=float), np.array(poses)),
            out / "trajectories" / f"{name}.tum",
        )
        for i, T in enumerate(poses):
            graph.add_node(make_key(name[0], i), pose_from_matrix(T), float(i))
    write_g2o(graph, out / "pose_graph.g2o")
    owner = np.array([0, 0, 0, 1, 1, 1], dtype=np.uint8)
    xyz = np.arange(18, dtype=np.float32).reshape(6, 3)
    write_ply({"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "robot": owner}, out / "map.ply")
    (out / "artifacts.csv").write_text(
        "id,class,x,y,z,sigma_m,robots,observations\n"
        "A1,survivor,1.000,2.000,0.500,0.250,alpha,3\n"
        "A4,backpack,3.000,5.000,0.200,0.125,alpha bravo,5\n"
        "B2,phone,0.000,6.000,1.000,1.500,bravo,2\n"
    )
    (out / "loop_closures.csv").write_text(
        "from,to,type,proposed_by,accepted,reason\n"
        "a0,a4,intra,base:radius,True,accepted\n"
        "a2,b3,inter,base:descriptor,True,accepted\n"
        "a3,b1,inter,base:radius,False,pcm: inconsistent\n"
    )
    (out / "summary.json").write_text(json.dumps({"robots": {"alpha": {}, "bravo": {}}}))
    return out


@needs_rerun
def test_lamp_view_logs_every_file_of_a_run(run_folder: Path, tmp_path: Path) -> None:
    rrd = tmp_path / "view.rrd"
    result = runner.invoke(app, ["view", str(run_folder), "--save", str(rrd)], env={"COLUMNS": "200"})
    assert result.exit_code == 0, result.output
    assert f"saved to {rrd}" in result.output
    assert "2 trajectories (9 poses), 6 map points, 3 artifacts, 2 accepted and 1 rejected" in result.output
    rows = read_rrd(rrd)
    assert rows["/world"][0]["xyz"] is not None  # the z-up view coordinates
    for index, name in enumerate(("alpha", "bravo")):
        (row,) = rows[f"/world/robots/{name}/trajectory"]
        (strip,) = strips(row)
        assert np.allclose(strip, read_tum(run_folder / "trajectories" / f"{name}.tum").positions)
        assert row["colors"] == [rgba(robot_colour(index))]
        (position,) = rows[f"/world/robots/{name}/position"]
        assert position["labels"] == [name] and np.allclose(position["positions"][0], strip[-1])
    (map_row,) = rows["/world/map"]
    cloud = read_ply(run_folder / "map.ply")
    assert np.allclose(map_row["positions"], np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=1))
    assert map_row["colors"] == [rgba(robot_colour(int(r))) for r in cloud["robot"]]
    (artifacts,) = rows["/world/artifacts"]
    assert artifacts["labels"] == ["survivor A1 ±0.25 m", "backpack A4 ±0.12 m", "phone B2 ±1.50 m"]
    assert np.allclose(artifacts["positions"], np.array([[1, 2, 0.5], [3, 5, 0.2], [0, 6, 1]]))
    (accepted,) = rows["/world/loop_closures/accepted"]
    (rejected,) = rows["/world/loop_closures/rejected"]
    assert segments_match(strips(accepted), [((0, 0, 0), (4, 0, 0)), ((2, 0, 0), (3, 5, 1))])
    assert segments_match(strips(rejected), [((3, 0, 0), (1, 5, 1))])
    assert all(row["time"] is None for entity in rows.values() for row in entity)  # a finished run is static


@needs_rerun
def test_lamp_view_of_a_folder_that_is_no_run_is_a_one_line_error(tmp_path: Path) -> None:
    result = runner.invoke(app, ["view", str(tmp_path), "--save", str(tmp_path / "x.rrd")])
    assert result.exit_code == 1
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "not a lamp run folder" in lines[0]


@needs_rerun
def test_lamp_view_reports_a_bad_csv_in_one_line(run_folder: Path, tmp_path: Path) -> None:
    (run_folder / "artifacts.csv").write_text("id,class,x,y,z,sigma_m\nA1,survivor,1,two,3,0.1\n")
    result = runner.invoke(app, ["view", str(run_folder), "--save", str(tmp_path / "x.rrd")])
    assert result.exit_code == 1
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "artifacts.csv" in lines[0] and "two" in lines[0]
    assert not (tmp_path / "x.rrd").exists()  # files are read before the recording starts


@needs_rerun
def test_view_run_subsamples_a_large_map_evenly(run_folder: Path, tmp_path: Path) -> None:
    counts = view_run(run_folder, "save", tmp_path / "small.rrd", max_map_points=4)
    assert counts["map_points"] == 3  # six points, every second one
    (row,) = read_rrd(tmp_path / "small.rrd")["/world/map"]
    xyz = np.arange(18, dtype=float).reshape(6, 3)
    assert np.allclose(row["positions"], xyz[::2])


def test_live_view_rejects_bad_settings(tmp_path: Path) -> None:
    with pytest.raises(OpenLampError, match="sink"):
        LiveView("window", tmp_path / "x.rrd")  # type: ignore[arg-type]
    with pytest.raises(OpenLampError, match="file to save to"):
        LiveView("save")
    with pytest.raises(OpenLampError, match="map_period_s"):
        LiveView("save", tmp_path / "x.rrd", map_period_s=0.0)


# ------------------------------------------------------------------------ a live base station


@pytest.fixture(scope="module")
def mission(two_robots_40s: Mission) -> Mission:
    """Two robots for 40 s, the second starting 10 s after the first: both move."""
    return two_robots_40s


class Recorded:
    """The replay's base station, what each step did, and the recording read back."""

    def __init__(self) -> None:
        self.steps: list[tuple[float, bool, tuple[int, int, int]]] = []
        self.base: BaseStationLamp | None = None
        self.rows: Rows = {}


@pytest.fixture(scope="module")
def recorded(mission: Mission, tmp_path_factory: pytest.TempPathFactory) -> Recorded:
    pytest.importorskip("rerun", reason="rerun-sdk is not installed (pip install 'openlamp[viz]')")
    path = tmp_path_factory.mktemp("live") / "live.rrd"
    out = Recorded()
    with LiveView("save", path, map_period_s=5.0) as view:

        def listen(stamp: float, base: BaseStationLamp, step: BaseOutput) -> None:
            view(stamp, base, step)
            counters = base.map.counters
            out.steps.append((stamp, step.solved, (counters.inserted, counters.removed, counters.rendered)))

        out.base = replay_mission(mission.messages(workers=0), base_listener=listen).base
    out.rows = read_rrd(path)
    return out


@needs_rerun
@pytest.mark.slow
def test_live_trajectories_end_as_the_base_station_estimates(recorded: Recorded) -> None:
    base = recorded.base
    assert base is not None and base.robots() == ["alpha", "bravo"]
    start = recorded.steps[0][0]
    step_times = {round(stamp - start, 3) for stamp, _, _ in recorded.steps}
    for name in base.robots():
        rows = recorded.rows[f"/world/robots/{name}/trajectory"]
        # Logged only when the robot's graph grew or a solve moved it, never more than once a step.
        assert 5 <= len(rows) <= len(recorded.steps)
        assert all(round(row["time"], 3) in step_times for row in rows)
        assert rows[-1]["time"] == pytest.approx(recorded.steps[-1][0] - start)
        (strip,) = strips(rows[-1])
        _, poses = base.trajectory(name)
        assert strip.shape == (len(poses), 3) and len(poses) > 10
        assert np.allclose(strip, poses[:, :3, 3], atol=1e-3)
        colour = robot_colour(base.map.robots.index(name))  # the report's colour of this robot
        assert rows[-1]["colors"] == [rgba(colour)]
        position = recorded.rows[f"/world/robots/{name}/position"][-1]
        assert position["labels"] == [name] and np.allclose(position["positions"][0], strip[-1], atol=1e-3)


@needs_rerun
@pytest.mark.slow
def test_live_map_is_sent_after_solves_or_every_period_and_ends_complete(recorded: Recorded) -> None:
    base = recorded.base
    assert base is not None
    start = recorded.steps[0][0]
    # The rule: the map goes out when it changed since it was last sent and the step solved or
    # map_period_s passed since then; close() sends a map that the last step left unsent.
    expected, sent_at, sent_state = [], -np.inf, None
    for stamp, solved, state in recorded.steps:
        if state != sent_state and (solved or stamp - sent_at >= 5.0):
            expected.append(round(stamp - start, 3))
            sent_at, sent_state = stamp, state
    if sent_state != recorded.steps[-1][2]:
        expected.append(round(recorded.steps[-1][0] - start, 3))
    rows = recorded.rows["/world/map"]
    assert [round(row["time"], 3) for row in rows] == expected
    assert len(rows) < len(recorded.steps) / 2  # far from once a step
    assert any(solved for _, solved, _ in recorded.steps)
    xyz, owner, robots = base.map.points()
    last = rows[-1]
    assert len(last["positions"]) == len(xyz) > 1000
    assert np.allclose(last["positions"], xyz, atol=1e-3)
    lut = [rgba(robot_colour(i)) for i in range(len(robots))]
    assert last["colors"] == [lut[i] for i in owner]
    assert len(set(last["colors"])) == 2  # both robots own part of the map


@needs_rerun
@pytest.mark.slow
def test_live_closures_and_artifacts_end_as_the_base_station_has_them(recorded: Recorded) -> None:
    base = recorded.base
    assert base is not None
    expected: dict[bool, list[tuple[np.ndarray, np.ndarray]]] = {True: [], False: []}
    for record in base.closures:
        a, b = base.pose_or_none(record.key), base.pose_or_none(record.other_key)
        assert a is not None and b is not None
        expected[record.accepted].append((a[:3, 3], b[:3, 3]))
    assert expected[True] and expected[False]  # the mission has both kinds
    accepted = recorded.rows["/world/loop_closures/accepted"][-1]
    rejected = recorded.rows["/world/loop_closures/rejected"][-1]
    assert segments_match(strips(accepted), expected[True])
    assert segments_match(strips(rejected), expected[False])
    assert accepted["colors"] == [rgba(live.ACCEPTED)] and rejected["colors"] == [rgba(live.REJECTED)]
    artifacts = recorded.rows["/world/artifacts"][-1]
    found = base.artifacts()
    assert len(artifacts["positions"] or []) == len(found)
    assert (artifacts["labels"] or []) == [f"{a.label} {a.id} ±{a.sigma_m:.2f} m" for a in found]


# ------------------------------------------------------------------------------ lamp run --viz


@needs_rerun
@pytest.mark.slow
def test_lamp_run_viz_save_streams_what_the_run_writes(
    mission: Mission, tmp_path_factory: pytest.TempPathFactory
) -> None:
    folder = tmp_path_factory.mktemp("mission")
    write_mission(mission, folder, workers=0)
    out, rrd = folder / "out", folder / "stream.rrd"
    result = runner.invoke(
        app, ["run", str(folder), "-o", str(out), "--viz-save", str(rrd)], env={"COLUMNS": "200"}
    )
    assert result.exit_code == 0, result.output
    assert f"saving to {rrd}" in result.output
    rows = read_rrd(rrd)
    for tum in sorted((out / "trajectories").glob("*.tum")):
        (strip,) = strips(rows[f"/world/robots/{tum.stem}/trajectory"][-1])
        assert np.allclose(strip, read_tum(tum).positions, atol=1e-3)
    assert len(rows["/world/map"][-1]["positions"]) == len(read_ply(out / "map.ply")["x"])
    with (out / "loop_closures.csv").open() as handle:
        table = list(csv.DictReader(handle))
    accepted = [r for r in table if r["accepted"] == "True"]
    assert len(strips(rows["/world/loop_closures/accepted"][-1])) == len(accepted) > 0
    assert len(strips(rows["/world/loop_closures/rejected"][-1])) == len(table) - len(accepted)
    with (out / "artifacts.csv").open() as handle:
        reported = list(csv.DictReader(handle))
    assert len(rows["/world/artifacts"][-1]["positions"] or []) == len(reported)


@needs_rerun
def test_a_live_robots_pose_is_logged_with_its_heading_on_the_mission_timeline(tmp_path: Path) -> None:
    path = tmp_path / "now.rrd"
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # facing +y
    T[:3, 3] = (4.0, -2.0, 1.5)
    with LiveView("save", path, start_s=100.0) as view:
        view.log_robot_pose("alpha", 100.0, np.eye(4))
        view.log_robot_pose("alpha", 102.5, T)
    rows = read_rrd(path)
    points, arrows = rows["/world/robots/alpha/now"], rows["/world/robots/alpha/now/heading"]
    assert [r["time"] for r in points] == [0.0, 2.5]
    assert points[-1]["labels"] == ["alpha (now)"]
    assert np.allclose(points[-1]["positions"], [[4.0, -2.0, 1.5]])
    assert np.allclose(arrows[-1]["vectors"], [[0.0, 1.0, 0.0]])
    assert np.allclose(arrows[-1]["origins"], [T[:3, 3]])
    assert points[-1]["colors"] == [rgba(robot_colour(0))]
    (trail,) = rows["/world/robots/alpha/trail"][-1:]
    assert np.allclose(np.array(trail["strips"][0]).reshape(-1, 3), [[0.0, 0.0, 0.0], [4.0, -2.0, 1.5]])
