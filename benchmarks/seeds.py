"""The demo mission's targets on other seeds: is the demo's result the system's or the seed's?

``lamp demo`` simulates one mission (seed 0). This simulates the same mission with other seeds (the
robots' routes, the odometry's errors, the artifacts and the place recogniser's seeds all change),
writes each as a bag with ground truth, and runs it as ``lamp run`` does (robots in two worker
processes beside the base station) with ``lamp run``'s defaults (``self``: the robots estimate and
apply their odometry's sigma factors themselves) and at each fixed odometry sigma factor given (the
robots' own estimate off). One row per seed and factor:
the base station's ATE per robot, false closures accepted (how many of them their own covariance
does not cover, and how many are stretched along a corridor: sigma over 1 m), artifacts within 5 m
and their mean error, and the real-time factor.

    .venv/bin/python benchmarks/seeds.py [--world mine|tunnels] [--seeds 0,3,7,11] [--scales self,1,4]
                                         [--duration 600] [--max-closure-sigma M] [--rotation-scale R]
                                         [--second-opinion M|none] [--keep DIR] [--quick]

``--rotation-scale R``: with a fixed factor, the rotation sigmas are multiplied by R instead
(``RobotConfig.odometry_rotation_sigma_scale``).
``--max-closure-sigma M``: the robots refuse a closure more uncertain than M metres along a
direction (``RobotConfig.max_closure_sigma_m``; by default lamp run's, 1 m).
``--second-opinion M|none``: the base station's second opinion on its closures (``common.base_config``).
``--quick``: seeds
0 and 7, the defaults only, 240 s missions. Missions and runs are written under a
temporary folder and removed afterwards, or kept in ``--keep DIR``.
"""

from __future__ import annotations

import csv
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from common import base_config, console, describe_base_config, option, table
from openlamp.io.ground_truth import read_ground_truth
from openlamp.loop_closure.verify import AMBIGUOUS
from openlamp.nodes.config import BaseConfig, RobotConfig
from openlamp.runs.run_outputs import write_run_outputs
from openlamp.runtime.replay import replay_bag
from openlamp.sim.mission import MissionConfig, simulate_mission
from openlamp.sim.recording import write_mission
from openlamp.sim.world_loader import find_mine, load_world

SELF = "self"
"""The factor named by the robots' own estimate: lamp run's defaults."""


def run_one(
    folder: Path,
    scale: str,
    refuse_m: float | None,
    rotation: float | None = None,
    base: BaseConfig | None = None,
) -> dict[str, Any]:
    """Replay one written mission with lamp run's defaults (``self``) or a fixed odometry sigma factor."""
    fields: dict[str, Any] = {}
    if refuse_m is not None:
        fields["max_closure_sigma_m"] = refuse_m
    if scale != SELF:
        fields |= {
            "odometry_self_calibration": False,
            "odometry_sigma_scale": float(scale),
            "odometry_rotation_sigma_scale": rotation,
        }
    replay = replay_bag(folder / "bag", 2, RobotConfig(**fields), base)
    out = folder / f"run_{scale if scale == SELF else 'x' + scale}"
    summary = write_run_outputs(replay, out, read_ground_truth(folder), figures=False)
    summary["false_stretched"] = stretched_false(out / "loop_closures.csv")
    return summary


def stretched_false(path: Path) -> int:
    """How many false accepted closures are stretched along a free direction (sigma over 1 m)."""
    with path.open() as handle:
        rows = [r for r in csv.DictReader(handle) if r["accepted"] == "True" and r["true_error_m"]]
    false = [r for r in rows if float(r["true_error_m"]) > 1.0 or float(r["true_error_deg"]) > 5.0]
    return sum(1 for r in false if r["sigma_m"] and float(r["sigma_m"]) > 1.0)


def row(seed: int, scale: str, summary: dict[str, Any]) -> list[str]:
    """One table row of a run's summary."""
    closures = summary["loop_closures"]
    ates = " / ".join(f"{e['ate_m']:.2f}" for _, e in sorted(summary["robots"].items()))
    scales = " / ".join(
        f"{e['odometry_consistency']['sigma_scale']:.1f}" for _, e in sorted(summary["robots"].items())
    )
    return [
        str(seed),
        "own estimate" if scale == SELF else f"x{scale}",
        ates,
        scales,
        f"{closures['accepted']} ({closures['accepted_inter']} inter)",
        str(closures["rejected_by_reason"].get(AMBIGUOUS, 0)),
        f"{closures['false_accepted']} ({closures['false_accepted_beyond_3_sigma']}, "
        f"{summary['false_stretched']})",
        f"{summary['artifacts_within_5m']} of {summary['artifacts_seen']} seen "
        f"({summary['artifacts_total']})",
        f"{summary['artifact_error_mean_m']:.2f}",
        f"{summary['realtime_factor']:.1f}x",
    ]


def main(argv: list[str]) -> None:
    """Simulate every seed, run it at every factor, and print one table."""
    quick = "--quick" in argv
    world = option(argv, "--world", "mine" if find_mine() is not None else "tunnels")
    seeds = [int(s) for s in option(argv, "--seeds", "0,7" if quick else "0,7,11").split(",")]
    scales = [s.strip() for s in option(argv, "--scales", SELF if quick else f"{SELF},1,4").split(",")]
    for scale in scales:
        if scale != SELF:
            float(scale)  # a factor is a number; anything else stops here, before any simulation
    duration = float(option(argv, "--duration", "240" if quick else "600"))
    started = time.perf_counter()
    rows: list[list[str]] = []
    failures: dict[str, list[int]] = {s: [] for s in scales}
    keep = option(argv, "--keep", "")
    refuse = option(argv, "--max-closure-sigma", "")
    refuse_m = float(refuse) if refuse else None
    turn = option(argv, "--rotation-scale", "")
    rotation = float(turn) if turn else None
    base = base_config(argv)
    console.print(describe_base_config(base))
    with tempfile.TemporaryDirectory(prefix="openlamp-seeds-") as temporary:
        scratch = keep or temporary
        for seed in seeds:
            config = MissionConfig(world=world, duration_s=duration, seed=seed)
            mission = simulate_mission(config, load_world(config.world, config.tunnels, config.seed))
            folder = Path(scratch) / f"seed{seed}"
            write_mission(mission, folder)
            for scale in scales:
                summary = run_one(folder, scale, refuse_m, rotation, base)
                rows.append(row(seed, scale, summary))
                failures[scale].append(summary["loop_closures"]["false_accepted"])
                console.print(f"seed {seed}, {scale}: done ({time.perf_counter() - started:.0f} s)")
    columns = [
        "seed",
        "odometry sigmas",
        "ATE m per robot",
        "odometry error / sigma",
        "closures accepted",
        "refused as ambiguous",
        "false (beyond 3 sigma, stretched)",
        "artifacts within 5 m (placed)",
        "artifact error m",
        "real time",
    ]
    refusing = "" if refuse_m is None else f", robots refuse closures beyond {refuse_m:g} m"
    if rotation is not None:
        refusing += f", rotation sigmas x{rotation:g}"
    table(f"the demo mission ({world}, {duration:.0f} s) on {len(seeds)} seeds{refusing}", columns, rows)
    for scale, false in failures.items():
        console.print(f"{scale}: median {statistics.median(false):g} false closures per mission, {false}")
    console.print(f"{time.perf_counter() - started:.0f} s wall")


if __name__ == "__main__":
    main(sys.argv[1:])
