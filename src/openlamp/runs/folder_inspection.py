"""What ``lamp inspect`` says of a KITTI sequence or a folder of stamped scans: the report a bag gets.

The report has the keys of ``bag_inspection.inspect_bag``'s, so the same tables print it. Its rows are
the folder's inputs as a run reads them: the sweeps of each robot (one per stretch of a ``--split``),
the trajectory file (a scan folder's TUM: its ``lidar`` odometry) and the ground truth (KITTI's
``poses.txt``), each with its count, rate and silences from the stamps. ``notes`` say what a run does
with the folder: where the odometry comes from, and what the sweeps hold (points and ranges of a few
sweeps spread over the sequence: what the keyed-scan filter and the odometry size their voxels from).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from openlamp.io.bag_inspect import GAP_FACTOR, TopicSummary, topic_summary
from openlamp.io.kitti import KittiSequence, is_kitti_sequence, read_scan
from openlamp.io.pointcloud import read_scan as read_cloud
from openlamp.io.pointcloud import xyz
from openlamp.io.scan_folder import ScanFolder, is_scan_folder
from openlamp.runs.bag_inspection import report_topic

SAMPLED_SWEEPS = 8
"""How many sweeps, spread over the sequence, are read for the points-per-sweep and range notes."""


def is_folder_input(path: Path) -> bool:
    """Whether ``path`` is a KITTI sequence or a scan folder (inspected here, not as a bag)."""
    return is_kitti_sequence(path) or is_scan_folder(path)


def inspect_folder(path: Path, split: int = 1, gap_factor: float = GAP_FACTOR) -> dict[str, Any]:
    """``lamp inspect``'s report of a KITTI sequence (cut into ``split`` robots) or a scan folder."""
    if is_kitti_sequence(path):
        return _kitti(KittiSequence(path, split), gap_factor)
    if split != 1:
        from openlamp.errors import DataError

        raise DataError(f"{path}: --split is for a KITTI sequence only")
    return _scans(ScanFolder(path), gap_factor)


def _report(
    path: Path, kind: str, rows: list[tuple[TopicSummary, str | None, str]], gap_factor: float
) -> dict[str, Any]:
    """The bag report's keys filled from the folder's rows (summary, robot, what it reads as)."""
    starts = [t.start_s for t, _, _ in rows if t.start_s is not None]
    ends = [t.end_s for t, _, _ in rows if t.end_s is not None]
    start = min(starts) if starts else None
    end = max(ends) if ends else None
    robots = sorted({robot for _, robot, reads in rows if robot and reads == "points"})
    return {
        "bags": [{"path": str(path), "kind": kind}],
        "start_s": start,
        "end_s": end,
        "duration_s": None if start is None or end is None else end - start,
        "messages": sum(t.count for t, _, _ in rows),
        "gap_factor": gap_factor,
        "topics": [
            {**report_topic(t, start), "robot": robot, "reads_as": reads, "skipped": None}
            for t, robot, reads in rows
        ],
        "robots": robots,
        "no_robot": None,
        "static_tf": None,
        "damage": [],
        "proposed": None,
    }


def _ns(seconds: np.ndarray) -> np.ndarray:
    """Stamps in seconds as the whole nanoseconds a bag's record times are."""
    return np.asarray(np.round(np.asarray(seconds, float) * 1e9), dtype=np.int64)


def _kitti(sequence: KittiSequence, gap_factor: float) -> dict[str, Any]:
    """A KITTI sequence: one sweeps row per robot, poses.txt as the ground truth."""
    sequence.check()
    times = sequence.times
    rows: list[tuple[TopicSummary, str | None, str]] = []
    for name, start, end, shift in sequence.pieces():
        label = f"velodyne/{start:06d}.bin to {end - 1:06d}.bin"
        summary = topic_summary(
            label,
            "KITTI sweep: float32 x, y, z, reflectance",
            end - start,
            _ns(times[start:end] - shift),
            gap_factor,
        )
        rows.append((summary, name, "points"))
    truth = sequence.ground_truth()
    if truth is not None:
        poses = topic_summary(
            "poses.txt", "KITTI poses (camera 0, through calib.txt's Tr)", len(times), _ns(times), gap_factor
        )
        rows.append((poses, ", ".join(sequence.robots), "ground truth"))
    report = _report(sequence.folder, "kitti", rows, gap_factor)
    notes = [
        "no odometry in a KITTI sequence: each robot's lidar source is openlamp's own lidar odometry",
        "KITTI keeps no firing time per point: each sweep is taken as one instant (no deskewing)",
    ]
    if sequence.split > 1:
        notes.append(f"split into {sequence.split} robots, each from its own unknown start (no gate)")
    if truth is None:
        notes.append("no poses.txt: a run is not scored (lamp run --ground-truth gives a truth)")
    else:
        lengths = ", ".join(f"{_path_length(truth.trajectories[r].poses):.1f}" for r in sequence.robots)
        notes.append(f"ground truth: {lengths} m of path ({', '.join(sequence.robots)})")
    notes.append(_sweep_note([read_scan(p)[0] for p in _spread(sequence.scans)]))
    report["notes"] = notes
    return report


def _scans(folder: ScanFolder, gap_factor: float) -> dict[str, Any]:
    """A scan folder: its scans and its TUM trajectory (the robot's lidar odometry)."""
    folder.check()
    robot = folder.robots[0]
    stamps = np.array([s for s, _ in folder.scans])
    suffixes = sorted({p.suffix.lower() for _, p in folder.scans})
    rows: list[tuple[TopicSummary, str | None, str]] = [
        (
            topic_summary(
                f"{'/'.join(suffixes)} scans", "scans named by stamp", len(stamps), _ns(stamps), gap_factor
            ),
            robot,
            "points",
        ),
    ]
    trajectory = folder.trajectory
    tum = next(p for p in folder.folder.iterdir() if p.suffix.lower() == ".tum")
    rows.append(
        (
            topic_summary(
                tum.name, "TUM trajectory", len(trajectory.stamps), _ns(trajectory.stamps), gap_factor
            ),
            robot,
            "odometry (lidar)",
        )
    )
    report = _report(folder.folder, "scan folder", rows, gap_factor)
    report["notes"] = [
        f"{tum.name} is the robot's lidar odometry, with no covariance (the motion model gives its sigmas)",
        f"its path: {_path_length(trajectory.poses):.1f} m; not a ground truth (--ground-truth gives one)",
        _sweep_note([xyz(read_cloud(p)) for p in _spread([p for _, p in folder.scans])]),
    ]
    return report


def _spread(paths: list[Path]) -> list[Path]:
    """Up to ``SAMPLED_SWEEPS`` files spread evenly over the sequence."""
    picks = np.unique(np.linspace(0, len(paths) - 1, min(SAMPLED_SWEEPS, len(paths))).round().astype(int))
    return [paths[i] for i in picks]


def _sweep_note(sweeps: list[np.ndarray]) -> str:
    """Points per sweep and ranges of the sampled sweeps, in one line."""
    counts = [len(s) for s in sweeps]
    ranges = np.concatenate([np.linalg.norm(s[np.all(np.isfinite(s), axis=1)], axis=1) for s in sweeps])
    if not len(ranges):
        return f"{len(sweeps)} sampled sweeps hold no finite point"
    p50, p95 = np.percentile(ranges, [50, 95])
    return (
        f"{len(sweeps)} sweeps sampled: {min(counts):,} to {max(counts):,} points; "
        f"range median {p50:.1f} m, 95th percentile {p95:.1f} m"
    )


def _path_length(poses: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(np.asarray(poses)[:, :3, 3], axis=0), axis=1).sum())
