"""``lamp base`` and ``lamp robot``: the base station and one robot as live processes over Zenoh.

The loops are in ``openlamp.runtime.live_base`` and ``openlamp.runtime.live_robot``; this module
reads the options, opens the link, installs the SIGTERM handler and says what happened.
"""

from __future__ import annotations

import signal
import sys
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from threading import Event
from typing import TYPE_CHECKING, Annotated

import typer

from openlamp.cli.app import QuietOpt, console, fail, warn
from openlamp.cli.run_cmd import ProfileOpt, SetOpt, SettingsOpt, settings_from_options
from openlamp.errors import ConfigError, KeyFormatError, OpenLampError

if TYPE_CHECKING:
    from openlamp.core.keys import RobotRegistry
    from openlamp.runtime.replay import MissionReplay
    from openlamp.viz.live import LiveView

ListenOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--listen",
        metavar="ENDPOINT",
        help="A Zenoh endpoint to listen on, such as tcp/0.0.0.0:7447 (repeatable).",
    ),
]
ConnectOpt = Annotated[
    list[str] | None,
    typer.Option(
        "--connect",
        metavar="ENDPOINT",
        help="A Zenoh endpoint to connect to: the base's or a Zenoh router's, such as tcp/10.0.0.2:7447 "
        "(repeatable).",
    ),
]
ZenohConfigOpt = Annotated[
    Path | None,
    typer.Option(
        "--zenoh-config",
        metavar="FILE",
        help="A whole Zenoh configuration file (JSON5) for what --security cannot say "
        "(docs/live_security.md); the mode, --listen and --connect go over it.",
    ),
]

SecurityOpt = Annotated[
    Path | None,
    typer.Option(
        "--security",
        metavar="FILE",
        help="The link's security file (YAML): mutual TLS and/or user/password, checked before the link "
        "opens (docs/live_security.md, examples/zenoh/).",
    ),
]


@contextmanager
def stop_on_signals() -> Iterator[Event]:
    """An event set by SIGTERM or SIGINT while the block runs (the old handlers come back after)."""
    stop = Event()
    old = {sig: signal.getsignal(sig) for sig in (signal.SIGTERM, signal.SIGINT)}
    for sig in old:
        signal.signal(sig, lambda *_: stop.set())
    try:
        yield stop
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def check_live_folder(output: Path) -> bool:
    """Refuse an output folder that is not new, empty or a live base's own; True when it is resumed."""
    from openlamp.io.folder_record import check_target, read_record
    from openlamp.runtime.live_base import LOG_FOLDER

    if (output / LOG_FOLDER).is_dir():
        return True
    record = read_record(output) if output.is_dir() else None
    if record is not None:
        raise ConfigError(
            f"-o {output} holds a finished lamp {record.get('kind')}: give a new or empty folder "
            "(lamp base resumes only a folder it wrote)"
        )
    check_target(output, "run", overwrite=False)  # a file, or a folder lamp did not write
    return False


def robot_registry(text: str | None, named: list[str] | None = None) -> RobotRegistry:
    """The robots ``--robots`` names (``alpha,bravo``: each the next free prefix, in that order, as
    ``lamp run`` gives a bag's robots in name order; ``alpha=a,bravo=b``: those prefixes), else those
    the settings name (``base.robots``)."""
    from openlamp.core.keys import RobotRegistry

    if text is None:
        if named is None:
            raise ConfigError(
                "name the robots the base takes: --robots alpha,bravo, or base.robots in the settings"
            )
        return RobotRegistry.from_entries(named)
    try:
        return RobotRegistry.from_entries(text.split(","))
    except KeyFormatError as err:
        raise ConfigError(f"--robots {text!r}: {err}") from None


@contextmanager
def open_view(target: str | None) -> Iterator[LiveView | None]:
    """The rerun live view ``--view`` asks for: into a .rrd file, or to a viewer at host:port or a URL;
    closed at the end (a viewer that never answered is a warning then: the outputs are written)."""
    if target is None:
        yield None
        return
    from openlamp.viz.live import LiveView

    url = target if "://" in target else f"rerun+http://{target}/proxy"
    try:
        if target.endswith(".rrd"):
            view = LiveView("save", Path(target), application_id="openlamp base")
        else:
            view = LiveView("connect", url=url, application_id="openlamp base")
    except RuntimeError as err:  # rerun's own refusal of an address
        raise ConfigError(f"--view {target}: {err}") from None
    try:
        yield view
    finally:
        try:
            view.close()
        except RuntimeError as err:
            warn(f"the live view {target}: {err}")


def base(
    output: Annotated[
        Path, typer.Option("--output", "-o", help="Folder for the results and the session log.")
    ],
    robots: Annotated[
        str | None,
        typer.Option(
            "--robots",
            metavar="NAME[=PREFIX],...",
            help="The robots the base takes, by name: alpha,bravo,charlie gives each the next free key "
            "prefix in that order (as lamp run does to a bag's robots in name order); alpha=a,bravo=b "
            "names the prefixes. Any other robot is refused. Default: the settings' base.robots.",
        ),
    ] = None,
    listen: ListenOpt = None,
    connect: ConnectOpt = None,
    workers: Annotated[
        int,
        typer.Option("--workers", min=0, help="Worker processes for the registrations (0: inline)."),
    ] = 2,
    write_period: Annotated[
        float | None,
        typer.Option(
            "--write-period",
            min=0.0,
            metavar="S",
            help="Rewrite the outputs after a solve at most every S wall seconds (default 5; 0: after every "
            "solve); the last solve and a snapshot are always written.",
        ),
    ] = None,
    view: Annotated[
        str | None,
        typer.Option(
            "--view",
            metavar="ADDR|FILE.rrd",
            help="A rerun live view: where each robot is now (in the base's frame) and its trail, the "
            "solved trajectories, loop closures and map, sent to a viewer at ADDR (host:port, or a "
            "rerun+http:// URL) or saved to FILE.rrd.",
        ),
    ] = None,
    profile: ProfileOpt = None,
    settings_file: SettingsOpt = None,
    sets: SetOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    security: SecurityOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Run the base station live over Zenoh: the robots' streams in, lamp run's outputs after each solve.

    SIGTERM (or Ctrl-C) solves a last time, writes the outputs and exits 0. Restarted on the same
    -o, it rebuilds from its session log and resumes."""
    from openlamp.runs.settings import FILENAME, write_settings
    from openlamp.runtime.live_base import DEFAULT_WRITE_PERIOD_S, LiveBase
    from openlamp.runtime.zenoh_link import ZenohLink

    try:
        settings = settings_from_options(profile, settings_file, sets)
        registry = robot_registry(robots, settings.base.robots)
        resumed = check_live_folder(output)
        output.mkdir(parents=True, exist_ok=True)
        write_settings(settings, output / FILENAME)
        config = None if zenoh_config is None else str(zenoh_config)
        with (
            stop_on_signals() as stop,
            open_view(view) as viewer,
            ZenohLink(
                "base",
                listen or [],
                connect or [],
                config_file=config,
                security=security,
                robots=list(registry),
            ) as link,
        ):
            live = LiveBase(
                settings.base,
                dict(registry),
                output,
                link,
                output_writer(output),
                workers,
                snapshot=_snapshot,
                write_period_s=DEFAULT_WRITE_PERIOD_S if write_period is None else write_period,
                view=viewer,
            )
            try:
                if not quiet:
                    where = ", ".join([*(listen or []), *(connect or [])])
                    again = f", {live.rebuilt} items of the session log replayed" if resumed else ""
                    console.print(f"lamp base: on {where}{again}; SIGTERM or Ctrl-C ends it")
                if live.rebuilt:
                    live.write(live.run(), False)
                live.serve(stop)
                live.finish()
            finally:
                live.close()
    except OpenLampError as err:
        raise fail(err) from None
    if not quiet:
        status = live.status()
        refused = sum(status["refused"].values())
        console.print(
            f"lamp base: {status['nodes']} nodes from {len(status['robots'])} robots, {status['solves']} "
            f"solves, {refused} messages refused; results in {output}"
        )


def output_writer(output: Path) -> Callable[[MissionReplay, bool], None]:
    """Write lamp run's outputs of the base station so far into ``output`` (each file whole)."""
    import json

    from openlamp.io.files import json_safe, write_text
    from openlamp.runs.run_outputs import write_run_outputs

    def write(run: MissionReplay, final: bool) -> None:
        if not len(run.base.travel):
            return  # nothing merged yet: no graph to write
        write_run_outputs(run, output, None, figures=final)
        keys = sorted(int(k) for k in run.base.scans.keys())
        write_text(output / "live_scans.json", json.dumps(json_safe({"keyed_scans": keys})) + "\n")

    return write


def _snapshot(run: MissionReplay, folder: Path) -> None:
    """An operator's snapshot: lamp run's outputs of now, without the report's figures (they take long)."""
    output_writer(folder)(run, False)


def robot(
    mission: Annotated[
        Path,
        typer.Argument(
            help="A mission folder (with bag/), a bag, a KITTI sequence or a scan folder: the robot's data.",
            show_default=False,
            metavar="MISSION_OR_BAG",
        ),
    ],
    name: Annotated[str, typer.Option("--robot", help="The robot of the mission to run.")],
    connect: ConnectOpt = None,
    listen: ListenOpt = None,
    rate: Annotated[
        float, typer.Option("--rate", min=0.01, help="Times real time the data is played at.")
    ] = 1.0,
    outbox: Annotated[
        Path | None,
        typer.Option(
            "--outbox",
            help="The durable outbox folder (default: lamp-outbox-NAME here). Restarted on the same "
            "outbox, the robot resumes.",
        ),
    ] = None,
    timeout: Annotated[
        float | None,
        typer.Option(
            "--timeout",
            min=0.0,
            help="Seconds to wait for the base's acks after the data ends (default: no end).",
        ),
    ] = None,
    resend: Annotated[
        float, typer.Option("--resend", min=0.1, help="Seconds before an unacked item is sent again.")
    ] = 3.0,
    solve_worker: Annotated[
        bool,
        typer.Option(
            "--solve-worker",
            help="Solve the robot's graph in a worker process, so a slow solve never holds up the sensor "
            "loop (its results come in when done: the run is no longer repeatable).",
        ),
    ] = False,
    profile: ProfileOpt = None,
    settings_file: SettingsOpt = None,
    sets: SetOpt = None,
    zenoh_config: ZenohConfigOpt = None,
    security: SecurityOpt = None,
    quiet: QuietOpt = False,
) -> None:
    """Run one robot live: its data at real time (or --rate times it), its outputs to the base over Zenoh
    through a durable outbox; exit 0 once the data ended and the base acknowledged everything."""
    from openlamp.runs.run_mission import open_mission
    from openlamp.runtime.intake import describe
    from openlamp.runtime.live_robot import LiveRobot, Stopped, robot_input
    from openlamp.runtime.outbox import Outbox
    from openlamp.runtime.zenoh_link import ZenohLink

    folder = outbox if outbox is not None else Path(f"lamp-outbox-{name}")
    try:
        settings = settings_from_options(profile, settings_file, sets)
        files = open_mission(mission, settings.topics)
        data = robot_input(files.bag, name, settings.topics, settings.robot.sweep_period_s)
        config = None if zenoh_config is None else str(zenoh_config)
        with (
            stop_on_signals() as stop,
            Outbox(folder, name) as box,
            ZenohLink(name, listen or [], connect or [], config_file=config, security=security) as link,
        ):
            live = LiveRobot(name, link, box, rate, resend, stop=stop)
            if not quiet:
                console.print(f"lamp robot {name}: outbox {folder}, {live.unacked} items unacked from before")
            try:
                live.run(data, settings.robot, solve_worker=solve_worker)
            except Stopped:
                raise OpenLampError(
                    f"{name}: stopped before its data ended; {live.unacked} items unacked, kept in {folder}"
                ) from None
            if not live.drain(timeout):
                raise OpenLampError(f"{name}: {live.unacked} items unacked by the base, kept in {folder}")
    except OpenLampError as err:
        raise fail(err) from None
    if not quiet:
        s = live.stats
        refused = f", {sum(s.refused.values())} refused on board ({describe(s.refused)})" if s.refused else ""
        solved = f", {live.solves[0]} solves in the worker ({live.solves[1]} failed)" if solve_worker else ""
        console.print(
            f"lamp robot {name}: {s.made} items made ({s.skipped} made before a restart), {s.published} "
            f"published ({s.resent} again){refused}{solved}, all acknowledged"
        )
    _exit_done()


def _exit_done() -> None:
    """Leave now, everything written, closed and acknowledged: past the interpreter's shutdown, where a
    native thread still taking the GIL aborts the process ("FATAL: exception not rethrown", seen under
    load after the Zenoh session was closed)."""
    import logging
    import os

    sys.stdout.flush()
    sys.stderr.flush()
    logging.shutdown()
    os._exit(0)
