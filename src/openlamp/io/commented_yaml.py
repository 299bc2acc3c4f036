"""YAML written with a comment above each key, that reads back (``yaml.safe_load``) as the plain data.

A mapping is written in block style, one key a line; lists and other values in flow style on the
key's line (``lidar_mount: [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]``), so that every value sits beside its key.
"""

from __future__ import annotations

import textwrap
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import yaml

INDENT = 2


@dataclass(frozen=True)
class Entry:
    """One key: its value, or the entries of the mapping under it, and the comment written above it."""

    key: str
    value: Any = None
    comment: str = ""
    children: tuple[Entry, ...] | None = None
    """The entries of a mapping under the key (an empty tuple writes ``{}``); None: ``value`` is written."""


def flow(value: Any) -> str:
    """``value`` as YAML on one line (flow style): ``null``, ``1.0e-05``, ``[0.0, 0.4]``, ``{a: 1}``."""
    text = str(yaml.safe_dump(value, default_flow_style=True, width=2**31 - 1, allow_unicode=True))
    return text.removesuffix("\n...\n").removesuffix("\n")


def commented_yaml(entries: Sequence[Entry], width: int = 100, depth: int = 0) -> str:
    """The entries as YAML, each comment wrapped to ``width`` columns above its key."""
    pad = " " * (INDENT * depth)
    lines: list[str] = []
    for entry in entries:
        if entry.comment:
            room = max(width - len(pad) - 2, 40)
            lines += [f"{pad}# {line}" for line in textwrap.wrap(entry.comment, room)]
        key = flow(entry.key)
        if entry.children is None:
            lines.append(f"{pad}{key}: {flow(entry.value)}")
        elif not entry.children:
            lines.append(f"{pad}{key}: {{}}")
        else:
            lines.append(f"{pad}{key}:")
            lines.append(commented_yaml(entry.children, width, depth + 1).rstrip("\n"))
    return "\n".join(lines) + "\n"
