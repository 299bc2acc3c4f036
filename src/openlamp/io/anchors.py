"""Surveyed ground truth for ``lamp evaluate``: landmark positions and timestamped robot fixes (CSV)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np

from openlamp.core.records import RobotFix, SurveyedLandmark
from openlamp.errors import DataError
from openlamp.io.files import read_text, write_text


def _rows(
    source: str | Path, what: str, required: tuple[str, ...]
) -> tuple[str, list[tuple[int, dict[str, str]]]]:
    name, text = read_text(source, what)
    # A spreadsheet's UTF-8 byte-order mark would otherwise be part of the first column's name.
    reader = csv.DictReader(io.StringIO(text.removeprefix("\ufeff")))
    columns = set(reader.fieldnames or ())
    missing = [c for c in required if c not in columns]
    if missing:
        raise DataError(
            f"{name}: expected columns {','.join(required)}[,sigma_m]; missing {','.join(missing)}"
        )
    # line_num counts physical lines, so blank lines (which DictReader skips) keep the numbers right.
    return name, [(reader.line_num, row) for row in reader]


def _number(row: dict[str, str], column: str, where: str) -> float:
    try:
        value = float(row[column])
    except (TypeError, ValueError):
        raise DataError(f"{where}: {column} is missing or not a number") from None
    if not np.isfinite(value):
        raise DataError(f"{where}: {column} is {value}")
    return value


def _sigma(row: dict[str, str], where: str) -> float | None:
    text = (row.get("sigma_m") or "").strip()
    if not text:
        return None
    value = _number(row, "sigma_m", where)
    if value <= 0:
        raise DataError(f"{where}: sigma_m must be positive, got {value}")
    return value


def read_landmarks(source: str | Path) -> list[SurveyedLandmark]:
    """Read ``id,x,y,z[,sigma_m]``; raise DataError on a bad row or a repeated id."""
    name, rows = _rows(source, "surveyed landmarks", ("id", "x", "y", "z"))
    out: list[SurveyedLandmark] = []
    seen: set[str] = set()
    for line, row in rows:
        where = f"{name}:{line}"
        ident = (row.get("id") or "").strip()
        if not ident:
            raise DataError(f"{where}: the id is empty")
        if ident in seen:
            raise DataError(f"{where}: landmark {ident!r} appears twice")
        seen.add(ident)
        xyz = np.array([_number(row, c, where) for c in ("x", "y", "z")])
        out.append(SurveyedLandmark(ident, xyz, _sigma(row, where)))
    if not out:
        raise DataError(f"{name}: no landmarks")
    return out


def read_fixes(source: str | Path) -> list[RobotFix]:
    """Read ``robot,stamp,x,y,z[,sigma_m]``; raise DataError on a bad row or a repeated (robot, stamp)."""
    name, rows = _rows(source, "robot fixes", ("robot", "stamp", "x", "y", "z"))
    out: list[RobotFix] = []
    seen: set[tuple[str, float]] = set()
    for line, row in rows:
        where = f"{name}:{line}"
        robot = (row.get("robot") or "").strip()
        if not robot:
            raise DataError(f"{where}: the robot name is empty")
        stamp = _number(row, "stamp", where)
        if (robot, stamp) in seen:
            raise DataError(f"{where}: {robot} has two fixes at {stamp}")
        seen.add((robot, stamp))
        xyz = np.array([_number(row, c, where) for c in ("x", "y", "z")])
        out.append(RobotFix(robot, stamp, xyz, _sigma(row, where)))
    if not out:
        raise DataError(f"{name}: no fixes")
    return out


def write_landmarks(landmarks: list[SurveyedLandmark], target: str | Path) -> None:
    """Write ``id,x,y,z[,sigma_m]`` (the format ``read_landmarks`` reads)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["id", "x", "y", "z", "sigma_m"])
    for item in landmarks:
        sigma = "" if item.sigma_m is None else f"{item.sigma_m:.6g}"
        writer.writerow([item.id, *(f"{v:.6f}" for v in item.xyz), sigma])
    write_text(target, buffer.getvalue())


def write_fixes(fixes: list[RobotFix], target: str | Path) -> None:
    """Write ``robot,stamp,x,y,z[,sigma_m]`` (the format ``read_fixes`` reads)."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["robot", "stamp", "x", "y", "z", "sigma_m"])
    for item in fixes:
        sigma = "" if item.sigma_m is None else f"{item.sigma_m:.6g}"
        writer.writerow([item.robot, f"{item.stamp:.6f}", *(f"{v:.6f}" for v in item.xyz), sigma])
    write_text(target, buffer.getvalue())
