"""Multi-robot benchmark: the thesis' three experiments, and a mission only the descriptor search can fuse.

Each experiment is a simulated mission replayed through the robots and the base station
(``replay_mission``). One replay gives three estimates of every robot, the rows of its table:

- odometry: the fused odometry in the gate's frame, no loop closure (``odometry_trajectory``);
- robot graph: the robot's own graph with its single-robot loop closures (``node_trajectory``);
- base station: every robot's graph fused, with inter-robot (and intra-robot) loop closures.

Columns. ATE: RMS position error of each robot against its ground truth, no alignment (the map
frame is the world frame: the gate calibration put it there), and in parentheses after the best
rigid (SE3) alignment, which scores the shape of the estimate and not its frame. Misalignment: for
every pair of pose nodes of two different robots whose true positions lie within MEET_M of each
other, the error of the estimated relative translation (p_b - p_a, world axes) against the true
one; the RMS over all such pairs, and how many pairs. It is what an operator sees as a doubled wall
in the fused map.
Artifacts: the reports scored one to one against the true artifacts of the same class within 5 m
(DARPA's radius; ``eval.truth_scores.score_artifacts``): mean error of the matches, and matches / the
true artifacts a camera ever saw (``Mission.sightings``) of all placed. Without a base station each
robot reports its own artifacts; the two robots' reports are scored together (so the better of two
reports of one artifact counts). Odometry-only artifacts are the robot's own landmark sightings
placed by the odometry at each sighting's node and associated as the robot would
(``mapping.artifact_table``). Loop closures: accepted (after the robust back-end's
latest verdict) / verified, inter-robot by proposer, and the accepted ones that are false against
the truth (off by more than 1 m or 5 deg): how many join two robots, and how many join a node that
lies in the featureless entrance corridor (where a registration can slide along the walls).

Experiments (two robots each, seed 1; missions of 600 s, the large one 900 s; ``--quick``: 240 s
and 420 s):

1. The same route driven twice (``RouteConfig(shared=True)``, bravo leaving 60 s after alpha), bravo's
   gate calibration 8 deg off in yaw (``GateConfig.yaw_offsets_deg``): the thesis' two runs
   stitched into one map.
2. Two robots on different routes.
3. A large mission: a bigger tunnel network (6 x 4 junctions instead of 4 x 3) and a longer mission.
4. A calibration so wrong that the radius search cannot close a loop between the robots: bravo
   35 deg and 5 m off (beyond the verifier's 30 deg correction limit, so every radius candidate's
   guess fails), replayed twice: the base's descriptor search off (``BaseConfig(descriptors=None)``)
   and on. Table 4 has one row per base station; both share the robots' rows.

The total station and the UWB beacons are off unless ``--survey`` is given: the thesis' experiments
had neither, and the total station's fixes in the entrance would correct the calibration offsets
before any loop closure.

Run: .venv/bin/python benchmarks/multirobot.py [--quick] [--survey] [--only 1,4] [robot options]
                                             [--second-opinion M|none]
  robot options (``common.robot_config``): --odometry-sigma-scale S, --odometry-rotation-sigma-scale R,
  --max-closure-sigma M, --settle; without them the robots run with lamp run's defaults.
  ``--second-opinion`` sets every base station's second opinion (``common.base_config``).
"""

from __future__ import annotations

import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from common import base_config as common_base_config
from common import console, describe_base_config, describe_robot_config, table
from common import robot_config as common_robot_config
from openlamp.core import lie
from openlamp.core.geometry import FloatArray, pose_from_matrix, pose_to_matrix
from openlamp.core.graph import PoseGraph
from openlamp.core.keys import key_prefix
from openlamp.core.records import Trajectory
from openlamp.eval.metrics import ate
from openlamp.eval.truth_scores import ClosureError, closure_errors, score_artifacts, truth_at
from openlamp.mapping.artifact_table import artifacts, associate, landmark_estimates
from openlamp.nodes.base_station import BaseStationLamp
from openlamp.nodes.config import BaseConfig, RobotConfig
from openlamp.nodes.robot import RobotLamp
from openlamp.runtime.replay import MissionReplay, replay_mission
from openlamp.sim.instruments import GateConfig, TotalStationConfig
from openlamp.sim.mission import Mission, MissionConfig, simulate_mission
from openlamp.sim.routes import RouteConfig
from openlamp.sim.uwb import UwbConfig
from openlamp.sim.world import TunnelConfig, World, near_featureless, procedural_tunnels

MEET_M = 3.0
"""Two robots' nodes whose true positions are this close see the same place: their relative error is
the maps' misalignment."""
CALIBRATION_DEG = 8.0
WRONG_DEG = 35.0
WRONG_M = (3.0, -4.0, 0.0)
SEED = 1

Report = list[tuple[str, FloatArray]]
"""Artifact reports as (class, world position)."""
TruthOf = Callable[[int], Trajectory | None]
"""The ground truth of the robot a node key belongs to (None: unknown)."""


@dataclass(frozen=True)
class Experiment:
    """One mission and the base stations it is replayed with (label, settings)."""

    title: str
    config: MissionConfig
    bases: tuple[tuple[str, BaseConfig], ...] = (("base station", BaseConfig()),)


@dataclass
class Variant:
    """One row of a table: every robot's estimate, artifact reports and loop-closure counts."""

    name: str
    trajectories: dict[str, Trajectory]
    """Per robot, every pose of the estimate (for the ATE)."""
    nodes: dict[str, Trajectory]
    """Per robot, the pose nodes (for the misalignment)."""
    reports: Report
    closures: list[str] = field(default_factory=lambda: ["-", "-", "-"])
    """Inter-robot (accepted / verified by proposer), intra-robot, false accepted."""


def experiments(quick: bool, survey: bool) -> list[Experiment]:
    """The four missions, at full length or shortened for ``--quick``."""
    short, large = (240.0, 420.0) if quick else (600.0, 900.0)

    def mission(**changes: Any) -> MissionConfig:
        """Two robots, and without ``--survey`` no total station (out of everything's reach) nor beacons."""
        quiet: dict[str, Any] = {}
        if not survey:
            quiet = {
                "total_station": TotalStationConfig(max_range_m=1e-3),
                "uwb": UwbConfig(beacons_per_robot=0),
            }
        return MissionConfig(robots=2, seed=SEED, **quiet, **changes)

    wrong = GateConfig(yaw_offsets_deg=(0.0, WRONG_DEG), translation_offsets_m=((0.0, 0.0, 0.0), WRONG_M))
    return [
        Experiment(
            f"1. the same route driven twice, bravo's gate calibration {CALIBRATION_DEG:.0f} deg off in yaw",
            mission(
                duration_s=short,
                start_interval_s=60.0,
                route=RouteConfig(shared=True),
                gate=GateConfig(yaw_offsets_deg=(0.0, CALIBRATION_DEG)),
            ),
        ),
        Experiment("2. two robots on different routes", mission(duration_s=short)),
        Experiment(
            "3. a large two-robot mission (6 x 4 junctions)",
            mission(duration_s=large, tunnels=TunnelConfig(grid=(6, 4))),
        ),
        Experiment(
            f"4. bravo's calibration {WRONG_DEG:.0f} deg and {np.linalg.norm(WRONG_M):.0f} m off: "
            "the radius search cannot close a loop between the robots",
            mission(duration_s=short, gate=wrong),
            (
                ("base station, radius search only", BaseConfig(descriptors=None)),
                ("base station, radius + descriptor search", BaseConfig()),
            ),
        ),
    ]


# ------------------------------------------------------------------------------------------ metrics
def misalignment(nodes: dict[str, Trajectory], truth: dict[str, Trajectory]) -> tuple[float, int]:
    """RMS relative-translation error of two robots' node pairs within MEET_M (truth), and the pair count."""
    names = sorted(nodes)
    true = {n: truth_at(truth[n], nodes[n].stamps)[:, :3, 3] for n in names}
    errors: list[FloatArray] = []
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            ok_a, ok_b = np.isfinite(true[a]).all(axis=1), np.isfinite(true[b]).all(axis=1)
            pa, pb = true[a][ok_a], true[b][ok_b]
            ea, eb = nodes[a].positions[ok_a], nodes[b].positions[ok_b]
            if not len(pa) or not len(pb):
                continue
            pairs = cKDTree(pa).query_ball_tree(cKDTree(pb), MEET_M)
            ia = np.repeat(np.arange(len(pa)), [len(p) for p in pairs])
            ib = np.fromiter((j for p in pairs for j in p), dtype=np.intp, count=len(ia))
            errors.append(np.linalg.norm((eb[ib] - ea[ia]) - (pb[ib] - pa[ia]), axis=1))
    every = np.concatenate(errors) if errors else np.zeros(0)
    return (float(np.sqrt(np.mean(every**2))) if len(every) else float("nan")), len(every)


def odometry_nodes(robot: RobotLamp) -> Trajectory:
    """The robot's pose nodes placed by its fused odometry alone (no loop closure)."""
    stamps, _ = robot.node_trajectory()
    odom_stamps, odom_poses = robot.odometry_trajectory()
    return Trajectory(stamps, lie.interpolate(odom_stamps, odom_poses, stamps))


def odometry_reports(robot: RobotLamp, nodes: Trajectory) -> Report:
    """The robot's artifacts with every sighting placed by the odometry, associated as the robot would."""
    graph = robot.graph.with_information(lambda info: info)  # a copy whose estimates we may change
    keys = robot.node_keys()
    graph.update_estimates({k: pose_from_matrix(T) for k, T in zip(keys, nodes.poses, strict=True)})
    estimates = landmark_estimates(graph, (), lambda _: robot.robot.name)
    aliases = associate(estimates, robot.config.association)
    found = artifacts(graph, aliases, estimates, robot.config.artifact_min_observations)
    return [(a.label, a.position) for a in found]


def _closure_truth(graph: PoseGraph, edge_ids: Sequence[int], truth_of: TruthOf) -> list[ClosureError | None]:
    """True error of the loop-closure edges ``edge_ids`` of ``graph``."""
    items = []
    for edge_id in edge_ids:
        edge = graph.edge(edge_id)
        items.append((edge.keys[0], edge.keys[1], pose_to_matrix(edge.measurement)))  # type: ignore[arg-type]
    return closure_errors(items, lambda k: float(graph.node(k).stamp or 0.0), truth_of)


def _always(trajectory: Trajectory) -> TruthOf:
    """The truth lookup of a one-robot graph: every key is that robot's."""
    return lambda _: trajectory


def _false(errors: Sequence[ClosureError | None]) -> list[bool]:
    """Which closures are false against the truth (off by more than 1 m or 5 deg)."""
    return [e is not None and e.is_false() for e in errors]


def _in_corridor(graph: PoseGraph, edge_ids: Sequence[int], truth_of: TruthOf, world: World) -> list[bool]:
    """Which closure edges join a node that truly lies in a featureless corridor (where lidar slides)."""
    out = []
    for edge_id in edge_ids:
        xy = []
        for key in graph.edge(edge_id).keys:
            truth = truth_of(key)
            if truth is not None:
                xy.append(truth_at(truth, np.array([graph.node(key).stamp or 0.0]))[0, :2, 3])
        out.append(bool(len(xy) and near_featureless(np.array(xy), world.segments).any()))
    return out


def robot_closures(robots: dict[str, RobotLamp], truth: dict[str, Trajectory], world: World) -> list[str]:
    """Loop-closure cells of the robot-graph row: none between robots; each robot's own; false ones."""
    own, false, corridor = [], 0, 0
    for name, robot in robots.items():
        accepted = [r for r in robot.loop_closures if r.accepted and r.edge_id is not None]
        own.append(f"{name[0]} {len(accepted)}/{len(robot.loop_closures)}")
        ids = [r.edge_id for r in accepted if r.edge_id is not None]
        wrong = _false(_closure_truth(robot.graph, ids, _always(truth[name])))
        inside = _in_corridor(robot.graph, ids, _always(truth[name]), world)
        false += sum(wrong)
        corridor += sum(w and c for w, c in zip(wrong, inside, strict=True))
    return ["-", ", ".join(own), f"{false} (0 inter, {corridor} in corridor)"]


def base_closures(base: BaseStationLamp, truth: dict[str, Trajectory], world: World) -> list[str]:
    """Loop-closure cells of a base-station row: inter-robot by proposer, intra-robot, false ones."""
    verified: Counter[str] = Counter()
    accepted: Counter[str] = Counter()
    intra = [0, 0]
    for record in base.closures:
        if record.kind == "inter":
            verified[record.proposed_by] += 1
            accepted[record.proposed_by] += record.accepted
        else:
            intra[0] += record.accepted
            intra[1] += 1
    inter = ", ".join(f"{how.split(':')[-1]} {accepted[how]}/{verified[how]}" for how in sorted(verified))
    ids = [r.edge_id for r in base.closures if r.accepted and r.edge_id is not None]

    def truth_of(key: int) -> Trajectory | None:
        """The ground truth of the robot a key belongs to."""
        return truth.get(base.robot_names.get(key_prefix(key), ""))

    wrong = _false(_closure_truth(base.graph, ids, truth_of))
    inside = _in_corridor(base.graph, ids, truth_of, world)
    kinds = [r.kind for r in base.closures if r.accepted and r.edge_id is not None]
    false_inter = sum(w for w, k in zip(wrong, kinds, strict=True) if k == "inter")
    corridor = sum(w and c for w, c in zip(wrong, inside, strict=True))
    return [
        inter or "none",
        f"{intra[0]}/{intra[1]}",
        f"{sum(wrong)} ({false_inter} inter, {corridor} in corridor)",
    ]


# ------------------------------------------------------------------------------------------ running
def robot_variants(run: MissionReplay, mission: Mission) -> list[Variant]:
    """The odometry and robot-graph rows of one replay."""
    truth = {name: r.trajectory for name, r in mission.robots.items()}
    odometry = Variant("odometry (no loop closures)", {}, {}, [])
    closures = robot_closures(run.robots, truth, mission.world)
    own = Variant("robot graph (single-robot closures)", {}, {}, [], closures)
    for name, robot in run.robots.items():
        odometry.trajectories[name] = Trajectory(*robot.odometry_trajectory())
        odometry.nodes[name] = odometry_nodes(robot)
        odometry.reports += odometry_reports(robot, odometry.nodes[name])
        own.trajectories[name] = own.nodes[name] = Trajectory(*robot.node_trajectory())
        own.reports += [(a.label, a.position) for a in robot.artifact_table()]
    odometry.closures = ["-", "-", "-"]
    return [odometry, own]


def base_variant(name: str, run: MissionReplay, mission: Mission) -> Variant:
    """The base-station row of one replay."""
    base = run.base
    truth = {name: r.trajectory for name, r in mission.robots.items()}
    fused = {robot: Trajectory(*base.trajectory(robot)) for robot in base.robots()}
    reports = [(a.label, a.position) for a in base.artifacts()]
    return Variant(name, fused, fused, reports, base_closures(base, truth, mission.world))


def row(variant: Variant, truth: dict[str, Trajectory], mission: Mission) -> list[str]:
    """One table row: ATE per robot, misalignment, artifacts, loop closures."""
    cells = [variant.name]
    for name in sorted(truth):
        estimate = variant.trajectories.get(name)
        if estimate is None or len(estimate) < 2:
            cells.append("-")
            continue
        plain = ate(estimate, truth[name], align="none", max_diff_s=0.06).rmse
        aligned = ate(estimate, truth[name], align="se3", max_diff_s=0.06).rmse
        cells.append(f"{plain:.2f} ({aligned:.2f})")
    rms, pairs = misalignment(variant.nodes, truth)
    cells.append(f"{rms:.2f} ({pairs})")
    score = score_artifacts(variant.reports, [(a.cls, a.position) for a in mission.artifacts])
    cells.append(f"{score.mean_error_m:.2f}" if score.within else "-")
    seen = sum(1 for n in mission.sightings.values() if n > 0)
    cells.append(f"{score.within}/{seen} seen of {score.total} ({score.reported} reports)")
    return cells + variant.closures


def run(experiment: Experiment, robot_config: RobotConfig | None = None, argv: Sequence[str] = ()) -> None:
    """Simulate one mission, replay it with each of its base stations, print its table.

    The base options in ``argv`` (``common.base_config``) apply to every base station.
    """
    started = time.perf_counter()
    config = experiment.config
    world = procedural_tunnels(config.tunnels, config.seed)
    mission = simulate_mission(config, world)
    truth = {name: r.trajectory for name, r in mission.robots.items()}
    variants: list[Variant] = []
    notes = []
    for label, given in experiment.bases:
        base_config = common_base_config(list(argv), given)
        replay = replay_mission(mission.messages(workers=1), config=robot_config, base_config=base_config)
        if not variants:
            variants = robot_variants(replay, mission)  # the robots do not depend on the base station
        variants.append(base_variant(label, replay, mission))
        notes.append(
            f"{label}: robots {replay.robots_wall_s:.0f} s, base {replay.base_wall_s:.0f} s, "
            f"{replay.base.counters.solves} solves, {replay.base.counters.dropped_candidates} candidates "
            "dropped for the budget"
        )
    wall = time.perf_counter() - started
    travel = ", ".join(
        f"{n} {np.linalg.norm(np.diff(t.positions, axis=0), axis=1).sum():.0f} m" for n, t in truth.items()
    )
    names = sorted(truth)
    table(
        f"{experiment.title}: {mission.end_s - mission.start_s:.0f} s mission ({travel}), "
        f"seed {config.seed}; {wall:.0f} s wall",
        [
            "estimate",
            *(f"ATE {n} m (SE3-aligned)" for n in names),
            f"misalignment m (pairs < {MEET_M:.0f} m)",
            "artifact error m",
            "artifacts within 5 m",
            "inter-robot closures acc./verified",
            "intra-robot acc./verified",
            "false accepted",
        ],
        [row(v, truth, mission) for v in variants],
    )
    for note in notes:
        console.print(f"  {note}")


def main(argv: list[str]) -> None:
    """Run the experiments (all, or those given as ``--only 1,4``) and print one table each.

    The robot options (``common.robot_config``) set the robots' ``RobotConfig``.
    """
    started = time.perf_counter()
    chosen = None
    if "--only" in argv:
        chosen = {int(n) for n in argv[argv.index("--only") + 1].split(",")}
    robot_config = common_robot_config(argv)
    console.print(describe_robot_config(robot_config))
    console.print(describe_base_config(common_base_config(argv)))
    for number, experiment in enumerate(experiments("--quick" in argv, "--survey" in argv), start=1):
        if chosen is None or number in chosen:
            run(experiment, robot_config, argv)
    console.print(f"all experiments: {time.perf_counter() - started:.0f} s wall")


if __name__ == "__main__":
    main(sys.argv[1:])
