"""``lamp simulate``: a multi-robot mission written as a ROS 2 bag with its ground truth."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer

from openlamp.cli.app import QuietOpt, bad_option, console, fail, progress_bar, status
from openlamp.errors import OpenLampError

_OutputOpt = Annotated[
    Path, typer.Option("--output", "-o", help="Mission folder to write (bag, ground truth).")
]
_WorldOpt = Annotated[
    str | None,
    typer.Option("--world", help="tunnels (default), mine (the real mine joined to tunnels), or a file."),
]
_RobotsOpt = Annotated[int | None, typer.Option("--robots", help="How many robots (1 to 8; default 3).")]
_DurationOpt = Annotated[float | None, typer.Option("--duration", help="Mission length in seconds.")]
_DistanceOpt = Annotated[
    float | None,
    typer.Option("--distance", help="Route length per robot in metres (instead of a duration)."),
]
_SeedOpt = Annotated[
    int | None, typer.Option("--seed", help="Random seed (default 0): the same seed gives the same bag.")
]
_FullRateOpt = Annotated[
    bool | None,
    typer.Option("--full-rate/--keyed", help="Every 10 Hz lidar sweep, or keyed scans only (default)."),
]
_GateErrorDegOpt = Annotated[
    float | None,
    typer.Option("--gate-error-deg", help="Fiducial-gate rotation error (default 2; 8 for the thesis test)."),
]
_LidarOpt = Annotated[
    str | None,
    typer.Option(
        "--lidar",
        help="The lidar: vlp16, vlp32c, os1-64, os0-128 (spinning), mid70 (Livox rosette, 70.4 deg ahead) "
        "or mid360 (Livox, 360 x 59 deg) (default: the simulator's VLP-16).",
    ),
]
_ConfigOpt = Annotated[
    Path | None, typer.Option("--config", help="A mission.yaml to re-create (other options override it).")
]
_OverwriteOpt = Annotated[
    bool, typer.Option("--overwrite", help="Replace the mission OUTPUT already holds, whole.")
]


def simulate(
    output: _OutputOpt,
    world: _WorldOpt = None,
    robots: _RobotsOpt = None,
    duration: _DurationOpt = None,
    distance: _DistanceOpt = None,
    seed: _SeedOpt = None,
    full_rate: _FullRateOpt = None,
    gate_error_deg: _GateErrorDegOpt = None,
    lidar: _LidarOpt = None,
    config: _ConfigOpt = None,
    quiet: QuietOpt = False,
    overwrite: _OverwriteOpt = False,
) -> None:
    """Simulate a multi-robot mission and write it as a ROS 2 bag with ground truth."""
    import time

    from pydantic import ValidationError

    from openlamp.io.folder_record import check_target
    from openlamp.io.output_paths import check_outputs
    from openlamp.runs.run_mission import mission_config, simulated_mission
    from openlamp.sim.mission import MissionConfig
    from openlamp.sim.recording import read_mission_config, write_mission

    world_file = Path(world) if world is not None and Path(world).is_file() else None
    try:
        check_outputs([config, world_file], folders={"-o": output})
        check_target(output, "mission", overwrite)  # before the world is built
        base = read_mission_config(config) if config is not None else MissionConfig()
        options = {"robots": robots, "seed": seed, "world": world, "full_rate": full_rate, "lidar": lidar}
        chosen = mission_config(
            base, **options, distance=distance, duration=duration, gate_error_deg=gate_error_deg
        )
    except ValidationError as err:
        raise bad_option(err, MissionConfig) from None
    except OpenLampError as err:
        raise fail(err) from None
    started = time.perf_counter()
    try:
        with status(quiet, "building the world"):
            mission = simulated_mission(chosen)
        span = mission.end_s - mission.start_s
        with progress_bar(quiet, "simulating", remaining=True) as bar:
            task = bar.add_task("mission", total=span, clock="")

            def progress(stamp: float) -> None:
                done = stamp - mission.start_s
                bar.update(task, completed=done, clock=f"{done:6.0f} / {span:.0f} s simulated")

            inputs = [config, world_file]
            counts = write_mission(
                mission,
                output,
                progress,
                overwrite=overwrite,
                finish=lambda folder: _plot(mission, folder / "mission.png"),
                inputs=inputs,
            )
    except OpenLampError as err:
        raise fail(err) from None
    if not quiet:
        _print_mission(mission, output, counts, time.perf_counter() - started)


def _plot(mission: Any, path: Path) -> None:
    """The mission's top view (matplotlib drawn lazily)."""
    from openlamp.viz.plot import plot_mission

    plot_mission(mission, path)


def _print_mission(mission: Any, output: Path, counts: dict[str, int], seconds: float) -> None:
    """The mission's table and what was written, how fast."""
    from openlamp.cli.tables import mission_table

    span = mission.end_s - mission.start_s
    console.print(mission_table(mission, counts))
    console.print(
        f"{len(mission.artifacts)} artifacts, {len(mission.beacons)} UWB beacons, "
        f"{len(mission.seeds)} loop seeds ({sum(s.true for s in mission.seeds)} true); "
        f"{sum(counts.values()):,} messages"
    )
    console.print(
        f"wrote {output}/bag, {output}/ground_truth, {output}/mission.yaml in {seconds:.1f} s "
        f"({span / max(seconds, 1e-9):.1f}x real time)"
    )
