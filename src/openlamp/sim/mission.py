"""A whole simulated mission: robots leave the gate in turn, explore, come back, and sense all the way.

``simulate_mission`` plans the routes and draws every random quantity that is cheap (odometry, IMU,
detections, UWB, total-station fixes, loop seeds, calibration); the lidar sweeps, which are the cost,
are cast lazily while ``Mission.messages()`` streams everything in time order. Every random stream
has its own generator seeded from (mission seed, robot, stream, index), so a sweep is the same
whatever else is simulated and the same seed always gives the same messages.
"""

from __future__ import annotations

import collections
import heapq
import os
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from openlamp.core import lie
from openlamp.core.geometry import FloatArray
from openlamp.core.messages import (
    ArtifactDetection,
    FiducialObservation,
    Imu,
    LoopSeed,
    Odometry,
    OdometrySource,
    PointCloud,
    SensorMessage,
    TotalStationFix,
    UwbDrop,
    UwbRange,
)
from openlamp.core.records import Trajectory
from openlamp.errors import ConfigError
from openlamp.sim.artifact_placement import Artifact, DetectorConfig, detect, place_artifacts
from openlamp.sim.imu import ImuConfig, simulate_imu
from openlamp.sim.instruments import (
    GateCalibration,
    GateConfig,
    TotalStationConfig,
    calibrate_at_gate,
    station_position,
    total_station_fixes,
)
from openlamp.sim.lidar import LidarConfig, simulate_scan, sweep_poses
from openlamp.sim.odometry import OdometryConfig, OdometryStream, simulate_odometry
from openlamp.sim.routes import RouteConfig, network_graph, plan_routes, route_trajectory
from openlamp.sim.uwb import Beacon, UwbConfig, drop_beacons, measure_ranges
from openlamp.sim.world import TunnelConfig, World

ROBOT_NAMES = ("alpha", "bravo", "charlie", "delta", "echo", "foxtrot", "golf", "hotel")
"""Robot names in order; their initials are the key prefixes (``u`` stays free for UWB beacons)."""
EPOCH_S = 1_700_000_000.0
"""Simulated time starts here (2023-11-14), so that stamps look like the real ones tools expect."""

# Stream numbers for the per-robot random generators.
_ODOMETRY, _IMU, _CAMERA, _UWB, _STATION, _GATE, _SEEDS, _SCAN, _OTHERS_SEEDS = range(9)
_ScanJob = tuple[str, int, int, float, FloatArray, FloatArray, int]
"""A sweep to cast: robot name, robot index, scan index, start stamp, route slice, sweep number."""


class SeedConfig(BaseModel):
    """The visual place recogniser whose proposals (loop seeds) go into the bag, true and false."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    revisit_radius_m: float = Field(3.0, gt=0.0, le=10_000.0)
    """A place is recognised when the robot passes within this distance of where it was before."""
    max_heading_deg: float = Field(45.0, gt=0.0, le=180.0)
    """... facing within this angle of how it faced then (cameras see one way)."""
    min_gap_s: float = Field(60.0, ge=0.0, le=86_400.0)
    recall: float = Field(0.3, ge=0.0, le=1.0)
    """Share of recognisable revisits that produce a seed."""
    spacing_m: float = Field(10.0, gt=0.0, le=10_000.0)
    """Travel between two seeds of one robot."""
    false_per_100m: float = Field(0.5, ge=0.0, le=1000.0)
    """False proposals per 100 m, half of them between look-alike junctions."""
    between_robots: bool = False
    """Also recognise places another robot passed before: seeds between robots, true and false.

    At the same recall, spacing and false rate as a robot's own (each robot has both kinds). Off, a
    mission's seeds are what they were before seeds between robots existed."""


class MissionConfig(BaseModel):
    """Everything that defines a mission; with the same values the same messages come out."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    world: str = "tunnels"
    """``tunnels`` (procedural), ``mine`` (the real mine joined to procedural tunnels) or a file."""
    tunnels: TunnelConfig = TunnelConfig()
    robots: int = Field(3, ge=1, le=len(ROBOT_NAMES))
    duration_s: float | None = Field(900.0, gt=0.0, le=86_400.0)
    """Mission length; robots that start later have less time."""
    distance_m: float | None = Field(None, gt=0.0, le=1_000_000.0)
    """Route length per robot instead of a duration."""
    seed: int = Field(0, ge=0, le=2**63 - 1)
    full_rate: bool = False
    """Every lidar sweep (10 Hz) instead of keyed scans only."""
    scan_spacing_m: float = Field(1.0, gt=0.0, le=10_000.0)
    scan_turn_deg: float = Field(30.0, gt=0.0, le=360.0)
    scan_idle_s: float = Field(5.0, gt=0.0, le=86_400.0)
    """Keyed scans: one per ``scan_spacing_m`` of travel, ``scan_turn_deg`` of turn, or idle period."""
    start_interval_s: float = Field(30.0, ge=0.0, le=86_400.0)
    dwell_s: float = Field(5.0, ge=0.0, le=86_400.0)
    """Each robot stands still at the gate this long before it leaves (gate calibration, IMU at rest)."""
    epoch_s: float = Field(EPOCH_S, ge=0.0, le=4e9)
    artifacts: int = Field(20, ge=0, le=10_000)
    artifact_reach_m: float | None = Field(6.0, gt=0.0, le=10_000.0)
    """Each artifact lies in a corridor a robot drives along, within this distance of its route
    (None: anywhere in the world's corridors, also where no robot goes)."""
    camera_rate_hz: float = Field(2.0, gt=0.0, le=10_000.0)
    uwb_rate_hz: float = Field(1.0, gt=0.0, le=10_000.0)
    route: RouteConfig = RouteConfig()
    lidar: LidarConfig = LidarConfig()
    imu: ImuConfig = ImuConfig()
    lidar_odometry: OdometryConfig = OdometryConfig(kind="lidar", rate_hz=10.0)
    visual_odometry: OdometryConfig = OdometryConfig(kind="visual", rate_hz=20.0)
    wheel_odometry: OdometryConfig = OdometryConfig(kind="wheel", rate_hz=50.0)
    detector: DetectorConfig = DetectorConfig()
    uwb: UwbConfig = UwbConfig()
    gate: GateConfig = GateConfig()
    total_station: TotalStationConfig = TotalStationConfig()
    seeds: SeedConfig = SeedConfig()

    @model_validator(mode="after")
    def _one_length(self) -> MissionConfig:
        if self.duration_s is None and self.distance_m is None:
            raise ValueError("give a duration_s or a distance_m")
        for name, odometry in (
            ("lidar", self.lidar_odometry),
            ("visual", self.visual_odometry),
            ("wheel", self.wheel_odometry),
        ):
            if odometry.kind != name:
                raise ValueError(f"{name}_odometry has kind {odometry.kind!r}")
        offsets = max(len(self.gate.yaw_offsets_deg), len(self.gate.translation_offsets_m))
        if offsets > self.robots:
            raise ValueError(f"gate calibration offsets for {offsets} robots in a mission of {self.robots}")
        return self


@dataclass(frozen=True)
class SeedTruth:
    """A loop seed in the bag and whether it is true (the two places are really the same)."""

    seed: LoopSeed
    true: bool
    distance_m: float


@dataclass
class RobotTruth:
    """A robot's ground truth: its route, its gate calibration, when each odometry source failed."""

    name: str
    trajectory: Trajectory  # T_world_base at the route rate
    calibration: GateCalibration
    failures: dict[str, list[tuple[float, float]]]
    scan_stamps: FloatArray
    odometry: dict[str, OdometryStream] = field(repr=False)


@dataclass
class Mission:
    """A simulated mission: its truth, and its sensor messages streamed in time order."""

    config: MissionConfig
    world: World
    robots: dict[str, RobotTruth]
    artifacts: list[Artifact]
    beacons: list[Beacon]
    station: FloatArray
    seeds: list[SeedTruth]
    _light: list[SensorMessage] = field(repr=False)
    sightings: dict[str, int] = field(default_factory=dict)
    """True detections of each artifact id, over every robot's camera frames (0: never in view)."""

    @property
    def start_s(self) -> float:
        """The first stamp of the mission."""
        return min(float(r.trajectory.stamps[0]) for r in self.robots.values())

    @property
    def end_s(self) -> float:
        """The last stamp of the mission."""
        return max(float(r.trajectory.stamps[-1]) for r in self.robots.values())

    def messages(self, workers: int | None = None) -> Iterator[SensorMessage]:
        """Yield every message of every robot in time order; lidar sweeps are cast as they come.

        ``workers`` processes cast the sweeps (default: one per core, at most 4); 0 casts them
        here. The messages are the same either way, since every sweep has its own random stream.
        """
        count = min(4, os.cpu_count() or 1) if workers is None else workers
        streams: list[Iterator[SensorMessage]] = [iter(self._light)]
        streams.extend(self._imu(index, truth) for index, truth in enumerate(self.robots.values()))
        streams.append(self._scans(count))
        return heapq.merge(*streams, key=lambda m: m.stamp)

    def light_messages(self) -> list[SensorMessage]:
        """Every message but the IMU readings and the lidar sweeps, in time order (none is cast)."""
        return list(self._light)

    def _imu(self, index: int, truth: RobotTruth) -> Iterator[SensorMessage]:
        imu = simulate_imu(truth.trajectory, self.config.imu, _rng(self.config.seed, index, _IMU))
        for stamp, gyro, accel in zip(imu.stamps, imu.gyro, imu.accel, strict=True):
            yield Imu(truth.name, float(stamp), gyro, accel)

    def _scan_jobs(self) -> Iterator[_ScanJob]:
        """Every sweep of the mission in time order, with the slice of route it needs."""
        period = 1.0 / self.config.lidar.rate_hz
        jobs = []
        for index, truth in enumerate(self.robots.values()):
            t = truth.trajectory
            for k, stamp in enumerate(truth.scan_stamps):
                lo = max(0, int(np.searchsorted(t.stamps, stamp)) - 1)
                hi = int(np.searchsorted(t.stamps, stamp + period)) + 1
                # Sweeps since the robot's lidar started (keyed scans skip some): where a solid-state
                # lidar's non-repetitive pattern has got to.
                sweep = round((float(stamp) - float(t.stamps[0])) / period)
                jobs.append((float(stamp), index, k, truth.name, t.stamps[lo:hi], t.poses[lo:hi], sweep))
        jobs.sort(key=lambda j: (j[0], j[1]))
        for stamp, index, k, name, stamps, poses, sweep in jobs:
            yield name, index, k, stamp, stamps, poses, sweep

    def _scans(self, workers: int) -> Iterator[SensorMessage]:
        jobs = self._scan_jobs()
        if workers <= 0:
            _worker_setup(self.world, self.config.lidar, self.config.seed)
            try:
                yield from map(_cast_sweep, jobs)
            finally:
                _WORKER.clear()
            return
        import multiprocessing
        from concurrent.futures import Future, ProcessPoolExecutor

        mesh = self.world.mesh
        bare = World(_bare_mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces)))
        # spawn, not fork: embree's threads do not survive a fork of a process that used them.
        context = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(
            workers,
            mp_context=context,
            initializer=_worker_setup,
            initargs=(bare, self.config.lidar, self.config.seed),
        ) as pool:
            pending: collections.deque[Future[PointCloud]] = collections.deque()
            for job in jobs:
                pending.append(pool.submit(_cast_sweep, job))
                if len(pending) >= 4 * workers:  # bounded: sweeps are big, keep few in flight
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()


_WORKER: dict[str, object] = {}


def _bare_mesh(vertices: FloatArray, faces: np.ndarray) -> object:
    """A mesh with nothing but its vertices and faces (what a worker needs, cheap to pickle)."""
    import trimesh

    return trimesh.Trimesh(vertices, faces, process=False)


def _worker_setup(world: World, lidar: LidarConfig, seed: int) -> None:
    """Keep the world and lidar settings in a worker process for all its sweeps."""
    _WORKER.update(world=world, lidar=lidar, seed=seed)


def _cast_sweep(job: _ScanJob) -> PointCloud:
    """Cast one sweep of one robot (in a worker process or here)."""
    name, index, k, stamp, stamps, poses, sweep = job
    world = _WORKER["world"]
    lidar = _WORKER["lidar"]
    seed = _WORKER["seed"]
    assert isinstance(world, World) and isinstance(lidar, LidarConfig) and isinstance(seed, int)
    # One pose per firing time: per azimuth column of a spinning lidar, per point of a solid-state one.
    firing = sweep_poses(Trajectory(stamps, poses), stamp, np.eye(4), lidar)
    scan = simulate_scan(world, firing, lidar, _rng(seed, index, _SCAN, k), sweep=sweep)
    return PointCloud(name, stamp, scan.points, scan.intensity, scan.ring, scan.time_s)


def _rng(seed: int, robot: int, stream: int, index: int = 0) -> np.random.Generator:
    return np.random.default_rng([seed, robot, stream, index])


def simulate_mission(
    config: MissionConfig, world: World, progress: Callable[[str], None] | None = None
) -> Mission:
    """Plan and draw a mission in ``world``; stream its messages with ``Mission.messages()``."""
    say = progress or (lambda _: None)
    names = ROBOT_NAMES[: config.robots]
    starts = [config.epoch_s + i * config.start_interval_s for i in range(config.robots)]
    say("planning routes")
    trajectories = _robot_trajectories(world, config, names, starts)
    say("placing artifacts, beacons and the total station")
    if config.artifact_reach_m is None:
        artifacts = place_artifacts(world, config.artifacts, config.seed)
    else:
        routes = [t.poses[:, :2, 3] for t in trajectories.values()]
        artifacts = place_artifacts(
            world, config.artifacts, config.seed, routes=routes, reach_m=config.artifact_reach_m
        )
    beacons = drop_beacons(world, trajectories, config.uwb)
    station = station_position(world, config.total_station)
    light: list[SensorMessage] = []
    robots: dict[str, RobotTruth] = {}
    seeds: list[SeedTruth] = []
    sightings = {a.id: 0 for a in artifacts}
    for index, (name, trajectory) in enumerate(trajectories.items()):
        say(f"sensing along {name}'s route")
        robots[name] = _sense(
            world, config, index, name, trajectory, (artifacts, beacons), sightings, light, seeds
        )
    if config.seeds.between_robots:
        between = _seeds_between_robots(world, trajectories, config.seeds, config.seed)
        seeds.extend(between)
        light.extend(s.seed for s in between)
    for beacon in beacons:
        truth = trajectories[beacon.robot]
        pose = lie.interpolate(truth.stamps, truth.poses, np.array([beacon.stamp]))[0]
        local = pose[:3, :3].T @ (beacon.position - pose[:3, 3])
        light.append(UwbDrop(beacon.robot, beacon.stamp, beacon.id, local))
    light.sort(key=lambda m: m.stamp)
    return Mission(config, world, robots, artifacts, beacons, station, seeds, light, sightings)


def _route_budgets(config: MissionConfig, starts: list[float]) -> list[float]:
    """Metres each robot's route may take: the configured distance, or what its time allows."""
    fast = config.route.speed_m_s[1]
    budgets: list[float] = []
    for start in starts:
        if config.distance_m is not None:
            budgets.append(config.distance_m)
            continue
        assert config.duration_s is not None
        available = config.duration_s - (start - config.epoch_s) - config.dwell_s
        if available <= 10.0:
            raise ConfigError(
                f"a {config.duration_s:.0f} s mission leaves robot {len(budgets) + 1} no time to move; "
                "use a longer duration or a shorter start_interval_s"
            )
        budgets.append(0.7 * fast * available)  # turns and slopes slow the robots
    return budgets


def _robot_trajectories(
    world: World, config: MissionConfig, names: tuple[str, ...] | list[str], starts: list[float]
) -> dict[str, Trajectory]:
    """Each robot's true trajectory: a planned route driven from its start, cut at the mission's end."""
    route_cfg = config.route
    budgets = _route_budgets(config, starts)
    for attempt in range(5):
        polylines = plan_routes(world, config.robots, route_cfg, config.seed, budgets)
        moving = [
            route_trajectory(world, polyline, route_cfg, start + config.dwell_s)
            for polyline, start in zip(polylines, starts, strict=True)
        ]
        if config.duration_s is None or attempt == 4:
            break
        # The speed guess is rough: scale each budget by how much of its time the route used.
        end = config.epoch_s + config.duration_s
        used = [(t.stamps[-1] - t.stamps[0]) / max(end - t.stamps[0], 1.0) for t in moving]
        if route_cfg.shared:
            # One route for all: it must fit the robot that leaves last, which has the least time.
            used = [max(used)] * len(used)
        if all(0.9 <= u <= 1.02 for u in used):
            break
        budgets = [b / max(u, 0.2) for b, u in zip(budgets, used, strict=True)]
    if config.duration_s is not None:
        _check_routes_fill(config, moving)
    trajectories: dict[str, Trajectory] = {}
    for name, route in zip(names, moving, strict=True):
        trajectory = _with_dwell(route, config.dwell_s, route_cfg.rate_hz)
        if config.duration_s is not None:
            keep = trajectory.stamps <= config.epoch_s + config.duration_s
            trajectory = Trajectory(trajectory.stamps[keep], trajectory.poses[keep])
        trajectories[name] = trajectory
    return trajectories


def _check_routes_fill(config: MissionConfig, moving: list[Trajectory]) -> None:
    """Refuse a duration longer than the world's routes can fill: the mission would end early, exit 0,
    and its mission.yaml would still say the duration asked."""
    assert config.duration_s is not None
    end = config.epoch_s + config.duration_s
    if max(end - t.stamps[-1] for t in moving) > max(60.0, 0.1 * config.duration_s):
        reached = min(t.stamps[-1] for t in moving) - config.epoch_s
        raise ConfigError(
            f"duration_s = {config.duration_s:g} s: the routes this world allows end after {reached:,.0f} s "
            "(a robot has seen all it can reach); give a shorter duration_s, or distance_m"
        )


def _sense(
    world: World,
    config: MissionConfig,
    index: int,
    name: str,
    trajectory: Trajectory,
    landmarks: tuple[list[Artifact], list[Beacon]],
    sightings: dict[str, int],
    light: list[SensorMessage],
    seeds: list[SeedTruth],
) -> RobotTruth:
    """Draw what robot ``index`` senses along its route into ``light`` (and its seeds); return its truth."""
    artifacts, beacons = landmarks
    calibration = calibrate_at_gate(
        trajectory.poses[0], config.gate, _rng(config.seed, index, _GATE), robot=index
    )
    light.append(
        FiducialObservation(
            name, float(trajectory.stamps[0]), calibration.T_world_start_reported, calibration.covariance
        )
    )
    odometry: dict[str, OdometryStream] = {}
    failures: dict[str, list[tuple[float, float]]] = {}
    for number, source_cfg in enumerate(
        (config.lidar_odometry, config.visual_odometry, config.wheel_odometry)
    ):
        rng = _rng(config.seed, index, _ODOMETRY, number)
        stream = simulate_odometry(trajectory, world, source_cfg, rng)
        odometry[source_cfg.kind] = stream
        failures[source_cfg.kind] = _episodes(stream)
        light.extend(_odometry_messages(name, stream))
    light.extend(
        _detections(world, name, trajectory, artifacts, config, _rng(config.seed, index, _CAMERA), sightings)
    )
    light.extend(_uwb(world, name, trajectory, beacons, config, _rng(config.seed, index, _UWB)))
    fixes = total_station_fixes(
        world, name, trajectory, config.total_station, _rng(config.seed, index, _STATION)
    )
    light.extend(TotalStationFix(name, f.stamp, f.position) for f in fixes)
    robot_seeds = _loop_seeds(world, name, trajectory, config.seeds, _rng(config.seed, index, _SEEDS))
    seeds.extend(robot_seeds)
    light.extend(s.seed for s in robot_seeds)
    return RobotTruth(name, trajectory, calibration, failures, _scan_stamps(trajectory, config), odometry)


def _with_dwell(moving: Trajectory, dwell_s: float, rate_hz: float) -> Trajectory:
    """Prepend ``dwell_s`` of standing still at the route's first pose."""
    count = round(dwell_s * rate_hz)
    if count == 0:
        return moving
    poses = np.concatenate([np.repeat(moving.poses[:1], count, axis=0), moving.poses])
    # One uniform grid (an IMU needs it), not two joined ones with a rounding seam.
    stamps = moving.stamps[0] + (np.arange(len(poses)) - count) / rate_hz
    return Trajectory(stamps, poses)


def _episodes(stream: OdometryStream) -> list[tuple[float, float]]:
    """Return the (start, end) stamps of each run of failing increments."""
    flags = np.r_[False, stream.failing, False].astype(np.int8)
    edges = np.diff(flags)
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    stamps = stream.trajectory.stamps
    return [(float(stamps[a]), float(stamps[b])) for a, b in zip(starts, ends, strict=True)]


def _odometry_messages(robot: str, stream: OdometryStream) -> Iterator[Odometry]:
    """Odometry in its own frame (identity at the first message), with the increment covariances."""
    poses = stream.trajectory.poses
    T_odom_world = lie.inverse(poses[:1])[0]
    source: OdometrySource = stream.kind  # type: ignore[assignment]
    first = np.diag(np.full(6, 1e-12))
    for k, (stamp, pose) in enumerate(zip(stream.trajectory.stamps, poses, strict=True)):
        covariance = first if k == 0 else stream.covariances[k - 1]
        yield Odometry(robot, float(stamp), source, T_odom_world @ pose, covariance)


def _detections(
    world: World,
    robot: str,
    trajectory: Trajectory,
    artifacts: list[Artifact],
    config: MissionConfig,
    rng: np.random.Generator,
    sightings: dict[str, int],
) -> Iterator[ArtifactDetection]:
    """Camera frames at ``camera_rate_hz``; each detection with the covariance of its noise model.

    Every true detection is counted in ``sightings``, which holds every artifact id.
    """
    stamps = np.arange(trajectory.stamps[0], trajectory.stamps[-1], 1.0 / config.camera_rate_hz)
    poses = lie.interpolate(trajectory.stamps, trajectory.poses, stamps)
    for stamp, pose in zip(stamps, poses, strict=True):
        for found in detect(world, pose, artifacts, config.detector, rng):
            if found.truth_id is not None:
                sightings[found.truth_id] += 1
            yield ArtifactDetection(
                robot,
                float(stamp),
                found.cls,
                found.position_sensor,
                _detection_covariance(found.position_sensor, config.detector),
            )


def _detection_covariance(local: FloatArray, config: DetectorConfig) -> FloatArray:
    """Covariance of a range-and-bearing position: long along the line of sight, narrow across it."""
    distance = max(float(np.linalg.norm(local)), 1e-3)
    direction = local / distance
    basis = np.linalg.svd(direction[None, :])[2]  # first row is the line of sight
    basis[0] = direction
    sigmas = np.array(
        [
            config.range_noise * distance,
            config.bearing_noise_rad * distance,
            config.bearing_noise_rad * distance,
        ]
    )
    sigmas = np.maximum(sigmas, 0.01)
    return np.asarray(basis.T @ np.diag(sigmas**2) @ basis, dtype=float)


def _uwb(
    world: World,
    robot: str,
    trajectory: Trajectory,
    beacons: list[Beacon],
    config: MissionConfig,
    rng: np.random.Generator,
) -> Iterator[UwbRange]:
    """Ranges at ``uwb_rate_hz`` to every beacon already on the ground and in radio range."""
    if not beacons:
        return
    stamps = np.arange(trajectory.stamps[0], trajectory.stamps[-1], 1.0 / config.uwb_rate_hz)
    positions = lie.interpolate(trajectory.stamps, trajectory.poses, stamps)[:, :3, 3]
    for stamp, position in zip(stamps, positions, strict=True):
        for reading in measure_ranges(world, float(stamp), position, beacons, config.uwb, rng):
            yield UwbRange(robot, reading.stamp, reading.beacon_id, reading.range_m, config.uwb.range_noise_m)


def _scan_stamps(trajectory: Trajectory, config: MissionConfig) -> FloatArray:
    """Sweep start times: every sweep (full rate) or keyed scans by travel, turn or idle time."""
    period = 1.0 / config.lidar.rate_hz
    grid = np.arange(trajectory.stamps[0], trajectory.stamps[-1] - period, period)
    if config.full_rate or len(grid) == 0:
        return grid
    poses = lie.interpolate(trajectory.stamps, trajectory.poses, grid)
    keep = [0]
    for k in range(1, len(grid)):
        last = poses[keep[-1]]
        moved = float(np.linalg.norm(poses[k, :3, 3] - last[:3, 3]))
        turned = float(np.degrees(lie.rotation_angle(lie.inverse(last[None]) @ poses[k][None])[0]))
        if (
            moved >= config.scan_spacing_m
            or turned >= config.scan_turn_deg
            or grid[k] - grid[keep[-1]] >= config.scan_idle_s
        ):
            keep.append(k)
    return np.asarray(grid[keep], dtype=float)


def _loop_seeds(
    world: World, robot: str, trajectory: Trajectory, config: SeedConfig, rng: np.random.Generator
) -> list[SeedTruth]:
    """Place-recogniser proposals along one robot's route: revisits it recognises, and false ones."""
    positions = trajectory.positions
    step = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))]
    marks = np.searchsorted(step, np.arange(0.0, step[-1], 1.0))  # one place per metre of travel
    stamps, where = trajectory.stamps[marks], positions[marks]
    heading = trajectory.poses[marks, :3, 0]
    junctions = network_graph(world)[0] if world.segments else np.zeros((0, 2))
    near_junction = (
        np.min(np.linalg.norm(where[:, None, :2] - junctions[None], axis=2), axis=1) < 5.0
        if len(junctions)
        else np.zeros(len(marks), dtype=bool)
    )
    cos_max = np.cos(np.radians(config.max_heading_deg))
    out: list[SeedTruth] = []
    last_seed = -np.inf
    for i in range(len(marks)):
        if step[marks[i]] - last_seed < config.spacing_m:
            continue
        earlier = stamps < stamps[i] - config.min_gap_s
        if not earlier.any():
            continue
        gaps = np.linalg.norm(where - where[i], axis=1)
        facing = heading @ heading[i] >= cos_max
        match = np.flatnonzero(earlier & facing & (gaps < config.revisit_radius_m))
        if len(match) and rng.random() < config.recall:
            j = int(match[np.argmin(gaps[match])])
            out.append(
                SeedTruth(
                    LoopSeed(robot, float(stamps[i]), robot, float(stamps[j]), 0.8), True, float(gaps[j])
                )
            )
            last_seed = step[marks[i]]
    travelled = float(step[-1])
    for _ in range(int(rng.poisson(config.false_per_100m * travelled / 100.0))):
        i = int(rng.integers(len(marks)))
        far = (stamps < stamps[i] - config.min_gap_s) & (np.linalg.norm(where - where[i], axis=1) > 20.0)
        if near_junction[i] and rng.random() < 0.5:
            far &= near_junction  # the look-alike junction: the hard false seed
        pool = np.flatnonzero(far)
        if not len(pool):
            continue
        j = int(pool[rng.integers(len(pool))])
        gap = float(np.linalg.norm(where[i] - where[j]))
        out.append(SeedTruth(LoopSeed(robot, float(stamps[i]), robot, float(stamps[j]), 0.6), False, gap))
    out.sort(key=lambda s: s.seed.stamp)
    return out


def _places(trajectory: Trajectory) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """One place per metre of travel along a route: travel (m), stamps, positions, headings."""
    positions = trajectory.positions
    step = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(positions, axis=0), axis=1))]
    marks = np.searchsorted(step, np.arange(0.0, step[-1], 1.0))
    return step[marks], trajectory.stamps[marks], positions[marks], trajectory.poses[marks, :3, 0]


def _seeds_between_robots(
    world: World, trajectories: dict[str, Trajectory], config: SeedConfig, mission_seed: int
) -> list[SeedTruth]:
    """Place-recogniser proposals naming a place another robot passed before: true ones where it did
    (within ``revisit_radius_m``, facing alike), false ones anywhere else it was, more than 20 m away."""
    places = {name: _places(t) for name, t in trajectories.items()}
    junctions = network_graph(world)[0] if world.segments else np.zeros((0, 2))
    cos_max = np.cos(np.radians(config.max_heading_deg))
    out: list[SeedTruth] = []
    for index, (name, (travel, stamps, where, heading)) in enumerate(places.items()):
        rng = _rng(mission_seed, index, _OTHERS_SEEDS)
        others = [(other, p) for other, p in places.items() if other != name]
        last_seed = -np.inf
        for i in range(len(stamps) if others else 0):
            if travel[i] - last_seed < config.spacing_m:
                continue
            found: list[tuple[float, str, float]] = []
            for other, (_, o_stamps, o_where, o_heading) in others:
                gaps = np.linalg.norm(o_where - where[i], axis=1)
                match = np.flatnonzero((o_stamps < stamps[i]) & (o_heading @ heading[i] >= cos_max))
                match = match[gaps[match] < config.revisit_radius_m]
                if len(match):
                    j = int(match[np.argmin(gaps[match])])
                    found.append((float(gaps[j]), other, float(o_stamps[j])))
            if found and rng.random() < config.recall:
                gap, other, other_stamp = min(found)
                out.append(SeedTruth(LoopSeed(name, float(stamps[i]), other, other_stamp, 0.8), True, gap))
                last_seed = travel[i]
        for _ in range(int(rng.poisson(config.false_per_100m * float(travel[-1]) / 100.0)) if others else 0):
            i = int(rng.integers(len(stamps)))
            other, (_, o_stamps, o_where, _) = others[int(rng.integers(len(others)))]
            gaps = np.linalg.norm(o_where - where[i], axis=1)
            far = (o_stamps < stamps[i]) & (gaps > 20.0)
            if len(junctions) and _near(junctions, where[i : i + 1])[0] and rng.random() < 0.5:
                far &= _near(junctions, o_where)  # the look-alike junction: the hard false seed
            pool = np.flatnonzero(far)
            if len(pool):
                j = int(pool[rng.integers(len(pool))])
                seed = LoopSeed(name, float(stamps[i]), other, float(o_stamps[j]), 0.6)
                out.append(SeedTruth(seed, False, float(gaps[j])))
    out.sort(key=lambda s: s.seed.stamp)
    return out


def _near(junctions: FloatArray, where: FloatArray) -> np.ndarray:
    """Which places lie within 5 m of a junction of the tunnel network."""
    return np.asarray(np.min(np.linalg.norm(where[:, None, :2] - junctions[None], axis=2), axis=1) < 5.0)
