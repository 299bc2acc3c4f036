"""openlamp's lidar odometry against KISS-ICP on the same scans (issue 23): drift and frames per second.

For each lidar of ``sim.lidar.LIDAR_MODELS`` (read when the script starts), one robot's full-rate
mission (every sweep, as ``lamp simulate --lidar NAME --full-rate`` writes it; ``--duration`` s, no
artifacts) is simulated once; both odometries then run on the same sweeps in this process, one after
the other, on one thread each (small_gicp's default; KISS-ICP's ``max_num_threads=1``):

- openlamp: ``frontend.lidar_odometry`` with its defaults, fed the sweeps with their per-point times
  and the IMU (as ``lamp run`` would);
- KISS-ICP: ``kiss_icp.kiss_icp.KissICP`` with its own defaults (``load_config(None)``: 100 m range,
  voxel max_range / 100, deskew on), fed each sweep with its point times normalised to [0, 1].

Drift is KITTI's relative translation error (``eval.metrics.segment_drift_percent``): over segments of
10, 20 and 50 m along the true path, starting every 10th sweep, the translation error of the motion
over the segment's length, averaged, in percent. fps is sweeps over the wall seconds of the
odometry alone (no simulation); cpu fps over the process's CPU seconds, which other programs on a
shared machine disturb less (both odometries run on one thread, so the two agree on an idle machine).
The ratio columns are openlamp over KISS-ICP: the target is a drift ratio <= 1 and an fps ratio >= 1.

Then the real KITTI keyframes (``../shared/data/real_sensors/kitti07_keyframes``, 5 HDL-64E sweeps
3 to 12 m apart, no point times): both odometries run over the 5 as a sequence, and each consecutive
pair's relative pose is compared with ``graph.txt``'s (translation error in percent of the pair's
distance, rotation error in degrees). Skipped when the shared data is absent.

Then, with ``--mission ROBOTS``, a full-rate mission of that many robots (the default lidar, the same
world, duration and seed) through robots and base station twice, in this process as ``lamp run``
replays a bag (``runtime.replay.replay_mission``): once as simulated, once with its odometry topics
removed, so that openlamp's own odometry drives every robot. For each: the base's loop closures (true,
and false: more than 1 m or 5 deg off the truth), each robot's ATE of the base's trajectory, and the
wall seconds.

    .venv/bin/python benchmarks/odometry.py [--lidars vlp16,os1-64] [--duration 60] [--seed 2]
                                            [--world tunnels|mine] [--mission 2]
                                            [--times given|azimuth|none]

``--times azimuth`` zeroes every sweep's point times and reads them back from the azimuth, as a bag
without them is read (``runtime.untimed_sweeps``), for both odometries; ``--times none`` zeroes them
(KISS-ICP then does not deskew).

The procedural tunnels' entrance corridor, which every robot drives first, is smooth on purpose (a
lidar odometry slips there and the fusion must catch it): ``--world mine`` starts in the real mine.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, replace

import numpy as np

from common import DATA, console, table
from openlamp.core import lie
from openlamp.core.geometry import pose_to_matrix
from openlamp.core.graph import EdgeKind
from openlamp.core.messages import Imu, Odometry, PointCloud
from openlamp.core.records import Trajectory
from openlamp.eval.metrics import ate, segment_drift_percent
from openlamp.eval.truth_scores import closure_errors
from openlamp.frontend.lidar_odometry import LidarOdometry, LidarOdometrySource
from openlamp.runtime.replay import replay_mission
from openlamp.runtime.untimed_sweeps import with_sweep_times
from openlamp.sim.lidar import LIDAR_MODELS
from openlamp.sim.mission import MissionConfig, simulate_mission
from openlamp.sim.world_loader import load_world

SEGMENTS_M = (10.0, 20.0, 50.0)


@dataclass
class Result:
    """One odometry's poses at the sweeps' stamps, its wall time and its process CPU time."""

    stamps: np.ndarray
    poses: np.ndarray
    seconds: float
    cpu_seconds: float


def run_openlamp(messages: list[Imu | PointCloud]) -> tuple[Result, LidarOdometrySource]:
    """openlamp's odometry over the messages (sweeps and IMU, in time order)."""
    source = LidarOdometrySource("alpha")
    out = []
    start, cpu = time.perf_counter(), time.process_time()
    for message in messages:
        out.extend(source.handle(message))
    out.extend(source.flush())
    seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu
    stamps, poses = np.array([o.stamp for o in out]), np.array([o.T_odom_base for o in out])
    return Result(stamps, poses, seconds, cpu_seconds), source


def run_kiss(sweeps: list[PointCloud], deskew: bool = True) -> Result:
    """KISS-ICP with its defaults over the sweeps (point times normalised to [0, 1] per sweep)."""
    from kiss_icp.config import load_config  # type: ignore[import-untyped]
    from kiss_icp.kiss_icp import KissICP  # type: ignore[import-untyped]

    config = load_config(None)
    config.registration.max_num_threads = 1
    # Sweeps without point times (the KITTI keyframes) cannot be deskewed: KISS-ICP's deskew of
    # all-zero times aborts the process.
    config.data.deskew = deskew
    odometry = KissICP(config)
    poses = []
    start, cpu = time.perf_counter(), time.process_time()
    for sweep in sweeps:
        times = np.asarray(sweep.time_s, dtype=np.float64)
        span = float(times.max()) if len(times) and times.max() > 0 else 1.0
        odometry.register_frame(np.asarray(sweep.points, dtype=np.float64), times / span)
        poses.append(odometry.last_pose.copy())
    seconds, cpu_seconds = time.perf_counter() - start, time.process_time() - cpu
    return Result(np.array([s.stamp for s in sweeps]), np.array(poses), seconds, cpu_seconds)


def simulated(name: str, duration_s: float, seed: int, world: str) -> tuple[list[Imu | PointCloud], object]:
    """One robot's full-rate mission with lidar ``name``: its sweeps and IMU, and its true trajectory."""
    config = MissionConfig(
        world=world,
        robots=1,
        duration_s=duration_s,
        seed=seed,
        full_rate=True,
        lidar=LIDAR_MODELS[name],
        artifacts=0,
    )
    mission = simulate_mission(config, load_world(world, config.tunnels, seed))
    messages = [m for m in mission.messages(workers=0) if isinstance(m, Imu | PointCloud)]
    return messages, mission.robots["alpha"].trajectory


def drift(result: Result, truth: object) -> float:
    """The KITTI-style drift (%) of a result against the true trajectory at its stamps."""
    ref = lie.interpolate(truth.stamps, truth.poses, result.stamps)  # type: ignore[attr-defined]
    return segment_drift_percent(result.poses, ref, SEGMENTS_M, step=10)


def with_times(messages: list[Imu | PointCloud], times: str) -> list[Imu | PointCloud]:
    """The messages with their sweeps' point times as given, zeroed and read from the azimuth as a bag
    without them is read (``runtime.untimed_sweeps``), or zeroed."""
    if times == "given":
        return messages
    zeroed: list[Imu | PointCloud] = [
        replace(m, time_s=np.zeros_like(m.time_s)) if isinstance(m, PointCloud) else m for m in messages
    ]
    if times == "none":
        return zeroed
    # The first sweep has no rate to read a duration from, and stays untimed: it is left out (KISS-ICP's
    # deskew of all-zero times aborts the process).
    timed = [m for m in with_sweep_times(zeroed) if isinstance(m, Imu | PointCloud)]
    return [m for m in timed if not isinstance(m, PointCloud) or np.any(m.time_s)]


def simulated_rows(
    lidars: list[str], duration_s: float, seed: int, world: str, times: str = "given"
) -> list[list[str]]:
    """One row per lidar: drift and fps of both odometries and their ratios."""
    rows = []
    for name in lidars:
        console.print(f"simulating {name} in {world} ({duration_s:g} s, full rate)")
        messages, truth = simulated(name, duration_s, seed, world)
        messages = with_times(messages, times)
        sweeps = [m for m in messages if isinstance(m, PointCloud)]
        ours, source = run_openlamp(messages)
        kiss = run_kiss(sweeps, deskew=times != "none")
        travelled = float(
            np.sum(np.linalg.norm(np.diff(truth.positions, axis=0), axis=1))  # type: ignore[attr-defined]
        )
        d_ours, d_kiss = drift(ours, truth), drift(kiss, truth)
        fps_ours, fps_kiss = len(ours.stamps) / ours.seconds, len(kiss.stamps) / kiss.seconds
        cpu_ours, cpu_kiss = len(ours.stamps) / ours.cpu_seconds, len(kiss.stamps) / kiss.cpu_seconds
        failed = ", ".join(f"{k} {v}" for k, v in source.odometry.failed.items()) or "-"
        rows.append(
            [
                name,
                str(len(sweeps)),
                f"{travelled:.0f}",
                f"{d_ours:.2f}",
                f"{d_kiss:.2f}",
                f"{d_ours / d_kiss:.2f}",
                f"{fps_ours:.1f}",
                f"{fps_kiss:.1f}",
                f"{fps_ours / fps_kiss:.2f}",
                f"{cpu_ours:.1f}",
                f"{cpu_kiss:.1f}",
                f"{cpu_ours / cpu_kiss:.2f}",
                failed,
            ]
        )
    return rows


def kitti_rows() -> list[list[str]] | None:
    """Per consecutive keyframe pair: both odometries' relative pose errors against graph.txt."""
    folder = DATA / "real_sensors" / "kitti07_keyframes"
    if not folder.is_dir():
        return None
    truth = []
    for line in (folder / "graph.txt").read_text().split("\n"):
        fields = line.split()
        if len(fields) == 8:
            x, y, z, qx, qy, qz, qw = map(float, fields[1:])
            T = np.eye(4)
            T[:3, :3] = lie.quaternion_to_rotation(np.array([[qx, qy, qz, qw]]))[0]
            T[:3, 3] = x, y, z
            truth.append(T)
    clouds = [
        np.fromfile(folder / f"{i:06d}.bin", dtype=np.float32).reshape(-1, 3).astype(np.float64)
        for i in range(len(truth))
    ]
    sweeps = [
        PointCloud(
            "car", float(i), c.astype(np.float32), np.zeros(len(c), np.float32), np.zeros(len(c), np.uint16),
            np.zeros(len(c), np.float32),
        )
        for i, c in enumerate(clouds)
    ]  # fmt: skip
    ours = LidarOdometry()
    ours_poses = [e.T_odom_lidar for e in (ours.add_cloud(s) for s in sweeps) if e is not None]
    kiss = run_kiss(sweeps, deskew=False).poses
    rows = []
    for i in range(len(truth) - 1):
        rel_truth = lie.inverse(truth[i][None])[0] @ truth[i + 1]
        distance = float(np.linalg.norm(rel_truth[:3, 3]))
        row = [f"{i}-{i + 1}", f"{distance:.1f}"]
        for poses in (ours_poses, kiss):
            if len(poses) <= i + 1:
                row += ["n/a", "n/a"]
                continue
            rel = lie.inverse(poses[i][None])[0] @ poses[i + 1]
            error = lie.inverse(rel_truth[None])[0] @ rel
            row += [
                f"{100 * np.linalg.norm(error[:3, 3]) / distance:.1f}",
                f"{math.degrees(float(lie.rotation_angle(error[None])[0])):.2f}",
            ]
        rows.append(row)
    return rows


def mission_rows(robots: int, duration_s: float, seed: int, world: str) -> list[list[str]]:
    """One full-rate mission with and without its odometry topics: closures and ATE at the base."""
    config = MissionConfig(world=world, robots=robots, duration_s=duration_s, seed=seed, full_rate=True)
    mission = simulate_mission(config, load_world(world, config.tunnels, seed))
    messages = list(mission.messages(workers=0))
    truths = {name: robot.trajectory for name, robot in mission.robots.items()}
    rows = []
    for label, stream in (
        ("the simulator's odometry", messages),
        ("no odometry topic: openlamp's own", [m for m in messages if not isinstance(m, Odometry)]),
    ):
        start = time.perf_counter()
        replay = replay_mission(stream)
        seconds = time.perf_counter() - start
        base, stamp_of, robot_of, ates = replay.base, {}, {}, []
        for name, node in replay.robots.items():
            stamps, poses = base.trajectory(name)
            for key, stamp in zip(node.node_keys(), stamps, strict=True):
                stamp_of[key], robot_of[key] = float(stamp), name
            ates.append(ate(Trajectory(stamps, poses), truths[name], align="none", max_diff_s=0.06).rmse)
        closures = []
        for edge_id in base.graph.edge_ids(EdgeKind.LOOP_CLOSURE):
            edge = base.graph.edge(edge_id)
            if all(key in stamp_of for key in edge.keys):
                closures.append((edge.keys[0], edge.keys[1], pose_to_matrix(edge.measurement)))  # type: ignore[arg-type]
        errors = closure_errors(
            closures, stamp_of.__getitem__, lambda key, robot_of=robot_of: truths[robot_of[key]]
        )
        false = sum(1 for e in errors if e is not None and e.is_false())
        per_robot = " / ".join(f"{a:.2f}" for a in ates)
        rows.append([label, str(len(closures) - false), str(false), per_robot, f"{seconds:.0f}"])
    return rows


def main() -> None:
    """Measure and print both tables."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--lidars", default=",".join(LIDAR_MODELS))
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--seed", type=int, default=2)
    parser.add_argument(
        "--world", default="tunnels", help="tunnels (their entrance corridor is smooth) or mine"
    )
    parser.add_argument(
        "--mission", type=int, default=0, help="robots of a mission run with and without odometry"
    )
    parser.add_argument(
        "--times",
        default="given",
        choices=["given", "azimuth", "none"],
        help="the sweeps' point times: the simulator's, zeroed and read from the azimuth, or zeroed",
    )
    args = parser.parse_args()
    lidars = [name for name in args.lidars.split(",") if name and name != "none"]
    unknown = [name for name in lidars if name not in LIDAR_MODELS]
    if unknown:
        parser.error(f"unknown lidars {unknown}: the models are {', '.join(LIDAR_MODELS)}")
    rows = simulated_rows(lidars, args.duration, args.seed, args.world, args.times)
    if rows:
        table(
            f"lidar odometry on full-rate simulated missions ({args.world}, {args.duration:g} s, "
            f"seed {args.seed}, point times {args.times}); drift: KITTI relative translation error over "
            "10/20/50 m segments",
            ["lidar", "sweeps", "m", "drift % ours", "drift % kiss", "ratio", "fps ours", "fps kiss", "ratio",
             "cpu fps ours", "cpu fps kiss", "ratio", "our failure signs (sweeps)"],
            rows,
        )  # fmt: skip
    if args.mission:
        table(
            f"a {args.mission}-robot full-rate mission ({args.world}, {args.duration:g} s, seed {args.seed}) "
            "with and without its odometry topics: the base station's closures and ATE",
            ["odometry", "closures true", "false", "ATE m per robot", "wall s"],
            mission_rows(args.mission, args.duration, args.seed, args.world),
        )
    kitti = kitti_rows()
    if kitti is None:
        console.print(f"[yellow]no shared data at {DATA}: the KITTI keyframes are skipped[/]")
        return
    table(
        "real KITTI 07 keyframes (HDL-64E, 3-12 m apart): consecutive relative poses against graph.txt",
        ["pair", "m", "trans % ours", "rot deg ours", "trans % kiss", "rot deg kiss"],
        kitti,
    )


if __name__ == "__main__":
    main()
