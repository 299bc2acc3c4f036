"""Sweeps without point times (issue 21): one full-rate mission run three ways with ``lamp run``'s defaults.

A driver that writes no per-point time leaves a sweep taken while turning smeared by its turn. This
simulates one full-rate mission (every sweep, as a driver publishes them), copies its bag with every
point cloud's times zeroed (as such a driver gives them), and runs ``lamp run`` on:

- the mission as simulated (the driver's own times: the measure);
- the copy with the defaults (times read from each spinning sweep's azimuth, the duration from the
  clouds' rate: ``runtime.untimed_sweeps``);
- the copy with ``robot.sweep_period_s=0`` (no times: the sweeps are not deskewed).

    .venv/bin/python benchmarks/untimed.py [--world mine] [--lidar vlp16] [--robots 2] [--duration 150]
                                           [--seed 3] [--keep DIR]

One row each: the accepted closures true and false, their true error (median and 90th percentile,
translation and rotation: ``loop_closures.csv``), the base's ATE per robot, the robots' own odometry
factor, the map's points (a smeared keyed scan fills more voxels) and the wall seconds.
"""

from __future__ import annotations

import csv
import sys
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from common import console, option, simulate_folder, table, timed
from openlamp.cli.run_cmd import full_run, settings_from_options
from openlamp.core.messages import PointCloud
from openlamp.io.ros import BagWriter, read_bag


def untimed_copy(mission: Path, copy: Path) -> int:
    """The mission folder again, its clouds' point times zeroed; the number of clouds."""
    copy.mkdir(parents=True)
    for part in ("ground_truth", "mission.yaml"):
        source = mission / part
        target = copy / part
        if source.is_dir():
            target.mkdir()
            for file in source.iterdir():
                target.joinpath(file.name).write_bytes(file.read_bytes())
        else:
            target.write_bytes(source.read_bytes())
    clouds = 0
    with BagWriter(copy / "bag") as bag:
        for message in read_bag(mission / "bag"):
            if isinstance(message, PointCloud):
                message = replace(message, time_s=np.zeros_like(message.time_s))
                clouds += 1
            bag.write(message)
    return clouds


def row(name: str, run: Path, summary: dict[str, Any], wall_s: float) -> list[str]:
    """One table row of a finished run."""
    with (run / "loop_closures.csv").open() as file:
        accepted = [r for r in csv.DictReader(file) if r["accepted"] == "True"]
    metres = np.array([float(r["true_error_m"]) for r in accepted] or [np.nan])
    degrees = np.array([float(r["true_error_deg"]) for r in accepted] or [np.nan])
    closures = summary["loop_closures"]
    false = int(closures.get("false_accepted", 0))
    robots = summary["robots"]
    factors = [r["odometry_self_estimate"].get("translation_factor") for r in robots.values()]
    return [
        name,
        f"{len(accepted) - false} / {false}",
        f"{np.median(metres):.3f} / {np.percentile(metres, 90):.3f}",
        f"{np.median(degrees):.2f} / {np.percentile(degrees, 90):.2f}",
        " / ".join(f"{r['ate_m']:.3f}" for r in robots.values()),
        " / ".join("-" if f is None else f"{f:.2f}" for f in factors),
        f"{summary['map_points']:,}",
        f"{wall_s:.0f}",
    ]


def main(argv: list[str]) -> None:
    """Simulate, copy without times, run three ways, print the table."""
    world = option(argv, "--world", "mine")
    lidar = option(argv, "--lidar", "vlp16")
    robots = int(option(argv, "--robots", "2"))
    duration = float(option(argv, "--duration", "150"))
    seed = int(option(argv, "--seed", "3"))
    keep = option(argv, "--keep", "")
    with tempfile.TemporaryDirectory(prefix="openlamp-untimed-") as temporary:
        folder = Path(keep or temporary)
        timed_mission, untimed_mission = folder / "mission", folder / "untimed"
        _, simulate_s = timed(simulate_folder, world, lidar, robots, duration, seed, timed_mission, True)
        clouds = untimed_copy(timed_mission, untimed_mission)
        console.print(f"{world}, {lidar}: simulated in {simulate_s:.0f} s; {clouds:,} clouds copied untimed")
        runs = [
            ("the driver's times", timed_mission, []),
            ("none, read from the azimuth", untimed_mission, []),
            ("none, not deskewed", untimed_mission, ["robot.sweep_period_s=0"]),
        ]
        rows = []
        for k, (name, mission, sets) in enumerate(runs):
            run = folder / f"run{k}"
            summary, wall_s = timed(full_run, mission, run, True, settings_from_options(None, None, sets))
            rows.append(row(name, run, summary, wall_s))
    table(
        f"point times, {world}, {lidar}, {robots} robots, {duration:.0f} s at full rate, seed {seed}",
        [
            "point times",
            "closures true / false",
            "closure error m (median / p90)",
            "closure error deg (median / p90)",
            "base ATE m",
            "odometry factor own",
            "map points",
            "wall s",
        ],
        rows,
    )


if __name__ == "__main__":
    main(sys.argv[1:])
