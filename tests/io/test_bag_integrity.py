"""Damaged bags: a chunk whose bytes were flipped and a file cut short are skipped with one warning each,
counted in the run's summary, or stop `lamp run --strict`."""

from __future__ import annotations

import json
import logging
import shutil
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from openlamp.cli.main import app
from openlamp.core.messages import Imu, SensorMessage
from openlamp.errors import DataError
from openlamp.io import mcap_integrity
from openlamp.io.ros import BagReport, BagWriter, check_bag, read_bag
from openlamp.io.ros_codec import stamp_ns

EPOCH = 1_700_000_000.0
runner = CliRunner()


def _messages(count: int = 4000) -> list[SensorMessage]:
    """Enough IMU messages for several of the writer's 1 MB chunks."""
    rng = np.random.default_rng(3)
    return [Imu("alpha", EPOCH + 0.01 * k, rng.normal(size=3), rng.normal(size=3)) for k in range(count)]


def _written(folder: Path, messages: list[SensorMessage]) -> Path:
    with BagWriter(folder) as bag:
        for message in messages:
            bag.write(message)
    return folder


def _flip_middle(mcap: Path, count: int = 2000) -> None:
    data = bytearray(mcap.read_bytes())
    middle = len(data) // 2
    for i in range(middle, middle + count):
        data[i] ^= 0xFF
    mcap.write_bytes(bytes(data))


def test_every_chunk_a_bag_writer_closes_carries_its_crc(tmp_path: Path) -> None:
    bag = _written(tmp_path / "bag", _messages())
    chunks, cut = mcap_integrity.walk_chunks(bag / "bag.mcap")
    assert len(chunks) >= 2 and cut is None
    assert all(chunk.crc != 0 for chunk in chunks)


def test_a_flipped_chunk_is_skipped_with_one_warning_saying_where_and_how_many(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    messages = _messages()
    bag = _written(tmp_path / "bag", messages)
    _flip_middle(bag / "bag.mcap")
    report = BagReport()
    with caplog.at_level(logging.WARNING, logger="openlamp.io.ros"):
        back = list(read_bag(bag, report=report))
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 1, warnings
    assert "bag.mcap: CRC mismatch at byte" in warnings[0] and "messages lost" in warnings[0]
    lost = len(messages) - len(back)
    assert 0 < lost < len(messages)
    assert f"{lost:,} messages lost" in warnings[0]
    ((reason, count),) = report.skipped.items()
    assert "CRC mismatch" in reason and count == lost
    # What is read is what was written, in order, around the hole.
    stamps = {stamp_ns(m.stamp) for m in messages}
    assert all(stamp_ns(m.stamp) in stamps for m in back)
    assert [m.stamp for m in back] == sorted(m.stamp for m in back)
    with pytest.raises(DataError, match=r"bag\.mcap: CRC mismatch at byte [\d,]+.*messages cannot be read"):
        check_bag(bag)
    with pytest.raises(DataError, match="CRC mismatch"):
        list(read_bag(bag, strict=True))


def test_a_bag_cut_short_is_read_up_to_the_cut_with_one_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    messages = _messages()
    bag = _written(tmp_path / "bag", messages)
    data = (bag / "bag.mcap").read_bytes()
    (bag / "bag.mcap").write_bytes(data[: int(0.7 * len(data))])
    report = BagReport()
    with caplog.at_level(logging.WARNING, logger="openlamp.io.ros"):
        back = list(read_bag(bag, report=report))
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 1 and "cut short at byte" in warnings[0], warnings
    assert 0 < len(back) < len(messages)
    assert [stamp_ns(m.stamp) for m in back] == [stamp_ns(m.stamp) for m in messages[: len(back)]]
    # metadata.yaml still counts every message written: the loss is known exactly.
    assert sum(report.skipped.values()) == len(messages) - len(back)
    with pytest.raises(DataError, match="cut short"):
        check_bag(bag)


@pytest.fixture
def damaged_mission(one_robot_60s_folder: tuple[Path, Mapping[str, int]], tmp_path: Path) -> Path:
    """A copy of a simulated mission with 2,000 bytes flipped in the middle of its MCAP file."""
    folder = tmp_path / "mission"
    shutil.copytree(one_robot_60s_folder[0], folder)
    (mcap,) = (folder / "bag").glob("*.mcap")
    _flip_middle(mcap)
    return folder


def test_lamp_run_on_a_flipped_bag_warns_once_and_marks_the_summary_and_strict_stops(
    damaged_mission: Path, tmp_path: Path
) -> None:
    strict = runner.invoke(app, ["run", str(damaged_mission), "-o", str(tmp_path / "strict"), "--strict"])
    assert strict.exit_code == 1
    assert "CRC mismatch at byte" in strict.output and len(strict.output.strip().splitlines()) == 1
    assert not (tmp_path / "strict" / "summary.json").exists()
    out = tmp_path / "run"
    result = runner.invoke(app, ["run", str(damaged_mission), "-o", str(out), "--processes", "2"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    damaged = {k: v for k, v in summary["skipped_by_reason"].items() if "CRC mismatch" in k}
    assert len(damaged) == 1 and next(iter(damaged.values())) > 0
    assert "CRC mismatch" in result.output


def test_lamp_run_on_a_bag_cut_short_runs_on_what_was_read_and_marks_the_summary(
    one_robot_60s_folder: tuple[Path, Mapping[str, int]], tmp_path: Path
) -> None:
    folder = tmp_path / "mission"
    shutil.copytree(one_robot_60s_folder[0], folder)
    (mcap,) = (folder / "bag").glob("*.mcap")
    data = mcap.read_bytes()
    mcap.write_bytes(data[: int(0.8 * len(data))])
    out = tmp_path / "run"
    result = runner.invoke(app, ["run", str(folder), "-o", str(out), "--processes", "0"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    ((reason, lost),) = [(k, v) for k, v in summary["skipped_by_reason"].items() if "cut short" in k]
    assert lost > 0 and "bag.mcap: cut short at byte" in reason
    strict = runner.invoke(app, ["run", str(folder), "-o", str(tmp_path / "strict"), "--strict"])
    assert strict.exit_code == 1 and "cut short" in strict.output
