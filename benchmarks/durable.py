"""The durable outbox and session log: appends per second against a plain unsynced file write.

Every ``Outbox.append`` and ``SessionLog.accept`` is on the disk (written and fsynced) before it
returns; the baseline is the same payloads written to one plain file in the same process, each
handed to the kernel (``write`` + ``flush``) but never synced. The ratio says what durability costs
on this disk; the absolute rates say whether it matters (a robot makes about one node, so one
keyed scan and one graph update, per metre it travels: a few items per second).

    .venv/bin/python benchmarks/durable.py [--count 200] [--dir FOLDER]

Each rate is the median of five runs (the machine is shared and fsync times vary a lot). Rows: a
keyed scan of 3,000 points (~40 KB) and a small item (200 bytes, a graph update's size); for each,
the outbox appending, the outbox appending with an ack after each append (what a base that acks
every item makes the robot do), the session log accepting in order, both in batches of 10
(``append_many``, ``accept_many``: one sync a batch); then reopening an outbox of ``--count``
unacknowledged items and reading them back (the open reads and checks every record, ``unacked()``
reads the payloads again), and reopening a session log and replaying it (``delivered()`` reads
every record a second time), both against reading the baseline's file back. ``--dir``: where the
files go (by default a temporary folder on the disk of ``/tmp``; give a folder on the disk the
robots will use).
"""

from __future__ import annotations

import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from common import console, option, table
from openlamp.runtime.outbox import Outbox
from openlamp.runtime.session_log import SessionLog

SCAN_POINTS = 3_000
HEADER_BYTES = 4_000  # a keyed scan's envelope, key, stamp and pose, generously


def payloads(size: int, count: int) -> list[bytes]:
    """``count`` distinct payloads of ``size`` bytes (random, so nothing compresses or deduplicates)."""
    rng = np.random.default_rng(size)
    return [rng.bytes(size) for _ in range(count)]


REPEATS = 5


def rate(count: int, run: Callable[[int], None]) -> float:
    """Items per second of ``run(i)``, which handles ``count`` items: the median of ``REPEATS`` runs."""
    seconds = []
    for i in range(REPEATS):
        start = time.perf_counter()
        run(i)
        seconds.append(time.perf_counter() - start)
    return count / statistics.median(seconds)


def plain_writes(path: Path, items: list[bytes]) -> None:
    """The baseline: each payload handed to the kernel, never synced."""
    with path.open("wb") as handle:
        for data in items:
            handle.write(data)
            handle.flush()


def outbox_appends(folder: Path, items: list[bytes], ack_each: bool) -> None:
    """Append every payload to a new outbox (acking each one right after when ``ack_each``)."""
    with Outbox(folder, "a") as box:
        for data in items:
            seq = box.append(data)
            if ack_each:
                box.ack(seq)


BATCH = 10


def outbox_batches(folder: Path, items: list[bytes]) -> None:
    """Append the payloads ``BATCH`` at a time (``Outbox.append_many``: one sync a batch)."""
    with Outbox(folder, "a") as box:
        for start in range(0, len(items), BATCH):
            box.append_many(items[start : start + BATCH])


def session_batches(folder: Path, items: list[bytes]) -> None:
    """Accept the payloads ``BATCH`` at a time (``SessionLog.accept_many``: one sync a batch)."""
    with SessionLog(folder) as log:
        for start in range(0, len(items), BATCH):
            batch = items[start : start + BATCH]
            log.accept_many([("a", start + i + 1, data) for i, data in enumerate(batch)])


def session_accepts(folder: Path, items: list[bytes]) -> None:
    """Accept every payload, in order, into a new session log."""
    with SessionLog(folder) as log:
        for seq, data in enumerate(items, start=1):
            log.accept("a", seq, data)


def reopen(folder: Path, count: int) -> None:
    """Reopen an outbox and read back its ``count`` items, as a restarted robot does."""
    with Outbox(folder, "a") as box:
        assert len(box.unacked()) == count


def replay(folder: Path, count: int) -> None:
    """Reopen a session log and replay its ``count`` items, as a restarted base does."""
    with SessionLog(folder) as log:
        assert sum(1 for _ in log.delivered()) == count


def measure(root: Path, label: str, size: int, count: int) -> list[list[str]]:
    """The rows of one payload size."""
    items = payloads(size, count)
    base = rate(count, lambda i: plain_writes(root / f"{label}.plain{i}", items))
    rows = []

    def row(what: str, value: float, baseline: float) -> None:
        rows.append([label, what, f"{value:,.0f}", f"{baseline:,.0f}", f"{value / baseline:.3f}"])

    appends = rate(count, lambda i: outbox_appends(root / f"{label}.box{i}", items, False))
    row("outbox append", appends, base)
    acked = rate(count, lambda i: outbox_appends(root / f"{label}.acked{i}", items, True))
    row("outbox append + ack each", acked, base)
    accepts = rate(count, lambda i: session_accepts(root / f"{label}.log{i}", items))
    row("session log accept", accepts, base)
    batched = rate(count, lambda i: outbox_batches(root / f"{label}.batch{i}", items))
    row(f"outbox append_many ({BATCH} a batch)", batched, base)
    batched = rate(count, lambda i: session_batches(root / f"{label}.logbatch{i}", items))
    row(f"session log accept_many ({BATCH} a batch)", batched, base)
    read = rate(count, lambda i: (root / f"{label}.plain{i}").read_bytes() and None)
    reopens = rate(count, lambda i: reopen(root / f"{label}.box{i}", count))
    row("outbox reopen + unacked()", reopens, read)
    replays = rate(count, lambda i: replay(root / f"{label}.log{i}", count))
    row("session log reopen + delivered()", replays, read)
    return rows


def main() -> None:
    """Measure both payload sizes and print the table."""
    count = int(option(sys.argv, "--count", "200"))
    given = option(sys.argv, "--dir", "")
    root = Path(tempfile.mkdtemp(prefix="durable-", dir=given or None))
    try:
        scan = SCAN_POINTS * 3 * 4 + HEADER_BYTES  # xyz float32
        rows = measure(root, f"scan {scan / 1000:.0f} KB", scan, count)
        rows += measure(root, "small 200 B", 200, count)
    finally:
        shutil.rmtree(root, ignore_errors=True)
    table(
        f"Durable appends, {count} items each, median of {REPEATS}, in {given or tempfile.gettempdir()} "
        "(items/s; baseline: plain write+flush, no fsync; reopen's baseline: reading the plain file back)",
        ["payload", "operation", "items/s", "baseline items/s", "ratio"],
        rows,
    )
    console.print("ratio = items/s / baseline items/s in this process; the rest of the machine was not idle")


if __name__ == "__main__":
    main()
