"""``lamp run`` and ``lamp demo``: a mission through every robot and the base station, and its results.

The two commands share their settings options (declared once below) and the way a run is shown.
``old_flag_sets`` (from ``runs.settings``) is imported here for the callers that always took it here.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from openlamp.cli.app import (
    QuietOpt,
    console,
    deprecated,
    fail,
    progress_bar,
    status,
    warn,
)
from openlamp.errors import OpenLampError
from openlamp.io.bag_open import as_paths, bag_name
from openlamp.runs.settings import DEMO_PROFILE, old_flag_sets

if TYPE_CHECKING:
    from rich.progress import Progress, TaskID

    from openlamp.runs.settings import RunSettings

# The settings options of run and demo, declared once.
ProfileOpt = Annotated[
    str | None,
    typer.Option(
        "--profile",
        metavar="NAME|FILE",
        help="Tuned settings: one of openlamp's profiles by name (simulated: the simulator's odometry "
        "made honest) or a settings file of the same form. --settings and --set go over it.",
    ),
]
SettingsOpt = Annotated[
    Path | None,
    typer.Option(
        "--settings",
        help="A settings file (YAML: robot, base and topics sections, only what it changes; `lamp "
        "settings` prints them all, each with its doc). It goes over the profile. The run writes the "
        "settings it used to settings.yaml in its results folder.",
    ),
]
SetOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--set",
        metavar="SECTION.KEY=VALUE",
        help="Change one setting, over the profile and the settings file (repeatable): "
        "--set robot.node_spacing_m=2 --set base.gicp.second_opinion_shift_m=null.",
    ),
]
OdometrySigmaOpt = Annotated[
    float | None,
    typer.Option("--odometry-sigma-scale", min=0.01, help="Deprecated: --set robot.odometry_sigma_scale=S."),
]
RotationSigmaOpt = Annotated[
    float | None,
    typer.Option(
        "--odometry-rotation-sigma-scale",
        min=0.01,
        help="Deprecated: --set robot.odometry_rotation_sigma_scale=R.",
    ),
]
ClosureSigmaOpt = Annotated[
    float | None,
    typer.Option("--max-closure-sigma", min=0.01, help="Deprecated: --set robot.max_closure_sigma_m=M."),
]
OverwriteOpt = Annotated[
    bool,
    typer.Option(
        "--overwrite", help="Replace the finished run OUTPUT already holds, whole (no old file stays)."
    ),
]
SecondOpinionOpt = Annotated[
    float | None,
    typer.Option(
        "--second-opinion",
        min=0.0,
        help="Deprecated: --set base.gicp.second_opinion_shift_m=M (0: =null, no second opinion).",
    ),
]


def settings_from_options(
    profile: str | None,
    settings_file: Path | None,
    sets: list[str] | None,
    old_flags: Sequence[tuple[str, str]] = (),
) -> RunSettings:
    """The settings a run's options say: defaults < profile < --settings < --set < the deprecated options.

    Each deprecated option and each old setting name read prints one line on stderr saying what
    replaces it.
    """
    from openlamp.runs.settings import RenamedSetting, resolve_settings

    for flag, setting in old_flags:
        deprecated(f"{flag} goes in the next release: use --set {setting}")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", RenamedSetting)
        settings = resolve_settings(profile, settings_file, [*(sets or []), *(s for _, s in old_flags)])
    for warning in caught:
        if issubclass(warning.category, RenamedSetting):
            deprecated(str(warning.message))
        else:
            warnings.warn_explicit(warning.message, warning.category, warning.filename, warning.lineno)
    return settings


def _clock(bar: Progress, task: TaskID, completed: bool = True) -> Callable[[float], None]:
    """A replay's progress callback: the seconds of mission read so far, on the bar."""
    start: list[float] = []

    def progress(stamp: float) -> None:
        if not start:
            start.append(stamp)
        done = stamp - start[0]
        bar.update(task, completed=done if completed else None, clock=f"{done:6.0f} s of mission")

    return progress


def full_run(
    mission: Path,
    output: Path,
    quiet: bool,
    settings: RunSettings,
    span_s: float | None = None,
    base_listener: Any = None,
    processes: int = 2,
    *,
    overwrite: bool = False,
    inputs: Sequence[Path | None] | None = None,
) -> dict[str, Any]:
    """Replay robots and base station over a mission and write everything, whole; return the summary.

    The results go into a folder beside ``output``, moved into place with their record when done
    (``io.folder_record``); ``output`` may hold a finished run only with ``overwrite``.
    """
    from openlamp.io.folder_record import StagedFolder
    from openlamp.runs.run_folders import run_inputs

    staged = StagedFolder(
        output, "run", run_inputs(mission, None, None) if inputs is None else inputs, overwrite
    )
    with staged as partial:
        return _replay_and_write(mission, partial, quiet, settings, span_s, base_listener, processes)


def _replay_and_write(
    mission: Path | Sequence[Path],
    folder: Path,
    quiet: bool,
    settings: RunSettings,
    span_s: float | None,
    base_listener: Any,
    processes: int,
    truth: Path | None = None,
    split: int | None = None,
) -> dict[str, Any]:
    """Replay a mission (one bag or several) through robots and base station; write into ``folder``."""
    from openlamp.runs.run_mission import open_mission, replay_run, write_run

    files = open_mission(mission, truth=truth, split=split)
    with progress_bar(quiet, "replaying") as bar:
        task = bar.add_task("replay", total=span_s, clock="")
        done = replay_run(files, settings, processes, _clock(bar, task), base_listener)
    with status(quiet, "writing the map and report"):
        return write_run(done, folder, settings)


def _robots_only(
    mission: Path | Sequence[Path],
    folder: Path,
    quiet: bool,
    settings: RunSettings,
    output: Path,
    truth: Path | None = None,
    split: int | None = None,
) -> None:
    """Replay every robot alone over a mission, write each one's results into ``folder`` and show them."""
    from openlamp.cli.reports import print_robots_footer
    from openlamp.cli.tables import robots_table
    from openlamp.runs.run_mission import open_mission, replay_robots_alone, write_robots_alone

    files = open_mission(mission, settings.topics, truth, split)
    with progress_bar(quiet, "replaying") as bar:
        task = bar.add_task("replay", total=None, clock="")
        done = replay_robots_alone(files, settings, _clock(bar, task, completed=False))
    summaries = write_robots_alone(done, folder, settings)
    if not quiet:
        console.print(robots_table(summaries, f"lamp run --robots-only: {bag_name(mission)}"))
        print_robots_footer(summaries, done, output)


def check_run_paths(
    mission: Path | Sequence[Path], output: Path, inputs: Sequence[Path | None], viz_save: Path | None
) -> None:
    """Refuse, before any replay, a results folder that cannot be written or would clobber an input;
    warn (one line) on a simulated mission folder that is not whole."""
    from openlamp.io.folder_record import record_problem
    from openlamp.io.output_paths import check_outputs

    check_outputs([*as_paths(mission), *inputs], {"--viz-save": viz_save}, {"-o": output})
    for one in as_paths(mission):
        if (one / "mission.yaml").is_file():  # lamp simulate's (a folder of a real bag has none)
            warn(record_problem(one, "mission"))


def run(
    missions: Annotated[
        list[Path],
        typer.Argument(
            help="A mission folder (with bag/), a bag of any shape (a rosbag2 folder, an .mcap or .db3 "
            "file, a ROS 1 bag), a KITTI sequence folder, or a folder of scans named by stamp and a TUM "
            "trajectory; several bags are read as one mission in time order (one per robot, or one "
            "recording split in time).",
            show_default=False,
            metavar="MISSION",
        ),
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
    profile: ProfileOpt = None,
    settings_file: SettingsOpt = None,
    sets: SetOpt = None,
    odometry_sigma_scale: OdometrySigmaOpt = None,
    odometry_rotation_sigma_scale: RotationSigmaOpt = None,
    max_closure_sigma: ClosureSigmaOpt = None,
    second_opinion: SecondOpinionOpt = None,
    strict: Annotated[
        bool,
        typer.Option(
            "--strict",
            help="Stop with an error at a damaged part of the bag (a chunk failing its CRC, a cut end) "
            "instead of skipping it with a warning.",
        ),
    ] = False,
    overwrite: OverwriteOpt = False,
    truth: Annotated[
        Path | None,
        typer.Option(
            "--ground-truth",
            help="Ground truth to score against (a mission folder or its ground_truth folder); by "
            "default the one beside a single mission folder, none for several bags.",
        ),
    ] = None,
    split: Annotated[
        int | None,
        typer.Option(
            "--split",
            min=1,
            help="Cut a KITTI sequence into N robots: consecutive stretches overlapping by a tenth, "
            "driving at once, each from its own unknown start.",
        ),
    ] = None,
) -> None:
    """Replay a mission through every robot and the base station; write the map, graph and report."""
    from openlamp.cli.reports import print_run_footer
    from openlamp.cli.tables import run_table
    from openlamp.cli.view_cmd import live_view
    from openlamp.io.folder_record import StagedFolder
    from openlamp.runs.run_folders import run_inputs

    old = old_flag_sets(
        odometry_sigma_scale, odometry_rotation_sigma_scale, max_closure_sigma, second_opinion
    )
    try:
        settings = settings_from_options(profile, settings_file, sets, old)
        if robots_only and (viz or viz_save is not None):
            raise OpenLampError("--viz shows the base station: it cannot be used with --robots-only")
        mission: Path | list[Path] = missions[0] if len(missions) == 1 else missions
        inputs = run_inputs(mission, profile, settings_file, truth)
        check_run_paths(mission, output, inputs, viz_save)
        staged = StagedFolder(output, "run", inputs, overwrite)
        if strict:
            from openlamp.runs.run_mission import check_damage

            check_damage(mission)
        with staged as partial:
            if robots_only:
                _robots_only(mission, partial, quiet, settings, output, truth, split)
                return
            live = None
            if viz or viz_save is not None:
                live = live_view(partial / "live.rrd", viz_save, quiet, shown=output / "live.rrd")
            with live or nullcontext():
                summary = _replay_and_write(
                    mission, partial, quiet, settings, None, live, processes, truth, split
                )
    except OpenLampError as err:
        raise fail(err) from None
    if not quiet:
        console.print(run_table(summary, f"lamp run: {bag_name(mission)}"))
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
    profile: ProfileOpt = DEMO_PROFILE,
    settings_file: SettingsOpt = None,
    sets: SetOpt = None,
    odometry_sigma_scale: OdometrySigmaOpt = None,
    odometry_rotation_sigma_scale: RotationSigmaOpt = None,
    max_closure_sigma: ClosureSigmaOpt = None,
    second_opinion: SecondOpinionOpt = None,
) -> None:
    """Simulate the default 3-robot mission, run robots and base station on it, and show the results."""
    import time

    from openlamp.cli.reports import print_run_footer
    from openlamp.cli.tables import run_table
    from openlamp.runs.run_folders import demo_folder, run_inputs
    from openlamp.runs.run_mission import demo_world, simulated_mission
    from openlamp.sim.mission import MissionConfig
    from openlamp.sim.recording import write_mission

    started = time.perf_counter()
    old = old_flag_sets(
        odometry_sigma_scale, odometry_rotation_sigma_scale, max_closure_sigma, second_opinion
    )
    try:
        settings = settings_from_options(profile, settings_file, sets, old)
        staged = demo_folder(output, run_inputs(output, profile, settings_file)[2:])
        chosen = demo_world(world)
        if world is None and chosen == "tunnels" and not quiet:
            console.print("the real mine map was not found ($OPENLAMP_MINE): using procedural tunnels")
        with staged as partial:
            mission_dir, run_dir = partial / "mission", partial / "run"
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
        print_run_footer(summary, output / "run")
        seconds = time.perf_counter() - started
        console.print(f"mission (bag and ground truth): {output / 'mission'}; {seconds:.0f} s in all")
