"""The loop-closure verifier on pairs with a known answer, per lidar: true revisits pass, wrong pairs do not.

For each lidar model a short mission is simulated (2 robots, 240 s, the mine or the tunnels) and
replayed through the robots as ``lamp run`` does, which keeps every keyed scan and its true pose.
From them, three kinds of pairs, each registered from a guess as the search would give it:

* **consecutive**: a robot's keyed scan and its previous one, from the odometry (the robot's own
  match reference is learnt from the first 40 of them, as the robot learns it);
* **true**: two nodes within the search radius of each other in truth (of two robots, or of one
  robot 25 nodes apart or more), from the true relative pose moved by up to ``--perturb`` metres
  and 10 degrees;
* **wrong**: two nodes more than 25 m apart, from a guess that puts them within 3 m and 15 degrees of
  each other (as a drifted estimate would).

A pair counts as landed when the registration ends within 1 m and 5 deg of the truth. For each
lidar the table gives how many true pairs each verifier accepted and how many accepted pairs had not
landed, for the verifier of the code (a reference learnt per robot) and for the absolute tests of
earlier releases (inlier ratio 0.5 at 0.3 m, RMS 0.15 m, no coarse pass). With ``../shared/data``
present the real pairs follow: KITTI 07's HDL-64E keyframes with their known poses and the
Argoverse 2 VLP-32C pair with its relative pose, from guesses ``--perturb`` metres and 15 deg off.

    .venv/bin/python benchmarks/verification.py [--lidars vlp16,os1-64|none] [--world mine|tunnels]
                                                [--perturb 2] [--seed 3] [--duration 240]
                                                [--max-range M|none] [--fixed-isolation]

``--max-range`` and ``--fixed-isolation`` filter the real scans with another crop (``none``: none)
and with the isolated-return radius fixed at 1 m (as before issue 21), to compare with the default.
"""

from __future__ import annotations

import itertools
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from common import DATA, console, option, table
from openlamp.core import lie
from openlamp.core.geometry import pose3_from_xyz_quat, pose_to_matrix
from openlamp.frontend.scan_filter import ScanFilterConfig, filter_scan
from openlamp.loop_closure.match_reference import MatchReference, MatchThresholds, thresholds
from openlamp.loop_closure.verify import GicpConfig, PreparedScan, prepare_scan, register_consecutive, verify
from openlamp.runtime.replay import replay_robots
from openlamp.sim.lidar import LIDAR_MODELS, lidar_model
from openlamp.sim.mission import MissionConfig, simulate_mission
from openlamp.sim.world_loader import find_mine, load_world

OLD = GicpConfig(
    inlier_m=0.3,
    min_inlier_ratio=0.5,
    max_rms_m=0.15,
    min_overlap_share=1e-3,
    residual_margin=1.0,
    coarse_correspondence_m=None,
)
"""The absolute tests of earlier releases, the new ones made as loose as they go."""


@dataclass(frozen=True)
class Pair:
    """Scan ``source`` to register onto scan ``target`` from ``guess``; ``truth`` is T_target_source."""

    kind: str
    target: int
    source: int
    guess: np.ndarray
    truth: np.ndarray


def _perturbed(T: np.ndarray, rng: np.random.Generator, metres: float, degrees: float) -> np.ndarray:
    P = np.eye(4)
    P[:3, :3] = Rotation.from_euler("z", rng.uniform(-degrees, degrees), degrees=True).as_matrix()
    direction = rng.normal(size=3) * [1.0, 1.0, 0.2]
    P[:3, 3] = direction / np.linalg.norm(direction) * rng.uniform(0.0, metres)
    return T @ P


def _landed(T: np.ndarray, truth: np.ndarray) -> bool:
    E = np.linalg.inv(truth) @ T
    angle = np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1.0, 1.0)))
    return bool(np.linalg.norm(E[:3, 3]) < 1.0 and angle < 5.0)


def mission_pairs(
    lidar: str, world: str, seed: int, duration: float, perturb: float
) -> tuple[list[np.ndarray], list[Pair]]:
    """Keyed scans of a short simulated mission and its pairs of the three kinds."""
    config = MissionConfig(world=world, robots=2, duration_s=duration, seed=seed, lidar=lidar_model(lidar))
    mission = simulate_mission(config, load_world(world, config.tunnels, seed))
    nodes, _ = replay_robots(mission.messages())
    scans, robots, truths, odometry = [], [], [], []
    for name, node in nodes.items():
        route = mission.robots[name].trajectory
        for key, stamp, T_odom in node.node_poses():
            scans.append(np.asarray(node.scans.points(key), dtype=np.float64))
            robots.append(name)
            truths.append(lie.interpolate(route.stamps, route.poses, np.array([stamp]))[0])
            odometry.append(T_odom)
    rng = np.random.default_rng(0)
    pairs = [
        Pair("consecutive", i, i + 1, np.linalg.inv(odometry[i]) @ odometry[i + 1], np.eye(4))
        for i in range(len(scans) - 1)
        if robots[i] == robots[i + 1] and i % 3 == 0
    ]
    positions = np.array([T[:3, 3] for T in truths])
    apart = np.linalg.norm(positions[:, None] - positions[None], axis=2)
    near = [
        (i, j)
        for i, j in itertools.combinations(range(len(scans)), 2)
        if apart[i, j] < 7.5 and (robots[i] != robots[j] or j - i > 25)
    ]
    far = [(i, j) for i, j in itertools.combinations(range(len(scans)), 2) if apart[i, j] > 25.0]
    for kind, chosen in (("true", near), ("wrong", far)):
        for k in rng.permutation(len(chosen))[:60]:
            i, j = chosen[k]
            truth = np.linalg.inv(truths[i]) @ truths[j]
            if kind == "true":
                guess = _perturbed(truth, rng, perturb, 10.0)
            else:
                together = np.eye(4)
                together[:3, :3] = truth[:3, :3]
                guess = _perturbed(together, rng, 3.0, 15.0)
            pairs.append(Pair(kind, i, j, guess, truth))
    return scans, pairs


def score(
    prepared: Callable[[int], PreparedScan], pairs: list[Pair], config: GicpConfig, limits: MatchThresholds
) -> dict[str, tuple[int, int, int]]:
    """Per kind: (pairs, accepted, accepted but not landed)."""
    out: dict[str, tuple[int, int, int]] = {}
    for kind in ("true", "wrong"):
        chosen = [p for p in pairs if p.kind == kind]
        verdicts = [
            verify(prepared(p.target), prepared(p.source), p.guess, config, 1.0, limits) for p in chosen
        ]
        accepted = [(v, p) for v, p in zip(verdicts, chosen, strict=True) if v.accepted]
        off = sum(1 for v, p in accepted if not _landed(v.T_target_source, p.truth))
        out[kind] = (len(chosen), len(accepted), off)
    return out


def learnt(prepared: Callable[[int], PreparedScan], pairs: list[Pair], config: GicpConfig) -> MatchThresholds:
    """The thresholds of a match reference learnt from the consecutive pairs."""
    reference = MatchReference()
    for pair in pairs:
        found = register_consecutive(prepared(pair.target), prepared(pair.source), pair.guess, config)
        if found is not None:
            reference.add(found[1])
    return thresholds([reference], config.min_overlap_share, config.residual_margin)


def _cell(counts: tuple[int, int, int]) -> str:
    n, accepted, off = counts
    return f"{accepted}/{n}" + (f" ({off} off)" if off else "")


def _row(name: str, scans: list[np.ndarray], pairs: list[Pair], points: float) -> list[str]:
    config = GicpConfig()
    cache: dict[int, PreparedScan] = {}

    def prepared(i: int) -> PreparedScan:
        if i not in cache:
            cache[i] = prepare_scan(scans[i], config)
        return cache[i]

    consecutive = [p for p in pairs if p.kind == "consecutive"]
    limits = learnt(prepared, consecutive[:40], config)
    new = score(prepared, pairs, config, limits)
    old = score(prepared, pairs, OLD, limits)
    spacing = float(np.median([prepared(p.target).spacing_m for p in consecutive[:40]]))
    return [
        name,
        f"{points:,.0f}",
        f"{spacing:.2f} m",
        f"{limits.min_overlap:.2f} / {limits.max_residual:.2f}",
        _cell(new["true"]),
        _cell(new["wrong"]),
        _cell(old["true"]),
        _cell(old["wrong"]),
    ]


def _pose(fields: list[str]) -> np.ndarray:
    """The 4x4 pose of ``x y z qx qy qz qw`` (graph.txt's order)."""
    x, y, z, qx, qy, qz, qw = map(float, fields)
    return pose_to_matrix(pose3_from_xyz_quat([x, y, z, qw, qx, qy, qz]))


def real_pairs(
    perturb: float, scan_filter: ScanFilterConfig | None = None
) -> list[tuple[str, list[np.ndarray], list[Pair]]]:
    """KITTI 07 keyframes and the Argoverse pair as (name, scans, pairs), when the shared data is there,
    each scan filtered as a robot filters its keyed scans (by ``scan_filter``: the default's if None)."""
    folder = DATA / "real_sensors"
    if not folder.is_dir():
        return []
    rng = np.random.default_rng(0)
    kitti = folder / "kitti07_keyframes"
    poses = {
        int(f[0][1:]): _pose(f[1:8])
        for f in (line.split() for line in (kitti / "graph.txt").read_text().splitlines())
        if f and f[0].startswith("v")
    }
    keys = sorted(poses)
    cars = [
        np.fromfile(kitti / f"{k:06d}.bin", dtype=np.float32).reshape(-1, 3).astype(np.float64) for k in keys
    ]
    argo = folder / "argoverse2_pair"
    argo_scans = [np.load(f)[:, :3].astype(np.float64) for f in sorted(argo.glob("*.npy"))]
    sets = [
        ("kitti07 (HDL-64E)", cars, [poses[k] for k in keys], 6),
        ("argoverse2 (VLP-32C)", argo_scans, [np.eye(4), np.loadtxt(argo / "T_first_second.txt")], 20),
    ]
    out = []
    for name, scans, known, repeats in sets:
        pairs: list[Pair] = []
        for i, j in itertools.combinations(range(len(scans)), 2):
            truth = np.linalg.inv(known[i]) @ known[j]
            if j == i + 1:
                pairs += [Pair("consecutive", i, j, truth, truth)] * 3
            if np.linalg.norm(truth[:3, 3]) > 15.0:
                continue
            for _ in range(repeats):
                pairs.append(Pair("true", i, j, _perturbed(truth, rng, perturb, 15.0), truth))
                turned = truth.copy()
                turned[:3, :3] = (
                    turned[:3, :3] @ Rotation.from_euler("z", rng.uniform(90, 270), degrees=True).as_matrix()
                )
                pairs.append(Pair("wrong", i, j, _perturbed(turned, rng, 3.0, 15.0), truth))
        out.append((name, [filter_scan(s, scan_filter) for s in scans], pairs))
    return out


def main(argv: list[str]) -> None:
    """Build the pairs of every lidar (and the real ones), verify them both ways, print one table."""
    world = option(argv, "--world", "mine" if find_mine() is not None else "tunnels")
    lidars = [n for n in option(argv, "--lidars", ",".join(LIDAR_MODELS)).split(",") if n not in ("", "none")]
    perturb = float(option(argv, "--perturb", "2"))
    crop = option(argv, "--max-range", "")
    fields: dict[str, float | None] = {}
    if crop:
        fields["max_range_m"] = None if crop == "none" else float(crop)
    if "--fixed-isolation" in argv:
        fields["outlier_spacings"] = None
    scan_filter = ScanFilterConfig(**fields)
    seed = int(option(argv, "--seed", "3"))
    duration = float(option(argv, "--duration", "240"))
    started = time.perf_counter()
    rows = []
    for lidar in lidars:
        scans, pairs = mission_pairs(lidar, world, seed, duration, perturb)
        rows.append(_row(f"{lidar} ({world})", scans, pairs, float(np.mean([len(s) for s in scans]))))
        console.print(f"{lidar}: done ({time.perf_counter() - started:.0f} s)")
    for name, scans, pairs in real_pairs(perturb, scan_filter):
        rows.append(_row(name, scans, pairs, float(np.mean([len(s) for s in scans]))))
    table(
        f"loop-closure verification: true pairs from guesses {perturb:g} m off, wrong ones within 3 m",
        [
            "scans",
            "points/keyed scan",
            "spacing",
            "overlap / residual to reach",
            "true accepted",
            "wrong accepted",
            "true (old tests)",
            "wrong (old tests)",
        ],
        rows,
    )
    console.print(
        "'off': accepted but more than 1 m or 5 deg from the truth. Old tests: inlier ratio 0.5 at 0.3 m, "
        f"RMS 0.15 m, no coarse pass. {time.perf_counter() - started:.0f} s."
    )


if __name__ == "__main__":
    main(sys.argv[1:])
