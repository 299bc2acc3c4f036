"""``lamp evaluate``: a run anchored to a few surveyed points, and its error at every node."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape

from openlamp.cli.app import QuietOpt, console, fail, warn
from openlamp.errors import OpenLampError

_RunPathArg = Annotated[
    Path,
    typer.Argument(
        metavar="RUN", help="A lamp run folder, a session.json.gz or a g2o file.", show_default=False
    ),
]
_OutputOpt = Annotated[Path, typer.Option("--output", "-o", help="Folder for the evaluation.")]
_LandmarksOpt = Annotated[
    Path | None,
    typer.Option("--landmarks", help="Surveyed landmarks, CSV id,x,y,z[,sigma_m] (ids as in artifacts.csv)."),
]
_FixesOpt = Annotated[
    Path | None,
    typer.Option("--fixes", help="Total-station fixes of the robots, CSV robot,stamp,x,y,z[,sigma_m]."),
]
_TruthOpt = Annotated[
    Path | None,
    typer.Option("--truth", help="Folder of true trajectories <robot>.tum (or a simulated mission)."),
]
_KfoldKOpt = Annotated[
    int | None,
    typer.Option("--kfold", min=2, help="Hold the landmarks out in K folds to estimate the accuracy."),
]
_SigmaOpt = Annotated[
    float, typer.Option("--sigma", min=1e-6, help="Sigma (m) of a surveyed point that gives none.")
]
_AdviceOpt = Annotated[
    int, typer.Option("--advice", min=0, help="How many places to suggest for more surveyed points.")
]
_NoClosuresOpt = Annotated[
    bool, typer.Option("--no-closures", help="Evaluate the run with its loop closures left out.")
]
_OdometryOnlyOpt = Annotated[
    bool,
    typer.Option(
        "--odometry-only",
        help="Evaluate the run as dead reckoning: odometry, gate priors and landmark sightings only.",
    ),
]
_FiguresOpt = Annotated[bool, typer.Option("--figures/--no-figures", help="Draw the PNG figures.")]
_OverwriteOpt = Annotated[
    bool, typer.Option("--overwrite", help="Replace the evaluation OUTPUT already holds, whole.")
]


def evaluate(
    run_path: _RunPathArg,
    output: _OutputOpt,
    landmarks: _LandmarksOpt = None,
    fixes: _FixesOpt = None,
    truth: _TruthOpt = None,
    kfold_k: _KfoldKOpt = None,
    sigma: _SigmaOpt = 0.01,
    advice: _AdviceOpt = 3,
    no_closures: _NoClosuresOpt = False,
    odometry_only: _OdometryOnlyOpt = False,
    figures: _FiguresOpt = True,
    quiet: QuietOpt = False,
    overwrite: _OverwriteOpt = False,
) -> None:
    """Anchor a run to a few surveyed points and measure its error at every node."""
    from dataclasses import replace

    from openlamp.cli.tables import evaluation_tables, metres
    from openlamp.io.folder_record import StagedFolder, record_problem
    from openlamp.io.output_paths import check_outputs
    from openlamp.io.session import FILENAME as SESSION_FILE
    from openlamp.runs.evaluation_run import EvaluationJob, evaluate_run

    job = EvaluationJob(
        run_path, output, landmarks, fixes, truth, kfold_k, sigma, advice, no_closures, odometry_only, figures
    )
    try:
        check_outputs([run_path, landmarks, fixes, truth], folders={"-o": output})
        # a mission given as the truth: only its ground truth is read (and hashed), not its bag
        truth_read = (
            truth / "ground_truth" if truth is not None and (truth / "ground_truth").is_dir() else truth
        )
        staged = StagedFolder(output, "evaluation", [run_path, landmarks, fixes, truth_read], overwrite)
        if run_path.is_dir() and (run_path / SESSION_FILE).is_file():
            warn(record_problem(run_path, "run"))
        with staged as partial:
            result, summary = evaluate_run(replace(job, output=partial))
    except OpenLampError as err:
        raise fail(err) from None
    if quiet:
        return
    for table in evaluation_tables(summary, f"lamp evaluate: {run_path}", bool(result.truth)):
        console.print(table)
    anchors = summary["anchors"]
    console.print(
        f"anchored to {anchors['landmarks']} landmark(s) and {anchors['fixes']} fix(es); "
        f"residual rms {metres(anchors['residual_rms_m'], 3)}"
    )
    for why, count in anchors["rejected"].items():
        console.print(f"[yellow]not used:[/] {escape(why)} ({count})", markup=True)
    if "kfold" in summary:
        console.print(
            f"k-fold held-out landmark error: rmse {metres(summary['kfold']['kfold_heldout_rmse_m'], 3)}"
        )
    for i, item in enumerate(summary["advice"], start=1):
        console.print(
            f"survey next #{i}: near {item['robot']} node {item['key']} at "
            f"({item['x']:.1f}, {item['y']:.1f}, {item['z']:.1f}): RMS sigma "
            f"{item['sigma_before_m']:.3f} -> {item['sigma_after_m']:.3f} m"
        )
    console.print(f"wrote {output}/summary.json, report.md and the figures")
