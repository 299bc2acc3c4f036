"""The ``lamp`` Typer app, its consoles and the one way a command fails (one line, exit code 1)."""

from __future__ import annotations

import logging
import sys
from contextlib import AbstractContextManager, nullcontext
from typing import TYPE_CHECKING, Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape

from openlamp import __version__
from openlamp.errors import OpenLampError

if TYPE_CHECKING:
    from rich.progress import Progress

app = typer.Typer(
    name="lamp",
    help="openlamp: multi-robot lidar SLAM for GPS-denied places (a pip-installable LAMP).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
# Literal by default: paths and file contents hold brackets ([red]) and colons (:smile:) that rich would
# read as markup and emoji codes. The few styled prefixes below ask for markup themselves.
console = Console(markup=False, emoji=False)
err_console = Console(stderr=True, markup=False, emoji=False)

QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")]


def fail(err: OpenLampError) -> typer.Exit:
    """Print ``err`` as one line on stderr and return the exit (code 1) to raise."""
    # Escaped: paths and hints such as openlamp[viz] hold brackets that rich would read as markup.
    # soft_wrap: one line, however long.
    err_console.print(f"[bold red]error:[/] {escape(str(err))}", soft_wrap=True, markup=True)
    return typer.Exit(code=1)


def deprecated(line: str) -> None:
    """Say on stderr, in one line, that something given goes in the next release and what replaces it."""
    err_console.print(f"[yellow]deprecated:[/] {escape(line)}", soft_wrap=True, markup=True)


def warn(line: str | None) -> None:
    """Say on stderr, in one line, that what was read may not be what it seems (nothing for None)."""
    if line is not None:
        err_console.print(f"[bold yellow]warning:[/] {escape(line)}", soft_wrap=True, markup=True)


def bad_option(err: Any, model: Any = None) -> typer.Exit:
    """Turn a pydantic ValidationError of the options (of ``model``, for its ranges) into one line and
    exit code 1."""
    from openlamp.io.setting_errors import describe

    return fail(OpenLampError(f"bad option {describe(err, model)}"))


def choice(option: str, value: str, choices: tuple[str, ...]) -> None:
    """Raise a one-line CLI error unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise fail(OpenLampError(f"bad option {option}: {value!r} is not one of {', '.join(choices)}"))


def status(quiet: bool, text: str) -> AbstractContextManager[Any]:
    """A spinner with ``text`` while the block runs (nothing when quiet)."""
    return nullcontext() if quiet else console.status(text)


def progress_bar(quiet: bool, label: str, remaining: bool = False) -> Progress:
    """A bar for a replay or a simulation: ``label``, the bar, a clock field and the time elapsed
    (or, with ``remaining``, the time left)."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

    timer = TimeRemainingColumn() if remaining else TimeElapsedColumn()
    columns = (TextColumn(label), BarColumn(), TextColumn("{task.fields[clock]}"), timer)
    return Progress(*columns, console=console, disable=quiet)


@app.callback()
def main(
    verbose: Annotated[bool, typer.Option("--verbose", "-v", help="Log what the library does.")] = False,
) -> None:
    """Configure logging for every command."""
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def version() -> None:
    """Print the openlamp version."""
    console.print(f"openlamp {__version__}")
