"""Robot LAMP benchmark: per-step latency of the robot node, and the cost of loop-closure verification.

Table 1 replays a simulated one-robot mission through ``RobotLamp`` and times every ``step`` (the
node's whole work for 0.1 s of mission). The ratio to the lidar's 100 ms period is the share of one
core the robot needs; the issue asks for a large margin.

Table 2 times ``loop_closure.verify`` (prepare both scans, register, judge) against the bare
``small_gicp.align`` call on the same scans (the real scan pair of ../shared/data/scans when it is
there, else two simulated sweeps), measured in the same run: the overhead is what the verdict costs.
Its last row is the base station's case: scans prepared, and the second opinion on the pair
(``GicpConfig.second_opinion_shift_m``, two more registrations from shifted starts).

Run: .venv/bin/python benchmarks/robot.py
"""

from __future__ import annotations

import time

import numpy as np
import small_gicp

from common import DATA, table, timed
from openlamp.core.keys import Robot
from openlamp.io.pointcloud import read_ply, xyz
from openlamp.loop_closure.verify import GicpConfig, prepare_scan, verify
from openlamp.nodes.config import SECOND_OPINION_SHIFT_M
from openlamp.nodes.robot import RobotLamp
from openlamp.sim.lidar import LidarConfig, simulate_scan
from openlamp.sim.mission import MissionConfig, simulate_mission
from openlamp.sim.world import procedural_tunnels

REPEATS = 20


def step_latency() -> None:
    """Print the robot node's step latency over a simulated mission."""
    config = MissionConfig(robots=1, duration_s=240.0, seed=1)
    world = procedural_tunnels(config.tunnels, config.seed)
    mission = simulate_mission(config, world)
    messages = list(mission.messages())
    robot = RobotLamp(Robot("alpha", "a", "A"))
    steps: list[float] = []
    next_step = messages[0].stamp + 0.1
    for message in messages:
        while message.stamp >= next_step:
            start = time.perf_counter()
            robot.step(next_step)
            steps.append(time.perf_counter() - start)
            next_step += 0.1
        robot.handle(message)
    times = np.array(steps)
    rows = [
        [
            name,
            f"{value * 1000:.1f} ms",
            f"{value / 0.1:.2f}",
        ]
        for name, value in (
            ("median", float(np.median(times))),
            ("mean", float(times.mean())),
            ("95th percentile", float(np.percentile(times, 95))),
            ("99th percentile", float(np.percentile(times, 99))),
            ("max", float(times.max())),
        )
    ]
    table(
        f"RobotLamp.step over {len(times)} steps of 0.1 s ({robot.describe()}, {robot.solves} solves)",
        ["statistic", "latency", "share of the 100 ms lidar period"],
        rows,
    )


def _scan_pair() -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    scans = DATA / "scans"
    if (scans / "target.ply").is_file():
        target = xyz(read_ply(scans / "target.ply"))
        source = xyz(read_ply(scans / "source.ply"))
        return target, source, np.loadtxt(scans / "T_target_source.txt"), "real scan pair (69k points each)"
    world = procedural_tunnels()
    pose = np.eye(4)
    pose[:3, 3] = [world.segments[1].start[0], world.segments[1].start[1], 0.8]
    moved = pose.copy()
    moved[0, 3] += 0.5
    rng = np.random.default_rng(0)
    target = simulate_scan(world, pose, LidarConfig(), rng).points.astype(float)
    source = simulate_scan(world, moved, LidarConfig(), rng).points.astype(float)
    guess = np.eye(4)
    guess[0, 3] = 0.5
    return target, source, guess, "two simulated VLP-16 sweeps"


def verification_cost() -> None:
    """Print verify() against the bare small_gicp call on the same scans."""
    target, source, guess, what = _scan_pair()
    config = GicpConfig()
    _, raw = timed(
        lambda: [
            small_gicp.align(
                target, source, init_T_target_source=guess, downsampling_resolution=config.downsampling_m
            )
            for _ in range(REPEATS)
        ]
    )
    _, full = timed(
        lambda: [
            verify(prepare_scan(target, config), prepare_scan(source, config), guess, config)
            for _ in range(REPEATS)
        ]
    )
    prepared_t, prepared_s = prepare_scan(target, config), prepare_scan(source, config)
    _, warm = timed(lambda: [verify(prepared_t, prepared_s, guess, config) for _ in range(REPEATS)])
    doubting = GicpConfig(second_opinion_shift_m=SECOND_OPINION_SHIFT_M)
    _, doubted = timed(lambda: [verify(prepared_t, prepared_s, guess, doubting) for _ in range(REPEATS)])
    rows = [
        ["small_gicp.align (preprocess + register)", f"{raw / REPEATS * 1000:.1f} ms", "1.00"],
        ["verify, scans prepared each time", f"{full / REPEATS * 1000:.1f} ms", f"{full / raw:.2f}"],
        [
            "verify, scans already prepared (the robot's case)",
            f"{warm / REPEATS * 1000:.1f} ms",
            f"{warm / raw:.2f}",
        ],
        [
            "verify with the second opinion, prepared (the base station's case)",
            f"{doubted / REPEATS * 1000:.1f} ms",
            f"{doubted / raw:.2f}",
        ],
    ]
    table(f"loop-closure verification on the {what}, {REPEATS} runs", ["call", "time", "vs small_gicp"], rows)


if __name__ == "__main__":
    verification_cost()
    step_latency()
