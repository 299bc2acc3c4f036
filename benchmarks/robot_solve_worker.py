"""Robot solves in a worker process: the sensor loop's longest step, inline against ``WorkerSolver``.

A simulated one-robot mission (``--seconds``, default 300 s, seed 2, fine lidar: the node tests'
mission made longer) is replayed through ``replay_robots`` as fast as it goes, once with the
on-board solves inline (``lamp run``'s) and once in one worker process (``lamp robot
--solve-worker``'s), in the same process. A step's time is the wall time between two of the robot's
outputs (its step and the handling of the messages before it): with the solves inline a solve's
whole time falls into one step; with the worker the loop only snapshots the graph and takes the
result back. The table gives each run's wall time, median, 99th percentile and longest step, the
ratios to inline, the longest step that ran a solve in this process and the longest that did not
(the first and the last output are left out: the start, and the end's wait for the last result),
and the final accuracy (ATE against the mission's truth), which should not move.

Run: .venv/bin/python benchmarks/robot_solve_worker.py [--seconds 300]
"""

from __future__ import annotations

import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from common import option, table
from openlamp.core.records import Trajectory
from openlamp.eval.metrics import ate
from openlamp.io.ros import read_bag
from openlamp.nodes.config import RobotConfig
from openlamp.nodes.robot import StepOutput
from openlamp.nodes.solve import GraphSolver
from openlamp.runtime.replay import replay_robots
from openlamp.runtime.workers import WorkerSolver
from openlamp.sim.lidar import LidarConfig
from openlamp.sim.mission import MissionConfig, simulate_mission
from openlamp.sim.recording import write_mission
from openlamp.sim.world import procedural_tunnels

SOLVES_HERE = [0]
"""Solves run in this process so far (``GraphSolver.solve`` is counted below; the worker's are not)."""


def _counted(solve: Callable[..., Any]) -> Callable[..., Any]:
    def counted(*args: Any, **kwargs: Any) -> Any:
        SOLVES_HERE[0] += 1
        return solve(*args, **kwargs)

    return counted


GraphSolver.solve = _counted(GraphSolver.solve)  # type: ignore[method-assign]


def _run(bag: Path, worker: bool) -> tuple[float, np.ndarray, np.ndarray, object, int]:
    """Replay ``bag``; return the wall time, the step times, which steps solved here, the robot and
    the worker's jobs. The first and last outputs are left out (the start, and the end's wait)."""
    gaps: list[float] = []
    solved: list[bool] = []
    last = [time.perf_counter(), SOLVES_HERE[0]]

    def listen(_: str, out: StepOutput) -> None:
        now = time.perf_counter()
        gaps.append(now - last[0])
        solved.append(SOLVES_HERE[0] > last[1])
        last[:] = [now, SOLVES_HERE[0]]

    start = time.perf_counter()
    if worker:
        with WorkerSolver() as solves:
            robots, _ = replay_robots(
                read_bag(bag), config=RobotConfig(inline_solve=False), listener=listen, solves=solves
            )
        jobs = solves.submitted
    else:
        robots, _ = replay_robots(read_bag(bag), listener=listen)
        jobs = 0
    return time.perf_counter() - start, np.array(gaps[1:-1]), np.array(solved[1:-1]), robots["alpha"], jobs


def main(argv: list[str]) -> None:
    """Print the table."""
    seconds = float(option(argv, "--seconds", "300"))
    config = MissionConfig(
        robots=1, duration_s=seconds, seed=2, lidar=LidarConfig(azimuth_resolution_deg=0.4)
    )
    mission = simulate_mission(config, procedural_tunnels(config.tunnels, config.seed))
    truth = mission.robots["alpha"].trajectory
    with tempfile.TemporaryDirectory() as folder:
        write_mission(mission, Path(folder), workers=0)
        bag = Path(folder) / "bag"
        runs = {name: _run(bag, name == "worker") for name in ("inline", "worker")}
    base_wall, base_steps, _, _, _ = runs["inline"]
    rows = []
    for name, (wall, steps, solved, robot, jobs) in runs.items():
        stamps, poses = robot.node_trajectory()  # type: ignore[attr-defined]
        error = ate(Trajectory(stamps, poses), truth, align="none", max_diff_s=0.06).rmse
        longest = float(steps.max())
        rows.append(
            [
                name,
                f"{wall:.1f} s ({wall / base_wall:.2f})",
                f"{np.median(steps) * 1000:.1f} ms",
                f"{np.percentile(steps, 99) * 1000:.0f} ms",
                f"{longest * 1000:.0f} ms ({longest / base_steps.max():.2f})",
                f"{steps[solved].max() * 1000 if solved.any() else 0:.0f} ms ({int(solved.sum())})",
                f"{steps[~solved].max() * 1000:.0f} ms",
                str(robot.solves),  # type: ignore[attr-defined]
                str(jobs),
                f"{error:.3f} m",
            ]
        )
    table(
        f"Robot solves inline and in a worker, {seconds:.0f} s mission",
        [
            "run",
            "wall (ratio)",
            "median step",
            "p99 step",
            "longest step (ratio)",
            "longest solving step (steps)",
            "longest other step",
            "solves",
            "jobs",
            "ATE",
        ],
        rows,
    )


if __name__ == "__main__":
    main(sys.argv[1:])
