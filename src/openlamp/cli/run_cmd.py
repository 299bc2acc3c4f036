"""``lamp run`` and ``lamp demo``: a mission through every robot and the base station, and its results.

The two commands share their settings options (declared once below) and the way a run is shown.
"""

from __future__ import annotations

from contextlib import nullcontext
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from openlamp.cli.app import QuietOpt, console, fail, progress_bar, status
from openlamp.errors import OpenLampError

if TYPE_CHECKING:
    from rich.progress import Progress, TaskID

    from openlamp.runs.settings import RunSettings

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


# The settings options of run and demo, declared once.
OdometrySigmaOpt = Annotated[
    float | None,
    typer.Option(
        "--odometry-sigma-scale",
        min=0.01,
        help="Multiply the fused odometry's translation sigmas (and its rotation sigmas unless "
        "--odometry-rotation-sigma-scale) by this; a run with ground truth measures both. "
        f"Default: the settings' (1; lamp demo's {SIMULATED_ODOMETRY_SIGMA_SCALE:g}).",
    ),
]
RotationSigmaOpt = Annotated[
    float | None,
    typer.Option(
        "--odometry-rotation-sigma-scale",
        min=0.01,
        help="Multiply the fused odometry's rotation sigmas by this instead (default: the same factor; "
        f"lamp demo's {SIMULATED_ODOMETRY_ROTATION_SIGMA_SCALE:g}).",
    ),
]
ClosureSigmaOpt = Annotated[
    float | None,
    typer.Option(
        "--max-closure-sigma",
        min=0.01,
        help="Robots refuse a loop closure more uncertain than this (m) along a direction (a corridor). "
        f"Default: the settings' (none; lamp demo's {DEMO_MAX_CLOSURE_SIGMA_M:g}).",
    ),
]
SecondOpinionOpt = Annotated[
    float | None,
    typer.Option(
        "--second-opinion",
        min=0.0,
        help="The base station registers every closure it would accept again from its result shifted "
        "this far (m) both ways, and refuses it when a second fit passes too (a tunnel that repeats "
        "itself); 0 turns that off. Default: the base station's own setting.",
    ),
]
SettingsOpt = Annotated[
    Path | None,
    typer.Option(
        "--settings",
        help="A settings file (YAML: robot, base and topics sections, only what it changes; `lamp "
        "settings` prints them all). The options above override it. The run writes the settings it "
        "used to settings.yaml in its results folder.",
    ),
]


def run_settings(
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


def _clock(bar: Progress, task: TaskID, completed: bool = True) -> Any:
    """A replay's progress callback: the seconds of mission read so far, on the bar."""
    start: list[float] = []

    def progress(stamp: float) -> None:
        if not start:
            start.append(stamp)
        done = stamp - start[0]
        if completed:
            bar.update(task, completed=done, clock=f"{done:6.0f} s of mission")
        else:
            bar.update(task, clock=f"{done:6.0f} s of mission")

    return progress


def full_run(
    mission: Path,
    output: Path,
    quiet: bool,
    settings: RunSettings,
    span_s: float | None = None,
    base_listener: Any = None,
    processes: int = 2,
) -> dict[str, Any]:
    """Replay robots and base station over a mission and write everything; return the summary."""
    from openlamp.runs.run_mission import open_mission, replay_run, write_run

    files = open_mission(mission)
    with progress_bar(quiet, "replaying") as bar:
        task = bar.add_task("replay", total=span_s, clock="")
        done = replay_run(files, settings, processes, _clock(bar, task), base_listener)
    with status(quiet, "writing the map and report"):
        return write_run(done, output, settings)


def _robots_only(mission: Path, output: Path, quiet: bool, settings: RunSettings) -> None:
    """Replay every robot alone over a mission, write each one's results and show them."""
    from openlamp.cli.reports import print_robots_footer
    from openlamp.cli.tables import robots_table
    from openlamp.runs.run_mission import open_mission, replay_robots_alone, write_robots_alone

    files = open_mission(mission, settings.topics)
    with progress_bar(quiet, "replaying") as bar:
        task = bar.add_task("replay", total=None, clock="")
        done = replay_robots_alone(files, settings, _clock(bar, task, completed=False))
    summaries = write_robots_alone(done, output, settings)
    if not quiet:
        console.print(robots_table(summaries, f"lamp run --robots-only: {mission}"))
        print_robots_footer(summaries, done, output)


def run(
    mission: Annotated[
        Path, typer.Argument(help="A mission folder (with bag/) or a ROS 1/ROS 2 bag.", show_default=False)
    ],
    output: Annotated[Path, typer.Option("--output", "-o", help="Folder for the results.")],
    robots_only: Annotated[
        bool, typer.Option("--robots-only", help="Run every robot alone (no base station).")
    ] = False,
    quiet: QuietOpt = False,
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
    odometry_sigma_scale: OdometrySigmaOpt = None,
    odometry_rotation_sigma_scale: RotationSigmaOpt = None,
    max_closure_sigma: ClosureSigmaOpt = None,
    second_opinion: SecondOpinionOpt = None,
    settings_file: SettingsOpt = None,
) -> None:
    """Replay a mission through every robot and the base station; write the map, graph and report."""
    from openlamp.cli.reports import print_run_footer
    from openlamp.cli.tables import run_table
    from openlamp.cli.view_cmd import live_view
    from openlamp.runs.settings import RunSettings

    flags = (odometry_sigma_scale, odometry_rotation_sigma_scale, max_closure_sigma, second_opinion)
    try:
        settings = run_settings(settings_file, RunSettings(), *flags)
        if robots_only:
            if viz or viz_save is not None:
                raise OpenLampError("--viz shows the base station: it cannot be used with --robots-only")
            _robots_only(mission, output, quiet, settings)
            return
        live = live_view(output / "live.rrd", viz_save, quiet) if viz or viz_save is not None else None
        with live or nullcontext():
            summary = full_run(mission, output, quiet, settings, base_listener=live, processes=processes)
    except OpenLampError as err:
        raise fail(err) from None
    if not quiet:
        console.print(run_table(summary, f"lamp run: {mission}"))
        print_run_footer(summary, output)


def demo(
    output: Annotated[
        Path, typer.Option("--output", "-o", help="Folder for the mission and results.")
    ] = Path("out/demo"),
    duration: Annotated[float, typer.Option("--duration", help="Mission length in seconds.")] = 600.0,
    world: Annotated[
        str | None,
        typer.Option("--world", help="mine (default when the mine map is found) or tunnels."),
    ] = None,
    quiet: QuietOpt = False,
    odometry_sigma_scale: OdometrySigmaOpt = None,
    odometry_rotation_sigma_scale: RotationSigmaOpt = None,
    max_closure_sigma: ClosureSigmaOpt = None,
    second_opinion: SecondOpinionOpt = None,
    settings_file: SettingsOpt = None,
) -> None:
    """Simulate the default 3-robot mission, run robots and base station on it, and show the results."""
    import time

    from openlamp.cli.reports import print_run_footer
    from openlamp.cli.tables import run_table
    from openlamp.runs.run_mission import demo_world, simulated_mission
    from openlamp.sim.mission import MissionConfig
    from openlamp.sim.recording import write_mission

    started = time.perf_counter()
    flags = (odometry_sigma_scale, odometry_rotation_sigma_scale, max_closure_sigma, second_opinion)
    try:
        settings = run_settings(settings_file, demo_settings(), *flags)
        chosen = demo_world(world)
        if world is None and chosen == "tunnels" and not quiet:
            console.print("the real mine map was not found ($OPENLAMP_MINE): using procedural tunnels")
        mission_dir, run_dir = output / "mission", output / "run"
        with status(quiet, f"building the {chosen} world"):
            mission = simulated_mission(MissionConfig(world=chosen, duration_s=duration))
        span = mission.end_s - mission.start_s
        with progress_bar(quiet, "simulating") as bar:
            task = bar.add_task("mission", total=span, clock="")

            def progress(stamp: float) -> None:
                done = stamp - mission.start_s
                bar.update(task, completed=done, clock=f"{done:6.0f} / {span:.0f} s")

            write_mission(mission, mission_dir, progress)
        summary = full_run(mission_dir, run_dir, quiet, settings, span)
    except OpenLampError as err:
        raise fail(err) from None
    if not quiet:
        console.print(
            run_table(summary, f"lamp demo: {len(summary['robots'])} robots, {chosen}, {span / 60:.0f} min")
        )
        print_run_footer(summary, run_dir)
        console.print(
            f"mission (bag and ground truth): {mission_dir}; {time.perf_counter() - started:.0f} s in all"
        )
