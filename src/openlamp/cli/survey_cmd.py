"""``lamp survey``: the survey a total station would have measured on a simulated mission."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from openlamp.cli.app import QuietOpt, console, fail
from openlamp.errors import OpenLampError


def survey(
    mission: Annotated[Path, typer.Argument(help="A simulated mission folder (with ground_truth/).")],
    run_path: Annotated[Path, typer.Argument(metavar="RUN", help="Its lamp run folder (artifacts.csv).")],
    output: Annotated[Path, typer.Option("--output", "-o", help="Folder for landmarks.csv and fixes.csv.")],
    landmarks: Annotated[int, typer.Option("--landmarks", min=0, help="How many artifacts to survey.")] = 4,
    fixes_every: Annotated[
        float | None, typer.Option("--fixes-every", min=0.1, help="A fix of every robot every S seconds.")
    ] = None,
    noise: Annotated[float, typer.Option("--noise", min=0.0, help="Survey noise per axis (m).")] = 0.005,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the survey noise.")] = 0,
    quiet: QuietOpt = False,
) -> None:
    """Make the survey a total station would have measured on a simulated mission (for lamp evaluate)."""
    from openlamp.io.output_paths import check_outputs
    from openlamp.runs.survey_outputs import write_simulated_survey

    try:
        written = {
            "-o (landmarks.csv)": output / "landmarks.csv" if landmarks else None,
            "-o (fixes.csv)": output / "fixes.csv" if fixes_every is not None else None,
        }
        check_outputs([mission / "ground_truth", run_path / "artifacts.csv"], written)
        lines = write_simulated_survey(mission, run_path, output, landmarks, fixes_every, noise, seed)
    except OpenLampError as err:
        raise fail(err) from None
    if not quiet:
        for line in lines:
            console.print(f"wrote {line}")
