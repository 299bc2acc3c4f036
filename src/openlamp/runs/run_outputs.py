"""What ``lamp run`` writes: per robot its pose graph, trajectories, loop closures and a summary."""

from __future__ import annotations

import csv
import io
import json
import logging
import re
from collections import Counter
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from openlamp.backend.odometry_honesty import WINDOW_M
from openlamp.core.geometry import FloatArray, pose_to_matrix
from openlamp.core.graph import EdgeKind, PoseGraph
from openlamp.core.keys import format_key, key_prefix
from openlamp.core.noise import covariance_from_information, largest_sigma
from openlamp.core.records import GroundTruth, Trajectory
from openlamp.errors import DataError
from openlamp.eval.metrics import ate
from openlamp.eval.truth_scores import (
    ClosureError,
    OdometryConsistency,
    closure_errors,
    error_along,
    odometry_consistency,
    score_artifacts,
)
from openlamp.io.files import json_safe, write_text
from openlamp.io.g2o import write_g2o
from openlamp.io.pointcloud import write_ply
from openlamp.io.results_mcap import FILENAME as RESULTS_FILE
from openlamp.io.results_mcap import ArtifactMark, ClosureLine, Results, write_results_mcap
from openlamp.io.session import FILENAME as SESSION_FILE
from openlamp.io.session import write_session
from openlamp.io.trajectory import write_tum
from openlamp.loop_closure.match_reference import PRIOR, thresholds
from openlamp.loop_closure.seeds import SEED
from openlamp.nodes.robot import SEED_FORWARDED, RobotLamp

if TYPE_CHECKING:
    from openlamp.mapping.artifact_table import Artifact
    from openlamp.nodes.base_station import BaseStationLamp
    from openlamp.runtime.replay import MissionReplay

log = logging.getLogger(__name__)


def reason_kind(reason: str) -> str:
    """A verdict's reason without its numbers: "inlier RMS 0.2 m > 0.15 m" is "inlier RMS"."""
    return re.split(r"[:(\d]", reason, maxsplit=1)[0].strip() or reason


def pose_part(graph: PoseGraph, rejected: set[int]) -> tuple[PoseGraph, list[int]]:
    """The pose nodes and the accepted pose-to-pose edges: the part of a graph g2o can hold."""
    out = PoseGraph()
    for node in graph.nodes():
        if not isinstance(node.estimate, np.ndarray):
            out.add_node(node.key, node.estimate, node.stamp)
    kept = []
    for edge_id, edge in enumerate(graph.edges):
        if edge.kind in (EdgeKind.ODOMETRY, EdgeKind.LOOP_CLOSURE) and edge_id not in rejected:
            new_id = out.add_edge(edge)
            if new_id is not None:
                kept.append(new_id)
    return out, kept


def write_robot_outputs(
    robot: RobotLamp,
    folder: str | Path,
    truth: Trajectory | None = None,
    realtime_factor: float | None = None,
) -> dict[str, Any]:
    """Write one robot's outputs into ``folder``; return its summary (also written as summary.json)."""
    folder = Path(folder)
    graph, kept = pose_part(robot.graph, set(robot.rejected_edges))
    write_g2o(graph, folder / "pose_graph.g2o", kept)
    stamps, poses = robot.node_trajectory()
    trajectory = Trajectory(stamps, poses) if len(stamps) else None
    if trajectory is not None:
        write_tum(trajectory, folder / "trajectory.tum")
    odom_stamps, odom_poses = robot.odometry_trajectory()
    odometry = Trajectory(odom_stamps, odom_poses) if len(odom_stamps) else None
    if odometry is not None:
        write_tum(odometry, folder / "odometry.tum")
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(["from", "to", "type", "proposed_by", "accepted", "reason", "sigma_m"])
    for record in robot.loop_closures:
        covariance = _closure_covariance(robot.graph, record.edge_id)
        writer.writerow(
            [
                format_key(record.other_key),
                format_key(record.key),
                "intra",
                record.proposed_by,
                record.accepted,
                record.reason,
                "" if covariance is None else f"{largest_sigma(covariance[3:, 3:]):.3f}",
            ]
        )
    write_text(folder / "loop_closures.csv", buffer.getvalue())
    summary: dict[str, Any] = {
        "robot": robot.robot.name,
        "nodes": len(stamps),
        "distance_m": robot.travelled_m,
        "loop_closures": {
            "attempted": len(robot.loop_closures),
            "accepted": sum(1 for r in robot.loop_closures if r.accepted),
            "by_seed": sum(1 for r in robot.loop_closures if r.accepted and r.proposed_by == "seed"),
        },
        "artifacts": [
            {"key": format_key(k), "class": label, "xyz": [float(v) for v in p], "sightings": n}
            for k, label, p, n in robot.artifacts()
        ],
        "solves": robot.solves,
        "match_reference": match_summary(robot),
        "keyed_scans": keyed_scan_summary(robot),
        "odometry_self_estimate": self_estimate(robot),
        "odometry_failing_ticks": dict(robot.fusion.failing_ticks),
        "rejected_messages": dict(robot.counters.rejected),
        **_robot_settings(robot),
    }
    if realtime_factor is not None:
        summary["realtime_factor"] = realtime_factor
    if truth is not None and trajectory is not None and odometry is not None:
        true_length = float(np.sum(np.linalg.norm(np.diff(truth.positions, axis=0), axis=1)))
        optimised = ate(trajectory, truth, align="none", max_diff_s=0.06).rmse
        fused = ate(odometry, truth, align="none", max_diff_s=0.06).rmse
        summary["ate_m"] = optimised
        summary["ate_percent"] = 100.0 * optimised / max(true_length, 1e-9)
        summary["ate_odometry_m"] = fused
        summary["ate_se3_m"] = ate(trajectory, truth, align="se3", max_diff_s=0.06).rmse
        summary["true_distance_m"] = true_length
        summary["odometry_consistency"] = _odometry_consistency(robot, truth)
    write_text(folder / "summary.json", json.dumps(json_safe(summary), indent=2) + "\n")
    _write_robot_results(robot, folder / RESULTS_FILE, trajectory, odometry)
    return summary


def _write_robot_results(
    robot: RobotLamp, target: Path, trajectory: Trajectory | None, odometry: Trajectory | None
) -> None:
    """Write a robot's own ``results.mcap``: its paths, artifacts and closures (it has no fused map)."""
    name = robot.robot.name
    poses = dict(zip(robot.node_keys(), robot.node_trajectory()[1], strict=True))
    lines = [
        ClosureLine(poses[r.other_key][:3, 3], poses[r.key][:3, 3], r.accepted, "intra")
        for r in robot.loop_closures
        if r.key in poses and r.other_key in poses
    ]
    ends = [float(t.stamps[-1]) for t in (trajectory, odometry) if t is not None]
    results = Results(
        end_s=max(ends, default=0.0),
        paths={} if trajectory is None else {name: trajectory},
        odometry_paths={} if odometry is None else {name: odometry},
        map_xyz=None,
        artifacts=[ArtifactMark(a.id, a.label, a.position) for a in robot.artifact_table()],
        closures=lines,
    )
    _write_viewer_file(target, results)


def _write_viewer_file(target: Path, results: Results) -> None:
    """Write ``results.mcap``; results it cannot hold are a warning, not the loss of the whole run."""
    try:
        write_results_mcap(target, results)
    except DataError as err:
        log.warning("%s not written: %s", target.name, err)


def write_run_outputs(
    run: MissionReplay,
    folder: str | Path,
    truth: GroundTruth | None = None,
    figures: bool = True,
) -> dict[str, Any]:
    """Write a full run (robots and base station) into ``folder``; return the summary."""
    folder = Path(folder)
    base = run.base
    rejected_ids = {r.edge_id for r in base.closures if r.edge_id is not None and not r.accepted}
    trajectories = _write_graph(base, folder, rejected_ids)
    xyz, owner, map_robots = base.map.points()
    write_ply(
        {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "robot": owner.astype(np.uint8)}, folder / "map.ply"
    )
    artifacts = base.artifacts()
    _write_artifacts(artifacts, folder / "artifacts.csv")
    _write_session(base, folder / SESSION_FILE, rejected_ids, artifacts)
    errors = _closure_truth(base, truth)
    covariances = [_closure_covariance(base.graph, record.edge_id) for record in base.closures]
    _write_closures(base, folder / "loop_closures.csv", errors, covariances, truth is not None)
    summary = _base_summary(run, len(artifacts), len(xyz))
    curves: dict[str, dict[str, tuple[FloatArray, FloatArray]]] = {}
    consistency: dict[str, OdometryConsistency] = {}
    frame_of = _frames_of(base, run.robots)
    for name, robot in run.robots.items():
        reference = None if truth is None else truth.trajectories.get(name)
        entry = _robot_entry(robot, trajectories.get(name), reference, curves, consistency, frame_of[name])
        summary["robots"][name] = entry
    true_artifacts: list[tuple[str, FloatArray]] = []
    if truth is not None:
        true_artifacts = [(label, xyz_) for _, label, xyz_ in truth.artifacts]
        _add_truth_scores(summary, base, artifacts, true_artifacts, truth, errors, covariances)
    write_text(folder / "summary.json", json.dumps(json_safe(summary), indent=2) + "\n")
    _write_results(run, folder / RESULTS_FILE, trajectories, xyz, owner, artifacts)
    if figures:
        _run_figures(
            base,
            folder / "report",
            trajectories,
            xyz,
            owner,
            map_robots,
            artifacts,
            true_artifacts,
            curves,
            consistency,
        )
    return summary


def _write_graph(base: BaseStationLamp, folder: Path, rejected_ids: set[int]) -> dict[str, Trajectory]:
    """Write the accepted pose graph (g2o) and each robot's trajectory (TUM); return the trajectories."""
    graph, kept = pose_part(base.graph, rejected_ids)
    write_g2o(graph, folder / "pose_graph.g2o", kept)
    trajectories: dict[str, Trajectory] = {}
    for name in base.robots():
        stamps, poses = base.trajectory(name)
        if len(stamps):
            trajectories[name] = Trajectory(stamps, poses)
            write_tum(trajectories[name], folder / "trajectories" / f"{name}.tum")
    return trajectories


def _write_results(
    run: MissionReplay,
    target: Path,
    trajectories: dict[str, Trajectory],
    xyz: FloatArray,
    owner: np.ndarray,
    artifacts: list[Artifact],
) -> None:
    """Write ``results.mcap``: trajectories, map, artifacts and closures for Foxglove and RViz."""
    base = run.base
    odometry = {}
    for name, robot in run.robots.items():
        stamps, poses = robot.odometry_trajectory()
        if len(stamps):
            odometry[name] = Trajectory(stamps, poses)
    lines = []
    for record in base.closures:
        a, b = base.pose_or_none(record.key), base.pose_or_none(record.other_key)
        if a is not None and b is not None:  # a node merged away or never placed: nothing to draw
            lines.append(ClosureLine(a[:3, 3], b[:3, 3], record.accepted, record.kind))
    results = Results(
        end_s=run.report.end_s,
        paths=trajectories,
        odometry_paths=odometry,
        map_xyz=xyz,
        map_robot=owner.astype(np.uint8),
        artifacts=[ArtifactMark(a.id, a.label, a.position) for a in artifacts],
        closures=lines,
    )
    _write_viewer_file(target, results)


def _write_artifacts(artifacts: list[Artifact], target: Path) -> None:
    """Write the reported artifacts as ``artifacts.csv`` (millimetres in the positions)."""
    rows = io.StringIO()
    table = csv.writer(rows, lineterminator="\n")
    table.writerow(["id", "class", "x", "y", "z", "sigma_m", "robots", "observations"])
    for a in artifacts:
        x, y, z = (f"{v:.3f}" for v in a.position)
        table.writerow(
            [a.id, a.label, x, y, z, f"{a.sigma_m:.3f}", " ".join(sorted(a.robots)), a.observations]
        )
    write_text(target, rows.getvalue())


def _write_session(
    base: BaseStationLamp, target: Path, rejected_ids: set[int], artifacts: list[Artifact]
) -> None:
    """Write the whole graph with what the run left out (``session.json.gz``, for ``lamp evaluate``)."""
    solvable, ids = base.solvable_graph()
    not_accepted = set(base.rejected_edges) | rejected_ids
    left_out = {i for i, edge_id in enumerate(ids) if edge_id in not_accepted}
    write_session(
        target, solvable, base.robot_names, left_out, [(a.id, a.label, a.members) for a in artifacts]
    )


def _write_closures(
    base: BaseStationLamp,
    target: Path,
    errors: list[ClosureError | None],
    covariances: list[FloatArray | None],
    with_truth: bool,
) -> None:
    """Write every loop-closure verdict as ``loop_closures.csv`` (with its true error when known)."""
    rows = io.StringIO()
    table = csv.writer(rows, lineterminator="\n")
    header = ["from", "to", "type", "proposed_by", "accepted", "reason"]
    table.writerow(
        header + (["true_error_m", "true_error_deg", "true_error_sigmas"] if with_truth else []) + ["sigma_m"]
    )
    for record, error, covariance in zip(base.closures, errors, covariances, strict=True):
        row: list[Any] = [
            format_key(record.other_key),
            format_key(record.key),
            record.kind,
            record.proposed_by,
            record.accepted,
            record.reason,
        ]
        if with_truth:
            if error is None:
                row += ["", "", ""]
            else:
                # A refused registration has no covariance in the graph to measure its error in.
                sigmas = "" if covariance is None else f"{error.within_sigmas(covariance):.1f}"
                row += [f"{error.translation_m:.3f}", f"{error.rotation_deg:.2f}", sigmas]
        row.append("" if covariance is None else f"{largest_sigma(covariance[3:, 3:]):.3f}")
        table.writerow(row)
    write_text(target, rows.getvalue())


def _base_summary(run: MissionReplay, artifacts_reported: int, map_points: int) -> dict[str, Any]:
    """The base station's part of ``summary.json`` (its ``robots`` entry still empty)."""
    base = run.base
    counts = base.closure_counts()
    span = run.report.span_s
    return {
        "robots": {},
        "nodes": len(base.travel),
        "loop_closures": {
            "total": counts.get("total", 0),
            "accepted": counts.get("accepted", 0),
            "accepted_inter": counts.get("accepted_inter", 0),
            "accepted_intra": counts.get("accepted_intra", 0),
            "rejected": counts.get("rejected", 0),
            "by_proposer": dict(Counter(r.proposed_by for r in base.closures if r.accepted)),
            "rejected_by_reason": dict(
                Counter(reason_kind(r.reason) for r in base.closures if not r.accepted).most_common()
            ),
            "dropped_for_budget": base.counters.dropped_candidates,
            "second_opinion_shift_m": base.config.gicp.second_opinion_shift_m,
            "seeds": seed_summary(run),
        },
        "artifacts_reported": artifacts_reported,
        "map_points": map_points,
        "solves": base.counters.solves,
        "mission_s": span,
        "wall_s": run.report.wall_s,
        "realtime_factor": run.report.realtime_factor,
        "base_realtime_factor": span / run.base_wall_s if run.base_wall_s > 0 else None,
        "robots_wall_s": run.robots_wall_s,
        "base_wall_s": run.base_wall_s,
        "rejected": dict(base.counters.rejected),
        "gate_priors_rejected": base.rejected_gate_priors(),
        "gaps": [g.__dict__ for g in base.handler.gaps()],
    }


def seed_summary(run: MissionReplay) -> dict[str, Any]:
    """The loop seeds naming another robot's place: handed on by each robot, and what the base made of
    them (``received``, ``queued``, ``refused`` by reason; of those registered, accepted and not)."""
    base = run.base
    records = [r for r in base.closures if r.proposed_by == SEED]
    counts = base.seeds.counts
    return {
        "forwarded": {name: robot.counters.messages[SEED_FORWARDED] for name, robot in run.robots.items()},
        "received": counts["received"],
        "queued": counts["queued"],
        "waiting": len(base.seeds),
        "refused": {k.removeprefix("refused: "): n for k, n in counts.items() if k.startswith("refused: ")},
        "registered": len(records),
        "accepted": sum(1 for r in records if r.accepted),
        "rejected_by_reason": dict(Counter(reason_kind(r.reason) for r in records if not r.accepted)),
    }


def _frames_of(base: BaseStationLamp, robots: Mapping[str, RobotLamp]) -> dict[str, tuple[str, bool]]:
    """Each robot's frame at the end, ``world`` (a gate's), ``map`` (without a gate: the frame of the
    robot with the first prefix, or tied to it) or ``own`` (never tied to the map's), and whether the
    robot itself started in the map's frame (a gate's robots, and that first robot)."""
    frames = base.frame_groups()
    prefixes = {name: robot.robot.pose_prefix for name, robot in robots.items()}
    map_root = min((frames.root(p) for p in prefixes.values()), default="")
    out = {}
    for name, prefix in prefixes.items():
        root = frames.root(prefix)
        frame = "world" if root == "" else "map" if root == map_root else "own"
        out[name] = (frame, frame == "world" or prefix == map_root)
    return out


def _robot_entry(
    robot: RobotLamp,
    estimate: Trajectory | None,
    reference: Trajectory | None,
    curves: dict[str, dict[str, tuple[FloatArray, FloatArray]]],
    consistency: dict[str, OdometryConsistency],
    frame: tuple[str, bool] = ("world", True),
) -> dict[str, Any]:
    """One robot's entry of a full run's summary; with truth, its ATEs, error curves and consistency.

    The truth is in the map's frame. A robot that no gate put there started in a frame of its own:
    its odometry and its own graph are then compared with the truth from their first poses
    (``origin`` alignment), and so is the base's estimate of it while its frame was never tied to
    the map's; otherwise an ATE would be the two frames' offset, not an error of the trajectory.
    """
    name = robot.robot.name
    entry: dict[str, Any] = {
        "frame": frame[0],
        "distance_m": robot.travelled_m,
        "nodes": len(robot.node_keys()),
        **_robot_settings(robot),
        "match_reference": match_summary(robot),
        "keyed_scans": keyed_scan_summary(robot),
        "odometry_self_estimate": self_estimate(robot),
    }
    if reference is None or estimate is None:
        return entry
    odom = Trajectory(*robot.odometry_trajectory())
    own = Trajectory(*robot.node_trajectory())
    own_align = "none" if frame[1] else "origin"
    base_align = "origin" if frame[0] == "own" else "none"
    entry["ate_alignment"] = {"base": base_align, "robot_only": own_align, "odometry": own_align}
    entry["ate_m"] = ate(estimate, reference, align=base_align, max_diff_s=0.06).rmse
    entry["ate_robot_only_m"] = ate(own, reference, align=own_align, max_diff_s=0.06).rmse
    entry["ate_odometry_m"] = ate(odom, reference, align=own_align, max_diff_s=0.06).rmse
    entry["ate_percent"] = 100.0 * entry["ate_m"] / max(robot.travelled_m, 1e-9)
    consistency[name] = odometry_consistency(robot.graph, robot.node_keys(), reference)
    entry["odometry_consistency"] = _consistency_summary(consistency[name])
    curves[name] = {
        "odometry": error_along(odom, reference),
        "robot": error_along(own, reference),
        "base station": error_along(estimate, reference),
    }
    return entry


def _add_truth_scores(
    summary: dict[str, Any],
    base: BaseStationLamp,
    artifacts: list[Artifact],
    true_artifacts: list[tuple[str, FloatArray]],
    truth: GroundTruth,
    errors: list[ClosureError | None],
    covariances: list[FloatArray | None],
) -> None:
    """Add the artifact scores and the closures' truth counts to a full run's summary."""
    score = score_artifacts([(a.label, a.position) for a in artifacts], true_artifacts)
    summary["artifacts_total"] = score.total
    if truth.sightings is not None:
        # An artifact no camera ever had in view cannot be reported by any system.
        summary["artifacts_seen"] = sum(1 for n in truth.sightings.values() if n > 0)
    summary["artifacts_within_5m"] = score.within
    summary["artifact_error_mean_m"] = score.mean_error_m
    summary["artifact_error_max_m"] = max(score.errors_m) if score.errors_m else None
    checked = [
        (e, c)
        for r, e, c in zip(base.closures, errors, covariances, strict=True)
        if r.accepted and e is not None
    ]
    false = [(e, c) for e, c in checked if e.is_false()]
    closures = summary["loop_closures"]
    closures["false_accepted"] = len(false)
    # False ones whose own covariance does not cover the error either.
    closures["false_accepted_beyond_3_sigma"] = sum(not _covered(e, c) for e, c in false)
    closures["checked_against_truth"] = len(checked)
    # Refused registrations that had found the true relative pose: what the refusals cost.
    closures["rejected_true_by_reason"] = dict(
        Counter(
            reason_kind(r.reason)
            for r, e in zip(base.closures, errors, strict=True)
            if not r.accepted and e is not None and not e.is_false()
        ).most_common()
    )


def _closure_covariance(graph: PoseGraph, edge_id: int | None) -> FloatArray | None:
    """The covariance (6x6, rotation first) of a closure's edge in ``graph``; None without an edge."""
    if edge_id is None:
        return None
    try:
        return covariance_from_information(graph.edge(edge_id).information)
    except DataError:  # not positive definite: it has no covariance to speak of
        return None


def self_estimate(robot: RobotLamp) -> dict[str, Any]:
    """The robot's own estimate of its odometry's honesty, and the factors its last edges carried."""
    estimate = robot.odometry_estimate()
    rotation, translation = robot.odometry_factors
    return {
        **estimate.summary(),
        "windows_m": WINDOW_M,
        "applied": robot.config.odometry_self_calibration,
        "last_rotation_factor": rotation,
        "last_translation_factor": translation,
    }


def keyed_scan_summary(robot: RobotLamp) -> dict[str, float | int | dict[str, int]]:
    """How many sweeps and returns the robot's keyed scans were gathered from (``keyed_scan_returns``)."""
    gathered = robot.sweeps.gathered
    scans = sum(gathered.values())
    sweeps = sum(n * count for n, count in gathered.items())
    return {
        "scans": scans,
        "sweeps_mean": sweeps / scans if scans else 0.0,
        "returns_mean": robot.sweeps.returns / scans if scans else 0.0,
        "by_sweeps": {str(n): count for n, count in sorted(gathered.items())},
    }


def match_summary(robot: RobotLamp) -> dict[str, float | int]:
    """What the robot learnt a true match of its scans looks like, and what a closure must reach."""
    reference = robot.scans.references.get(robot.robot.pose_prefix)
    gicp = robot.config.gicp
    typical = reference.typical() if reference is not None else (PRIOR.overlap, PRIOR.residual, 0)
    limits = thresholds([reference], gicp.min_overlap_share, gicp.residual_margin)
    return {
        "pairs": typical[2],
        "registered": 0 if reference is None else reference.added,
        "median_overlap": typical[0],
        "residual_p90": typical[1],
        "min_overlap": limits.min_overlap,
        "max_residual": limits.max_residual,
        "map_overlap": limits.map_overlap,
    }


def _robot_settings(robot: RobotLamp) -> dict[str, Any]:
    """The robot settings a run's accuracy depends on, for summary.json."""
    return {
        "odometry_sigma_scale": robot.config.odometry_sigma_scale,
        "odometry_rotation_sigma_scale": robot.config.rotation_sigma_scale,
        "max_closure_sigma_m": robot.config.max_closure_sigma_m,
        # odometry messages that carried no covariance and got the fusion's motion model instead
        "odometry_covariance_modelled": dict(robot.fusion.modelled),
    }


def _odometry_consistency(robot: RobotLamp, truth: Trajectory) -> dict[str, Any]:
    """The robot's odometry edges against the truth over 20 m windows (``odometry_consistency``)."""
    return _consistency_summary(odometry_consistency(robot.graph, robot.node_keys(), truth))


def _consistency_summary(result: OdometryConsistency) -> dict[str, Any]:
    """The summary.json entry of one robot's odometry consistency."""
    return {
        "window_m": result.window_m,
        "windows": result.windows,
        "nees_median": result.nees_median,
        "sigma_scale": result.sigma_scale,
        "rotation_sigma_scale": result.rotation_sigma_scale,
        "share_beyond_95": result.share_beyond_95,
    }


def _covered(error: ClosureError, covariance: FloatArray | None) -> bool:
    """Whether a closure's covariance covers its true error: within 3 sigma, and 5 deg at most."""
    return covariance is not None and error.within_sigmas(covariance) <= 3.0 and error.rotation_deg <= 5.0


def _closure_truth(base: BaseStationLamp, truth: GroundTruth | None) -> list[ClosureError | None]:
    """True error of every recorded closure's measurement, or of the pose a refused registration
    ended at (None without truth, or for a candidate never registered)."""
    if truth is None:
        return [None] * len(base.closures)
    items, where = [], []
    for i, record in enumerate(base.closures):
        if record.edge_id is not None:
            edge = base.graph.edge(record.edge_id)
            items.append((edge.keys[0], edge.keys[1], pose_to_matrix(edge.measurement)))  # type: ignore[arg-type]
        elif record.refused_pose is not None:
            items.append((record.other_key, record.key, record.refused_pose))
        else:
            continue
        where.append(i)

    def truth_of(key: int) -> Trajectory | None:
        return truth.trajectories.get(base.robot_names.get(key_prefix(key), ""))

    def stamp_of(key: int) -> float:
        return float(base.graph.node(key).stamp or 0.0)

    out: list[ClosureError | None] = [None] * len(base.closures)
    for i, error in zip(where, closure_errors(items, stamp_of, truth_of), strict=True):
        out[i] = error
    return out


def _run_figures(
    base: BaseStationLamp,
    folder: Path,
    trajectories: dict[str, Trajectory],
    xyz: FloatArray,
    owner: np.ndarray,
    robots: list[str],
    artifacts: list[Artifact],
    true_artifacts: list[tuple[str, FloatArray]],
    curves: dict[str, dict[str, tuple[FloatArray, FloatArray]]],
    consistency: dict[str, OdometryConsistency],
) -> None:
    from openlamp.viz.plot import plot_error_over_distance, plot_odometry_consistency, plot_run_map

    accepted: list[tuple[FloatArray, FloatArray]] = []
    rejected: list[tuple[FloatArray, FloatArray]] = []
    for record in base.closures:
        if record.edge_id is None and record.accepted:
            continue
        a, b = base.pose_or_none(record.key), base.pose_or_none(record.other_key)
        if a is None or b is None:
            continue
        (accepted if record.accepted else rejected).append((a[:3, 3], b[:3, 3]))
    plot_run_map(
        folder / "map_top_view.png",
        xyz,
        owner,
        robots,
        trajectories,
        accepted,
        rejected,
        [(a.label, a.position) for a in artifacts],
        true_artifacts,
        title="base station map (points coloured by robot)",
    )
    if curves:
        plot_error_over_distance(folder / "error_over_distance.png", curves, "position error against truth")
    windows = {name: (np.asarray(c.at_m), np.asarray(c.nees)) for name, c in consistency.items() if c.windows}
    if windows:
        window_m = next(iter(consistency.values())).window_m
        rotation = {name: np.asarray(consistency[name].rotation_nees) for name in windows}
        plot_odometry_consistency(folder / "odometry_consistency.png", windows, window_m, rotation=rotation)
