"""Staged folders (io.folder_record): whole or absent at their place, with a record that tells the truth."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from openlamp.errors import ConfigError, DataError
from openlamp.io.folder_record import RECORD, StagedFolder, read_record, record_problem


def test_a_staged_folder_appears_whole_with_its_record_of_inputs_and_outputs(tmp_path: Path) -> None:
    source = tmp_path / "in.txt"
    source.write_text("input\n")
    target = tmp_path / "out"
    with StagedFolder(target, "run", [source], command=["lamp", "run"]) as partial:
        assert partial.parent == tmp_path and ".partial-" in partial.name and not target.exists()
        (partial / "a.txt").write_text("a\n")
        (partial / "sub").mkdir()
        (partial / "sub" / "b.txt").write_text("bb\n")
    record = read_record(target)
    assert record is not None and record["kind"] == "run" and record["command"] == ["lamp", "run"]
    assert record["inputs"] == [
        {"path": str(source.resolve()), "size": 6, "sha256": hashlib.sha256(b"input\n").hexdigest()}
    ]
    assert [(e["path"], e["size"]) for e in record["outputs"]] == [("a.txt", 2), ("sub/b.txt", 3)]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["in.txt", "out"]
    assert record_problem(target, "run") is None
    assert "not an evaluation" in (record_problem(target, "evaluation") or "")
    assert "holds a run" in (record_problem(target, "evaluation") or "")


def test_an_exception_in_the_block_leaves_the_old_folder_as_it_was(tmp_path: Path) -> None:
    target = tmp_path / "out"
    with StagedFolder(target, "run") as partial:
        (partial / "old.txt").write_text("old\n")
    with pytest.raises(KeyboardInterrupt), StagedFolder(target, "run", overwrite=True) as partial:
        (partial / "new.txt").write_text("new\n")
        raise KeyboardInterrupt
    assert sorted(p.name for p in target.iterdir()) == [RECORD, "old.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_overwrite_replaces_a_finished_folder_whole_and_only_one_of_its_kind(tmp_path: Path) -> None:
    target = tmp_path / "out"
    with StagedFolder(target, "run") as partial:
        (partial / "stale.txt").write_text("old\n")
    with pytest.raises(ConfigError, match="--overwrite"):
        StagedFolder(target, "run")
    with pytest.raises(ConfigError, match="holds a lamp run, not a mission"):
        StagedFolder(target, "mission", overwrite=True)
    with StagedFolder(target, "run", overwrite=True) as partial:
        (partial / "fresh.txt").write_text("new\n")
    assert sorted(p.name for p in target.iterdir()) == ["fresh.txt", RECORD]
    (tmp_path / "foreign").mkdir()
    (tmp_path / "foreign" / "notes.txt").write_text("mine\n")
    with pytest.raises(ConfigError, match="holds no finished lamp run"):
        StagedFolder(tmp_path / "foreign", "run", overwrite=True)
    (tmp_path / "a_file").write_text("x\n")
    with pytest.raises(ConfigError, match="is a file"):
        StagedFolder(tmp_path / "a_file", "run")


def test_a_folder_staged_inside_another_records_its_inputs_where_they_end_up(tmp_path: Path) -> None:
    demo = tmp_path / "demo"
    with StagedFolder(demo, "demo") as outer:
        (outer / "mission").mkdir()
        (outer / "mission" / "bag.mcap").write_bytes(b"bag")
        with StagedFolder(outer / "run", "run", [outer / "mission"]) as inner:
            (inner / "summary.json").write_text("{}\n")
    record = read_record(demo / "run")
    assert record is not None
    assert [e["path"] for e in record["inputs"]] == [str(demo.resolve() / "mission" / "bag.mcap")]
    assert record_problem(demo, "demo") is None and record_problem(demo / "run", "run") is None
    outer = read_record(demo)
    assert outer is not None
    digests = {e["path"]: e["sha256"] for e in outer["outputs"]}
    assert digests["mission/bag.mcap"] == hashlib.sha256(b"bag").hexdigest()
    assert digests["run/summary.json"] == hashlib.sha256(b"{}\n").hexdigest()  # from the run's own record
    assert {"run/lamp.json", "mission/bag.mcap"} <= set(digests)


def test_a_full_disk_in_the_block_is_one_data_error_and_leaves_nothing(tmp_path: Path) -> None:
    target = tmp_path / "out"
    full = r"out was not written: No space left on device \(.*map.ply\)"
    with pytest.raises(DataError, match=full), StagedFolder(target, "run") as partial:
        raise OSError(28, "No space left on device", str(partial / "map.ply"))
    assert list(tmp_path.iterdir()) == []
