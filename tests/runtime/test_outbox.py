"""The robot's durable outbox: numbering, acks, compaction, reopening, torn tails, refusals, kill -9."""

from __future__ import annotations

import errno
import inspect
import logging
import os
import random
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from openlamp.errors import DataError
from openlamp.runtime import segment_files
from openlamp.runtime.outbox import Outbox, _slot, read_acked
from openlamp.runtime.segment_files import HEADER, MAGIC, summarize
from openlamp.runtime.session_log import SessionLog

SRC = Path(__file__).resolve().parents[2] / "src"


pytestmark = pytest.mark.usefixtures("syncs")


def payload(seq: int) -> bytes:
    """A payload that says which seq it is, of a size that varies with it (up to a big scan's)."""
    size = random.Random(seq).choice([0, 7, 300, 4_000, 40_000, 250_000])
    return (seq.to_bytes(8, "little") * (size // 8 + 1))[:size]


def segments(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.seg"))


def filled(folder: Path, count: int, **kwargs: int) -> Outbox:
    box = Outbox(folder, "a", **kwargs)
    for seq in range(1, count + 1):
        assert box.append(payload(seq)) == seq
    return box


def test_appended_items_come_back_in_seq_order_after_a_reopen(tmp_path: Path) -> None:
    box = filled(tmp_path / "out", 5)
    assert (box.next_seq, box.acked_upto, box.backlog) == (6, 0, 5)
    box.close()
    with Outbox(tmp_path / "out", "a") as again:
        assert again.unacked() == [(s, payload(s)) for s in range(1, 6)]
        assert again.append(b"more") == 6
        assert again.unacked(limit=2) == [(1, payload(1)), (2, payload(2))]
        assert again.robot == "a"


def test_an_ack_drops_items_is_idempotent_and_ignores_an_older_ack(tmp_path: Path) -> None:
    box = filled(tmp_path / "out", 6)
    box.ack(3)
    box.ack(3)
    box.ack(1)
    assert box.acked_upto == 3
    assert [s for s, _ in box.unacked()] == [4, 5, 6]
    box.close()
    with Outbox(tmp_path / "out", "a") as again:
        assert again.acked_upto == 3
        assert [s for s, _ in again.unacked()] == [4, 5, 6]


def test_an_ack_beyond_the_last_seq_is_counted_logged_and_cut(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    box = filled(tmp_path / "out", 3)
    with caplog.at_level(logging.WARNING):
        box.ack(10)
    assert box.acked_upto == 3 and box.unacked() == [] and box.next_seq == 4
    assert box.counts["ack_beyond_appended"] == 1
    assert "only 3 items were ever appended" in caplog.text
    box.ack(11)  # nothing left to ack: counted, nothing written
    assert box.counts["ack_beyond_appended"] == 2 and box.acked_upto == 3


def test_compaction_removes_acked_segments_and_numbering_survives_an_empty_folder(tmp_path: Path) -> None:
    folder = tmp_path / "out"
    box = filled(folder, 12, segment_bytes=300)  # every record of ~300 bytes or more starts a segment
    before = len(segments(folder))
    assert before == box.segment_count > 3
    box.ack(7)
    assert len(segments(folder)) < before
    assert [s for s, _ in box.unacked()] == list(range(8, 13))
    box.ack(12)
    box.close()
    with Outbox(folder, "a", segment_bytes=300) as again:
        assert again.next_seq == 13 and again.backlog == 0
        assert again.append(b"x") == 13
    assert not list(folder.glob("*.trash")) and not list(folder.glob("*.tmp"))


def test_a_compaction_cut_short_is_finished_at_the_next_open(tmp_path: Path) -> None:
    folder = tmp_path / "out"
    box = filled(folder, 8, segment_bytes=1)  # one record per segment
    box.close()
    # What a process killed between writing the ack and removing the files leaves behind.
    (folder / "acked").write_bytes(_slot(5) + _slot(2))
    first = segments(folder)[0]
    first.rename(first.with_name(first.name + ".trash"))
    with Outbox(folder, "a", segment_bytes=1) as again:
        assert [s for s, _ in again.unacked()] == [6, 7, 8]
    assert len(segments(folder)) == 3 and not list(folder.glob("*.trash"))


@pytest.mark.parametrize("cut", [1, HEADER.size - 1, HEADER.size, HEADER.size + 5, -1])
def test_a_torn_last_record_is_dropped_with_one_warning(
    tmp_path: Path, caplog: pytest.LogCaptureFixture, cut: int
) -> None:
    folder = tmp_path / "out"
    filled(folder, 3).close()
    last = segments(folder)[-1]
    record = HEADER.size + len(payload(3))
    size = last.stat().st_size
    os.truncate(last, size - record + (cut if cut > 0 else record + cut))
    with caplog.at_level(logging.WARNING), Outbox(folder, "a") as again:
        assert again.unacked() == [(1, payload(1)), (2, payload(2))]
        assert again.counts["torn_tail"] == 1
        assert again.append(b"after") == 3
    assert len([r for r in caplog.records if r.levelno == logging.WARNING]) == 1
    assert "being written when the process stopped" in caplog.text
    with Outbox(folder, "a") as third:
        assert third.unacked()[-1] == (3, b"after") and third.counts["torn_tail"] == 0


def test_a_last_segment_cut_at_any_byte_reopens_to_the_records_before_the_cut(tmp_path: Path) -> None:
    sizes = [3, 0, 11, 5]
    base = tmp_path / "whole"
    with Outbox(base, "a") as box:
        for size in sizes:
            box.append(bytes([size]) * size)
    data = segments(base)[0].read_bytes()
    ends = [len(MAGIC)]
    for size in sizes:
        ends.append(ends[-1] + HEADER.size + size)
    assert ends[-1] == len(data)
    for cut in range(len(MAGIC), len(data)):
        folder = tmp_path / f"cut{cut}"
        folder.mkdir()
        (folder / "manifest.json").write_bytes((base / "manifest.json").read_bytes())
        (folder / segments(base)[0].name).write_bytes(data[:cut])
        with Outbox(folder, "a") as box:
            whole = sum(end <= cut for end in ends[1:])
            assert [len(p) for _, p in box.unacked()] == sizes[:whole]
            assert box.counts["torn_tail"] == (cut not in ends)
            assert box.next_seq == whole + 1


def test_a_tail_of_zeros_from_a_power_cut_is_dropped(tmp_path: Path) -> None:
    folder = tmp_path / "out"
    filled(folder, 2).close()
    with segments(folder)[-1].open("ab") as handle:
        handle.write(bytes(5000))
    with Outbox(folder, "a") as again:
        assert [s for s, _ in again.unacked()] == [1, 2] and again.counts["torn_tail"] == 1


def test_a_segment_cut_inside_its_magic_is_removed(tmp_path: Path) -> None:
    folder = tmp_path / "out"
    filled(folder, 2, segment_bytes=1).close()
    os.truncate(segments(folder)[-1], 3)
    with Outbox(folder, "a", segment_bytes=1) as again:
        assert [s for s, _ in again.unacked()] == [1] and again.next_seq == 2
        assert again.append(b"b") == 2


def test_corruption_in_the_middle_of_a_segment_is_a_one_line_error_with_file_and_offset(
    tmp_path: Path,
) -> None:
    folder = tmp_path / "out"
    filled(folder, 3).close()
    path = segments(folder)[0]
    data = bytearray(path.read_bytes())
    data[len(MAGIC) + HEADER.size] ^= 0xFF  # first payload byte of record 1
    path.write_bytes(bytes(data))
    with pytest.raises(
        DataError, match=rf"{path.name}: corrupt record at byte {len(MAGIC)} \(a CRC mismatch\)"
    ):
        Outbox(folder, "a")


def test_a_bad_record_at_the_end_of_an_earlier_segment_is_corruption_not_a_torn_tail(tmp_path: Path) -> None:
    folder = tmp_path / "out"
    filled(folder, 3, segment_bytes=1).close()
    first = segments(folder)[0]
    os.truncate(first, first.stat().st_size - 1)
    with pytest.raises(DataError, match="corrupt record at byte 8"):
        Outbox(folder, "a")


def test_a_missing_segment_is_reported(tmp_path: Path) -> None:
    folder = tmp_path / "out"
    filled(folder, 3, segment_bytes=1).close()
    segments(folder)[1].unlink()
    with pytest.raises(DataError, match="starts at seq 3 but the segment before it ends at 1"):
        Outbox(folder, "a")
    segments(folder)[0].unlink()
    with pytest.raises(DataError, match=r"items 1\.\.2 are missing"):
        Outbox(folder, "a")


def test_records_that_disagree_with_their_segment_name_are_reported(tmp_path: Path) -> None:
    folder = tmp_path / "out"
    filled(folder, 2).close()
    segments(folder)[0].rename(folder / "00000000000000000005.seg")
    with pytest.raises(DataError, match="record at byte 8 has seq 1, expected 5"):
        Outbox(folder, "a")


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        (
            lambda f: (f / "notes.txt").write_text("x"),
            r"holds other files \(notes.txt\) and no manifest.json",
        ),
        (lambda f: SessionLog(f).close(), "holds an openlamp 'session log', not an outbox"),
        (lambda f: Outbox(f, "b").close(), "this is robot 'b''s outbox, not 'a''s"),
        (
            lambda f: (f / "manifest.json").write_text('{"kind": "outbox", "robot": "a", "format": 9}'),
            "outbox format 9; this openlamp reads 1",
        ),
        (lambda f: (f / "manifest.json").write_text("{not json"), "manifest.json: unreadable"),
    ],
    ids=["other files", "a session log", "another robot", "a newer format", "a broken manifest"],
)
def test_a_folder_of_other_data_is_refused(tmp_path: Path, setup: object, message: str) -> None:
    folder = tmp_path / "out"
    folder.mkdir()
    setup(folder)  # type: ignore[operator]
    with pytest.raises(DataError, match=message):
        Outbox(folder, "a")


def test_a_file_in_place_of_the_folder_is_refused(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("x")
    with pytest.raises(DataError, match="not a folder"):
        Outbox(tmp_path / "file", "a")


def test_the_ack_survives_a_torn_copy_and_both_copies_torn_is_an_error(tmp_path: Path) -> None:
    folder = tmp_path / "out"
    box = filled(folder, 5)
    for upto in (1, 2, 3):
        box.ack(upto)
    box.close()
    data = bytearray((folder / "acked").read_bytes())
    assert len(data) == 24
    data[0] ^= 0xFF  # the copy written last (slot 0: acks 1 and 3)
    (folder / "acked").write_bytes(bytes(data))
    with Outbox(folder, "a") as again:
        assert again.acked_upto == 2 and again.unacked()[0][0] == 3
        again.ack(4)
    data = bytearray((folder / "acked").read_bytes())
    data[4] ^= 1
    data[20] ^= 1
    (folder / "acked").write_bytes(bytes(data))
    with pytest.raises(DataError, match="both copies of the acknowledged seq are corrupt"):
        Outbox(folder, "a")


def test_a_failed_write_is_cut_off_so_the_next_append_follows_good_data(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    box = filled(tmp_path / "out", 2)
    real_write = os.write

    def half_then_full(fd: int, data: bytes) -> int:
        real_write(fd, bytes(data[: len(data) // 2]))
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(segment_files.os, "write", half_then_full)
    with pytest.raises(OSError, match="No space left"):
        box.append(b"x" * 100)
    monkeypatch.undo()
    assert box.append(b"y") == 3
    box.close()
    with Outbox(tmp_path / "out", "a") as again:
        assert again.unacked()[-1] == (3, b"y") and again.counts["torn_tail"] == 0


def test_a_second_process_cannot_open_an_open_outbox(tmp_path: Path) -> None:
    box = filled(tmp_path / "out", 1)
    with pytest.raises(DataError, match=r"already open \(in another process, or in this one\)"):
        Outbox(tmp_path / "out", "a")
    box.close()
    Outbox(tmp_path / "out").close()  # no robot given: any robot's outbox opens


def test_a_payload_must_be_bytes(tmp_path: Path) -> None:
    with Outbox(tmp_path / "out", "a") as box:
        with pytest.raises(TypeError, match="must be bytes, got str"):
            box.append("text")  # type: ignore[arg-type]
        assert box.append(bytearray(b"ok")) == 1


def test_appends_and_acks_from_several_threads_lose_nothing(tmp_path: Path) -> None:
    box = Outbox(tmp_path / "out", "a", segment_bytes=2_000)
    got: list[int] = []

    def producer() -> None:
        for _ in range(20):
            got.append(box.append(b"p" * 100))

    threads = [threading.Thread(target=producer) for _ in range(3)]
    for thread in threads:
        thread.start()
    for upto in range(0, 50, 5):
        box.ack(min(upto, box.next_seq - 1))
    for thread in threads:
        thread.join()
    assert sorted(got) == list(range(1, 61))
    seqs = [s for s, _ in box.unacked()]
    assert seqs == list(range(box.acked_upto + 1, 61))
    box.close()


# -- kill -9 -------------------------------------------------------------------------------------------
CHILD_HEAD = """
import os, random, sys
from pathlib import Path
from openlamp.runtime import segment_files
from openlamp.runtime.outbox import Outbox, _slot, read_acked
"""
CHILD = (
    CHILD_HEAD
    + inspect.getsource(payload)
    + """
folder, seed, fd = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
rng = random.Random(seed)
box = Outbox(folder, "a", segment_bytes=200_000)
os.write(fd, b"ready\\n")
while True:
    seq = box.append(payload(box.next_seq))
    os.write(fd, f"a {seq}\\n".encode())
    if rng.random() < 0.2:
        upto = rng.randint(box.acked_upto, seq)
        box.ack(upto)
        os.write(fd, f"k {upto}\\n".encode())
"""
)


def run_and_kill(script: str, args: list[str], delay: float) -> list[str]:
    """Run ``script`` in a new Python, SIGKILL it ``delay`` s after it says ready; the lines it wrote."""
    read_end, write_end = os.pipe()
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    child = subprocess.Popen(
        [sys.executable, "-c", script, *args, str(write_end)],
        pass_fds=[write_end],
        env=env,
    )
    os.close(write_end)
    reader = os.fdopen(read_end, "rb")
    try:
        first = reader.readline()
        assert first == b"ready\n", f"the child did not start: {first!r}"
        time.sleep(delay)
        child.send_signal(signal.SIGKILL)
        assert child.wait(timeout=10) == -signal.SIGKILL
        # Each line is one small write to a pipe, so a line is never cut by the kill.
        return reader.read().decode().splitlines()
    finally:
        reader.close()
        if child.poll() is None:
            child.kill()


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_every_item_whose_append_returned_survives_kill_9_exactly_once_in_order(
    tmp_path: Path, seed: int
) -> None:
    rng = random.Random(seed)
    folder = tmp_path / "out"
    appended, acked = 0, 0
    for _ in range(2):
        lines = run_and_kill(CHILD, [str(folder), str(rng.randrange(1 << 30))], rng.uniform(0.02, 0.15))
        for line in lines:
            what, value = line.split()
            if what == "a":
                appended = max(appended, int(value))
            else:
                acked = max(acked, int(value))
        with Outbox(folder, "a") as box:
            assert box.acked_upto >= acked
            items = box.unacked()
            seqs = [s for s, _ in items]
            assert seqs == list(range(box.acked_upto + 1, box.next_seq))
            assert box.next_seq - 1 >= appended
            assert all(data == payload(s) for s, data in items)
    assert appended > 0


def test_a_summary_reads_the_folder_without_changing_it(tmp_path: Path) -> None:
    folder = tmp_path / "out"
    box = filled(folder, 4, segment_bytes=1)
    box.ack(2)
    box.close()
    last = segments(folder)[-1]
    os.truncate(last, last.stat().st_size - 3)
    before = {p.name: p.read_bytes() for p in folder.iterdir()}
    summary = summarize(folder)
    assert (summary.kind, summary.robot, summary.segments) == ("outbox", "a", 2)
    assert (summary.records, summary.first_seq, summary.last_seq) == (1, 3, 3)
    assert summary.torn_tail_bytes == HEADER.size + len(payload(4)) - 3
    assert read_acked(folder) == 2
    assert {p.name: p.read_bytes() for p in folder.iterdir()} == before
    with pytest.raises(DataError, match=r"no manifest\.json"):
        summarize(tmp_path)


@pytest.mark.parametrize("seed", [0, 1])
def test_random_appends_acks_and_reopens_match_a_list(tmp_path: Path, seed: int) -> None:
    rng = random.Random(seed)
    folder = tmp_path / "out"
    model: list[tuple[int, bytes]] = []
    acked, last = 0, 0
    box = Outbox(folder, "a", segment_bytes=rng.choice([1, 50, 400]))
    for _ in range(150):
        op = rng.random()
        if op < 0.6:
            data = rng.randbytes(rng.randrange(0, 120))
            last = box.append(data)
            model.append((last, data))
        elif op < 0.85:
            upto = rng.randint(0, last + 3)
            box.ack(upto)
            acked = max(acked, min(upto, last))
            model = [(s, d) for s, d in model if s > acked]
        else:
            box.close()
            box = Outbox(folder, "a", segment_bytes=rng.choice([1, 50, 400]))
        assert box.unacked() == model
        assert (box.acked_upto, box.next_seq) == (acked, last + 1)
    box.close()


def test_an_append_is_synced_before_it_returns_and_a_new_segment_with_its_folder(
    tmp_path: Path, syncs: list[int]
) -> None:
    box = Outbox(tmp_path / "out", "a", segment_bytes=1)
    syncs.clear()
    box.append(b"first")  # a new segment: its file, the folder, then the record
    assert len(syncs) == 3
    syncs.clear()
    box.append(b"second")
    assert len(syncs) == 3
    box.close()
    with Outbox(tmp_path / "out", "a") as again:
        syncs.clear()
        again.append(b"third")  # the last segment is not full: the record alone
        assert len(syncs) == 1
        syncs.clear()
        again.ack(1)  # the first segment goes: the ack synced first, then the folder twice
        assert len(syncs) == 3
        syncs.clear()
        again.ack(2)  # the last segment still holds item 3: the ack is written, not synced
        assert syncs == []


def test_an_outbox_dropped_without_close_releases_its_folder(tmp_path: Path) -> None:
    box = filled(tmp_path / "out", 2)
    del box
    with Outbox(tmp_path / "out", "a") as again:
        assert again.backlog == 2


def test_a_compaction_syncs_the_ack_before_it_renames_and_removes_segments(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    box = filled(tmp_path / "out", 3, segment_bytes=1)
    events: list[str] = []
    real_rename, real_unlink = os.rename, Path.unlink
    monkeypatch.setattr(
        os, "fsync", lambda fd: events.append("sync " + Path(os.readlink(f"/proc/self/fd/{fd}")).name)
    )
    monkeypatch.setattr(
        os, "rename", lambda a, b: (events.append(f"rename {Path(b).name}"), real_rename(a, b))[1]
    )
    monkeypatch.setattr(
        Path, "unlink", lambda p, **k: (events.append(f"unlink {p.name}"), real_unlink(p, **k))[1]
    )
    box.ack(2)
    assert events == [
        "sync acked",
        "rename 00000000000000000001.seg.trash",
        "rename 00000000000000000002.seg.trash",
        "sync out",
        "unlink 00000000000000000001.seg.trash",
        "unlink 00000000000000000002.seg.trash",
        "sync out",
    ]
    box.close()


def test_a_new_segment_is_synced_renamed_and_its_folder_synced_before_its_first_record(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    box = Outbox(tmp_path / "out", "a")
    events: list[str] = []
    real_rename, real_write = os.rename, os.write
    monkeypatch.setattr(
        os, "fsync", lambda fd: events.append("sync " + Path(os.readlink(f"/proc/self/fd/{fd}")).name)
    )
    monkeypatch.setattr(
        os, "rename", lambda a, b: (events.append(f"rename {Path(b).name}"), real_rename(a, b))[1]
    )
    monkeypatch.setattr(
        os, "write", lambda fd, data: (events.append(f"write {len(data)}"), real_write(fd, data))[1]
    )
    box.append(b"abc")
    name = "00000000000000000001.seg"
    assert events == [
        f"write {len(MAGIC)}",
        f"sync {name}.tmp",
        f"rename {name}",
        "sync out",
        f"write {HEADER.size + 3}",
        f"sync {name}",
    ]
    box.close()


def test_a_batch_of_appends_takes_one_sync_and_fails_whole(
    tmp_path: Path, syncs: list[int], monkeypatch: pytest.MonkeyPatch
) -> None:
    box = filled(tmp_path / "out", 1)
    syncs.clear()
    assert box.append_many([b"b", b"c", b"d"]) == [2, 3, 4]
    assert len(syncs) == 1
    monkeypatch.setattr(os, "fsync", lambda fd: (_ for _ in ()).throw(OSError(errno.EIO, "I/O error")))
    with pytest.raises(OSError, match="I/O error"):
        box.append_many([b"e", b"f"])
    monkeypatch.undo()
    assert box.next_seq == 5 and [s for s, _ in box.unacked()] == [1, 2, 3, 4]
    assert box.append_many([]) == []
    box.close()
    with Outbox(tmp_path / "out", "a") as again:
        assert again.unacked()[1:] == [(2, b"b"), (3, b"c"), (4, b"d")]


BIG_CHILD = (
    CHILD_HEAD
    + """
folder, seed, fd = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
box = Outbox(folder, "a", segment_bytes=1 << 30)
os.write(fd, b"ready\\n")
while True:  # 8 MB in one write: a kill lands inside it often enough to tear its last record
    first = box.next_seq
    seqs = box.append_many([seq.to_bytes(8, "little") * (1 << 17) for seq in range(first, first + 8)])
    os.write(fd, f"a {seqs[-1]}\\n".encode())
"""
)


@pytest.mark.slow  # 3 kills and ~100 MB written: a second or two
def test_a_kill_inside_a_big_write_tears_at_most_its_last_record(tmp_path: Path) -> None:
    rng = random.Random(7)
    torn = 0
    for run in range(3):
        folder = tmp_path / f"out{run}"
        lines = run_and_kill(BIG_CHILD, [str(folder), "0"], rng.uniform(0.05, 0.25))
        returned = max((int(line.split()[1]) for line in lines), default=0)
        with Outbox(folder, "a") as box:
            items = box.unacked()
            assert [s for s, _ in items] == list(range(1, box.next_seq)) and box.next_seq - 1 >= returned
            assert all(data == s.to_bytes(8, "little") * (1 << 17) for s, data in items)
            torn += box.counts["torn_tail"]
    print(f"torn tails: {torn} of 3 kills")  # how often a kill landed inside a write, for the record


def test_unacked_with_a_limit_reads_only_that_many(tmp_path: Path) -> None:
    with filled(tmp_path / "out", 4) as box:
        assert box.unacked(limit=0) == []
        assert box.unacked(limit=-1) == []
        assert box.unacked(limit=10) == box.unacked()
        box.ack(4)
        assert box.unacked(limit=1) == [] == box.unacked()
