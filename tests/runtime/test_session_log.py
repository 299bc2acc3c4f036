"""The base's session log: contiguous delivery, held gaps, duplicates, replay in delivery order, kill -9."""

from __future__ import annotations

import inspect
import logging
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from openlamp.errors import DataError
from openlamp.runtime.outbox import Outbox
from openlamp.runtime.segment_files import encode_record
from openlamp.runtime.session_log import SessionLog

SRC = Path(__file__).resolve().parents[2] / "src"


pytestmark = pytest.mark.usefixtures("syncs")


def item(robot: str, seq: int) -> bytes:
    """A payload that says whose item it is."""
    return f"{robot}:{seq}:".encode() * (1 + seq % 7)


def seg_files(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.seg"))


def test_items_in_order_are_delivered_at_once_and_acked(tmp_path: Path) -> None:
    with SessionLog(tmp_path / "log") as log:
        for seq in (1, 2, 3):
            assert log.accept("a", seq, item("a", seq)) == [(seq, item("a", seq))]
        assert log.acked_upto("a") == 3 and log.acked_upto("b") == 0
        assert log.robots() == ["a"]


def test_a_duplicate_is_dropped_counted_and_not_written(tmp_path: Path) -> None:
    with SessionLog(tmp_path / "log") as log:
        log.accept("a", 1, item("a", 1))
        log.accept("a", 3, item("a", 3))
        size = seg_files(tmp_path / "log")[0].stat().st_size
        assert log.accept("a", 1, item("a", 1)) == []  # already delivered
        assert log.accept("a", 3, item("a", 3)) == []  # already held
        assert log.counts["duplicate"] == 2
        assert seg_files(tmp_path / "log")[0].stat().st_size == size


def test_items_ahead_of_a_gap_are_held_until_it_is_filled(tmp_path: Path) -> None:
    with SessionLog(tmp_path / "log") as log:
        assert log.accept("a", 3, item("a", 3)) == []
        assert log.accept("a", 5, item("a", 5)) == []
        assert log.held("a") == [3, 5] and log.acked_upto("a") == 0
        assert log.counts["held"] == 2
        assert log.accept("a", 1, item("a", 1)) == [(1, item("a", 1))]
        assert log.accept("a", 2, item("a", 2)) == [(2, item("a", 2)), (3, item("a", 3))]
        assert log.acked_upto("a") == 3 and log.held("a") == [5]
        assert log.accept("a", 4, item("a", 4)) == [(4, item("a", 4)), (5, item("a", 5))]
        assert log.held("a") == []


def test_held_items_survive_a_restart_and_are_not_needed_again(tmp_path: Path) -> None:
    with SessionLog(tmp_path / "log") as log:
        log.accept("a", 2, item("a", 2))
        log.accept("a", 3, item("a", 3))
    with SessionLog(tmp_path / "log") as log:
        assert log.held("a") == [2, 3] and log.acked_upto("a") == 0
        assert log.accept("a", 3, item("a", 3)) == []  # a resend after the restart: a duplicate
        assert log.accept("a", 1, item("a", 1)) == [(s, item("a", s)) for s in (1, 2, 3)]
        assert log.acked_upto("a") == 3


def test_delivered_replays_items_and_operator_entries_in_first_delivery_order(tmp_path: Path) -> None:
    folder = tmp_path / "log"
    live: list[tuple[str, int, bytes]] = []
    with SessionLog(folder, segment_bytes=64) as log:  # small segments: the replay crosses files
        for robot, seq in [("a", 2), ("b", 1), ("a", 1), ("b", 3), ("a", 3)]:
            live += [(robot, s, p) for s, p in log.accept(robot, seq, item(robot, seq))]
            if (robot, seq) == ("b", 1):
                log.log_operator(b"close a1 b1")
                live.append(("", 0, b"close a1 b1"))
        assert len(seg_files(folder)) > 2
        assert list(log.delivered()) == live
    assert [(r, s) for r, s, _ in live] == [("b", 1), ("", 0), ("a", 1), ("a", 2), ("a", 3)]
    with SessionLog(folder) as again:
        assert list(again.delivered()) == live
        assert again.operator_entries == 1 and again.held("b") == [3]


def test_delivered_reads_the_log_as_it_stood_while_accepts_go_on(tmp_path: Path) -> None:
    with SessionLog(tmp_path / "log") as log:
        log.accept("a", 1, b"1")
        replay = log.delivered()
        assert next(replay) == ("a", 1, b"1")
        log.accept("a", 2, b"2")
        assert list(replay) == []
        assert [s for _, s, _ in log.delivered()] == [1, 2]


def test_an_item_far_ahead_is_refused_and_counted(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with SessionLog(tmp_path / "log", max_ahead=10) as log, caplog.at_level(logging.WARNING):
        assert log.accept("a", 12, b"x") == []
        assert log.counts["too_far_ahead"] == 1 and log.held("a") == []
        assert "more than 10 past its acked seq" in caplog.text
        assert log.accept("a", 13, b"x") == []  # counted again, not logged again
        assert log.counts["too_far_ahead"] == 2 and len(caplog.records) == 1
        assert log.accept("a", 10, b"x") == [] and log.held("a") == [10]


@pytest.mark.parametrize(
    ("robot", "seq", "message"),
    [
        ("", 1, "needs a robot name"),
        ("a", 0, "needs a seq >= 1"),
        ("a", True, "needs a seq"),
        ("é" * 200, 1, "255"),
    ],
)
def test_a_bad_robot_or_seq_is_a_clear_error(tmp_path: Path, robot: str, seq: int, message: str) -> None:
    with SessionLog(tmp_path / "log") as log, pytest.raises(DataError, match=message):
        log.accept(robot, seq, b"x")


def test_a_torn_tail_is_dropped_and_the_rest_replays(tmp_path: Path) -> None:
    folder = tmp_path / "log"
    with SessionLog(folder) as log:
        log.accept("a", 1, b"one")
        log.accept("a", 2, b"two")
    last = seg_files(folder)[-1]
    os.truncate(last, last.stat().st_size - 2)
    with SessionLog(folder) as log:
        assert log.counts["torn_tail"] == 1 and log.acked_upto("a") == 1
        assert log.accept("a", 2, b"two") == [(2, b"two")]
        assert [s for _, s, _ in log.delivered()] == [1, 2]


def test_a_record_that_is_not_a_session_entry_is_reported(tmp_path: Path) -> None:
    folder = tmp_path / "log"
    with SessionLog(folder) as log:
        log.accept("a", 1, b"one")
    with seg_files(folder)[0].open("ab") as handle:
        handle.write(encode_record(2, b"\x07garbage"))  # a good checksum around a bad body
    with pytest.raises(DataError, match=r"record at byte \d+ is not a session-log entry"):
        SessionLog(folder)


def test_a_log_missing_its_first_segment_is_reported(tmp_path: Path) -> None:
    folder = tmp_path / "log"
    with SessionLog(folder, segment_bytes=1) as log:
        log.accept("a", 1, b"one")
        log.accept("a", 2, b"two")
    seg_files(folder)[0].unlink()
    with pytest.raises(DataError, match="starts at record 2, not 1"):
        SessionLog(folder)


def test_an_outbox_folder_is_not_a_session_log(tmp_path: Path) -> None:
    Outbox(tmp_path / "box", "a").close()
    with pytest.raises(DataError, match="holds an openlamp 'outbox', not a session log"):
        SessionLog(tmp_path / "box")


# -- kill -9 -------------------------------------------------------------------------------------------
def schedule(seed: int) -> list[tuple[str, int]]:
    """What the robots send: each robot's stream slightly shuffled, with resends, two robots mixed."""
    rng = random.Random(seed)
    streams = {}
    for robot in ("a", "b"):
        seqs = list(range(1, 400))
        for i in range(0, len(seqs) - 4, 3):
            window = seqs[i : i + 4]
            rng.shuffle(window)
            seqs[i : i + 4] = window
        seqs += rng.sample(seqs, 40)  # resends: duplicates
        streams[robot] = seqs
    out: list[tuple[str, int]] = []
    while streams["a"] or streams["b"]:
        robot = rng.choice([r for r in streams if streams[r]])
        out.append((robot, streams[robot].pop(0)))
    return out


CHILD_HEAD = """
import os, random, sys
from pathlib import Path
from openlamp.runtime.session_log import SessionLog
"""
CHILD = (
    CHILD_HEAD
    + inspect.getsource(item)
    + inspect.getsource(schedule)
    + """
folder, seed, fd = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
log = SessionLog(folder, segment_bytes=4000)
os.write(fd, f"start {sum(1 for _ in log.delivered())}\\n".encode())
os.write(fd, b"ready\\n")
rng = random.Random(seed)
for n, (robot, seq) in enumerate(schedule(seed)):
    out = log.accept(robot, seq, item(robot, seq))
    os.write(fd, "".join(f"d {robot} {s}\\n" for s, _ in out).encode() + f"x {robot} {seq}\\n".encode())
    if rng.random() < 0.05:
        log.log_operator(f"op {seed} {n}".encode())
        os.write(fd, f"o {seed} {n}\\n".encode())
os.write(fd, b"done\\n")
"""
)


def run_and_kill(args: list[str], delay: float) -> list[str]:
    """Run the child, SIGKILL it ``delay`` s after it says ready (unless done); the lines it wrote."""
    read_end, write_end = os.pipe()
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, *args, str(write_end)],
        pass_fds=[write_end],
        env={**os.environ, "PYTHONPATH": str(SRC)},
    )
    os.close(write_end)
    reader = os.fdopen(read_end, "rb")
    try:
        start = reader.readline().decode()
        assert reader.readline() == b"ready\n", "the child did not start"
        time.sleep(delay)
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
        return [start.strip(), *reader.read().decode().splitlines()]
    finally:
        reader.close()
        if child.poll() is None:
            child.kill()


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_every_accepted_item_survives_kill_9_and_replays_in_the_order_it_was_delivered(
    tmp_path: Path, seed: int
) -> None:
    rng = random.Random(seed)
    folder = tmp_path / "log"
    accepted: set[tuple[str, int]] = set()
    rounds: list[tuple[int, list[tuple[str, int]]]] = []
    operators: list[bytes] = []
    for _ in range(2):
        lines = run_and_kill([str(folder), str(rng.randrange(1 << 30))], rng.uniform(0.02, 0.15))
        start, live = int(lines[0].split()[1]), []
        for line in lines[1:]:
            what, *rest = line.split()
            if what == "x":
                accepted.add((rest[0], int(rest[1])))
            elif what == "d":
                live.append((rest[0], int(rest[1])))
            elif what == "o":
                live.append(("", 0))
                operators.append(f"op {rest[0]} {rest[1]}".encode())
        rounds.append((start, live))
    with SessionLog(folder) as log:
        replay = list(log.delivered())
        for robot, seq in accepted:
            assert seq <= log.acked_upto(robot) or seq in log.held(robot), (robot, seq)
        order = [(robot, seq) for robot, seq, _ in replay]
        for start, live in rounds:
            assert order[start : start + len(live)] == live
        for robot in ("a", "b"):
            assert [s for r, s in order if r == robot] == list(range(1, log.acked_upto(robot) + 1))
        assert all(p == item(r, s) for r, s, p in replay if r)
        assert set(operators) <= {p for r, _, p in replay if not r}
    assert accepted


@pytest.mark.parametrize("seed", [0, 1])
def test_random_accepts_and_reopens_match_a_simple_model(tmp_path: Path, seed: int) -> None:
    rng = random.Random(seed)
    folder = tmp_path / "log"
    log = SessionLog(folder, segment_bytes=rng.choice([1, 200]))
    received: dict[str, set[int]] = {"a": set(), "b": set()}
    order: list[tuple[str, int]] = []
    for step in range(200):
        if rng.random() < 0.1:
            log.close()
            log = SessionLog(folder, segment_bytes=rng.choice([1, 200]))
            continue
        if rng.random() < 0.05:
            log.log_operator(f"op{step}".encode())
            order.append(("", 0))
            continue
        robot = rng.choice("ab")
        acked = log.acked_upto(robot)
        seq = rng.randint(max(1, acked - 2), acked + 4)
        out = log.accept(robot, seq, item(robot, seq))
        received[robot].add(seq)
        contiguous = 0
        while contiguous + 1 in received[robot]:
            contiguous += 1
        assert [s for s, _ in out] == list(range(acked + 1, contiguous + 1))
        assert all(p == item(robot, s) for s, p in out)
        order += [(robot, s) for s, _ in out]
        assert log.acked_upto(robot) == contiguous
        assert log.held(robot) == sorted(s for s in received[robot] if s > contiguous)
    assert [(r, s) for r, s, _ in log.delivered()] == order
    log.close()


def test_a_batch_of_accepts_is_one_sync_and_the_same_as_one_by_one(tmp_path: Path, syncs: list[int]) -> None:
    items = [
        ("a", 2, b"a2"),
        ("b", 1, b"b1"),
        ("a", 2, b"a2"),
        ("a", 1, b"a1"),
        ("b", 1, b"b1"),
        ("a", 4, b"a4"),
    ]
    with SessionLog(tmp_path / "one") as one:
        singly = [(r, s, p) for r, q, d in items for s, p in one.accept(r, q, d)]
        counts = one.counts.copy()
    with SessionLog(tmp_path / "many") as many:
        syncs.clear()
        assert many.accept_many(items) == singly == [("b", 1, b"b1"), ("a", 1, b"a1"), ("a", 2, b"a2")]
        assert len(syncs) == 3  # the new segment's file and folder, then the whole batch
        syncs.clear()
        many.accept_many([("b", 2, b"b2"), ("b", 3, b"b3")])
        assert len(syncs) == 1
        assert many.counts == counts and many.held("a") == [4]
        assert list(many.delivered()) == [*singly, ("b", 2, b"b2"), ("b", 3, b"b3")]
        with pytest.raises(DataError, match="needs a seq"):
            many.accept_many([("a", 5, b"x"), ("a", -1, b"y")])
        assert many.held("a") == [4]  # a bad item refuses the whole batch before anything is written
