"""Reading and writing a path or an open stream, the one way every format module does it."""

from __future__ import annotations

import math
import os
import shutil
import uuid
from pathlib import Path
from typing import Any, BinaryIO, TextIO, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from openlamp.errors import ConfigError, DataError

Model = TypeVar("Model", bound=BaseModel)


def source_name(source: str | Path | TextIO | BinaryIO) -> str:
    """Return a name for error messages: the path, or the stream's name."""
    return str(source) if isinstance(source, str | Path) else getattr(source, "name", "<stream>")


def read_text(source: str | Path | TextIO, what: str) -> tuple[str, str]:
    """Return the name and text of a path or text stream; an unreadable path is a DataError."""
    if isinstance(source, str | Path):
        path = Path(source)
        try:
            return str(path), path.read_text()
        except (OSError, UnicodeDecodeError) as err:
            reason = err.strerror if isinstance(err, OSError) else "it is not text"
            raise DataError(f"cannot read {what} {path}: {reason}") from None
    return source_name(source), source.read()


def read_bytes(source: str | Path | BinaryIO, what: str) -> tuple[str, bytes]:
    """Return the name and bytes of a path or binary stream; an unreadable path is a DataError."""
    if isinstance(source, str | Path):
        path = Path(source)
        try:
            return str(path), path.read_bytes()
        except OSError as err:
            raise DataError(f"cannot read {what} {path}: {err.strerror}") from None
    return source_name(source), source.read()


def write_text(target: str | Path | TextIO, text: str) -> None:
    """Write text to a path (creating its folder, whole or not at all) or to a text stream."""
    path = _output_path(target)
    if path is None:
        target.write(text)  # type: ignore[union-attr]
    else:
        _replace(path, text.encode())


def write_bytes(target: str | Path | BinaryIO, data: bytes) -> None:
    """Write bytes to a path (creating its folder, whole or not at all) or to a binary stream."""
    path = _output_path(target)
    if path is None:
        target.write(data)  # type: ignore[union-attr]
    else:
        _replace(path, data)


def _replace(path: Path, data: bytes) -> None:
    """Write ``data`` beside ``path`` and move it over ``path`` when whole.

    A write stopped half-way (Ctrl-C, a full disk) leaves the old file as it was, never half a file;
    a path that is not a regular file (``/dev/null``) is written as it is, and a symlink's target
    is replaced, not the link.
    """
    if path.exists() and not path.is_file():
        path.write_bytes(data)
        return
    path = path.resolve()
    partial = path.with_name(f".{path.name[:100]}.partial-{uuid.uuid4().hex[:8]}")  # within NAME_MAX
    try:
        partial.write_bytes(data)
        if path.exists():
            shutil.copymode(path, partial)
        os.replace(partial, path)
    except BaseException:
        partial.unlink(missing_ok=True)
        raise


def _output_path(target: object) -> Path | None:
    """Return the path to write (its folder created), or None when ``target`` is a stream."""
    if not isinstance(target, str | Path):
        return None
    path = Path(target)
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def json_safe(value: Any) -> Any:
    """Replace NaN and infinities (not JSON) by None, recursively through dicts and lists."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list):
        return [json_safe(v) for v in value]
    return value


def load_yaml(name: str, text: str) -> Any:
    """Parse YAML ``text`` read from ``name``; a syntax error is a DataError with the line."""
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        problem = getattr(err, "problem", None) or type(err).__name__
        raise DataError(f"{name} is not valid YAML{where}: {problem}") from None


def validated(model: type[Model], data: Any, name: str) -> Model:
    """``model`` validated from ``data`` read from ``name``; a bad value is a ConfigError naming its key."""
    if not isinstance(data, dict):
        raise DataError(f"{name} does not hold a mapping of settings")
    try:
        return model.model_validate(data)
    except ValidationError as err:
        from openlamp.io.setting_errors import describe

        raise ConfigError(f"{name}: {describe(err, model)}") from None
