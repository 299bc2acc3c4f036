"""Degeneracy per lidar: does the test for a free direction judge the same walls the same on every lidar?

A robot's route is planned in a world (the mine, or the tunnels) and every lidar model of
``sim.lidar.LIDAR_MODELS`` takes a sweep at the same poses along it (at rest). Each sweep is filtered
into a keyed scan as a robot filters it, its normals estimated as for GICP, and its weakest direction
judged two ways: as a share of all its normals (the test before issue 21: degenerate under 0.10), and
as a share of the normals that could constrain that direction
(``loop_closure.observability.translation_observability``: degenerate under ``GicpConfig``'s
``closure_degeneracy_share``). A lidar whose vertical field of view takes in more floor and ceiling
has less of its normals on the walls; the second measure should not care.

    .venv/bin/python benchmarks/degeneracy.py [--world mine|tunnels] [--poses 120] [--seed 0]
"""

from __future__ import annotations

import sys
import time

import numpy as np

from common import console, option, table
from openlamp.eval.truth_scores import truth_at
from openlamp.frontend.scan_filter import filter_scan
from openlamp.loop_closure.observability import translation_observability
from openlamp.loop_closure.verify import GicpConfig, prepare_scan
from openlamp.sim.lidar import LIDAR_MODELS, simulate_scan
from openlamp.sim.mission import MissionConfig, simulate_mission
from openlamp.sim.world_loader import find_mine, load_world

OLD_SHARE = 0.10
"""The closure degeneracy share of all normals before issue 21."""


def shares_of_all(normals: np.ndarray) -> float:
    """The weakest direction's share of all the normals (the measure before issue 21)."""
    values = np.linalg.eigvalsh(normals.T @ normals / len(normals))
    return float(values[0] / values.sum())


def main(argv: list[str]) -> None:
    """Sweep every lidar at the same poses and print how often each measure calls the scene degenerate."""
    world_name = option(argv, "--world", "mine" if find_mine() is not None else "tunnels")
    count = int(option(argv, "--poses", "120"))
    seed = int(option(argv, "--seed", "0"))
    started = time.perf_counter()
    config = MissionConfig(world=world_name, robots=1, duration_s=300.0, seed=seed)
    world = load_world(config.world, config.tunnels, config.seed)
    route = next(iter(simulate_mission(config, world).robots.values())).trajectory
    stamps = np.asarray(route.stamps)
    poses = truth_at(route, stamps[np.linspace(0, len(stamps) - 1, count).astype(int)])
    threshold = GicpConfig().closure_degeneracy_share
    rng = np.random.default_rng(seed)
    rows = []
    for name, lidar in LIDAR_MODELS.items():
        old, new, floor = [], [], []
        for k, T in enumerate(poses):
            points = filter_scan(np.asarray(simulate_scan(world, T, lidar, rng, sweep=k).points, dtype=float))
            normals = prepare_scan(points).normals
            old.append(shares_of_all(normals))
            new.append(float(translation_observability(normals)[0].min()))
            floor.append(float(np.mean(np.abs(normals[:, 2]) > 0.8)))
        rows.append(
            [
                name,
                f"{np.mean(floor):.2f}",
                f"{np.median(old):.3f}",
                f"{np.mean(np.array(old) < OLD_SHARE):.2f}",
                f"{np.median(new):.3f}",
                f"{np.mean(np.array(new) < threshold):.2f}",
            ]
        )
        console.print(f"{name}: done ({time.perf_counter() - started:.0f} s)")
    table(
        f"the weakest direction of {count} keyed scans along one route ({world_name}, seed {seed})",
        [
            "lidar",
            "normals on floor and ceiling",
            "share of all, median",
            f"degenerate (< {OLD_SHARE:g} of all)",
            "share of those that could, median",
            f"degenerate (< {threshold:g} of those)",
        ],
        rows,
    )


if __name__ == "__main__":
    main(sys.argv[1:])
