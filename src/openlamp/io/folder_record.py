"""Folders that are whole or marked: written beside their place, moved in when done, with a record.

``lamp run``, ``lamp demo``, ``lamp evaluate`` and ``lamp simulate`` write their folder through a
``StagedFolder``: everything goes into ``<name>.partial-XXXX`` beside the target, and only when
the last file is written does the folder get its completion record (``lamp.json``: what wrote it,
when, from which inputs with their sizes and sha256, and every file written) and move into place.
A stopped command leaves no folder at the target (the partial one is removed, or keeps its
``.partial`` name when the process is killed outright). Readers call ``record_problem`` and warn
on a folder without its record, or whose files no longer match it.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import tempfile
import uuid
from collections.abc import Iterable, Sequence
from datetime import UTC, datetime
from importlib import metadata
from pathlib import Path
from types import TracebackType
from typing import Any

from openlamp.errors import ConfigError, DataError

RECORD = "lamp.json"
KINDS = ("run", "mission", "evaluation", "demo")

# The staged folders being written, outermost first: a folder staged inside another (lamp demo's run
# inside the demo) records its inputs at the places they will have once the outer one is moved in.
_ACTIVE: list[StagedFolder] = []


def _version() -> str:
    try:
        return metadata.version("openlamp")
    except metadata.PackageNotFoundError:  # pragma: no cover - the package runs from a checkout
        return "unknown"


def read_record(folder: Path) -> dict[str, Any] | None:
    """The completion record of ``folder``, or None when it has none (or an unreadable one)."""
    try:
        data = json.loads((folder / RECORD).read_text())
    except (OSError, ValueError):
        return None
    return data if isinstance(data, dict) else None


def check_target(
    target: Path, kind: str, overwrite: bool, option: str = "-o", replace_unrecorded: bool = False
) -> None:
    """Refuse (ConfigError) a target folder that may not receive a new ``kind`` folder.

    A new or empty folder is fine; one holding a finished ``kind`` only with ``overwrite`` (it is
    then replaced whole); anything else (a file, another kind, a folder lamp did not write) never,
    but with ``replace_unrecorded`` (a caller that recognised an older openlamp's folder of its own).
    """
    if not target.exists():
        return
    if not target.is_dir():
        raise ConfigError(f"{option} {target} is a file: give a folder for the results")
    if not any(target.iterdir()):
        return
    record = read_record(target)
    if record is None and replace_unrecorded:
        return
    if record is None:
        raise ConfigError(
            f"{option} {target} is not empty and holds no finished lamp {kind} (no {RECORD}): "
            "give a new or empty folder"
        )
    if record.get("kind") != kind:
        raise ConfigError(
            f"{option} {target} holds a lamp {record.get('kind')}, not {_a(kind)}: give another folder"
        )
    if not overwrite:
        raise ConfigError(
            f"{option} {target} holds a finished {kind}: give --overwrite to replace it whole "
            "(or another folder)"
        )


def file_entry(path: Path, root: Path | None = None, digest: bool = True) -> dict[str, Any]:
    """A file's path (relative to ``root`` when given), size and, with ``digest``, its sha256."""
    entry: dict[str, Any] = {
        "path": str(path.relative_to(root)) if root is not None else str(path.resolve()),
        "size": path.stat().st_size,
    }
    if digest:
        sha = hashlib.sha256()
        with path.open("rb") as stream:
            for block in iter(lambda: stream.read(1 << 20), b""):
                sha.update(block)
        entry["sha256"] = sha.hexdigest()
    return entry


def _files(path: Path) -> list[Path]:
    """A file, or every file under a folder (sorted); nothing for a path that does not exist."""
    if path.is_file():
        return [path]
    if path.is_dir():
        return sorted(p for p in path.rglob("*") if p.is_file())
    return []


def describe_inputs(paths: Iterable[Path | None]) -> list[dict[str, Any]]:
    """Every input file (the files of an input folder each) with its size and sha256."""
    return [file_entry(f) for p in paths if p is not None for f in _files(p)]


class StagedFolder:
    """A folder written beside ``target`` and moved into place, with its record, when the block ends.

    The target is checked when the StagedFolder is made (``check_target``), before any work; an
    exception (Ctrl-C included) in the block removes the partial folder and leaves the target as it
    was; an OSError there (a full disk) comes out as a one-line DataError.
    """

    def __init__(
        self,
        target: Path,
        kind: str,
        inputs: Sequence[Path | None] = (),
        overwrite: bool = False,
        command: Sequence[str] | None = None,
        option: str = "-o",
        replace_unrecorded: bool = False,
    ) -> None:
        """Check ``target`` for a ``kind`` folder read from ``inputs`` (ConfigError when it may not be).

        The record holds the process's command line (``sys.argv``), or ``command`` when given.
        """
        if kind not in KINDS:
            raise ValueError(f"unknown folder kind {kind!r}")
        check_target(target, kind, overwrite, option, replace_unrecorded)
        self.target = target.resolve()
        self.kind = kind
        self.inputs = list(inputs)
        self.command = None if command is None else list(command)
        self.partial: Path | None = None
        self._started = ""
        self._input_entries: list[dict[str, Any]] = []

    def __enter__(self) -> Path:
        """Hash the inputs, make the partial folder beside the target and return it."""
        self._started = _now()
        self._input_entries = [{**e, "path": _final(e["path"])} for e in describe_inputs(self.inputs)]
        self.target.parent.mkdir(parents=True, exist_ok=True)
        self.partial = Path(tempfile.mkdtemp(prefix=f"{self.target.name}.partial-", dir=self.target.parent))
        _ACTIVE.append(self)
        return self.partial

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        """Move the finished folder into place, or remove the partial one after an exception."""
        assert self.partial is not None, "StagedFolder used outside a with block"
        _ACTIVE.remove(self)
        if kind is not None:
            shutil.rmtree(self.partial, ignore_errors=True)
            if isinstance(error, OSError):  # a full disk, a file gone: one line, not a traceback
                where = f" ({error.filename})" if error.filename else ""
                raise DataError(f"{self.target} was not written: {error.strerror or error}{where}") from None
            return
        try:
            self._write_record(self.partial)
            self._swap(self.partial)
        except BaseException:
            shutil.rmtree(self.partial, ignore_errors=True)
            raise

    def _write_record(self, folder: Path) -> None:
        """The record: who wrote the folder, when, from what, and every file in it (size and sha256)."""
        outputs = _output_entries(folder)
        record = {
            "kind": self.kind,
            "openlamp": _version(),
            "command": list(sys.argv) if self.command is None else self.command,
            "started": self._started,
            "finished": _now(),
            "inputs": self._input_entries,
            "outputs": outputs,
        }
        (folder / RECORD).write_text(json.dumps(record, indent=2) + "\n")

    def _swap(self, folder: Path) -> None:
        """Put ``folder`` where the target is; an old target goes whole (no stale file of it stays)."""
        old: Path | None = None
        if self.target.is_dir() and not any(self.target.iterdir()):
            self.target.rmdir()
        elif self.target.exists():
            old = self.target.with_name(f"{self.target.name}.old-{uuid.uuid4().hex[:8]}")
            os.rename(self.target, old)
        os.rename(folder, self.target)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def _output_entries(folder: Path) -> list[dict[str, Any]]:
    """Every file of ``folder`` with its size and sha256; a file a nested record (lamp demo's run and
    mission, written by this process moments ago) lists at the same size keeps its digest from there,
    so that a demo's bag is not hashed twice more."""
    known: dict[Path, dict[str, Any]] = {}
    for nested in folder.rglob(RECORD):
        for entry in (read_record(nested.parent) or {}).get("outputs", []):
            known[nested.parent / str(entry.get("path"))] = entry
    entries = []
    for path in _files(folder):
        entry = known.get(path)
        if entry is not None and entry.get("size") == path.stat().st_size and "sha256" in entry:
            entries.append(
                {"path": str(path.relative_to(folder)), "size": entry["size"], "sha256": entry["sha256"]}
            )
        else:
            entries.append(file_entry(path, folder))
    return entries


def record_problem(folder: Path, kind: str) -> str | None:
    """One line saying why ``folder`` may not be a whole ``kind`` folder, or None when its record holds.

    No record (an older openlamp, or a command stopped before the end), a record of another kind,
    or a file it lists that is gone or changed size.
    """
    record = read_record(folder)
    if record is None:
        return (
            f"{folder} has no {RECORD}: it was stopped before it finished or written by an older openlamp; "
            "its files may be incomplete"
        )
    if record.get("kind") != kind:
        return f"{folder}/{RECORD} says it holds {_a(str(record.get('kind')))}, not {_a(kind)}"
    changed = []
    for entry in record.get("outputs", []):
        path = folder / str(entry.get("path", ""))
        if not path.is_file() or path.stat().st_size != entry.get("size"):
            changed.append(str(entry.get("path")))
    if changed:
        more = f" and {len(changed) - 1} more" if len(changed) > 1 else ""
        return f"{folder}: {changed[0]}{more} missing or changed since {RECORD} was written"
    return None


def _final(path: str) -> str:
    """``path`` as it will read once every folder being staged around it is in place."""
    for outer in reversed(_ACTIVE):
        if outer.partial is not None and Path(path).is_relative_to(outer.partial):
            path = str(outer.target / Path(path).relative_to(outer.partial))
    return path


def _a(kind: str) -> str:
    """``kind`` with its article: a run, an evaluation."""
    return f"{'an' if kind[:1] in 'aeiou' else 'a'} {kind}"


def _now() -> str:
    return datetime.now(UTC).isoformat(timespec="seconds")
