"""Place-recognition benchmark: descriptor build time, and index queries at 1k, 10k and 50k stored.

Table 1 times ``scan_descriptor`` per scan, on simulated keyed scans (about 3000 points, what the
base station holds), whole simulated VLP-16 sweeps, and the real scans of ../shared/data/scans when
they are there (69k and 124k points). The baseline, run on the same scans, is ``filter_scan``: the
cost the robot already pays for every keyed scan.

Table 2 times ``DescriptorIndex.query`` (a k-d tree over the keys, then the full comparison of the
``candidates`` nearest) against a brute-force scan of every stored key followed by the same full
comparison, in the same run, with 1k, 10k and 50k stored descriptors. The stored descriptors are
synthetic, made from 300 real ones of simulated tunnels (turned, with noise on every value), so that
the keys cluster as real places do; a second set of uniformly random descriptors shows the k-d
tree's worst case (keys spread evenly over 20 dimensions). "same answers" compares the two searches'
best distance (within float16 rounding). Adding, the first query that builds the trees, and the key
search alone (brute force against one k-d tree over the same keys, without the full comparison
that both searches share) are timed too.

Run: .venv/bin/python benchmarks/descriptors.py [--quick]   (--quick: 1k and 10k stored, fewer runs)
"""

from __future__ import annotations

import sys
import time

import numpy as np
from scipy.spatial import cKDTree

from common import DATA, table, timed
from openlamp.frontend.scan_filter import filter_scan
from openlamp.io.pointcloud import read_ply, xyz
from openlamp.loop_closure.descriptors import (
    DescriptorConfig,
    DescriptorIndex,
    ScanDescriptor,
    descriptor_distances,
    scan_descriptor,
)
from openlamp.sim.lidar import LidarConfig, simulate_scan
from openlamp.sim.routes import RouteConfig, plan_routes, route_trajectory
from openlamp.sim.world import TunnelConfig, procedural_tunnels

CONFIG = DescriptorConfig()


def simulated_sweeps(count: int) -> list[np.ndarray]:
    """Full VLP-16 sweeps at ``count`` poses spread along a robot's route through a tunnel network."""
    world = procedural_tunnels(TunnelConfig(), 0)
    route = route_trajectory(
        world, plan_routes(world, 1, RouteConfig(targets_per_robot=6), 0)[0], RouteConfig()
    )
    rng = np.random.default_rng(0)
    picks = np.linspace(0, len(route) - 1, count).astype(int)
    return [simulate_scan(world, route.poses[i], LidarConfig(), rng).points.astype(float) for i in picks]


def build_times(sweeps: list[np.ndarray], repeats: int) -> None:
    """Print the descriptor's build time per scan against the keyed-scan filter's."""
    scans = [("simulated keyed scans", [filter_scan(s) for s in sweeps]), ("simulated VLP-16 sweeps", sweeps)]
    folder = DATA / "scans"
    if (folder / "target.ply").is_file():
        scans.append(("real scan target.ply", [xyz(read_ply(folder / "target.ply"))]))
    if (folder / "kitti00" / "000000.bin").is_file():
        raw = np.fromfile(folder / "kitti00" / "000000.bin", dtype=np.float32).reshape(-1, 4)
        scans.append(("KITTI 00 frame 0 (HDL-64)", [raw[:, :3].astype(float)]))
    rows = []
    for name, clouds in scans:
        runs = repeats * max(1, 20 // len(clouds))
        _, filtering = timed(
            lambda clouds=clouds, runs=runs: [filter_scan(c) for _ in range(runs) for c in clouds]
        )
        _, describing = timed(
            lambda clouds=clouds, runs=runs: [scan_descriptor(c, CONFIG) for _ in range(runs) for c in clouds]
        )
        per = runs * len(clouds)
        rows.append(
            [
                name,
                f"{np.mean([len(c) for c in clouds]):.0f}",
                f"{filtering / per * 1000:.1f} ms",
                f"{describing / per * 1000:.1f} ms",
                f"{describing / filtering:.2f}",
            ]
        )
    table(
        "scan_descriptor per scan, against filter_scan on the same scans",
        ["scans", "points", "filter_scan (baseline)", "scan_descriptor", "ratio"],
        rows,
    )


def synthetic(seeds: list[ScanDescriptor], count: int, rng: np.random.Generator) -> list[ScanDescriptor]:
    """``count`` descriptors near the seeds: turned by whole steps, every value perturbed by 10 %."""
    out = []
    for i in rng.integers(len(seeds), size=count):
        turn = int(rng.integers(CONFIG.angles))
        spectra = np.roll(seeds[i].spectra, turn, axis=0) * rng.uniform(0.9, 1.1, seeds[i].spectra.shape)
        profile = np.roll(seeds[i].profile, turn, axis=1) * rng.uniform(0.9, 1.1, seeds[i].profile.shape)
        out.append(ScanDescriptor.from_arrays(spectra, profile))
    return out


def uniform(count: int, rng: np.random.Generator) -> list[ScanDescriptor]:
    """``count`` descriptors of uniformly random values: keys spread evenly, the k-d tree's worst case."""
    shape = (CONFIG.angles, CONFIG.frequencies)
    return [
        ScanDescriptor.from_arrays(rng.random(shape), rng.random((4, 2 * CONFIG.angles)))
        for _ in range(count)
    ]


def brute_force(keys: np.ndarray, stored: list[ScanDescriptor], query: ScanDescriptor) -> float:
    """The baseline: distances to every stored key, then the same full comparison of the nearest."""
    count = CONFIG.candidates
    nearest = np.argpartition(np.linalg.norm(keys - query.key, axis=1), count)[:count]
    distances, _ = descriptor_distances(query, [stored[i] for i in nearest], CONFIG)
    return float(distances.min())


def one_size(probes: list[ScanDescriptor], stored: list[ScanDescriptor]) -> list[str]:
    """Time adding ``stored``, the first query, then every probe by the index and by brute force."""
    index = DescriptorIndex(CONFIG.model_copy(update={"max_distance": 1.0}))
    start = time.perf_counter()
    for key, descriptor in enumerate(stored):
        index.add(key, descriptor, "alpha" if key % 2 else "beta")
    adding = time.perf_counter() - start
    _, first = timed(index.query, probes[0])  # builds the k-d trees
    answers, tree = timed(lambda: [index.query(q) for q in probes])
    keys = np.stack([d.key for d in stored])
    baseline, brute = timed(lambda: [brute_force(keys, stored, q) for q in probes])
    # The key search alone, without the full comparison both share: all keys against one k-d tree.
    count, tree_keys = CONFIG.candidates, cKDTree(keys)
    _, brute_keys = timed(
        lambda: [np.argpartition(np.linalg.norm(keys - q.key, axis=1), count)[:count] for q in probes]
    )
    _, tree_only = timed(lambda: [tree_keys.query(q.key, k=count) for q in probes])
    # Near-copies tie: the best distance is compared (the index stores float16), not the key.
    same = sum(bool(a) and abs(a[0].distance - b) < 1e-3 for a, b in zip(answers, baseline, strict=True))
    n = len(probes)
    return [
        f"{len(stored):,}",
        f"{adding / len(stored) * 1e6:.1f} us",
        f"{first * 1000:.1f} ms",
        f"{brute / n * 1000:.2f} ms",
        f"{tree / n * 1000:.2f} ms",
        f"{brute / tree:.1f}",
        f"{brute_keys / n * 1000:.2f} / {tree_only / n * 1000:.2f} ms ({brute_keys / tree_only:.0f}x)",
        f"{same}/{n}",
    ]


def query_times(seeds: list[ScanDescriptor], sizes: list[int], queries: int) -> None:
    """Print the index's query time against brute force, for each stored count and both data sets."""
    rng = np.random.default_rng(1)
    rows = []
    for kind in ("from tunnel scans", "uniform random"):
        count = max(sizes) + queries
        pool = synthetic(seeds, count, rng) if kind == "from tunnel scans" else uniform(count, rng)
        rows += [[kind, *one_size(pool[:queries], pool[queries : queries + size])] for size in sizes]
    table(
        f"DescriptorIndex.query ({CONFIG.candidates} candidates, 2 groups) against brute force on all keys",
        [
            "stored descriptors",
            "count",
            "add, each",
            "first query (tree build)",
            "brute force (baseline)",
            "k-d tree index",
            "speed-up",
            "keys alone: brute / tree",
            "same answers",
        ],
        rows,
    )


def main(quick: bool) -> None:
    """Run both tables."""
    sweeps = simulated_sweeps(20 if quick else 300)
    build_times(sweeps[:20], 1 if quick else 3)
    seeds = [scan_descriptor(filter_scan(s), CONFIG) for s in sweeps]
    query_times(seeds, [1_000, 10_000] if quick else [1_000, 10_000, 50_000], 50 if quick else 200)


if __name__ == "__main__":
    main("--quick" in sys.argv)
