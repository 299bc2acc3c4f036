"""Simulator benchmark: building a procedural tunnel world and ray-casting VLP-16 sweeps in it.

Prints the world's build time and size, the ray-casting throughput in rays per second, and the time
of one sweep as a ratio to the lidar's own period (10 Hz): below 1 means faster than real time, per
robot. The baseline is measured in the same run: a sweep inside a plain box of the same size.

Run: .venv/bin/python benchmarks/simulate.py
"""

from __future__ import annotations

import numpy as np
import trimesh

from common import table, timed
from openlamp.sim.lidar import LidarConfig, beam_directions, simulate_scan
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


if __name__ == "__main__":
    main()
