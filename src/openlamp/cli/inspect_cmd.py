"""``lamp inspect``: what a bag holds (topics, types, counts, rates, span, silences, static tf, damage) and
what ``lamp run`` would read from it."""

from __future__ import annotations

import json
import sys
from datetime import UTC, datetime
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.table import Table

from openlamp.cli.app import console, fail
from openlamp.cli.run_cmd import settings_from_options
from openlamp.cli.tables import key_value_table
from openlamp.errors import DataError, OpenLampError
from openlamp.io.ros_codec import USED_TYPES


def inspect(
    bags: Annotated[
        list[Path],
        typer.Argument(
            help="A bag of any shape (a rosbag2 folder by any name, an .mcap or .db3 file, a ROS 1 bag), "
            "a mission folder, a KITTI sequence or a folder of stamped scans with a TUM trajectory; "
            "several bags are inspected as the one mission lamp run would read.",
            show_default=False,
            metavar="BAG",
        ),
    ],
    settings_file: Annotated[
        Path | None,
        typer.Option(
            "--settings", help="A settings file whose topics map a run would be given (lamp run --settings)."
        ),
    ] = None,
    robot: Annotated[
        str,
        typer.Option("--robot", help="The robot's name in the proposed topics map (lamp settings --bag)."),
    ] = "robot",
    gap_factor: Annotated[
        float,
        typer.Option("--gap-factor", min=1.0, help="A silence over this many median periods is a gap."),
    ] = 5.0,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print the report as JSON instead of tables.")
    ] = False,
    split: Annotated[
        int,
        typer.Option(
            "--split", min=1, help="A KITTI sequence cut into this many robots, as lamp run --split cuts it."
        ),
    ] = 1,
) -> None:
    """Show a bag's topics, types, counts, rates, span, gaps, static tf tree and damage, and what
    openlamp would read from it."""
    from openlamp.runs.bag_inspection import inspect_bag
    from openlamp.runs.folder_inspection import inspect_folder, is_folder_input
    from openlamp.runs.run_folders import mission_bags

    try:
        if len(bags) == 1 and is_folder_input(bags[0]):
            report = inspect_folder(bags[0], split, gap_factor)
        elif split != 1:
            raise DataError("--split is for a KITTI sequence (a folder with velodyne/)")
        else:
            settings = settings_from_options(None, settings_file, None)
            report = inspect_bag(mission_bags(bags), settings, robot, gap_factor)
    except OpenLampError as err:
        raise fail(err) from None
    if as_json:
        sys.stdout.write(json.dumps(report, indent=2) + "\n")
        return
    print_report(report)


_NO_DATE_S = 3e8
"""Stamps below this (1979) are a clock started at power-on or at 0 (KITTI's), not a date."""


def _seconds(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f} s"


def _short_type(msgtype: str) -> str:
    """A type by its name alone (``sensor_msgs/msg/Imu``: ``Imu``); ``--json`` gives it whole."""
    return msgtype.rsplit("/", 1)[-1]


def print_report(report: dict[str, Any]) -> None:
    """Print ``inspect_bag``'s report as tables and lines."""
    console.print(_summary_table(report))
    console.print(_topics_table(report))
    for t in report["topics"]:
        if t["gaps"]:
            listed = ", ".join(f"{g['length_s']:.2f} s at {g['after_s']:.1f} s" for g in t["gaps"])
            more = (
                f" (the {len(t['gaps'])} longest of {t['gap_count']})"
                if t["gap_count"] > len(t["gaps"])
                else ""
            )
            console.print(f"gaps on {t['topic']}{more}: {listed}")
    for note in report.get("notes", []):
        console.print(f"note: {note}")
    if report["static_tf"]:
        console.print("static transforms (/tf_static), parent -> child: xyz (m), roll pitch yaw (deg)")
        for t in report["static_tf"]:
            xyz = " ".join(f"{v:.3f}" for v in t["xyz_m"])
            rpy = " ".join(f"{v:.1f}" for v in t["rpy_deg"])
            console.print(f"  {t['parent']} -> {t['child']}: {xyz}; {rpy}")
    elif report["static_tf"] is not None:  # None: a folder of sweeps, which has no tf tree
        console.print("static transforms: none (no /tf_static)")
    for part in report["damage"]:
        lost = sum(part["lost"].values())
        count = f"{lost:,} messages" if lost else "an unknown number of messages"
        console.print(
            f"damaged: {part['where']}: {count} cannot be read (lamp run skips them, with a warning)"
        )
    if report["proposed"] is not None:
        _print_proposed(report["proposed"], [b["path"] for b in report["bags"]])


def _summary_table(report: dict[str, Any]) -> Table:
    """The bags, their span, their message count and the robots a run would replay."""
    rows = [(b["kind"], b["path"]) for b in report["bags"]]
    if report["start_s"] is not None and report["start_s"] < _NO_DATE_S:
        rows.append(("span", f"{_seconds(report['duration_s'], 1)} from {report['start_s']:.3f} s"))
    elif report["start_s"] is not None:
        start = datetime.fromtimestamp(report["start_s"], UTC).strftime("%Y-%m-%d %H:%M:%S UTC")
        rows.append(("span", f"{_seconds(report['duration_s'], 1)} from {start}"))
    rows.append(("messages", f"{report['messages']:,} on {len(report['topics'])} topics"))
    if report["robots"]:
        rows.append(("robots", ", ".join(report["robots"])))
    else:
        rows.append(("robots", "none: no topic is /<robot>/...; map them in a settings file's topics"))
    if report["damage"]:
        rows.append(("damage", f"{len(report['damage'])} damaged parts (below)"))
    return key_value_table("lamp inspect", rows)


def _topics_table(report: dict[str, Any]) -> Table:
    """One row a topic: type, count, rate, silences, and what openlamp reads it as (or why not)."""
    title = f"topics (silences: length @ seconds in; a gap: over {report['gap_factor']:g} median periods)"
    table = Table(title=title)
    table.add_column("topic, type", min_width=16, overflow="fold")
    for name in ("count", "Hz", "longest silence", "gaps"):
        table.add_column(name, justify="right")
    table.add_column("read as", min_width=12, overflow="fold")
    for t in report["topics"]:
        longest = t["longest_silence"]
        silence = "-" if longest is None else f"{longest['length_s']:.2f} s @{longest['after_s']:.1f}"
        count = f"{t['count']:,}" + (f" ({t['read']:,} read)" if t["read"] != t["count"] else "")
        if t["reads_as"] and t["topic"].startswith(f"/{t['robot']}/"):
            reads = t["reads_as"]  # the robot is in the topic's name
        elif t["reads_as"]:
            reads = f"{t['robot']}: {t['reads_as']}"
        elif t["type"] == "tf2_msgs/msg/TFMessage" and t["topic"].rstrip("/").endswith("tf_static"):
            reads = "the static tf tree (below): lamp settings --bag reads the mounts from it"
        else:  # the reason, short (--json and the run's report say it whole)
            reads = _skipped(t)
        table.add_row(
            f"{t['topic']}\n  {_short_type(t['type'])}",
            count,
            "-" if t["rate_hz"] is None else f"{t['rate_hz']:.1f}",
            silence,
            str(t["gap_count"]) if t["gap_count"] else "-",
            reads,
        )
    return table


def _skipped(topic: dict[str, Any]) -> str:
    """Why a run skips a topic, in a few words."""
    if topic["type"] not in USED_TYPES:
        return "-: type not used"
    if topic["robot"] is None:
        return "-: no robot (map it)"
    return "-: not its kind's type"


def _print_proposed(proposed: dict[str, Any], bags: list[str]) -> None:
    """The topics map and mounts ``lamp settings --bag`` proposes, and how to use them."""
    console.print("proposed settings (lamp settings --bag): topics")
    for source, target in proposed["topics"].items():
        console.print(f"  {source}: {target}")
    for key, value in proposed["robot"].items():
        console.print(f"  robot.{key}: {', '.join(f'{v:g}' for v in value)}")
    for note in proposed["notes"]:
        console.print(f"  note: {note}")
    given = " ".join(f"--bag {b}" for b in bags)
    console.print(
        f"  write them: lamp settings {given} -o settings.yaml; then lamp run ... --settings settings.yaml"
    )
