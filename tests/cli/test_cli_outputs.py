"""Outputs that cannot clobber inputs, output paths checked before any work, and run folders that are
whole or marked (issue 22): every command refuses in one line, before it reads anything big."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path
from typing import Any

import pytest
from typer.testing import CliRunner, Result

from openlamp.cli.main import app
from openlamp.io.folder_record import RECORD, read_record

runner = CliRunner()
WIDE = {"COLUMNS": "200"}
GRAPH = "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1\n"


def lines_of(result: Result) -> list[str]:
    return [line for line in result.output.splitlines() if line.strip()]


def assert_one_line_error(result: Result, *words: str) -> None:
    assert result.exit_code == 1, result.output
    assert isinstance(result.exception, SystemExit), result.exception  # never a traceback
    lines = lines_of(result)
    assert len(lines) == 1 and lines[0].startswith("error: "), result.output
    for word in words:
        assert word in lines[0], (word, lines[0])


def prisms_csv(folder: Path) -> Path:
    """Four prisms the station sees from the world origin, unrotated."""
    path = folder / "p.csv"
    rows = [("P1", 10, 0, 0), ("P2", 0, 10, 0), ("P3", -10, 0, 1), ("P4", 0, -10, 2)]
    path.write_text("id,x,y,z,sx,sy,sz\n" + "".join(f"{i},{x},{y},{z},{x},{y},{z}\n" for i, x, y, z in rows))
    return path


def test_optimize_refuses_to_write_over_its_input_or_one_path_twice(tmp_path: Path) -> None:
    graph = tmp_path / "g.g2o"
    graph.write_text(GRAPH)
    link = tmp_path / "link.g2o"
    link.symlink_to(graph)
    cases = [
        (["-o", str(graph)], ["-o", "is also an input"]),
        (["-o", str(link)], ["-o", "is also an input"]),  # the same file through a symlink
        (["-o", str(tmp_path / "o.g2o"), "--report", str(graph)], ["--report", "is also an input"]),
        (["-o", str(tmp_path / "o.g2o"), "--report", str(tmp_path / "o.g2o")], ["the same path"]),
        (["-o", str(tmp_path / "o.png"), "--plot", str(tmp_path / "o.png")], ["the same path"]),
    ]
    for args, words in cases:
        assert_one_line_error(runner.invoke(app, ["optimize", str(graph), *args]), *words)
    assert graph.read_text() == GRAPH
    assert not (tmp_path / "o.g2o").exists()


def test_an_output_file_is_replaced_whole_or_left_as_it_was(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import openlamp.io.files as files

    graph = tmp_path / "g.g2o"
    graph.write_text(GRAPH)
    old = tmp_path / "o.g2o"
    old.write_text("an earlier result\n")
    calls: list[tuple[str, str]] = []

    def stopped(source: str, target: str) -> None:
        calls.append((str(source), str(target)))
        raise KeyboardInterrupt  # Ctrl-C between writing the new file and moving it over the old

    monkeypatch.setattr(files.os, "replace", stopped)
    result = runner.invoke(app, ["optimize", str(graph), "-o", str(old), "-q"])
    assert result.exit_code != 0 and len(calls) == 1
    assert old.read_text() == "an earlier result\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.g2o", "o.g2o"]  # no partial file left
    monkeypatch.undo()
    assert runner.invoke(app, ["optimize", str(graph), "-o", str(old), "-q"]).exit_code == 0
    assert old.read_text().startswith("VERTEX_SE2")
    devnull = Path(os.devnull)
    assert runner.invoke(app, ["optimize", str(graph), "-o", str(devnull), "-q"]).exit_code == 0
    assert devnull.is_char_device()  # written to, never replaced by a file


def test_a_plot_and_a_session_are_replaced_whole_or_left_as_they_were(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import openlamp.io.files as files
    from openlamp.core.graph import PoseGraph
    from openlamp.io.session import read_session, write_session

    graph = tmp_path / "g.g2o"
    graph.write_text(GRAPH)
    plot, session = tmp_path / "o.png", tmp_path / "s.json.gz"
    plot.write_bytes(b"an earlier plot")
    session.write_bytes(b"an earlier session")
    real = files.os.replace

    def stopped_at_plot_or_session(source: str, target: str) -> None:
        if Path(target).name in {plot.name, session.name}:
            raise KeyboardInterrupt  # Ctrl-C while the new file is written beside the old
        real(source, target)

    monkeypatch.setattr(files.os, "replace", stopped_at_plot_or_session)
    result = runner.invoke(
        app, ["optimize", str(graph), "-o", str(tmp_path / "o.g2o"), "--plot", str(plot), "-q"]
    )
    assert result.exit_code != 0
    with pytest.raises(KeyboardInterrupt):
        write_session(session, PoseGraph(), {})
    assert plot.read_bytes() == b"an earlier plot" and session.read_bytes() == b"an earlier session"
    assert not list(tmp_path.glob(".*partial-*"))
    monkeypatch.undo()
    assert (
        runner.invoke(
            app, ["optimize", str(graph), "-o", str(tmp_path / "o.g2o"), "--plot", str(plot), "-q"]
        ).exit_code
        == 0
    )
    assert plot.read_bytes().startswith(b"\x89PNG")
    write_session(session, PoseGraph(), {})
    assert len(read_session(session).graph) == 0


def test_resection_refuses_to_write_its_station_over_the_prisms(tmp_path: Path) -> None:
    prisms = prisms_csv(tmp_path)
    before = prisms.read_text()
    assert_one_line_error(
        runner.invoke(app, ["resection", str(prisms), "-o", str(prisms)]), "is also an input"
    )
    assert prisms.read_text() == before
    station = tmp_path / "station.yaml"
    assert runner.invoke(app, ["resection", str(prisms), "-o", str(station), "-q"]).exit_code == 0
    measured = tmp_path / "m.csv"
    measured.write_text("id,sx,sy,sz\nX,1,2,3\n")
    over = ["resection", "--station", str(station), "--convert", str(measured), "--converted", str(station)]
    assert_one_line_error(runner.invoke(app, over), "--converted", "is also an input")


def test_settings_refuses_to_write_over_the_profile_it_reads(tmp_path: Path) -> None:
    mine = tmp_path / "mine.yaml"
    mine.write_text("robot:\n  node_spacing_m: 2.5\n")
    result = runner.invoke(app, ["settings", "--profile", str(mine), "-o", str(mine)])
    assert_one_line_error(result, "is also an input")
    assert mine.read_text() == "robot:\n  node_spacing_m: 2.5\n"


@pytest.mark.parametrize(
    ("output", "extra", "words"),
    [
        ("g.g2o/out.g2o", [], ["is a file, not a folder"]),
        (".", [], ["is a folder"]),
        ("/proc/out.g2o", [], ["system folder"]),
        ("/sys/out.g2o", [], ["system folder"]),
        ("/dev/full", [], ["system folder"]),
        ("a" * 300 + ".g2o", [], ["over the length limit"]),
        ("o.g2o", ["--plot", "x.xyz"], ["--plot", "unknown extension '.xyz'", ".png"]),
        ("o.g2o", ["--report", "g.g2o/r.json"], ["--report", "is a file, not a folder"]),
    ],
)
def test_an_output_path_that_cannot_be_written_is_one_line_before_any_work(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, output: str, extra: list[str], words: list[str]
) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / "g.g2o").write_text(GRAPH)
    assert_one_line_error(runner.invoke(app, ["optimize", "g.g2o", "-o", output, *extra]), *words)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["g.g2o"]


@pytest.mark.skipif(os.geteuid() == 0, reason="root writes into a read-only folder all the same")
def test_a_read_only_folder_is_refused_before_any_work(tmp_path: Path) -> None:
    (tmp_path / "g.g2o").write_text(GRAPH)
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    result = runner.invoke(app, ["optimize", str(tmp_path / "g.g2o"), "-o", str(locked / "o.g2o")])
    assert_one_line_error(result, "cannot write in")


def test_run_into_a_file_or_a_folder_it_reads_is_refused_before_the_replay(
    mission_folder: Path, tmp_path: Path
) -> None:
    a_file = tmp_path / "results"
    a_file.write_text("mine\n")
    cases = [
        (a_file, ["-o", "is a file"]),
        (mission_folder, ["-o", "holds an input"]),
        (mission_folder / "bag", ["-o", "holds an input"]),
        (a_file / "run", ["is a file, not a folder"]),
    ]
    for output, words in cases:
        result = runner.invoke(app, ["run", str(mission_folder), "-o", str(output)], env=WIDE)
        assert_one_line_error(result, *words)
        assert "replaying" not in result.output
    assert a_file.read_text() == "mine\n"


def test_run_refuses_a_folder_lamp_did_not_write(mission_folder: Path, tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("mine\n")
    result = runner.invoke(app, ["run", str(mission_folder), "-o", str(tmp_path)], env=WIDE)
    assert_one_line_error(result, "holds no finished lamp run", RECORD)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]


def test_a_finished_run_has_its_record_of_inputs_and_outputs(full_run: Any, mission_folder: Path) -> None:
    assert full_run.exit_code == 0, full_run.output
    record = read_record(full_run.folder)
    assert record is not None and record["kind"] == "run"
    assert record["openlamp"] and record["command"] and record["started"] <= record["finished"]
    inputs = {Path(entry["path"]).name: entry for entry in record["inputs"]}
    bag = mission_folder / "bag" / "bag.mcap"
    assert inputs["bag.mcap"]["size"] == bag.stat().st_size
    assert inputs["bag.mcap"]["sha256"] == hashlib.sha256(bag.read_bytes()).hexdigest()
    assert "alpha.tum" in inputs  # the ground truth read beside the bag
    outputs = {entry["path"] for entry in record["outputs"]}
    written = {str(p.relative_to(full_run.folder)) for p in full_run.folder.rglob("*") if p.is_file()}
    assert outputs == written - {RECORD}
    assert {"summary.json", "settings.yaml", "map.ply", "session.json.gz"} <= outputs
    assert any(path.startswith("report/") for path in outputs)
    assert not list(full_run.folder.parent.glob("*.partial-*"))


def test_a_re_used_run_folder_is_refused_and_overwrite_replaces_it_whole(
    full_run: Any, mission_folder: Path, tmp_path: Path
) -> None:
    old = tmp_path / "old"
    shutil.copytree(full_run.folder, old)
    stale = old / "trajectories" / "charlie.tum"  # a robot this mission does not have
    stale.write_text("0 0 0 0 0 0 0 1\n")
    args = ["run", str(mission_folder), "-o", str(old), "--processes", "0"]
    refused = runner.invoke(app, args, env=WIDE)
    assert_one_line_error(refused, "holds a finished run", "--overwrite")
    assert stale.is_file()
    again = runner.invoke(app, [*args, "--overwrite", "-q"], env=WIDE)
    assert again.exit_code == 0, again.output
    assert not stale.exists()
    assert sorted(p.name for p in (old / "trajectories").iterdir()) == ["alpha.tum", "bravo.tum"]
    assert read_record(old) is not None
    assert sorted(p.name for p in tmp_path.iterdir()) == ["old"]  # nothing partial or old left beside it


def test_a_run_stopped_with_ctrl_c_leaves_nothing_at_its_place(
    mission_folder: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import openlamp.runs.run_mission as run_mission

    def interrupted(*args: Any, **kwargs: Any) -> None:
        raise KeyboardInterrupt  # after summary.json, before settings.yaml: as issue 22 saw it

    monkeypatch.setattr(run_mission, "write_settings", interrupted)
    out = tmp_path / "run"
    result = runner.invoke(app, ["run", str(mission_folder), "-o", str(out), "--processes", "0"], env=WIDE)
    assert result.exit_code != 0
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def test_readers_warn_in_one_line_on_a_folder_without_its_record(
    full_run: Any, mission_folder: Path, tmp_path: Path
) -> None:
    mission = tmp_path / "mission"
    shutil.copytree(mission_folder, mission)
    (mission / RECORD).unlink()  # as an interrupted lamp simulate of an older openlamp left it
    result = runner.invoke(app, ["run", str(mission), "-o", str(tmp_path / "r"), "--robots-only"], env=WIDE)
    assert result.exit_code == 0, result.output
    warnings = [line for line in lines_of(result) if line.startswith("warning:")]
    assert len(warnings) == 1 and f"no {RECORD}" in warnings[0] and "incomplete" in warnings[0]
    run = tmp_path / "run"
    shutil.copytree(full_run.folder, run)
    (run / RECORD).unlink()
    fixes = tmp_path / "fixes.csv"
    fixes.write_text("robot,stamp,x,y,z\n")
    evaluated = runner.invoke(app, ["evaluate", str(run), "-o", str(tmp_path / "e"), "--fixes", str(fixes)])
    first = lines_of(evaluated)[0]
    assert first.startswith("warning:") and f"no {RECORD}" in first, evaluated.output


def test_evaluate_refuses_to_write_into_the_run_it_reads(full_run: Any, tmp_path: Path) -> None:
    summary = (full_run.folder / "summary.json").read_text()
    fixes = tmp_path / "fixes.csv"
    fixes.write_text("robot,stamp,x,y,z\nalpha,1,0,0,0\n")
    for output in (full_run.folder, full_run.folder.parent):
        result = runner.invoke(
            app, ["evaluate", str(full_run.folder), "-o", str(output), "--fixes", str(fixes)]
        )
        assert_one_line_error(result, "holds an input")
    assert (full_run.folder / "summary.json").read_text() == summary


def test_simulate_refuses_a_finished_mission_unless_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "mission"
    args = ["simulate", "-o", str(out), "--robots", "1", "--duration", "20", "-q"]
    assert runner.invoke(app, args).exit_code == 0
    record = read_record(out)
    assert record is not None and record["kind"] == "mission"
    assert "mission.png" in {entry["path"] for entry in record["outputs"]}
    bag = (out / "bag" / "bag.mcap").read_bytes()
    assert_one_line_error(runner.invoke(app, args), "holds a finished mission", "--overwrite")
    (out / "ground_truth" / "charlie.tum").write_text("0 0 0 0 0 0 0 1\n")
    again = runner.invoke(app, [*args, "--overwrite", "--seed", "4"])
    assert again.exit_code == 0, again.output
    assert (
        not (out / "ground_truth" / "charlie.tum").exists() and (out / "bag" / "bag.mcap").read_bytes() != bag
    )
    config = out / "mission.yaml"
    own = runner.invoke(app, ["simulate", "-o", str(out), "--config", str(config), "--overwrite"])
    assert_one_line_error(own, "holds an input")


def test_demo_replaces_its_own_finished_folder_and_refuses_any_other(tmp_path: Path) -> None:
    from openlamp.errors import ConfigError
    from openlamp.runs.run_folders import demo_folder

    finished = tmp_path / "finished"
    finished.mkdir()
    (finished / RECORD).write_text(json.dumps({"kind": "demo"}))
    demo_folder(finished, [])  # a second `make demo` on the same folder
    old = tmp_path / "old"
    (old / "mission").mkdir(parents=True)
    (old / "mission" / "mission.yaml").write_text("robots: 3\n")
    (old / "run").mkdir()
    (old / "run" / "summary.json").write_text("{}\n")
    demo_folder(old, [])  # an older openlamp's demo, no record yet
    (old / "mine.txt").write_text("keep me\n")
    with pytest.raises(ConfigError, match="holds no finished lamp demo"):
        demo_folder(old, [])
    a_run = tmp_path / "run"
    a_run.mkdir()
    (a_run / RECORD).write_text(json.dumps({"kind": "run"}))
    with pytest.raises(ConfigError, match="holds a lamp run, not a demo"):
        demo_folder(a_run, [])
