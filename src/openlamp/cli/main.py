"""The ``lamp`` command. The only place that prints, configures logging or exits."""

from __future__ import annotations

import json
import logging
import math
import sys
from contextlib import nullcontext
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import numpy as np
import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from openlamp import __version__
from openlamp.errors import OpenLampError
from openlamp.io.files import json_safe

if TYPE_CHECKING:
    from openlamp.runs.settings import RunSettings

app = typer.Typer(
    name="lamp",
    help="openlamp: multi-robot lidar SLAM for GPS-denied places (a pip-installable LAMP).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)
console = Console()
err_console = Console(stderr=True)

SIMULATED_ODOMETRY_SIGMA_SCALE = 4.0
"""``lamp demo``'s odometry sigma factor. The simulated sources report white noise, but their
errors are slow (lidar slip along corridors, a visual scale drift, undetected wheel slip). At 1.0
the robots' odometry measured 1.2-2.9x on the demo mission, 3.7-6.2x on seed 7 of the mine mission
and 1.3-2.1x on the tunnels demo. At 4 the demo has no false closure (2 at 1.0) and seed 7 has 4
(7), with 19 of 20 artifacts within 5 m (11); the tunnels demo keeps 0 false closures, its ATE
0.48-0.50 m instead of 0.38-0.43 when the rotation is widened by 4 too (it is not since the rotation
has its own factor, below)."""

SIMULATED_ODOMETRY_ROTATION_SIGMA_SCALE = 1.0
"""``lamp demo``'s factor on the odometry's rotation sigmas: the simulated sources' own, for only
their translation sigmas are too small. Over 20 m windows of the demo mission the rotation error is
0.6x the rotation sigma they claim, the translation error 1.2-2.9x the translation sigma. With the
refusal below, widening the rotation by 4 as well gave the four mine seeds (0, 3, 7, 11) artifact
errors of 0.70, 0.55, 1.62 and 1.21 m (77 of their 78 seen artifacts within 5 m); by 1, 0.73, 0.65,
1.32 and 0.47 m (all 78), with no false closure either way. The tunnels demo then has an ATE of
0.25-0.29 m (0.47-0.49 with the rotation x4, 0.38-0.43 with the sources' sigmas)."""

_ROTATION_SCALE_HELP = (
    "Multiply the fused odometry's rotation sigmas by this instead (default: the same factor)."
)

_CLOSURE_SIGMA_HELP = (
    "Robots refuse a loop closure more uncertain than this (m) along a direction (a corridor)."
)

_SECOND_OPINION_HELP = (
    "The base station registers every closure it would accept again from its result shifted this far "
    "(m) both ways, and refuses it when a second fit passes too (a tunnel that repeats itself); "
    "0 turns that off. Default: the base station's own setting."
)

_SETTINGS_HELP = (
    "A settings file (YAML: robot, base and topics sections, only what it changes; `lamp settings` "
    "prints them all). The options above override it. The run writes the settings it used to "
    "OUTPUT/settings.yaml."
)

DEMO_MAX_CLOSURE_SIGMA_M = 1.0
"""``lamp demo``'s robots refuse a loop closure that leaves a direction more uncertain than this (a
smooth corridor, where the closure keeps the robot's guess along it). With the sigmas times 4, each
of the four mine seeds measured (0, 3, 7, 11) had 0 such closures false instead of 0, 4, 4, 4."""


def demo_settings() -> RunSettings:
    """``lamp demo``'s settings: openlamp's defaults with the three robot settings above."""
    from openlamp.runs.settings import RunSettings

    return RunSettings().changed(
        robot={
            "odometry_sigma_scale": SIMULATED_ODOMETRY_SIGMA_SCALE,
            "odometry_rotation_sigma_scale": SIMULATED_ODOMETRY_ROTATION_SIGMA_SCALE,
            "max_translation_sigma_m": DEMO_MAX_CLOSURE_SIGMA_M,
        }
    )


def _bad_option(err: Any) -> typer.Exit:
    """Turn a pydantic ValidationError of the options into one line and exit code 1."""
    first = err.errors()[0]
    where = ".".join(str(p) for p in first["loc"])
    return _fail(OpenLampError(f"bad option {where}: {first['msg']}"))


def _fail(err: OpenLampError) -> typer.Exit:
    # Escaped: paths and hints such as openlamp[viz] hold brackets that rich would read as markup.
    err_console.print(f"[bold red]error:[/] {escape(str(err))}", soft_wrap=True)  # one line, however long
    return typer.Exit(code=1)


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


@app.command()
def version() -> None:
    """Print the openlamp version."""
    console.print(f"openlamp {__version__}")


@app.command()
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
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")] = False,
) -> None:
    """Optimise a pose graph with a robust back-end; rejected loop closures are left out of OUTPUT."""
    from pydantic import ValidationError

    from openlamp.backend.pcm import PcmConfig
    from openlamp.backend.report import optimize_report
    from openlamp.backend.robust import RobustConfig, robust_optimize
    from openlamp.backend.solvers import SolverConfig
    from openlamp.io.g2o import read_g2o, write_g2o

    try:
        config = RobustConfig(
            mode=robust,
            pcm=PcmConfig(test=test),
            solver=SolverConfig(init=init),
        )
    except ValidationError as err:
        raise _bad_option(err) from None
    try:
        graph = read_g2o(*inputs)
        with console.status("optimising") if not quiet else nullcontext() as status:

            def progress(iteration: int, before: float, after: float) -> None:
                if status is not None:
                    status.update(f"optimising: iteration {iteration}, error {after:.6g}")

            result = robust_optimize(graph, config, progress)
        graph.update_estimates(result.values)
        write_g2o(graph, output, result.accepted)
        summary = optimize_report(graph, result)
        if report is not None:
            report.parent.mkdir(parents=True, exist_ok=True)
            report.write_text(json.dumps(json_safe(summary), indent=2) + "\n")
        if plot is not None:
            from openlamp.viz.plot import plot_top_view

            lc = summary["loop_closures"]
            name = inputs[0].stem + (f" + {len(inputs) - 1} more" if len(inputs) > 1 else "")
            title = f"{name}: {lc['accepted']} of {lc['total']} loop closures kept ({summary['mode']})"
            plot_top_view(graph, plot, result.rejected, title)
    except OpenLampError as err:
        raise _fail(err) from None
    if not quiet:
        _print_summary(inputs, output, summary, plot)


def _print_summary(inputs: list[Path], output: Path, summary: dict[str, Any], plot: Path | None) -> None:
    table = Table(title=f"lamp optimize ({summary['mode']})", show_header=False)
    table.add_column("what", style="bold")
    table.add_column("value")
    table.add_row("input", ", ".join(str(p) for p in inputs))
    table.add_row("nodes / edges", f"{summary['nodes']} / {summary['edges']}")
    lc = summary["loop_closures"]
    table.add_row(
        "loop closures", f"{lc['total']} total, {lc['accepted']} accepted, {lc['rejected']} rejected"
    )
    lm = summary["landmark_edges"]
    if lm["total"]:
        table.add_row(
            "landmark edges", f"{lm['total']} total, {lm['accepted']} accepted, {lm['rejected']} rejected"
        )
    if "pcm" in summary:
        pcm = summary["pcm"]
        scale = pcm["noise_scale"]
        scale_text = f", noise scale {scale:.3g}" if isinstance(scale, float) and math.isfinite(scale) else ""
        table.add_row("pcm", f"test {pcm['test']}, threshold {pcm['threshold']:.3g}{scale_text}")
    table.add_row("error", f"{summary['initial_error']:.6g} -> {summary['final_error']:.6g}")
    table.add_row("iterations", str(summary["iterations"]))
    if "sesync_objective" in summary:
        table.add_row("SE-Sync objective", f"{summary['sesync_objective']:.6g}")
    table.add_row("time", f"{summary['time_s']:.2f} s")
    table.add_row("output", str(output))
    if plot is not None:
        table.add_row("plot", str(plot))
    console.print(table)


@app.command()
def simulate(
    output: Annotated[
        Path, typer.Option("--output", "-o", help="Mission folder to write (bag, ground truth).")
    ],
    world: Annotated[
        str | None,
        typer.Option("--world", help="tunnels (default), mine (the real mine joined to tunnels), or a file."),
    ] = None,
    robots: Annotated[
        int | None, typer.Option("--robots", help="How many robots (1 to 8; default 3).")
    ] = None,
    duration: Annotated[float | None, typer.Option("--duration", help="Mission length in seconds.")] = None,
    distance: Annotated[
        float | None,
        typer.Option("--distance", help="Route length per robot in metres (instead of a duration)."),
    ] = None,
    seed: Annotated[
        int | None, typer.Option("--seed", help="Random seed (default 0): the same seed gives the same bag.")
    ] = None,
    full_rate: Annotated[
        bool | None,
        typer.Option("--full-rate/--keyed", help="Every 10 Hz lidar sweep, or keyed scans only (default)."),
    ] = None,
    gate_error_deg: Annotated[
        float | None,
        typer.Option(
            "--gate-error-deg", help="Fiducial-gate rotation error (default 2; 8 for the thesis test)."
        ),
    ] = None,
    config: Annotated[
        Path | None, typer.Option("--config", help="A mission.yaml to re-create (other options override it).")
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")] = False,
) -> None:
    """Simulate a multi-robot mission and write it as a ROS 2 bag with ground truth."""
    import time

    from pydantic import ValidationError
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from openlamp.sim.mission import MissionConfig, simulate_mission
    from openlamp.sim.recording import read_mission_config, write_mission
    from openlamp.sim.world_loader import load_world

    try:
        base = read_mission_config(config) if config is not None else MissionConfig()
        changes: dict[str, Any] = {}
        if robots is not None:
            changes["robots"] = robots
        if seed is not None:
            changes["seed"] = seed
        if world is not None:
            changes["world"] = world
        if full_rate is not None:
            changes["full_rate"] = full_rate
        if distance is not None:
            changes.update(distance_m=distance, duration_s=None)
        elif duration is not None:
            changes.update(duration_s=duration, distance_m=None)
        if gate_error_deg is not None:
            changes["gate"] = base.gate.model_copy(update={"rotation_error_deg": gate_error_deg}).model_dump()
        mission_config = MissionConfig.model_validate({**base.model_dump(), **changes})
    except ValidationError as err:
        raise _bad_option(err) from None
    except OpenLampError as err:
        raise _fail(err) from None
    started = time.perf_counter()
    try:
        with console.status("building the world") if not quiet else nullcontext():
            the_world = load_world(mission_config.world, mission_config.tunnels, mission_config.seed)
            mission = simulate_mission(mission_config, the_world)
        span = mission.end_s - mission.start_s
        columns = (
            TextColumn("simulating"),
            BarColumn(),
            TextColumn("{task.fields[clock]}"),
            TimeRemainingColumn(),
        )
        with Progress(*columns, console=console, disable=quiet) as bar:
            task = bar.add_task("mission", total=span, clock="")

            def progress(stamp: float) -> None:
                done = stamp - mission.start_s
                bar.update(task, completed=done, clock=f"{done:6.0f} / {span:.0f} s simulated")

            counts = write_mission(mission, output, progress)
        from openlamp.viz.plot import plot_mission

        plot_mission(mission, output / "mission.png")
    except OpenLampError as err:
        raise _fail(err) from None
    if not quiet:
        _print_mission(mission, output, counts, time.perf_counter() - started)


def _print_mission(mission: Any, output: Path, counts: dict[str, int], seconds: float) -> None:
    table = Table(
        title=f"lamp simulate: {mission.config.world}, seed {mission.config.seed}", show_header=True
    )
    for column in ("robot", "distance", "duration", "scans", "artifacts seen", "total-station fixes"):
        table.add_column(column)
    for name, truth in mission.robots.items():
        steps = truth.trajectory.positions
        length = float(np.linalg.norm(np.diff(steps, axis=0), axis=1).sum())
        table.add_row(
            name,
            f"{length:.0f} m",
            f"{truth.trajectory.stamps[-1] - truth.trajectory.stamps[0]:.0f} s",
            str(counts.get(f"/{name}/points", 0)),
            str(counts.get(f"/{name}/artifacts", 0)),
            str(counts.get(f"/{name}/total_station", 0)),
        )
    console.print(table)
    span = mission.end_s - mission.start_s
    console.print(
        f"{len(mission.artifacts)} artifacts, {len(mission.beacons)} UWB beacons, "
        f"{len(mission.seeds)} loop seeds ({sum(s.true for s in mission.seeds)} true); "
        f"{sum(counts.values()):,} messages"
    )
    console.print(
        f"wrote {output}/bag, {output}/ground_truth, {output}/mission.yaml in {seconds:.1f} s "
        f"({span / max(seconds, 1e-9):.1f}x real time)"
    )


# ---------------------------------------------------------------------------------------------------
# lamp metrics: trajectory errors (evo's APE and RPE definitions).

metrics_app = typer.Typer(
    help="Trajectory errors of an estimate against a reference (evo's ATE/APE and RPE).",
    no_args_is_help=True,
)
app.add_typer(metrics_app, name="metrics")

_TRAJECTORY_FORMATS = ("auto", "tum", "kitti")


def _choice(option: str, value: str, choices: tuple[str, ...]) -> None:
    """Raise a one-line CLI error unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise _fail(OpenLampError(f"bad option {option}: {value!r} is not one of {', '.join(choices)}"))


def _trajectory_format(path: Path, fmt: str, times: Path | None) -> str:
    """Return tum or kitti for ``path``: as given, else by suffix, times file or column count."""
    from openlamp.errors import DataError
    from openlamp.io.files import read_text

    if fmt != "auto":
        return fmt
    if path.suffix.lower() == ".tum":
        return "tum"
    if path.suffix.lower() == ".kitti" or times is not None:
        return "kitti"
    name, text = read_text(path, "trajectory")
    for line in text.splitlines():
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            columns = len(stripped.replace(",", " ").split())
            if columns == 8:
                return "tum"
            if columns == 12:
                return "kitti"
            raise DataError(
                f"{name}: cannot tell the format from {columns} columns (TUM has 8, KITTI 12); use --format"
            )
    raise DataError(f"{name}: no poses")


def _load_pair(
    est_path: Path, ref_path: Path, fmt: str, est_times: Path | None, ref_times: Path | None
) -> tuple[Any, Any, bool, dict[str, str]]:
    """Read both trajectories; return them, whether to match by index, and their formats."""
    # Typed Any: the readers are imported lazily, like every command's, to keep start-up fast.
    from openlamp.errors import DataError
    from openlamp.io.trajectory import read_kitti, read_tum

    loaded = []
    formats: dict[str, str] = {}
    untimed: list[str] = []
    for role, path, times in (("est", est_path, est_times), ("ref", ref_path, ref_times)):
        kind = _trajectory_format(path, fmt, times)
        if kind == "tum":
            if times is not None:
                raise DataError(f"--{role}-times is for KITTI files, but {path} is TUM (it has stamps)")
            loaded.append(read_tum(path))
        else:
            loaded.append(read_kitti(path, times))
            if times is None:
                untimed.append(role)
        formats[role] = kind
    if len(untimed) == 1:
        # Index-based stamps of one file cannot be compared with real stamps of the other.
        raise DataError(
            f"the {untimed[0]} KITTI file has no times: give --{untimed[0]}-times (or times for neither)"
        )
    return loaded[0], loaded[1], len(untimed) == 2, formats


def _print_metric(title: str, unit: str, settings: dict[str, Any], stats: dict[str, Any]) -> None:
    table = Table(title=title, show_header=False)
    table.add_column("what", style="bold")
    table.add_column("value")
    for key, value in settings.items():
        if value is not None:
            table.add_row(key.replace("_", " "), str(value))
    for key in ("rmse", "mean", "median", "std", "min", "max"):
        table.add_row(key, f"{stats[key]:.6f} {unit}")
    table.add_row("count", str(stats["count"]))
    console.print(table)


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

    _choice("--format", fmt, _TRAJECTORY_FORMATS)
    _choice("--align", align, ALIGN_MODES)
    try:
        est_traj, ref_traj, by_index, formats = _load_pair(est, ref, fmt, est_times, ref_times)
        result = ate(est_traj, ref_traj, align=align, max_diff_s=max_diff, by_index=by_index)
    except OpenLampError as err:
        raise _fail(err) from None
    settings: dict[str, Any] = {
        "metric": "ate",
        "part": "trans",
        "unit": "m",
        "align": align,
        "match": "index" if by_index else "stamp",
        "max_diff_s": None if by_index else max_diff,
        "est": str(est),
        "ref": str(ref),
        "est_format": formats["est"],
        "ref_format": formats["ref"],
        "est_poses": len(est_traj),
        "ref_poses": len(ref_traj),
    }
    stats = result.to_dict()
    if as_json:
        typer.echo(json.dumps(json_safe({**stats, **settings})))
    else:
        _print_metric(f"lamp metrics ate ({align})", "m", settings, stats)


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

    _choice("--format", fmt, _TRAJECTORY_FORMATS)
    _choice("--align", align, ALIGN_MODES)
    _choice("--delta-unit", delta_unit, DELTA_UNITS)
    _choice("--part", part, PARTS)
    try:
        est_traj, ref_traj, by_index, formats = _load_pair(est, ref, fmt, est_times, ref_times)
        result = rpe(
            est_traj,
            ref_traj,
            delta=delta,
            unit=delta_unit,
            align=align,
            part=part,
            max_diff_s=max_diff,
            by_index=by_index,
        )
    except OpenLampError as err:
        raise _fail(err) from None
    unit = "m" if part == "trans" else "deg"
    settings: dict[str, Any] = {
        "metric": "rpe",
        "part": part,
        "unit": unit,
        "align": align,
        "delta": delta,
        "delta_unit": delta_unit,
        "match": "index" if by_index else "stamp",
        "max_diff_s": None if by_index else max_diff,
        "est": str(est),
        "ref": str(ref),
        "est_format": formats["est"],
        "ref_format": formats["ref"],
        "est_poses": len(est_traj),
        "ref_poses": len(ref_traj),
    }
    stats = result.to_dict()
    if as_json:
        typer.echo(json.dumps(json_safe({**stats, **settings})))
    else:
        _print_metric(f"lamp metrics rpe ({part}, {delta:g} {delta_unit})", unit, settings, stats)


@app.command()
def run(
    mission: Annotated[
        Path, typer.Argument(help="A mission folder (with bag/) or a ROS 1/ROS 2 bag.", show_default=False)
    ],
    output: Annotated[Path, typer.Option("--output", "-o", help="Folder for the results.")],
    robots_only: Annotated[
        bool, typer.Option("--robots-only", help="Run every robot alone (no base station).")
    ] = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")] = False,
    viz: Annotated[
        bool, typer.Option("--viz", help="Stream to rerun: a viewer, or OUTPUT/live.rrd without a display.")
    ] = False,
    viz_save: Annotated[
        Path | None, typer.Option("--viz-save", help="Stream to this .rrd file instead (implies --viz).")
    ] = None,
    processes: Annotated[
        int,
        typer.Option(
            "--processes",
            min=0,
            help="Worker processes for the robots, beside the base station (0: all in one process).",
        ),
    ] = 2,
    odometry_sigma_scale: Annotated[
        float | None,
        typer.Option(
            "--odometry-sigma-scale",
            min=0.01,
            help="Multiply the fused odometry's translation sigmas (and its rotation sigmas unless "
            "--odometry-rotation-sigma-scale) by this; a run with ground truth measures both. "
            "Default: the settings' (1).",
        ),
    ] = None,
    odometry_rotation_sigma_scale: Annotated[
        float | None,
        typer.Option("--odometry-rotation-sigma-scale", min=0.01, help=_ROTATION_SCALE_HELP),
    ] = None,
    max_closure_sigma: Annotated[
        float | None,
        typer.Option(
            "--max-closure-sigma",
            min=0.01,
            help=_CLOSURE_SIGMA_HELP + " Default: the settings' (none).",
        ),
    ] = None,
    second_opinion: Annotated[
        float | None, typer.Option("--second-opinion", min=0.0, help=_SECOND_OPINION_HELP)
    ] = None,
    settings_file: Annotated[Path | None, typer.Option("--settings", help=_SETTINGS_HELP)] = None,
) -> None:
    """Replay a mission through every robot and the base station; write the map, graph and report."""
    from openlamp.runs.settings import RunSettings

    try:
        settings = _run_settings(
            settings_file,
            RunSettings(),
            odometry_sigma_scale,
            odometry_rotation_sigma_scale,
            max_closure_sigma,
            second_opinion,
        )
        if robots_only:
            if viz or viz_save is not None:
                raise OpenLampError("--viz shows the base station: it cannot be used with --robots-only")
            _run_robots_only(mission, output, quiet, settings)
            return
        live = _live_view(output / "live.rrd", viz_save, quiet) if viz or viz_save is not None else None
        with live or nullcontext():
            summary = _run_full(mission, output, quiet, settings, base_listener=live, processes=processes)
    except OpenLampError as err:
        raise _fail(err) from None
    if not quiet:
        console.print(_run_table(summary, f"lamp run: {mission}"))
        _print_run_footer(summary, output)


def _open_mission(mission: Path) -> tuple[Path, Any]:
    """The bag of a mission folder (or the bag itself) and the ground truth beside it, if any."""
    from openlamp.io.ground_truth import read_ground_truth
    from openlamp.io.ros import bag_topics

    bag = mission / "bag" if (mission / "bag").is_dir() else mission
    bag_topics(bag)  # a clear error now for a path that is not a bag
    truth = read_ground_truth(mission) if (mission / "ground_truth").is_dir() else None
    return bag, truth


def _replay_progress(quiet: bool, label: str) -> Any:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (TextColumn(label), BarColumn(), TextColumn("{task.fields[clock]}"), TimeElapsedColumn())
    return Progress(*columns, console=console, disable=quiet)


def _run_settings(
    path: Path | None,
    defaults: RunSettings,
    odometry_sigma_scale: float | None,
    odometry_rotation_sigma_scale: float | None,
    max_closure_sigma: float | None,
    second_opinion: float | None,
) -> RunSettings:
    """A run's settings: ``defaults``, the settings file over them, and the options given over both.

    An option left out (None) keeps the file's value; ``second_opinion`` 0 turns the second opinion off.
    """
    from openlamp.runs.settings import read_settings

    settings = read_settings(path, defaults) if path is not None else defaults
    robot = {
        "odometry_sigma_scale": odometry_sigma_scale,
        "odometry_rotation_sigma_scale": odometry_rotation_sigma_scale,
        "max_translation_sigma_m": max_closure_sigma,
    }
    settings = settings.changed(robot={k: v for k, v in robot.items() if v is not None})
    if second_opinion is None:
        return settings
    base = settings.base.with_second_opinion(second_opinion if second_opinion > 0 else None)
    return settings.model_copy(update={"base": base})  # every other field, topics too, kept


def _run_full(
    mission: Path,
    output: Path,
    quiet: bool,
    settings: RunSettings,
    span_s: float | None = None,
    base_listener: Any = None,
    processes: int = 2,
) -> dict[str, Any]:
    """Replay robots and base station over a mission and write everything; return the summary."""
    from openlamp.io.ros import BagReport
    from openlamp.runs.run_outputs import write_run_outputs
    from openlamp.runs.settings import FILENAME, write_settings
    from openlamp.runtime.replay import replay_bag

    bag, truth = _open_mission(mission)
    report = BagReport()
    with _replay_progress(quiet, "replaying") as bar:
        task = bar.add_task("replay", total=span_s, clock="")
        start: list[float] = []

        def progress(stamp: float) -> None:
            if not start:
                start.append(stamp)
            done = stamp - start[0]
            bar.update(task, completed=done, clock=f"{done:6.0f} s of mission")

        replay = replay_bag(
            bag,
            processes,
            settings.robot,
            settings.base,
            progress=progress,
            base_listener=base_listener,
            bag_report=report,
            topics=settings.topics,
        )
    with console.status("writing the map and report") if not quiet else nullcontext():
        summary = write_run_outputs(replay, output, truth)
        write_settings(settings, output / FILENAME)
    summary["messages"] = sum(replay.report.messages.values())
    summary["skipped_messages"] = sum(report.skipped.values())
    summary["skipped_by_reason"] = dict(report.skipped)
    return summary


def _print_input_warnings(robots: dict[str, Any], skipped: dict[str, int]) -> None:
    """Say which robots made no node or had odometry without covariance, and what of the bag was
    skipped (a user's own bag, mostly)."""
    for name, entry in robots.items():
        for source, count in entry.get("odometry_covariance_modelled", {}).items():
            console.print(
                f"odometry: {count:,} {source} messages of {escape(name)} carry no covariance; their sigmas "
                "are the fusion's motion model's (settings: robot.fusion.motion_noise)"
            )
        if entry.get("nodes") == 0:
            console.print(
                f"[yellow]warning:[/] {escape(name)} made no node: a node needs a keyed scan, and no point "
                f"cloud (sensor_msgs/PointCloud2 on /{escape(name)}/points) was read for it. If "
                f"{escape(name)} is a topic namespace (/imu/data), not a robot, map the bag's topics to "
                "robots in a settings file's topics section"
            )
    if skipped:
        worst = sorted(skipped.items(), key=lambda item: -item[1])
        listed = "; ".join(f"{escape(reason)} ({count:,})" for reason, count in worst[:4])
        more = f"; and {len(worst) - 4} more" if len(worst) > 4 else ""
        console.print(f"bag: {sum(skipped.values()):,} messages skipped: {listed}{more}")


def _run_table(summary: dict[str, Any], title: str) -> Table:
    """The per-robot table of a full run: ATE without, with single-robot and with all loop closures."""
    table = Table(title=title)
    for column in ("robot", "distance", "ATE odometry", "ATE single-robot", "ATE multi-robot", ""):
        table.add_column(column, justify="right" if column != "robot" else "left")

    def metres(value: Any) -> str:
        return "-" if value is None else f"{value:.2f} m"

    for name, entry in summary["robots"].items():
        ate = entry.get("ate_m")
        table.add_row(
            name,
            f"{entry['distance_m']:.0f} m",
            metres(entry.get("ate_odometry_m")),
            metres(entry.get("ate_robot_only_m")),
            metres(ate),
            "" if ate is None else f"{entry['ate_percent']:.2f} % of distance",
        )
    return table


def _print_odometry_consistency(robots: dict[str, dict[str, Any]]) -> None:
    """Say how the robots' odometry errors compare with the sigmas their odometry claims."""
    known = {
        name: entry["odometry_consistency"]
        for name, entry in sorted(robots.items())
        if entry.get("odometry_consistency", {}).get("windows")
    }
    if known:
        scales = ", ".join(f"{name} {c['sigma_scale']:.1f}x" for name, c in known.items())
        turns = ", ".join(f"{c.get('rotation_sigma_scale', float('nan')):.1f}x" for c in known.values())
        window = next(iter(known.values()))["window_m"]
        applied = {_applied_factors(robots[name]) for name in known}
        where, note = "it claims", ""
        if applied != {(1.0, 1.0)}:
            factors = ", ".join(
                f"x{t:g}" + ("" if r == t else f", rotation x{r:g}") for t, r in sorted(applied)
            )
            where, note = "in the graph", f"; the graph has the sources' sigmas {factors}"
        console.print(
            f"odometry: over {window:.0f} m windows the true error is {scales} the translation sigma "
            f"{where}, {turns} the rotation sigma (1.0 is honest{note})"
        )
        honest = _honest_factors(robots, known)
        if honest is not None:
            console.print(
                f"  honest sigmas for these robots: --odometry-sigma-scale {honest[0]:.2g} "
                f"--odometry-rotation-sigma-scale {honest[1]:.2g} (the median over the robots)"
            )


def _applied_factors(entry: dict[str, Any]) -> tuple[float, float]:
    """The (translation, rotation) factors a robot's summary says its odometry sigmas had."""
    translation = float(entry.get("odometry_sigma_scale", 1.0))
    # a summary written before the rotation had its own factor scaled both alike
    return translation, float(entry.get("odometry_rotation_sigma_scale", translation))


def _honest_factors(
    robots: dict[str, dict[str, Any]], known: dict[str, dict[str, Any]]
) -> tuple[float, float] | None:
    """The factors on the sources' sigmas that would make the robots' median error honest, or None
    when the ones applied are within 25 % of them already (or the rotation was not measured)."""
    applied, honest = [], []
    for name, consistency in known.items():
        translation, rotation = _applied_factors(robots[name])
        applied.append((translation, rotation))
        measured = (consistency["sigma_scale"], consistency.get("rotation_sigma_scale", float("nan")))
        honest.append((translation * measured[0], rotation * measured[1]))
    now, wanted = np.median(applied, axis=0), np.median(honest, axis=0)
    if not np.all(np.isfinite(wanted)) or np.all(np.abs(wanted / now - 1.0) <= 0.25):
        return None
    return float(wanted[0]), float(wanted[1])


def _print_run_footer(summary: dict[str, Any], output: Path) -> None:
    closures = summary["loop_closures"]
    line = (
        f"loop closures: {closures['accepted']} accepted ({closures['accepted_inter']} between robots), "
        f"{closures['rejected']} rejected"
    )
    if "false_accepted" in closures:
        line += f", {closures['false_accepted']} false accepted"
        if closures["false_accepted"]:
            line += f" ({closures['false_accepted_beyond_3_sigma']} beyond 3 sigma of their own covariance)"
    console.print(line)
    _print_input_warnings(summary["robots"], summary.get("skipped_by_reason", {}))
    _print_odometry_consistency(summary["robots"])
    if "artifacts_total" in summary:
        seen = summary.get("artifacts_seen")
        console.print(
            f"artifacts: {summary['artifacts_within_5m']} of {summary['artifacts_total']} within 5 m"
            + ("" if seen is None else f", of the {seen} a camera ever saw")
            + f"; mean error {summary['artifact_error_mean_m']:.2f} m"
            + f"; {summary['artifacts_reported']} reported"
        )
    else:
        console.print(f"artifacts: {summary['artifacts_reported']} reported")
    base_rtf = summary.get("base_realtime_factor")
    console.print(
        f"{summary['mission_s']:.0f} s of mission in {summary['wall_s']:.0f} s "
        f"({summary['realtime_factor']:.1f}x real time for every robot and the base on this machine; "
        f"base station alone {'-' if base_rtf is None else f'{base_rtf:.0f}x'})"
    )
    console.print(
        f"map: {output / 'map.ply'} ({summary['map_points']:,} points); report: {output / 'report'}/; "
        f"summary: {output / 'summary.json'}"
    )


def _run_robots_only(mission: Path, output: Path, quiet: bool, settings: RunSettings) -> None:
    """Replay every robot alone over a mission and write each one's results."""
    from openlamp.io.ros import BagReport, bag_robots, read_bag
    from openlamp.runs.run_outputs import write_robot_outputs
    from openlamp.runs.settings import FILENAME, write_settings
    from openlamp.runtime.replay import replay_robots

    bag, truth = _open_mission(mission)
    bag_robots(bag, settings.topics)  # a clear error now for a bag whose topics name no robot
    report = BagReport()
    with _replay_progress(quiet, "replaying") as bar:
        task = bar.add_task("replay", total=None, clock="")
        start: list[float] = []

        def progress(stamp: float) -> None:
            if not start:
                start.append(stamp)
            bar.update(task, clock=f"{stamp - start[0]:6.0f} s of mission")

        messages = read_bag(bag, report=report, topics=settings.topics)
        nodes, replay = replay_robots(messages, config=settings.robot, progress=progress)
    summaries = {}
    for name, robot in nodes.items():
        reference = None if truth is None else truth.trajectories.get(name)
        summaries[name] = write_robot_outputs(
            robot, output / "robots" / name, reference, replay.realtime_factor
        )
    write_settings(settings, output / FILENAME)
    if quiet:
        return
    table = Table(title=f"lamp run --robots-only: {mission}")
    for column in ("robot", "nodes", "distance", "loop closures", "artifacts", "ATE odometry", "ATE"):
        table.add_column(column)
    for name, summary in summaries.items():
        ate_odo = summary.get("ate_odometry_m")
        ate_opt = summary.get("ate_m")
        table.add_row(
            name,
            str(summary["nodes"]),
            f"{summary['distance_m']:.0f} m",
            str(summary["loop_closures"]["accepted"]),
            str(len(summary["artifacts"])),
            "-" if ate_odo is None else f"{ate_odo:.2f} m",
            "-" if ate_opt is None else f"{ate_opt:.2f} m ({summary['ate_percent']:.2f} %)",
        )
    console.print(table)
    _print_input_warnings(summaries, dict(report.skipped))
    _print_odometry_consistency(summaries)
    skipped = sum(report.skipped.values())
    console.print(
        f"{sum(replay.messages.values()):,} messages in {replay.wall_s:.1f} s "
        f"({replay.realtime_factor:.1f}x real time); {skipped} skipped; results in {output}/robots/"
    )


@app.command()
def demo(
    output: Annotated[
        Path, typer.Option("--output", "-o", help="Folder for the mission and results.")
    ] = Path("out/demo"),
    duration: Annotated[float, typer.Option("--duration", help="Mission length in seconds.")] = 600.0,
    world: Annotated[
        str | None,
        typer.Option("--world", help="mine (default when the mine map is found) or tunnels."),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")] = False,
    odometry_sigma_scale: Annotated[
        float | None,
        typer.Option(
            "--odometry-sigma-scale",
            min=0.01,
            help="Multiply the fused odometry's translation sigmas by this (the simulated sources' are "
            f"too small). Default: {SIMULATED_ODOMETRY_SIGMA_SCALE:g}.",
        ),
    ] = None,
    odometry_rotation_sigma_scale: Annotated[
        float | None,
        typer.Option(
            "--odometry-rotation-sigma-scale",
            min=0.01,
            help="Multiply its rotation sigmas by this. "
            f"Default: {SIMULATED_ODOMETRY_ROTATION_SIGMA_SCALE:g}.",
        ),
    ] = None,
    max_closure_sigma: Annotated[
        float | None,
        typer.Option(
            "--max-closure-sigma",
            min=0.01,
            help=_CLOSURE_SIGMA_HELP + f" Default: {DEMO_MAX_CLOSURE_SIGMA_M:g}.",
        ),
    ] = None,
    second_opinion: Annotated[
        float | None, typer.Option("--second-opinion", min=0.0, help=_SECOND_OPINION_HELP)
    ] = None,
    settings_file: Annotated[
        Path | None,
        typer.Option("--settings", help=_SETTINGS_HELP.replace("OUTPUT/", "OUTPUT/run/")),
    ] = None,
) -> None:
    """Simulate the default 3-robot mission, run robots and base station on it, and show the results."""
    import time

    from openlamp.sim.mission import MissionConfig, simulate_mission
    from openlamp.sim.recording import write_mission
    from openlamp.sim.world_loader import find_mine, load_world

    started = time.perf_counter()
    try:
        settings = _run_settings(
            settings_file,
            demo_settings(),
            odometry_sigma_scale,
            odometry_rotation_sigma_scale,
            max_closure_sigma,
            second_opinion,
        )
        if world is None:
            world = "mine" if find_mine() is not None else "tunnels"
            if world == "tunnels" and not quiet:
                console.print("the real mine map was not found ($OPENLAMP_MINE): using procedural tunnels")
        config = MissionConfig(world=world, duration_s=duration)
        mission_dir, run_dir = output / "mission", output / "run"
        with console.status(f"building the {world} world") if not quiet else nullcontext():
            the_world = load_world(config.world, config.tunnels, config.seed)
            mission = simulate_mission(config, the_world)
        span = mission.end_s - mission.start_s
        with _replay_progress(quiet, "simulating") as bar:
            task = bar.add_task("mission", total=span, clock="")

            def progress(stamp: float) -> None:
                done = stamp - mission.start_s
                bar.update(task, completed=done, clock=f"{done:6.0f} / {span:.0f} s")

            write_mission(mission, mission_dir, progress)
        summary = _run_full(mission_dir, run_dir, quiet, settings, span)
    except OpenLampError as err:
        raise _fail(err) from None
    if not quiet:
        title = f"lamp demo: {len(summary['robots'])} robots, {world}, {span / 60:.0f} min"
        console.print(_run_table(summary, title))
        _print_run_footer(summary, run_dir)
        console.print(
            f"mission (bag and ground truth): {mission_dir}; {time.perf_counter() - started:.0f} s in all"
        )


@app.command("settings")
def settings_command(
    demo: Annotated[bool, typer.Option("--demo", help="lamp demo's settings instead of lamp run's.")] = False,
    output: Annotated[
        Path | None, typer.Option("--output", "-o", help="Write them to this file instead of printing.")
    ] = None,
    bag: Annotated[
        Path | None,
        typer.Option(
            "--bag",
            help="Propose the topics map for this one-robot bag of your own (its point-cloud, IMU and "
            "odometry topics, by type and name) and the lidar's and IMU's mounts (from its "
            "/tf_static); check them before a run.",
        ),
    ] = None,
    robot: Annotated[str, typer.Option("--robot", help="The robot's name in the proposed map.")] = "robot",
) -> None:
    """Print every robot and base-station setting with its default, as a file for --settings."""
    from openlamp.runs.settings import RunSettings, settings_yaml, suggest_settings, write_settings

    chosen = demo_settings() if demo else RunSettings()
    notes: list[str] = []
    try:
        if bag is not None:
            chosen, notes = suggest_settings(bag, robot, chosen)
        if output is None:
            sys.stdout.write(settings_yaml(chosen, notes))  # plain text: rich would wrap and colour it
            return
        write_settings(chosen, output, notes)
    except OpenLampError as err:
        raise _fail(err) from None
    except OSError as err:
        raise _fail(OpenLampError(f"cannot write {output}: {err.strerror}")) from None


def _resection_plan(
    prisms: Path | None,
    output: Path | None,
    station: Path | None,
    pairs: list[tuple[Path | None, Path | None, str, str]],
    sigma: float | None,
) -> None:
    """Refuse an inconsistent set of lamp resection options before any file is read."""
    from openlamp.errors import ConfigError

    if (prisms is None) == (station is None):
        raise ConfigError("give PRISMS.csv (to resect the station) or --station station.yaml, one of the two")
    if prisms is not None and output is None:
        raise ConfigError("PRISMS.csv needs -o station.yaml: where to write the resected station")
    if station is not None and output is not None:
        raise ConfigError("-o writes a resected station: it goes with PRISMS.csv, not with --station")
    for given, target, option, partner in pairs:
        if (given is None) != (target is None):
            raise ConfigError(f"{option} and {partner} go together ({option} IN.csv {partner} OUT)")
    if station is not None and all(given is None for given, *_ in pairs):
        raise ConfigError(
            "--station alone does nothing: add --convert m.csv --converted w.csv "
            "or --map-tags tags.csv --map-output map_to_world.yaml"
        )
    if sigma is not None and not (math.isfinite(sigma) and sigma > 0.0):
        raise ConfigError(f"--sigma must be a positive number of metres, got {sigma}")


def _residual_table(title: str, label: str, ids: tuple[str, ...], residuals: Any) -> Table:
    """A table of each prism's or tag's residual in millimetres."""
    table = Table(title=title)
    for column in (label, "residual x", "residual y", "residual z", "|residual|"):
        table.add_column(column)
    for name, r in zip(ids, residuals, strict=True):
        table.add_row(name, *(f"{v * 1000:.1f} mm" for v in r), f"{np.linalg.norm(r) * 1000:.1f} mm")
    return table


@app.command()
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
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")] = False,
) -> None:
    """Make the survey a total station would have measured on a simulated mission (for lamp evaluate)."""
    from openlamp.eval.simulated_survey import survey_fixes, survey_landmarks
    from openlamp.io.anchors import write_fixes, write_landmarks
    from openlamp.io.artifacts import read_artifacts
    from openlamp.io.ground_truth import read_ground_truth

    try:
        truth = read_ground_truth(mission)
        written = []
        if landmarks:
            reported = [(i, label, xyz) for i, label, xyz, _ in read_artifacts(run_path / "artifacts.csv")]
            picked = survey_landmarks(reported, truth, landmarks, noise, seed)
            write_landmarks(picked, output / "landmarks.csv")
            written.append(
                f"{len(picked)} landmarks ({', '.join(p.id for p in picked)}) to {output}/landmarks.csv"
            )
        if fixes_every is not None:
            fixes = survey_fixes(truth, fixes_every, noise, seed)
            write_fixes(fixes, output / "fixes.csv")
            written.append(f"{len(fixes)} fixes to {output}/fixes.csv")
        if not written:
            raise OpenLampError("nothing to survey: give --landmarks N and/or --fixes-every S")
    except OpenLampError as err:
        raise _fail(err) from None
    if not quiet:
        for line in written:
            console.print(f"wrote {line}")


@app.command()
def evaluate(
    run_path: Annotated[
        Path,
        typer.Argument(
            metavar="RUN", help="A lamp run folder, a session.json.gz or a g2o file.", show_default=False
        ),
    ],
    output: Annotated[Path, typer.Option("--output", "-o", help="Folder for the evaluation.")],
    landmarks: Annotated[
        Path | None,
        typer.Option(
            "--landmarks", help="Surveyed landmarks, CSV id,x,y,z[,sigma_m] (ids as in artifacts.csv)."
        ),
    ] = None,
    fixes: Annotated[
        Path | None,
        typer.Option("--fixes", help="Total-station fixes of the robots, CSV robot,stamp,x,y,z[,sigma_m]."),
    ] = None,
    truth: Annotated[
        Path | None,
        typer.Option("--truth", help="Folder of true trajectories <robot>.tum (or a simulated mission)."),
    ] = None,
    kfold_k: Annotated[
        int | None,
        typer.Option("--kfold", min=2, help="Hold the landmarks out in K folds to estimate the accuracy."),
    ] = None,
    sigma: Annotated[
        float, typer.Option("--sigma", min=1e-6, help="Sigma (m) of a surveyed point that gives none.")
    ] = 0.01,
    advice: Annotated[
        int, typer.Option("--advice", min=0, help="How many places to suggest for more surveyed points.")
    ] = 3,
    no_closures: Annotated[
        bool, typer.Option("--no-closures", help="Evaluate the run with its loop closures left out.")
    ] = False,
    odometry_only: Annotated[
        bool,
        typer.Option(
            "--odometry-only",
            help="Evaluate the run as dead reckoning: odometry, gate priors and landmark sightings only.",
        ),
    ] = False,
    figures: Annotated[bool, typer.Option("--figures/--no-figures", help="Draw the PNG figures.")] = True,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")] = False,
) -> None:
    """Anchor a run to a few surveyed points and measure its error at every node."""
    from openlamp.eval.anchoring import AnchorConfig
    from openlamp.eval.evaluate import evaluate as run_evaluation
    from openlamp.eval.evaluate import odometry_only as dead_reckoning
    from openlamp.eval.evaluate import without_closures
    from openlamp.io.anchors import read_fixes, read_landmarks
    from openlamp.io.ground_truth import read_true_trajectories
    from openlamp.runs.evaluation_outputs import load_run, write_evaluation

    try:
        if landmarks is None and fixes is None:
            raise OpenLampError("nothing to anchor to: give --landmarks and/or --fixes")
        if no_closures and odometry_only:
            raise OpenLampError("--odometry-only already leaves the loop closures out: give one of the two")
        session, map_ply = load_run(run_path)
        if odometry_only:
            session, map_ply = dead_reckoning(session), None
        elif no_closures:
            session, map_ply = without_closures(session), None
        result = run_evaluation(
            session,
            read_landmarks(landmarks) if landmarks is not None else [],
            read_fixes(fixes) if fixes is not None else [],
            read_true_trajectories(truth) if truth is not None else None,
            kfold_k,
            advice,
            AnchorConfig(sigma_m=sigma),
        )
        summary = write_evaluation(result, output, map_ply, figures)
    except OpenLampError as err:
        raise _fail(err) from None
    if quiet:
        return
    table = Table(title=f"lamp evaluate: {run_path}")
    columns = ["robot", "nodes", "distance", "error rmse", "max", "heading rmse"]
    with_truth = bool(result.truth)
    if with_truth:
        columns += ["original vs truth", "corrected vs truth"]
    for column in columns:
        table.add_column(column, justify="left" if column == "robot" else "right")

    def metres(value: Any) -> str:
        return "-" if value is None or not math.isfinite(value) else f"{value:.3f} m"

    for name, entry in [*summary["robots"].items(), ("all", summary["overall"])]:
        row = [
            name,
            str(entry["nodes"]),
            f"{entry['distance_m']:.0f} m",
            metres(entry["raw_error_rmse_m"]),
            metres(entry["raw_error_m"].get("max")),
            f"{entry['heading_deg'].get('rmse', float('nan')):.2f} deg",
        ]
        if with_truth:
            row += [metres(entry.get("raw_vs_truth_rmse_m")), metres(entry.get("corrected_vs_truth_rmse_m"))]
        table.add_row(*row)
    console.print(table)
    anchors = summary["anchors"]
    console.print(
        f"anchored to {anchors['landmarks']} landmark(s) and {anchors['fixes']} fix(es); "
        f"residual rms {metres(anchors['residual_rms_m'])}"
    )
    for why, count in anchors["rejected"].items():
        console.print(f"[yellow]not used:[/] {escape(why)} ({count})")
    if "kfold" in summary:
        console.print(
            f"k-fold held-out landmark error: rmse {metres(summary['kfold']['kfold_heldout_rmse_m'])}"
        )
    for i, item in enumerate(summary["advice"], start=1):
        console.print(
            f"survey next #{i}: near {item['robot']} node {item['key']} at "
            f"({item['x']:.1f}, {item['y']:.1f}, {item['z']:.1f}): RMS sigma "
            f"{item['sigma_before_m']:.3f} -> {item['sigma_after_m']:.3f} m"
        )
    console.print(f"wrote {output}/summary.json, report.md and the figures")


@app.command()
def resection(
    prisms: Annotated[
        Path | None,
        typer.Argument(
            help="CSV: id,x,y,z and sx,sy,sz or range_m,horizontal_deg,vertical_deg (or use --station).",
            show_default=False,
        ),
    ] = None,
    output: Annotated[
        Path | None, typer.Option("--output", "-o", help="Where to write station.yaml (with PRISMS).")
    ] = None,
    station: Annotated[
        Path | None,
        typer.Option("--station", help="A station.yaml saved by lamp resection -o, instead of PRISMS."),
    ] = None,
    convert: Annotated[
        Path | None,
        typer.Option("--convert", help="CSV to convert: id, the station columns, optional stamp,robot."),
    ] = None,
    converted: Annotated[
        Path | None, typer.Option("--converted", help="Output CSV: id, stamp/robot if given, x,y,z,sigma_m.")
    ] = None,
    map_tags: Annotated[
        Path | None,
        typer.Option("--map-tags", help="CSV: id,mx,my,mz (map frame) and the station columns."),
    ] = None,
    map_output: Annotated[
        Path | None, typer.Option("--map-output", help="Where to write map_to_world.yaml (T_world_map).")
    ] = None,
    sigma: Annotated[
        float | None,
        typer.Option(
            "--sigma",
            help="A-priori accuracy of one station coordinate (m): 0.003, or the --station file's value.",
            show_default=False,
        ),
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")] = False,
) -> None:
    """Resect the total station from prisms; convert measurements and calibrate a map with it.

    PRISMS.csv -o station.yaml: fit the station's pose in the world frame (three or more prisms).
    --station station.yaml: use a saved station instead of PRISMS.csv.
    --convert m.csv --converted w.csv: measurements into world x,y,z with a propagated sigma_m.
    --map-tags tags.csv --map-output map_to_world.yaml: the map-to-world transform from tags.
    """
    from openlamp.core.surveying import DEFAULT_SIGMA_M
    from openlamp.eval.resection import calibrate_map, convert_measurements, resect
    from openlamp.io.survey import (
        read_map_tags,
        read_measurements,
        read_prisms,
        read_station,
        write_converted,
        write_map_calibration,
        write_station,
    )

    pairs = [
        (convert, converted, "--convert", "--converted"),
        (map_tags, map_output, "--map-tags", "--map-output"),
    ]
    conversion = calibration = None
    try:
        _resection_plan(prisms, output, station, pairs, sigma)
        if prisms is not None and output is not None:
            ids, measured, world = read_prisms(prisms)
            result = resect(measured, world, ids, DEFAULT_SIGMA_M if sigma is None else sigma)
            write_station(result, output)
        elif station is not None:
            result = read_station(station)
        if convert is not None and converted is not None:
            measurements = read_measurements(convert)
            conversion = convert_measurements(result, measurements.station_xyz, sigma)
            write_converted(measurements, conversion, converted)
        if map_tags is not None and map_output is not None:
            tag_ids, tag_station, tag_map = read_map_tags(map_tags)
            calibration = calibrate_map(result, tag_station, tag_map, tag_ids, sigma)
            write_map_calibration(calibration, map_output)
    except OpenLampError as err:
        raise _fail(err) from None
    if quiet:
        return
    s = result.sigmas
    where = f"station at {np.round(result.T_world_station[:3, 3], 4).tolist()} m"
    spread = f"sigma {np.degrees(s[:3]).max():.3f} deg, {s[3:].max() * 1000:.1f} mm"
    if prisms is not None:
        title = f"lamp resection: {len(result.ids)} prisms"
        console.print(_residual_table(title, "prism", result.ids, result.residuals))
        console.print(f"{where}; rms {result.rms_m * 1000:.1f} mm; {spread}; wrote {escape(str(output))}")
    else:
        console.print(f"{where} (from {escape(str(station))}); {spread}")
    if conversion is not None:
        sigmas = conversion.sigma_m
        console.print(
            f"converted {len(sigmas)} measurements into world coordinates: sigma median "
            f"{np.median(sigmas) * 1000:.1f} mm, max {sigmas.max() * 1000:.1f} mm; "
            f"wrote {escape(str(converted))}"
        )
    if calibration is not None:
        c = calibration
        console.print(_residual_table(f"lamp resection: {len(c.ids)} map tags", "tag", c.ids, c.residuals))
        console.print(
            f"map origin at {np.round(c.T_world_map[:3, 3], 4).tolist()} m in the world; "
            f"rms {c.rms_m * 1000:.1f} mm; sigma {np.degrees(c.sigmas[:3]).max():.3f} deg, "
            f"{c.sigmas[3:].max() * 1000:.1f} mm; wrote {escape(str(map_output))}"
        )


# ---------------------------------------------------------------------------------------------------
# Live view in rerun (the optional extra openlamp[viz]): lamp run --viz and lamp view.


def _viz_sink(fallback: Path, save: Path | None) -> tuple[Any, Path | None]:
    """Where a view goes: the --save file, else a viewer, else ``fallback`` when there is no display."""
    from openlamp.viz.live import default_sink, require_rerun

    require_rerun()  # the install hint before any work is done
    return default_sink(save, fallback)


def _viz_note(sink: Any, path: Path | None, save: Path | None, done: bool = False) -> None:
    """Say where the view went (and why, when it fell back to a file)."""
    if sink == "spawn":
        console.print(f"live view: {'sent to' if done else 'opening'} the rerun viewer")
    else:
        reason = "" if save is not None else "no display: "
        verb = "saved to" if done else "saving to"
        line = f"live view: {reason}{verb} {path} (open it with: rerun {path})"
        console.print(line, soft_wrap=True, markup=False)  # a path may hold brackets


def _live_view(fallback: Path, save: Path | None, quiet: bool) -> Any:
    """A LiveView for lamp run --viz (a base listener that must be closed)."""
    from openlamp.viz.live import LiveView

    sink, path = _viz_sink(fallback, save)
    view = LiveView(sink, path)
    if not quiet:
        _viz_note(sink, path, save)
    return view


@app.command()
def view(
    run_dir: Annotated[Path, typer.Argument(help="A folder written by lamp run.", show_default=False)],
    save: Annotated[
        Path | None, typer.Option("--save", help="Write a .rrd file instead of opening the viewer.")
    ] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="Print nothing but errors.")] = False,
) -> None:
    """Open a finished run (map, trajectories, loop closures, artifacts) in the rerun viewer."""
    from openlamp.viz.live import view_run

    try:
        if not run_dir.is_dir():
            raise OpenLampError(f"{run_dir}: no such run folder")
        sink, path = _viz_sink(run_dir / "view.rrd", save)
        counts = view_run(run_dir, sink, path)
    except OpenLampError as err:
        raise _fail(err) from None
    if not quiet:
        _viz_note(sink, path, save, done=True)
        console.print(
            f"{counts['trajectories']} trajectories ({counts['trajectory_poses']:,} poses), "
            f"{counts['map_points']:,} map points, {counts['artifacts']} artifacts, "
            f"{counts['accepted_closures']} accepted and {counts['rejected_closures']} rejected loop closures"
        )


if __name__ == "__main__":  # pragma: no cover
    app()
