"""Simulator benchmark: ray casting, and whole missions written as bags.

Table 1: the world's build time and size, the ray-casting throughput in rays per second, and the
time of one sweep as a ratio to the lidar's own period (10 Hz): below 1 means faster than real
time, per robot. The baseline is measured in the same run: a sweep inside a plain box of the same
size.

Table 2: a 3-robot, 15-minute mission simulated and written (bag, ground truth) end to end, with
keyed scans (the target is under 60 s) and at full rate (every 10 Hz sweep; the first 90 s of the
mission are simulated and the time is scaled to 15 minutes, since the full bag would be ~30 GB).
Ratios are simulated seconds per wall-clock second, and the keyed run's time against the 60 s
target.

Run: .venv/bin/python benchmarks/simulate.py [--quick]   (--quick: a 5-minute mission, no full rate)
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import trimesh

from common import table, timed
from openlamp.sim.lidar import LidarConfig, beam_directions, simulate_scan
from openlamp.sim.mission import MissionConfig, simulate_mission
from openlamp.sim.recording import write_mission
from openlamp.sim.world import TunnelConfig, World, procedural_tunnels

SWEEPS = 20


def sweep_time(world: World, pose: np.ndarray, config: LidarConfig) -> float:
    """Mean seconds per sweep over SWEEPS sweeps."""
    rng = np.random.default_rng(0)
    simulate_scan(world, pose, config, rng)  # builds the ray intersector once
    _, seconds = timed(lambda: [simulate_scan(world, pose, config, rng) for _ in range(SWEEPS)])
    return seconds / SWEEPS


def main() -> None:
    """Print the simulator tables."""
    config = LidarConfig()
    rays = beam_directions(config)[0].shape[0]
    rows = []
    for name, tunnel in (("default", TunnelConfig()), ("fine walls (0.5 m)", TunnelConfig(resolution_m=0.5))):
        world, build = timed(procedural_tunnels, tunnel, 0)
        x = 10.0
        pose = np.eye(4)
        pose[:3, 3] = [x, world.gate_xy[1], float(world.floor_z(np.array([[x, world.gate_xy[1]]]))[0]) + 0.8]
        seconds = sweep_time(world, pose, config)
        lo, hi = world.mesh.bounds
        box = trimesh.creation.box(extents=hi - lo)
        box.apply_translation((hi + lo) / 2)
        box.invert()
        baseline = sweep_time(World(box), pose, config)
        rows.append(
            [
                name,
                f"{len(world.mesh.faces):,}",
                f"{build:.2f} s",
                f"{rays / seconds:,.0f}",
                f"{seconds * 1000:.1f} ms",
                f"{seconds / 0.1:.2f}",
                f"{seconds / baseline:.2f}",
            ]
        )
    table(
        f"VLP-16 ray casting ({rays} rays per sweep, {SWEEPS} sweeps)",
        ["world", "faces", "build", "rays/s", "per sweep", "sweep / 100 ms", "vs plain box"],
        rows,
    )


def mission_time(config: MissionConfig, folder: Path) -> tuple[float, int, int, float]:
    """Simulate and write one mission; return wall seconds, scans, bytes of bag, simulated seconds."""
    world, build = timed(procedural_tunnels, config.tunnels, config.seed)
    mission, plan = timed(simulate_mission, config, world)
    counts, write = timed(write_mission, mission, folder)
    scans = sum(n for topic, n in counts.items() if topic.endswith("/points"))
    size = sum(p.stat().st_size for p in (folder / "bag").iterdir())
    return build + plan + write, scans, size, mission.end_s - mission.start_s


def missions(quick: bool) -> None:
    """Print the mission table."""
    rows = []
    runs = [("keyed scans", MissionConfig(duration_s=300.0 if quick else 900.0), 1.0)]
    if not quick:
        runs.append(
            (
                "full rate (90 s, scaled)",
                MissionConfig(duration_s=90.0, start_interval_s=10.0, full_rate=True),
                10.0,
            )
        )
    for name, config, scale in runs:
        folder = Path(tempfile.mkdtemp(prefix="openlamp-bench-"))
        try:
            seconds, scans, size, span = mission_time(config, folder / "mission")
        finally:
            shutil.rmtree(folder, ignore_errors=True)
        rows.append(
            [
                name,
                f"{config.robots} x {config.duration_s * scale / 60:.0f} min",
                f"{scans * scale:,.0f}",
                f"{size * scale / 1e9:.1f} GB",
                f"{seconds * scale:.1f} s",
                f"{span / seconds:.1f}",
                f"{seconds * scale / 60.0:.2f}" if scale == 1.0 and not quick else "-",
            ]
        )
    table(
        "missions simulated and written (bag + ground truth)",
        ["mission", "robots x length", "sweeps", "bag", "wall time", "sim s / wall s", "vs 60 s target"],
        rows,
    )


if __name__ == "__main__":
    main()
    missions("--quick" in sys.argv)
