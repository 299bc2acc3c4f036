"""Voxel map benchmark: the incremental update after a loop closure against a rebuild from scratch.

Maps of 1k, 5k and 20k nodes: synthetic keyed scans of 2000 points on the walls of a rough tunnel
that follows a random walk (one node per metre, points within 15 m of the node, two robots, the
second one driving on from where the first stopped). A loop closure then moves the last 10 % of the
nodes (a correction growing to about 1 m and 1 deg along them) and jitters every other node by about a
millimetre, below the thresholds; three such loop closures are applied one after the other.

Table 1 times ``VoxelMap.update`` (median and slowest of the three loop closures; the slowest one
may include the voxel hash growing) against the baseline measured in the same run: ``render_full``
of every node at the same poses (the faster of two runs), what LAMP did after every update. It also
times an update in which no node moved more than a few millimetres (the fixed cost of checking the
poses), and checks that the incremental map equals the rebuild. Table 2 is the memory per node,
against the node's raw points, and the cost of publishing: the whole map (``points``) or only the
voxels an update touched (``voxels``). Times are CPU seconds of this process (see ``timed``).

Run: .venv/bin/python benchmarks/map.py [--quick]   (--quick: 1k and 5k nodes only)
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from common import table
from openlamp.mapping.voxel_map import MapUpdate, VoxelMap, VoxelMapConfig, render_full

T = TypeVar("T")
POINTS_PER_SCAN = 2000
REACH_M = 15.0
RADIUS_M = 2.0
LOOP_CLOSURES = 3
MOVED_SHARE = 0.10


def timed(fn: Callable[..., T], *args: Any) -> tuple[T, float]:
    """Return ``fn(*args)`` and the CPU seconds this process spent on it.

    CPU time, not wall time: the machine may be shared, and other jobs would skew the ratios. numpy
    runs every step here on one thread, so on an idle machine the two are the same.
    """
    start = time.process_time()
    out = fn(*args)
    return out, time.process_time() - start


def _yaw(angle: np.ndarray) -> np.ndarray:
    """Rotations about z, one per angle, shape (n, 3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros((angle.size, 3, 3))
    out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1], out[:, 2, 2] = c, -s, s, c, 1.0
    return out


def tunnel_walk(nodes: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Node positions one metre apart along a smooth random walk, and the heading at each."""
    heading = np.cumsum(rng.normal(0.0, 0.06, nodes))
    steps = np.stack([np.cos(heading), np.sin(heading), rng.normal(0.0, 0.01, nodes)], axis=1)
    return np.cumsum(steps, axis=0), heading


def keyed_scan(i: int, centres: np.ndarray, heading: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Points on the tunnel wall near node ``i``, in the node's base frame (float32, like a PointCloud2)."""
    # Lidar returns are denser near the sensor: offsets along the tunnel concentrate around the node.
    s = np.clip(
        i + np.clip(rng.normal(0.0, REACH_M / 2.5, POINTS_PER_SCAN), -REACH_M, REACH_M), 0, len(centres) - 1
    )
    j = np.minimum(np.floor(s).astype(int), len(centres) - 2)
    frac = (s - j)[:, None]
    centre = centres[j] * (1 - frac) + centres[j + 1] * frac
    along = heading[j] * (1 - frac[:, 0]) + heading[j + 1] * frac[:, 0]
    theta = rng.uniform(0.0, 2 * np.pi, POINTS_PER_SCAN)
    # The wall's roughness is a function of where it is, so that every node sees the same wall.
    radius = RADIUS_M + 0.15 * np.sin(3 * theta + 0.7 * s) + rng.normal(0.0, 0.01, POINTS_PER_SCAN)
    side = np.stack([-np.sin(along), np.cos(along), np.zeros_like(along)], axis=1)
    world = centre + radius[:, None] * (np.cos(theta)[:, None] * side + np.sin(theta)[:, None] * [0, 0, 1])
    rotation = _yaw(np.array([heading[i]]))[0]
    return ((world - centres[i]) @ rotation).astype(np.float32)


def initial_poses(centres: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """The nodes' poses T_world_base, shape (n, 4, 4)."""
    poses = np.tile(np.eye(4), (len(centres), 1, 1))
    poses[:, :3, :3] = _yaw(heading)
    poses[:, :3, 3] = centres
    return poses


def loop_closure(poses: np.ndarray, strength: float, rng: np.random.Generator) -> np.ndarray:
    """New poses: the last MOVED_SHARE of nodes corrected by up to ``strength`` m and deg, others jittered."""
    n = len(poses)
    first = int(n * (1 - MOVED_SHARE))
    # From a fifth of the correction at the first moved node to all of it at the last.
    moved = np.arange(n) >= first
    ramp = np.where(moved, 0.2 + 0.8 * (np.arange(n) - first) / max(n - first - 1, 1), 0.0)
    pivot = poses[first, :3, 3]
    turn = _yaw(np.radians(strength * ramp))
    out = poses.copy()
    out[:, :3, :3] = turn @ poses[:, :3, :3]
    out[:, :3, 3] = np.einsum("nij,nj->ni", turn, poses[:, :3, 3] - pivot) + pivot
    out[:, :3, 3] += ramp[:, None] * strength * np.array([0.8, -0.5, 0.1])
    # Everyone else moves by about a millimetre and a hundredth of a degree: below the thresholds.
    still = ~moved
    out[still, :3, 3] += rng.normal(0.0, 0.001, (int(still.sum()), 3))
    out[still, :3, :3] = _yaw(rng.normal(0.0, np.radians(0.01), int(still.sum()))) @ out[still, :3, :3]
    return out


def run(nodes: int, rows_time: list[list[str]], rows_memory: list[list[str]]) -> None:
    """Build one map, apply the loop closures, and add its rows to both tables."""
    rng = np.random.default_rng(nodes)
    centres, heading = tunnel_walk(nodes, rng)
    poses = initial_poses(centres, heading)
    robots = ["alpha" if i < nodes // 2 else "bravo" for i in range(nodes)]
    scans = {i: (robots[i], keyed_scan(i, centres, heading, rng)) for i in range(nodes)}
    config = VoxelMapConfig()
    voxel_map = VoxelMap(config)

    def build() -> None:
        for i, (robot, points) in scans.items():
            voxel_map.insert(i, robot, points, poses[i])

    _, build_s = timed(build)
    update_s: list[float] = []
    last: MapUpdate | None = None
    for _ in range(LOOP_CLOSURES):
        poses = loop_closure(poses, 1.0, rng)
        last, seconds = timed(voxel_map.update, {i: poses[i] for i in range(nodes)})
        update_s.append(seconds)
    assert last is not None
    # Nothing but millimetres: what an update costs when no node needs re-rendering.
    still = loop_closure(poses, 0.0, rng)
    idle, idle_s = timed(voxel_map.update, {i: still[i] for i in range(nodes)})
    rendered = {i: voxel_map.rendered_pose(i) for i in range(nodes)}
    # The faster of two rebuilds: in a VM the first touch of fresh memory is slow, and the rebuild
    # allocates hundreds of MB that the incremental map never does.
    (full_xyz, full_owner, full_robots), full_s = timed(render_full, scans, rendered, config)
    full_s = min(full_s, timed(render_full, scans, rendered, config)[1])
    (xyz, owner, names), points_s = timed(voxel_map.points)
    same = (
        xyz.shape == full_xyz.shape
        and float(np.abs(xyz - full_xyz).max()) < 1e-6
        and [names[r] for r in owner] == [full_robots[r] for r in full_owner]
    )
    _, touched_s = timed(voxel_map.voxels, last.voxels_touched)
    median = float(np.median(update_s))
    rows_time.append(
        [
            f"{nodes:,}",
            f"{nodes * POINTS_PER_SCAN / 1e6:.0f} M",
            f"{len(voxel_map) / 1e6:.2f} M",
            f"{build_s / nodes * 1000:.2f} ms",
            f"{full_s:.2f} s",
            f"{median:.3f} s",
            f"{max(update_s):.3f} s",
            f"{full_s / median:.1f}",
            f"{idle_s * 1000:.0f} ms ({idle.rendered})",
            f"{last.rendered:,} / {nodes:,}",
            f"{last.voxels_touched.size / 1e3:.0f} k",
            "yes" if same else "NO",
        ]
    )
    memory = voxel_map.memory_bytes() / nodes
    raw = POINTS_PER_SCAN * 3 * 4
    rows_memory.append(
        [
            f"{nodes:,}",
            f"{memory / 1024:.1f} KiB",
            f"{raw / 1024:.1f} KiB",
            f"{memory / raw:.2f}",
            f"{memory * 50_000 / 2**30:.1f} GiB",
            f"{points_s * 1000:.0f} ms",
            f"{touched_s * 1000:.0f} ms",
            f"{points_s / touched_s:.1f}",
        ]
    )


def main(quick: bool) -> None:
    """Print both tables."""
    sizes = [1_000, 5_000] if quick else [1_000, 5_000, 20_000]
    rows_time: list[list[str]] = []
    rows_memory: list[list[str]] = []
    for nodes in sizes:
        run(nodes, rows_time, rows_memory)
    table(
        f"VoxelMap.update after a loop closure moving {MOVED_SHARE:.0%} of the nodes "
        f"({LOOP_CLOSURES} loop closures) vs render_full of every node (LAMP's rebuild), "
        f"{POINTS_PER_SCAN} points per keyed scan, 0.2 m voxels",
        [
            "nodes",
            "points",
            "voxels",
            "insert per node",
            "render_full",
            "update (median)",
            "update (slowest)",
            "render_full / update",
            "update, none moved (re-rendered)",
            "re-rendered",
            "voxels touched",
            "same as render_full",
        ],
        rows_time,
    )
    table(
        "memory per node, and publishing the map: all of it (points) or the voxels one update touched",
        [
            "nodes",
            "map memory per node",
            "raw points per node",
            "ratio",
            "x 50 000 nodes (extrapolated)",
            "points()",
            "voxels(touched)",
            "points / voxels(touched)",
        ],
        rows_memory,
    )


if __name__ == "__main__":
    main("--quick" in sys.argv)
