"""The rooms of the package and what each may import (docs/architecture.md draws them).

Every module of ``src/openlamp`` is parsed and each ``import openlamp.X`` or ``from openlamp.X ...``
(at any depth, lazy imports inside functions included) is checked against the table below: a room
imports only itself and the rooms its row names. Imports under ``if TYPE_CHECKING:`` count too, since
they are arrows of the design all the same.
"""

from __future__ import annotations

import ast
from collections import Counter
from pathlib import Path

import pytest

SRC = Path(__file__).resolve().parents[1] / "src" / "openlamp"

MODEL = {"core", "errors"}
ALGORITHMS = MODEL  # each algorithm room stands on the model alone
NODE_PARTS = {"handlers", "frontend", "loop_closure", "backend", "mapping"}

# room -> the rooms it may import (besides itself)
ALLOWED: dict[str, set[str]] = {
    "errors": set(),
    "core": {"errors"},
    "handlers": ALGORITHMS,
    "frontend": ALGORITHMS,
    "loop_closure": ALGORITHMS,
    "backend": ALGORITHMS,
    "mapping": ALGORITHMS,
    "nodes": MODEL | NODE_PARTS,
    "io": MODEL,
    "runtime": MODEL | NODE_PARTS | {"nodes", "io"},
    "sim": MODEL | {"io"},
    "eval": MODEL | {"backend", "io"},
    "viz": MODEL | NODE_PARTS | {"nodes", "io", "eval", "sim"},
    "runs": MODEL | NODE_PARTS | {"nodes", "io", "eval", "sim", "runtime", "viz"},
    "cli": MODEL | NODE_PARTS | {"nodes", "io", "eval", "sim", "runtime", "viz", "runs", "__init__"},
    # the package's front door re-exports the public API; __main__ starts the command
    "__init__": MODEL | NODE_PARTS | {"nodes", "io", "runtime", "runs"},
    "__main__": {"cli"},
}

MAX_MODULE_LINES = 700
MAX_CLI_MODULE_LINES = 400


def _modules() -> list[Path]:
    return sorted(p for p in SRC.rglob("*.py"))


def _room(path: Path) -> str:
    parts = path.relative_to(SRC).parts
    return parts[0] if len(parts) > 1 else path.stem


def _rooms_in_source(source: str, package: str) -> set[tuple[str, int]]:
    """The openlamp rooms a module's source imports (with the line of each), read as part of ``package``."""
    found = set()
    for node in ast.walk(ast.parse(source)):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                parts = package.split(".")
                base = parts[: len(parts) - node.level + 1]
                names = [".".join([*base, *([node.module] if node.module else [])])]
            elif node.module:
                names = [node.module]
            if names == ["openlamp"]:  # a subpackage, or a name of the package's front door
                names = [
                    f"openlamp.{a.name}" if a.name in ALLOWED else "openlamp.__init__" for a in node.names
                ]
        for name in names:
            parts = name.split(".")
            if parts[0] == "openlamp" and len(parts) > 1:
                found.add((parts[1], node.lineno))
    return found


def _imported_rooms(path: Path) -> set[tuple[str, int]]:
    """The openlamp rooms a module of the package imports."""
    package = ".".join(("openlamp", *path.relative_to(SRC).with_suffix("").parts[:-1]))
    return _rooms_in_source(path.read_text(), package)


def test_every_room_of_the_package_is_in_the_table() -> None:
    rooms = {_room(p) for p in _modules()}
    assert rooms <= set(ALLOWED), f"rooms with no row in ALLOWED: {sorted(rooms - set(ALLOWED))}"


@pytest.mark.parametrize("path", _modules(), ids=lambda p: str(p.relative_to(SRC)))
def test_a_module_imports_only_the_rooms_its_room_may(path: Path) -> None:
    room = _room(path)
    allowed = ALLOWED[room] | {room}
    bad = sorted(
        f"line {line}: openlamp.{target}" for target, line in _imported_rooms(path) if target not in allowed
    )
    assert not bad, f"{path.relative_to(SRC)} ({room}/) may import only {sorted(allowed)}; it imports {bad}"


def test_the_import_walker_sees_lazy_relative_and_type_checking_imports() -> None:
    source = (
        "from typing import TYPE_CHECKING\n"
        "from . import g2o\n"
        "from ..core import keys\n"
        "if TYPE_CHECKING:\n    from openlamp.nodes.robot import RobotLamp\n"
        "def f():\n    import openlamp.sim.world\n    from openlamp import eval\n"
    )
    rooms = {target for target, _ in _rooms_in_source(source, "openlamp.io")}
    assert rooms == {"io", "core", "nodes", "sim", "eval"}
    assert ALLOWED["io"] == {"core", "errors"}  # so each of nodes, sim, eval above would fail an io module


def test_no_two_modules_share_a_file_name() -> None:
    names = Counter(p.name for p in _modules() if p.name != "__init__.py")
    assert not [n for n, c in names.items() if c > 1], {n: c for n, c in names.items() if c > 1}


def test_no_module_is_over_the_size_limit() -> None:
    over = {}
    for path in _modules():
        limit = MAX_CLI_MODULE_LINES if _room(path) == "cli" else MAX_MODULE_LINES
        lines = len(path.read_text().splitlines())
        if lines > limit:
            over[str(path.relative_to(SRC))] = (lines, limit)
    assert not over, f"modules over their line limit (lines, limit): {over}"
