"""``lamp settings``: every robot and base-station setting, as a file for ``lamp run --settings``."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from openlamp.cli.app import fail
from openlamp.cli.run_cmd import settings_from_options
from openlamp.errors import OpenLampError
from openlamp.runs.settings import DEMO_PROFILE


def settings_command(
    demo: Annotated[
        bool, typer.Option("--demo", help="lamp demo's settings instead of lamp run's (--profile simulated).")
    ] = False,
    profile: Annotated[
        str | None,
        typer.Option(
            "--profile",
            metavar="NAME|FILE",
            help="A profile's settings instead: one of openlamp's by name (simulated) or a file.",
        ),
    ] = None,
    output: Annotated[
        Path | None, typer.Option("--output", "-o", help="Write them to this file instead of printing.")
    ] = None,
    bag: Annotated[
        list[Path] | None,
        typer.Option(
            "--bag",
            help="Propose the topics map for this one-robot bag of your own (its point-cloud, IMU and "
            "odometry topics, by type and name) and the lidar's and IMU's mounts (from its "
            "/tf_static); check them before a run. A bag of any shape; repeat it for a recording in "
            "several bags.",
        ),
    ] = None,
    robot: Annotated[str, typer.Option("--robot", help="The robot's name in the proposed map.")] = "robot",
) -> None:
    """Print every robot and base-station setting with its default and its doc, as a file for --settings."""
    from openlamp.io.output_paths import check_outputs
    from openlamp.runs.settings import settings_yaml, suggest_settings, write_settings

    notes: list[str] = []
    try:
        profile_file = Path(profile) if profile is not None and Path(profile).is_file() else None
        check_outputs([profile_file, *(bag or [])], {"-o": output})
        if demo and profile is not None:
            raise OpenLampError("--demo is --profile simulated: give one of the two")
        chosen = settings_from_options(DEMO_PROFILE if demo else profile, None, None)
        if bag:
            chosen, notes = suggest_settings(bag, robot, chosen)
        if output is None:
            sys.stdout.write(settings_yaml(chosen, notes))  # plain text: rich would wrap and colour it
            return
        write_settings(chosen, output, notes)
    except OpenLampError as err:
        raise fail(err) from None
    except OSError as err:
        raise fail(OpenLampError(f"cannot write {output}: {err.strerror}")) from None
