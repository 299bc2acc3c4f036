"""``lamp optimize``: a g2o pose graph through the robust back-end."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from openlamp.cli.app import QuietOpt, bad_option, console, fail, status
from openlamp.errors import OpenLampError


def optimize(
    inputs: Annotated[list[Path], typer.Argument(help="g2o file(s), read as one graph.", show_default=False)],
    output: Annotated[Path, typer.Option("--output", "-o", help="Where to write the optimised g2o file.")],
    robust: Annotated[
        str, typer.Option("--robust", help="Outlier rejection: none, pcm, gnc or pcm+gnc.")
    ] = "pcm+gnc",
    test: Annotated[str, typer.Option("--test", help="PCM consistency test: auto, chi2 or metric.")] = "auto",
    init: Annotated[
        str, typer.Option("--init", help="Start from a chordal relaxation or from the file's values (given).")
    ] = "chordal",
    report: Annotated[Path | None, typer.Option("--report", help="Write a JSON report here.")] = None,
    plot: Annotated[
        Path | None, typer.Option("--plot", help="Save a top view with accepted/rejected closures (PNG).")
    ] = None,
    quiet: QuietOpt = False,
) -> None:
    """Optimise a pose graph with a robust back-end; rejected loop closures are left out of OUTPUT."""
    from pydantic import ValidationError
    from rich.text import Text

    from openlamp.backend.pcm import PcmConfig
    from openlamp.backend.robust import RobustConfig
    from openlamp.backend.solvers import SolverConfig
    from openlamp.cli.tables import optimize_table
    from openlamp.io.g2o import reading_progress
    from openlamp.io.output_paths import FIGURE_SUFFIXES, check_outputs
    from openlamp.runs.optimize_outputs import optimize_files

    try:
        outputs = {"-o": output, "--report": report, "--plot": plot}
        check_outputs(inputs, outputs, suffixes={"--plot": FIGURE_SUFFIXES})
    except OpenLampError as err:
        raise fail(err) from None
    try:
        config = RobustConfig(mode=robust, pcm=PcmConfig(test=test), solver=SolverConfig(init=init))
    except ValidationError as err:
        raise bad_option(err) from None
    try:
        with status(quiet, "reading") as spinner:

            def reading(what: str, done: int, total: int) -> None:
                # Text, not markup: a file name is shown as it is.
                if spinner is not None:
                    size = f"{total / 1e6:,.1f} MB" if what.startswith("reading") else f"{total:,} edges"
                    share = f": {done / total:.0%} of {size}" if total > 0 else ""
                    spinner.update(Text(f"{what}{share}"))

            def progress(iteration: int, before: float, after: float) -> None:
                if spinner is not None:
                    spinner.update(f"optimising: iteration {iteration}, error {after:.6g}")

            with reading_progress(reading):
                summary = optimize_files(inputs, output, config, progress, report, plot)
    except OpenLampError as err:
        raise fail(err) from None
    if not quiet:
        console.print(optimize_table(inputs, output, summary, plot))
