"""``lamp metrics ate|rpe``: trajectory errors (evo's APE and RPE definitions)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

from openlamp.cli.app import choice, console, fail
from openlamp.errors import OpenLampError
from openlamp.io.files import json_safe
from openlamp.io.trajectory_pair import TRAJECTORY_FORMATS, TrajectoryPair, read_trajectory_pair

metrics_app = typer.Typer(
    help="Trajectory errors of an estimate against a reference (evo's ATE/APE and RPE).",
    no_args_is_help=True,
)

_EstArg = Annotated[Path, typer.Argument(help="Estimated trajectory (TUM or KITTI).", show_default=False)]
_RefArg = Annotated[Path, typer.Argument(help="Reference trajectory (TUM or KITTI).", show_default=False)]
_FormatOpt = Annotated[
    str, typer.Option("--format", help="tum, kitti or auto (.tum suffix, else 8 or 12 columns).")
]
_EstTimesOpt = Annotated[
    Path | None, typer.Option("--est-times", help="Times file (one stamp a line) for a KITTI estimate.")
]
_RefTimesOpt = Annotated[
    Path | None, typer.Option("--ref-times", help="Times file (one stamp a line) for a KITTI reference.")
]
_MaxDiffOpt = Annotated[
    float, typer.Option("--max-diff", help="Largest stamp difference (s) for two poses to match.")
]
_JsonOpt = Annotated[bool, typer.Option("--json", help="Print one JSON object instead of a table.")]


def _read(est: Path, ref: Path, fmt: str, est_times: Path | None, ref_times: Path | None) -> TrajectoryPair:
    """Both trajectories, or the one-line error."""
    try:
        return read_trajectory_pair(est, ref, fmt, est_times, ref_times)
    except OpenLampError as err:
        raise fail(err) from None


def _inputs(pair: TrajectoryPair, est: Path, ref: Path, max_diff: float) -> dict[str, Any]:
    """How the poses were matched, and the two files with their formats and sizes (in this order)."""
    return {
        "match": "index" if pair.by_index else "stamp",
        "max_diff_s": None if pair.by_index else max_diff,
        "est": str(est),
        "ref": str(ref),
        "est_format": pair.formats["est"],
        "ref_format": pair.formats["ref"],
        "est_poses": len(pair.est),
        "ref_poses": len(pair.ref),
    }


def _show(title: str, unit: str, settings: dict[str, Any], stats: dict[str, Any], as_json: bool) -> None:
    """Print the statistics and settings as one JSON object, or as a table."""
    from openlamp.cli.tables import metric_table

    if as_json:
        typer.echo(json.dumps(json_safe({**stats, **settings})))
    else:
        console.print(metric_table(title, unit, settings, stats))


@metrics_app.command("ate")
def metrics_ate(
    est: _EstArg,
    ref: _RefArg,
    fmt: _FormatOpt = "auto",
    est_times: _EstTimesOpt = None,
    ref_times: _RefTimesOpt = None,
    align: Annotated[str, typer.Option("--align", help="se3, sim3, origin or none.")] = "se3",
    max_diff: _MaxDiffOpt = 0.01,
    as_json: _JsonOpt = False,
) -> None:
    """Absolute trajectory error: translation error of each pose after aligning EST to REF (m)."""
    from openlamp.eval.metrics import ALIGN_MODES, ate

    choice("--format", fmt, TRAJECTORY_FORMATS)
    choice("--align", align, ALIGN_MODES)
    pair = _read(est, ref, fmt, est_times, ref_times)
    try:
        result = ate(pair.est, pair.ref, align=align, max_diff_s=max_diff, by_index=pair.by_index)
    except OpenLampError as err:
        raise fail(err) from None
    settings = {
        "metric": "ate",
        "part": "trans",
        "unit": "m",
        "align": align,
        **_inputs(pair, est, ref, max_diff),
    }
    _show(f"lamp metrics ate ({align})", "m", settings, result.to_dict(), as_json)


@metrics_app.command("rpe")
def metrics_rpe(
    est: _EstArg,
    ref: _RefArg,
    fmt: _FormatOpt = "auto",
    est_times: _EstTimesOpt = None,
    ref_times: _RefTimesOpt = None,
    align: Annotated[str, typer.Option("--align", help="none, se3, sim3 or origin.")] = "none",
    delta: Annotated[float, typer.Option("--delta", help="Distance between the poses of a pair.")] = 10.0,
    delta_unit: Annotated[
        str, typer.Option("--delta-unit", help="m (path length on the estimate) or frames (poses).")
    ] = "m",
    part: Annotated[str, typer.Option("--part", help="trans (m) or rot (angle, degrees).")] = "trans",
    max_diff: _MaxDiffOpt = 0.01,
    as_json: _JsonOpt = False,
) -> None:
    """Relative pose error over pose pairs DELTA apart along EST's path (m, or degrees for rot)."""
    from openlamp.eval.metrics import ALIGN_MODES, DELTA_UNITS, PARTS, rpe

    choice("--format", fmt, TRAJECTORY_FORMATS)
    choice("--align", align, ALIGN_MODES)
    choice("--delta-unit", delta_unit, DELTA_UNITS)
    choice("--part", part, PARTS)
    pair = _read(est, ref, fmt, est_times, ref_times)
    try:
        result = rpe(
            pair.est,
            pair.ref,
            delta=delta,
            unit=delta_unit,
            align=align,
            part=part,
            max_diff_s=max_diff,
            by_index=pair.by_index,
        )
    except OpenLampError as err:
        raise fail(err) from None
    unit = "m" if part == "trans" else "deg"
    settings = {"metric": "rpe", "part": part, "unit": unit, "align": align, "delta": delta}
    settings.update(delta_unit=delta_unit, **_inputs(pair, est, ref, max_diff))
    _show(f"lamp metrics rpe ({part}, {delta:g} {delta_unit})", unit, settings, result.to_dict(), as_json)
