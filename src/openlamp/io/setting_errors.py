"""One line for a setting pydantic refused: its key, the value given, the range it allows and its unit.

Pydantic says "Input should be greater than 0" and no more; a user fixing a settings file needs to see
which key, what was given, and what would be accepted, in the setting's own unit.
"""

from __future__ import annotations

import contextlib
import math
import types
import typing
from typing import Any

from pydantic import BaseModel, ValidationError

# The unit a setting's name ends with (longest first: ``_m_s2`` before ``_s``).
_UNITS = (
    ("_rad_per_rad", "rad/rad"),
    ("_rad_per_m", "rad/m"),
    ("_m_per_m", "m/m"),
    ("_per_100m", "per 100 m"),
    ("_m_s2", "m/s^2"),
    ("_rad_s", "rad/s"),
    ("_m_s", "m/s"),
    ("_deg", "deg"),
    ("_rad", "rad"),
    ("_hz", "Hz"),
    ("_m", "m"),
    ("_s", "s"),
)


def unit_of(key: str) -> str:
    """The unit a setting's name gives (``tick_s``: s, ``max_speed_m_s``: m/s), or "" for a plain number."""
    return next((unit for suffix, unit in _UNITS if key.endswith(suffix)), "")


def _number(value: float) -> str:
    """A bound as a person writes it: 0.001, 10, 86400, 1e+06."""
    if isinstance(value, int) or (math.isfinite(value) and value == int(value) and abs(value) < 1e7):
        return f"{int(value):d}"
    return f"{value:g}"


def _field(model: type[BaseModel] | None, loc: tuple[Any, ...]) -> Any:
    """The FieldInfo (or, for a tuple's element, its bounds) a validation error's location names inside
    ``model`` (None when it names none)."""
    info: Any = None
    annotation: Any = None
    for part in loc:
        if isinstance(part, int) and annotation is not None:  # an element of a tuple
            annotation = _element(annotation, part)
            bounds = [m for a in typing.get_args(annotation)[1:] for m in getattr(a, "metadata", [a])]
            info = types.SimpleNamespace(metadata=bounds)
            continue
        if model is None or not isinstance(part, str) or part not in model.model_fields:
            return None
        info = model.model_fields[part]
        annotation = info.annotation
        model = _model_of(annotation)
    return info


def _element(annotation: Any, index: int) -> Any:
    """The type of element ``index`` of a tuple annotation (``tuple[X, ...]``, ``tuple[X, Y] | None``)."""
    args = [a for a in typing.get_args(annotation) if a is not type(None)]
    if typing.get_origin(annotation) in (typing.Union, types.UnionType) and len(args) == 1:
        return _element(args[0], index)
    if len(args) == 2 and args[1] is Ellipsis:
        return args[0]
    return args[index] if index < len(args) else None


def _model_of(annotation: Any) -> type[BaseModel] | None:
    """The settings model an annotation holds (``X``, ``X | None``), else None."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return annotation
    if typing.get_origin(annotation) in (typing.Union, types.UnionType):
        inner = [a for a in typing.get_args(annotation) if isinstance(a, type) and issubclass(a, BaseModel)]
        return inner[0] if len(inner) == 1 else None
    return None


def allowed_range(info: Any, unit: str) -> str:
    """The range a field's bounds allow, in words (``0.001 to 10 s``, ``more than 0 m``), or ""."""
    low = high = ""
    for bound in getattr(info, "metadata", []):
        for name, words in (("ge", "at least"), ("gt", "more than"), ("le", "at most"), ("lt", "less than")):
            value = getattr(bound, name, None)
            if value is None:
                continue
            text = f"{words} {_number(value)}"
            if name in ("ge", "gt"):
                low = text
            else:
                high = text
    suffix = f" {unit}" if unit else ""
    if low.startswith("at least") and high.startswith("at most"):
        return f"{low.removeprefix('at least ')} to {high.removeprefix('at most ')}{suffix}"
    return " and ".join(t for t in (low, high) if t) + (suffix if low or high else "")


def describe(err: ValidationError, model: type[BaseModel] | None = None) -> str:
    """The first error of ``err`` as ``key = value: why (allowed: range unit)`` in one line, more counted."""
    first = err.errors()[0]
    loc = tuple(first["loc"])
    where = ".".join(str(p) for p in loc) or "settings"
    key = next((p for p in reversed(loc) if isinstance(p, str)), "")
    unit = unit_of(key)
    given = first.get("input")
    if isinstance(given, str) and first["type"] not in ("float_parsing", "int_parsing"):
        # YAML reads 1e-12 (no dot) as text, which pydantic then reads as the number it says.
        with contextlib.suppress(ValueError):
            given = float(given)
    scalar = isinstance(given, int | float | str) or given is None  # a whole section is not shown
    shown = f" = {given!r}" if scalar and first["type"] not in ("missing", "extra_forbidden") else ""
    if shown and unit and isinstance(given, int | float) and not isinstance(given, bool):
        shown += f" {unit}"
    info = _field(model, loc)
    span = allowed_range(info, unit) if info is not None else ""
    why = first["msg"]
    more = f" (and {err.error_count() - 1} more)" if err.error_count() > 1 else ""
    allowed = f" (allowed: {span})" if span else ""
    return f"{where}{shown}: {why}{allowed}{more}"
