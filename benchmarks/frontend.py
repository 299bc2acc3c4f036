"""Front-end benchmark: odometry fusion, pose interpolation, scan filtering and deskewing.

A simulated one-robot mission is replayed the way ``RobotLamp`` does it: odometry and IMU into the
fusion, ``advance`` every 0.1 s of mission, and every keyed scan deskewed along the fused odometry
and filtered. Each step is timed with the current code and with the code it replaced, kept in this
file (the ``_reference_*`` functions and ``_ReferenceFusion``, verbatim but for their names) and
run in the same process on the same inputs: the ratio new/old is what the rewrite bought, and the
last column is the largest difference between their outputs (they must agree to rounding).

Rows: ``OdometryFusion.advance`` per 0.1 s step, and its ``add_odometry``/``add_imu`` per step;
``lie.interpolate`` per call on the calls the fusion makes (windows of a few poses, two times) and
on the sweep-sized calls of deskewing (one per firing time); ``deskew`` per scan (its pose callback
interpolates, as the robot's does); ``filter_scan`` per scan and, inside it, ``remove_isolated`` and
the fine ``voxel_downsample``; and filter plus deskew together, the robot's cost per keyed scan.

Run: .venv/bin/python benchmarks/frontend.py [--quick]   (--quick: a 40 s mission, two repeats, not three)
"""

from __future__ import annotations

import bisect
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from common import table
from openlamp.core import lie
from openlamp.core.geometry import FloatArray
from openlamp.core.lie import skew
from openlamp.core.messages import ODOMETRY_SOURCES, Imu, Odometry, PointCloud
from openlamp.errors import DataError
from openlamp.frontend import scan_filter
from openlamp.frontend.fusion import GRAVITY_M_S2, FusedIncrement, FusionConfig, OdometryFusion
from openlamp.frontend.scan_filter import (
    _MAX_VOXEL_STEPS,
    _MIN_VOXEL_M,
    _TARGET_TOLERANCE,
    ScanFilterConfig,
    _closer,
    deskew,
    filter_scan,
)
from openlamp.sim.mission import MissionConfig, simulate_mission
from openlamp.sim.world import procedural_tunnels

STEP_S = 0.1
"""The robot steps its node (and so advances the fusion) every 0.1 s of mission."""


@dataclass
class Timing:
    """Seconds per call of the reference and of the current code, over the same calls."""

    reference: float
    new: float
    calls: int
    max_diff: float


def compare(
    repeats: int, reference: Callable[[Any], Any], new: Callable[[Any], Any], inputs: list[Any], block: int
) -> tuple[float, float]:
    """Seconds per input of each function: every block of inputs is run by the two in turn,
    ``repeats`` times, and the shortest run of each counts. A shared machine's load changes by the
    second: so measured, a busy moment weighs on both alike."""
    total = [0.0, 0.0]
    for at in range(0, len(inputs), block):
        chunk = inputs[at : at + block]
        best = [np.inf, np.inf]
        for _ in range(repeats):
            for k, fn in enumerate((reference, new)):
                start = time.perf_counter()
                for item in chunk:
                    fn(item)
                best[k] = min(best[k], time.perf_counter() - start)
        total = [total[0] + best[0], total[1] + best[1]]
    return total[0] / len(inputs), total[1] / len(inputs)


# ------------------------------------------------------------------------------------ the mission


@dataclass
class Inputs:
    """The robot's odometry and IMU stream in time order, and its keyed scans."""

    stream: list[Odometry | Imu]
    clouds: list[PointCloud]


def mission_inputs(duration_s: float) -> Inputs:
    """Simulate a one-robot mission and keep what the front end is fed."""
    config = MissionConfig(robots=1, duration_s=duration_s, seed=1)
    mission = simulate_mission(config, procedural_tunnels(config.tunnels, config.seed))
    stream: list[Odometry | Imu] = []
    clouds: list[PointCloud] = []
    for message in mission.messages():
        if isinstance(message, Odometry | Imu):
            stream.append(message)
        elif isinstance(message, PointCloud) and len(message.points):
            clouds.append(message)
    return Inputs(stream, clouds)


# ----------------------------------------------------------------------------------------- fusion


@dataclass
class Replay:
    """What one fusion said over the stream, and the seconds it spent in each 0.1 s step."""

    increments: list[FusedIncrement]
    advance_s: FloatArray  # per step
    ingest_s: FloatArray  # per step: add_odometry and add_imu of the messages before it


def replay(fusions: list[Any], stream: list[Odometry | Imu]) -> list[Replay]:
    """Feed the stream and advance every 0.1 s of it, as ``RobotLamp.handle`` and ``step`` do.

    Several fusions go in lockstep, message by message and step by step, so that a busy moment of
    the machine falls on all of them alike.
    """
    out: list[list[FusedIncrement]] = [[] for _ in fusions]
    advance: list[list[float]] = [[] for _ in fusions]
    ingest: list[list[float]] = [[0.0] for _ in fusions]
    next_step = stream[0].stamp + STEP_S
    clock = time.perf_counter
    for message in stream:
        while message.stamp >= next_step:
            for k, fusion in enumerate(fusions):
                start = clock()
                out[k].extend(fusion.advance(next_step))
                advance[k].append(clock() - start)
                ingest[k].append(0.0)
            next_step += STEP_S
        for k, fusion in enumerate(fusions):
            start = clock()
            if isinstance(message, Odometry):
                fusion.add_odometry(message)
            else:
                fusion.add_imu(message)
            ingest[k][-1] += clock() - start
    return [
        Replay(o, np.array(a), np.array(i[: len(a)])) for o, a, i in zip(out, advance, ingest, strict=True)
    ]


def increment_difference(a: list[FusedIncrement], b: list[FusedIncrement]) -> tuple[float, int]:
    """The largest difference of the increments' poses and covariances, and how many ticks differ in
    anything else (span, sources used, failures, standing still)."""
    if len(a) != len(b):
        return np.inf, abs(len(a) - len(b))
    diff, other = 0.0, 0
    for x, y in zip(a, b, strict=True):
        diff = max(diff, float(np.abs(x.T - y.T).max()), float(np.abs(x.covariance - y.covariance).max()))
        other += (x.start, x.end, x.used, x.failures, x.stationary) != (
            y.start,
            y.end,
            y.used,
            y.failures,
            y.stationary,
        )
    return diff, other


def fusion_timings(
    stream: list[Odometry | Imu], repeats: int
) -> tuple[Timing, Timing, int, list[FusedIncrement]]:
    """Advance and ingest per step of the reference and the current fusion; also their disagreements."""
    runs = [replay([_ReferenceFusion(), OdometryFusion()], stream) for _ in range(repeats)]
    old, new = runs[0]
    diff, other = increment_difference(old.increments, new.increments)

    def best(k: int, what: str) -> float:
        """Seconds per step: each step's shortest time over the repeats, averaged."""
        return float(np.min([getattr(run[k], what) for run in runs], axis=0).mean())

    steps = len(old.advance_s)
    advance = Timing(best(0, "advance_s"), best(1, "advance_s"), steps, diff)
    ingest = Timing(best(0, "ingest_s"), best(1, "ingest_s"), steps, 0.0)
    return advance, ingest, other, old.increments


# ---------------------------------------------------------------------------------- interpolation


def fusion_interpolations(stream: list[Odometry | Imu]) -> list[tuple[FloatArray, FloatArray, FloatArray]]:
    """The (stamps, poses, query) of every interpolation the reference fusion made over the stream: a
    window of a few poses and the tick's two ends, per source and tick (the current fusion batches
    them across sources instead)."""
    calls: list[tuple[FloatArray, FloatArray, FloatArray]] = []
    original = _reference_interpolate

    def spy(stamps: FloatArray, poses: FloatArray, query: FloatArray) -> FloatArray:
        calls.append((np.array(stamps), np.array(poses), np.array(query)))
        return original(stamps, poses, query)

    module = globals()
    module["_reference_interpolate"] = spy
    try:
        replay([_ReferenceFusion()], stream)
    finally:
        module["_reference_interpolate"] = original
    return calls


def interpolation_timing(calls: list[tuple[FloatArray, FloatArray, FloatArray]], repeats: int) -> Timing:
    """lie.interpolate against the reference on the same calls."""
    diff = max(float(np.abs(lie.interpolate(*c) - _reference_interpolate(*c)).max()) for c in calls)
    # Blocks of about 2000 query times: a few milliseconds of the reference each.
    block = max(1, 2000 // max(len(c[2]) for c in calls))
    old, new = compare(
        repeats, lambda c: _reference_interpolate(*c), lambda c: lie.interpolate(*c), calls, block
    )
    return Timing(old, new, len(calls), diff)


# ------------------------------------------------------------------------------------------ scans


@dataclass
class Sweep:
    """A keyed scan and the fused odometry around it, as ``RobotLamp._on_scan`` has them."""

    cloud: PointCloud
    start: FloatArray  # T_odom_base at the sweep's stamp
    stamps: FloatArray
    poses: FloatArray


def sweeps(clouds: list[PointCloud], increments: list[FusedIncrement]) -> list[Sweep]:
    """Each keyed scan inside the fused span, with the fused poses of its sweep (0.25 s of them)."""
    stamps = np.array([increments[0].start] + [i.end for i in increments])
    poses = [np.eye(4)]
    for increment in increments:
        poses.append(poses[-1] @ increment.T)
    stack = np.array(poses)
    out = []
    for cloud in clouds:
        if not stamps[0] <= cloud.stamp <= stamps[-1] - 0.25:
            continue
        i = int(np.searchsorted(stamps, cloud.stamp))
        start = lie.interpolate(stamps[max(0, i - 1) : i + 1], stack[max(0, i - 1) : i + 1], cloud.stamp)[0]
        lo = max(0, i - 1)
        hi = int(np.searchsorted(stamps, cloud.stamp + 0.25)) + 1
        out.append(Sweep(cloud, start, stamps[lo:hi], stack[lo:hi]))
    return out


def motion(sweep: Sweep, interpolate: Callable[[FloatArray, FloatArray, FloatArray], FloatArray]) -> Any:
    """The robot's ``T_start_at`` callback for this sweep, interpolating with ``interpolate``."""
    inverse_start = lie.inverse(sweep.start[None])[0]

    def T_start_at(times: FloatArray) -> FloatArray:
        return np.asarray(inverse_start[None] @ interpolate(sweep.stamps, sweep.poses, np.atleast_1d(times)))

    return T_start_at


def scan_timings(scans: list[Sweep], repeats: int) -> dict[str, Timing]:
    """deskew, filter_scan and the steps inside it, against the reference, per scan."""
    config = ScanFilterConfig()
    k, r, fine_m = config.outlier_neighbours, config.outlier_radius_m, 0.5 * config.voxel_m
    deskewed = [_reference_deskew(s.cloud, motion(s, _reference_interpolate)) for s in scans]
    cropped = [_crop(p, config) for p in deskewed]
    fine = [_reference_voxel_downsample(p, fine_m) for p in cropped]
    sweep_calls = [
        (s.stamps, s.poses, s.cloud.stamp + np.unique(s.cloud.time_s.astype(float))) for s in scans
    ]
    # (reference, current, inputs) of each step, the steps inside filter_scan on their own inputs:
    # the cropped scan, and its fine voxel grid.
    cases: dict[str, tuple[Callable[[Any], FloatArray], Callable[[Any], FloatArray], list[Any]]] = {
        "deskew": (
            lambda s: _reference_deskew(s.cloud, motion(s, _reference_interpolate)),
            lambda s: deskew(s.cloud, motion(s, lie.interpolate)),
            scans,
        ),
        "filter_scan": (
            lambda p: _reference_filter_scan(p, config),
            lambda p: filter_scan(p, config),
            deskewed,
        ),
        "voxel_downsample (fine grid)": (
            lambda p: _reference_voxel_downsample(p, fine_m),
            lambda p: scan_filter.voxel_downsample(p, fine_m),
            cropped,
        ),
        "remove_isolated": (
            lambda p: _reference_remove_isolated(p, k, r),
            lambda p: scan_filter.remove_isolated(p, k, r),
            fine,
        ),
    }
    out = {"interpolate (sweep)": interpolation_timing(sweep_calls, repeats)}
    for name, (reference, new, inputs) in cases.items():
        old_s, new_s = compare(repeats, reference, new, inputs, block=1)  # one scan is milliseconds
        diff = _cloud_difference([reference(i) for i in inputs], [new(i) for i in inputs])
        out[name] = Timing(old_s, new_s, len(inputs), diff)
    both = out["deskew"], out["filter_scan"]
    out["deskew + filter_scan"] = Timing(
        sum(t.reference for t in both), sum(t.new for t in both), len(scans), max(t.max_diff for t in both)
    )
    return out


def _crop(points: FloatArray, config: ScanFilterConfig) -> FloatArray:
    points = points[np.all(np.isfinite(points), axis=1)]
    distance = np.linalg.norm(points, axis=1)
    return points[(distance >= config.min_range_m) & (distance <= config.max_range_m)]


def _cloud_difference(a: list[FloatArray], b: list[FloatArray]) -> float:
    """The largest coordinate difference of two lists of clouds (infinite if any two differ in size)."""
    if any(x.shape != y.shape for x, y in zip(a, b, strict=True)):
        return np.inf
    return max((float(np.abs(x - y).max()) for x, y in zip(a, b, strict=True) if len(x)), default=0.0)


# ------------------------------------------------------------------------------------------- main


def main() -> None:
    """Print the front-end table."""
    quick = "--quick" in sys.argv[1:]
    duration, repeats = (40.0, 2) if quick else (120.0, 3)
    inputs = mission_inputs(duration)
    advance, ingest, other, increments = fusion_timings(inputs.stream, repeats)
    calls = fusion_interpolations(inputs.stream)
    small = interpolation_timing(calls, repeats)
    scans = scan_timings(sweeps(inputs.clouds, increments), repeats)
    rows: list[tuple[str, Timing, str]] = [
        ("OdometryFusion.advance, per 0.1 s step", advance, "<= 0.25"),
        ("OdometryFusion.add_odometry + add_imu, per step", ingest, ""),
        ("lie.interpolate, fusion's calls (a few poses, 2 times)", small, "<= 0.20"),
        ("lie.interpolate, a sweep's firing times", scans["interpolate (sweep)"], ""),
        ("deskew (with its interpolation), per scan", scans["deskew"], ""),
        ("filter_scan, per scan", scans["filter_scan"], ""),
        ("  remove_isolated, per scan", scans["remove_isolated"], ""),
        ("  voxel_downsample (fine grid), per scan", scans["voxel_downsample (fine grid)"], ""),
        ("deskew + filter_scan, per scan", scans["deskew + filter_scan"], "<= 0.33"),
    ]
    table(
        f"front end over a {duration:.0f} s one-robot mission (best of {repeats}); "
        f"ticks that differ in sources, failures or span: {other}",
        ["call", "calls", "reference", "new", "new/old", "target", "max |new - old|"],
        [
            [
                name,
                str(t.calls),
                _duration(t.reference),
                _duration(t.new),
                f"{t.new / t.reference:.3f}",
                target,
                f"{t.max_diff:.1e}",
            ]
            for name, t, target in rows
        ],
    )


def _duration(seconds: float) -> str:
    return f"{seconds * 1e3:.2f} ms" if seconds >= 1e-3 else f"{seconds * 1e6:.1f} us"


# ------------------------------------------------------------------- the code the rewrite replaced
# Copied from src/openlamp/frontend/fusion.py, scan_filter.py and core/lie.py as they were before
# (renamed only), so that every run measures its own baseline on the same machine and inputs.


@dataclass
class _ReferenceHistory:
    stamps: list[float] = field(default_factory=list)
    poses: list[FloatArray] = field(default_factory=list)
    covariances: list[FloatArray] = field(default_factory=list)  # of the increment ending at each stamp


class _ReferenceFusion:
    """The fusion as it was before the rewrite (openlamp.frontend.fusion.OdometryFusion), verbatim."""

    def __init__(
        self, config: FusionConfig | None = None, sources: tuple[str, ...] = ODOMETRY_SOURCES
    ) -> None:
        """Fuse the named sources (absent ones are simply never heard from)."""
        self.config = config or FusionConfig()
        self.sources = sources
        self._history = {s: _ReferenceHistory() for s in sources}
        self._imu: deque[tuple[float, FloatArray, FloatArray]] = deque()
        self._next_tick: float | None = None
        self._window: deque[dict[str, FloatArray]] = deque(maxlen=self.config.window_ticks)
        self._degenerate_stamps: list[float] = []
        self._degenerate: list[FloatArray] = []  # weak unit directions (k, 3) from each stamp on
        self.rejected: dict[str, int] = {}
        self.failing_ticks: dict[str, int] = dict.fromkeys(sources, 0)
        self.ticks = 0

    def _reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def add_odometry(self, message: Odometry) -> bool:
        """Take one odometry message; return False (and count why) when it is rejected."""
        history = self._history.get(message.source)
        if history is None:
            self._reject(f"unknown source {message.source}")
            return False
        T = np.asarray(message.T_odom_base, dtype=float)
        cov = np.asarray(message.covariance, dtype=float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)) or not np.all(np.isfinite(message.stamp)):
            self._reject(f"{message.source}: non-finite pose")
            return False
        if cov.shape != (6, 6) or not np.all(np.isfinite(cov)) or np.any(np.diag(cov) < 0):
            self._reject(f"{message.source}: bad covariance")
            return False
        if history.stamps and message.stamp <= history.stamps[-1]:
            self._reject(f"{message.source}: stamp not after the previous one")
            return False
        history.stamps.append(float(message.stamp))
        history.poses.append(T)
        history.covariances.append(cov)
        if self._next_tick is None:
            self._next_tick = float(message.stamp)
        return True

    def add_imu(self, message: Imu) -> bool:
        """Take one IMU reading; return False (and count why) when it is rejected."""
        if not (np.all(np.isfinite(message.gyro)) and np.all(np.isfinite(message.accel))):
            self._reject("imu: non-finite reading")
            return False
        if self._imu and message.stamp <= self._imu[-1][0]:
            self._reject("imu: stamp not after the previous one")
            return False
        self._imu.append(
            (float(message.stamp), np.asarray(message.gyro, float), np.asarray(message.accel, float))
        )
        return True

    def set_degeneracy(self, stamp: float, weak_directions: FloatArray) -> None:
        """From ``stamp`` on, the lidar cannot see motion along these base-frame unit directions."""
        weak = np.asarray(weak_directions, dtype=float).reshape(-1, 3)
        if not np.all(np.isfinite(weak)):
            self._reject("degeneracy: non-finite direction")
            return
        self._degenerate_stamps.append(float(stamp))
        self._degenerate.append(weak)

    def advance(self, now: float) -> list[FusedIncrement]:
        """Return the increments of every tick that ends by ``now`` and whose sources have reported."""
        out: list[FusedIncrement] = []
        if self._next_tick is None:
            return out
        step = self.config.tick_s
        while True:
            start = self._next_tick
            end = start + step
            latest = max((h.stamps[-1] for h in self._history.values() if h.stamps), default=start)
            if end > now or end > latest:
                break  # the future, or past the last thing any source said
            waiting = [
                s
                for s, h in self._history.items()
                if h.stamps and h.stamps[-1] < end and now - h.stamps[-1] < self.config.silence_s
            ]
            if waiting and now < end + self.config.silence_s:
                break  # a live source has not reported past this tick yet
            out.append(self._fuse(start, end))
            self._next_tick = end
        self._trim()
        return out

    def _trim(self) -> None:
        """Forget what no future tick can need (keeps memory flat over a long mission)."""
        if self._next_tick is None:
            return
        keep_from = self._next_tick - 2.0
        for h in self._history.values():
            cut = max(0, bisect.bisect_left(h.stamps, keep_from) - 2)
            if cut > 1000:
                del h.stamps[:cut], h.poses[:cut], h.covariances[:cut]
        while len(self._imu) > 2 and self._imu[1][0] < keep_from:
            self._imu.popleft()

    def _increment(self, source: str, start: float, end: float) -> tuple[FloatArray, FloatArray] | None:
        """The source's motion over [start, end] and its covariance, or None if it cannot say."""
        h = self._history[source]
        if len(h.stamps) < 2 or h.stamps[0] > start or h.stamps[-1] < end:
            return None
        # Bisect the list itself: converting the whole history every tick was the fusion's hot spot.
        lo = max(0, bisect.bisect_left(h.stamps, start) - 1)
        hi = min(len(h.stamps), bisect.bisect_left(h.stamps, end) + 1)
        window = np.asarray(h.stamps[lo:hi])
        poses = np.asarray(h.poses[lo:hi])
        a, b = _reference_interpolate(window, poses, np.array([start, end]))
        # Sum the reported increment covariances, each weighted by its overlap with the tick.
        cov = np.zeros((6, 6))
        for k in range(lo + 1, hi):
            t0, t1 = h.stamps[k - 1], h.stamps[k]
            overlap = max(0.0, min(t1, end) - max(t0, start)) / max(t1 - t0, 1e-9)
            cov += overlap * h.covariances[k]
        return lie.inverse(a[None])[0] @ b, cov

    def accelerations(self, start: float, end: float) -> list[FloatArray]:
        """The accelerometer readings kept between ``start`` and ``end`` (the last two seconds or so)."""
        return [a for t, _, a in self._imu if start <= t <= end]

    def _gyro(self, start: float, end: float) -> tuple[FloatArray | None, bool]:
        """Rotation over [start, end] from the gyro, and whether the IMU says the robot stands still."""
        readings = [(t, g, a) for t, g, a in self._imu if start - 0.05 <= t < end]
        if len(readings) < 2 or readings[0][0] > start + 1e-6:
            return None, False
        # Each reading holds until the next one; integrate exactly the part inside [start, end].
        R = np.eye(3)
        bounds = [t for t, _, _ in readings[1:]] + [end]
        for (t0, g, _), t1 in zip(readings, bounds, strict=True):
            span = min(t1, end) - max(t0, start)
            if span > 0:
                R = R @ Rotation.from_rotvec(g * span).as_matrix()
        gyro = np.array([g for _, g, _ in readings])
        accel = np.array([a for _, _, a in readings])
        still = bool(
            np.all(np.linalg.norm(gyro, axis=1) < self.config.stationary_gyro_rad_s)
            and np.all(
                np.abs(np.linalg.norm(accel, axis=1) - GRAVITY_M_S2) < self.config.stationary_accel_m_s2
            )
        )
        return R, still

    def _weak_directions(self, stamp: float) -> FloatArray:
        i = bisect.bisect_right(self._degenerate_stamps, stamp) - 1
        return self._degenerate[i] if i >= 0 else np.zeros((0, 3))

    def _fuse(self, start: float, end: float) -> FusedIncrement:
        cfg = self.config
        self.ticks += 1
        failures: dict[str, str] = {}
        increments: dict[str, tuple[FloatArray, FloatArray]] = {}
        for source in self.sources:
            got = self._increment(source, start, end)
            if got is None:
                if self._history[source].stamps:
                    failures[source] = "silent"
                continue
            increments[source] = got
        gyro, still = self._gyro(start, end)
        # An IMU cannot tell rest from constant velocity: the odometry must agree that nothing moved.
        moving = [float(np.linalg.norm(T[:3, 3])) for T, _ in increments.values()]
        still = still and bool(moving) and float(np.median(moving)) < cfg.stationary_motion_m
        if still:
            cov = np.diag(np.r_[np.full(3, cfg.min_sigma_rad**2), np.full(3, cfg.stationary_sigma_m**2)])
            self._window.append({s: np.zeros(3) for s in increments})
            return FusedIncrement(start, end, np.eye(4), cov, (), failures, stationary=True)
        translations = {s: T[:3, 3] for s, (T, _) in increments.items()}
        self._window.append(translations)
        healthy = self._check(increments, gyro, failures)
        weak = self._weak_directions(start)
        if "lidar" in increments and len(weak):
            # After the checks: a degenerate direction removes the lidar's information along it
            # only, it is not a failure of the lidar as a whole.
            T, cov = increments["lidar"]
            cov = cov.copy()
            cov[3:, 3:] += (weak.T @ weak) * cfg.degenerate_sigma_m**2
            increments["lidar"] = (T, cov)
        for s in failures:
            if s in self.failing_ticks:
                self.failing_ticks[s] += 1
        if not healthy:
            # Nothing trustworthy: take the most confident source, but say how little it is worth.
            pool = increments or {}
            if not pool:
                cov = np.diag(np.r_[np.full(3, 0.1**2), np.full(3, 1.0**2)])
                return FusedIncrement(start, end, np.eye(4), cov, (), failures)
            best = min(pool, key=lambda s: float(np.trace(pool[s][1])))
            T, cov = pool[best]
            return FusedIncrement(start, end, T, cov * 100.0 + np.eye(6) * 1e-4, (best,), failures)
        return self._combine(start, end, {s: increments[s] for s in healthy}, failures)

    def _check(
        self,
        increments: dict[str, tuple[FloatArray, FloatArray]],
        gyro: FloatArray | None,
        failures: dict[str, str],
    ) -> list[str]:
        """Flag failing sources (into ``failures``) and return the healthy ones, in source order."""
        cfg = self.config
        for source, (T, cov) in increments.items():
            motion = float(np.linalg.norm(T[:3, 3]))
            sigma = float(np.sqrt(max(np.max(np.diag(cov)[3:]), 0.0)))
            if sigma > max(0.2, cfg.blowup_sigma_m_per_m * motion):
                failures[source] = f"covariance blow-up ({sigma:.2f} m)"
            elif gyro is not None:
                angle = float(np.linalg.norm(Rotation.from_matrix(gyro.T @ T[:3, :3]).as_rotvec()))
                sigma_r = float(np.sqrt(max(np.max(np.diag(cov)[:3]), 0.0)))
                if angle > np.radians(cfg.rotation_floor_deg) + cfg.gate_sigma * sigma_r:
                    failures[source] = f"rotation disagrees with the gyro by {np.degrees(angle):.1f} deg"
        candidates = [s for s in increments if s not in failures]
        if len(candidates) >= 3:
            for source in list(candidates):
                reason = self._disagrees(source, candidates, increments)
                if reason:
                    failures[source] = reason
        return [s for s in candidates if s not in failures]

    def _disagrees(
        self, source: str, candidates: list[str], increments: dict[str, tuple[FloatArray, FloatArray]]
    ) -> str:
        """Why ``source``'s translation disagrees with the others' median, over the tick or the window."""
        cfg = self.config
        T, cov = increments[source]
        sigma = np.sqrt(np.clip(np.diag(cov)[3:], 0.0, None))
        tick = np.median([increments[s][0][:3, 3] for s in candidates], axis=0)
        gap = float(np.linalg.norm(T[:3, 3] - tick))
        allowed = (
            cfg.floor_m
            + cfg.floor_fraction * float(np.linalg.norm(tick))
            + cfg.gate_sigma * float(np.linalg.norm(sigma))
        )
        if gap > allowed:
            return f"translation off the others' median by {gap:.2f} m in one tick"
        sums = {s: np.zeros(3) for s in candidates}
        for entry in self._window:
            if all(s in entry for s in candidates):
                for s in candidates:
                    sums[s] += entry[s]
        reference = np.median(np.array(list(sums.values())), axis=0)
        gap = float(np.linalg.norm(sums[source] - reference))
        span = len(self._window)
        allowed = (
            cfg.floor_m * np.sqrt(span)
            + cfg.floor_fraction * float(np.linalg.norm(reference))
            + cfg.gate_sigma * float(np.linalg.norm(sigma)) * np.sqrt(span)
        )
        if gap > allowed:
            return f"translation off the others' median by {gap:.2f} m over {span * cfg.tick_s:.1f} s"
        return ""

    def _combine(
        self,
        start: float,
        end: float,
        increments: dict[str, tuple[FloatArray, FloatArray]],
        failures: dict[str, str],
    ) -> FusedIncrement:
        """Information-weighted mean in the tangent space of the most confident source."""
        cfg = self.config
        floor = np.diag(np.r_[np.full(3, cfg.min_sigma_rad**2), np.full(3, cfg.min_sigma_m**2)])
        names = list(increments)
        reference = min(names, key=lambda s: float(np.trace(increments[s][1])))
        T_ref = increments[reference][0]
        inv_ref = lie.inverse(T_ref[None])[0]
        total = np.zeros((6, 6))
        weighted = np.zeros(6)
        xis, infos = [], []
        for s in names:
            T, cov = increments[s]
            info = np.linalg.inv(cov + floor)
            xi = _reference_log((inv_ref @ T)[None])[0]
            total += info
            weighted += info @ xi
            xis.append(xi)
            infos.append(info)
        covariance = np.linalg.inv(total)
        xi = covariance @ weighted
        if len(names) > 1:
            # Sources that disagree more than their covariances allow make the fused one larger.
            chi2 = sum(float((x - xi) @ info @ (x - xi)) for x, info in zip(xis, infos, strict=True))
            covariance = covariance * max(1.0, chi2 / (6.0 * (len(names) - 1)))
        T = T_ref @ _reference_exp(xi)
        return FusedIncrement(start, end, T, 0.5 * (covariance + covariance.T), tuple(names), failures)


def _reference_exp(xi: FloatArray) -> FloatArray:
    """SE(3) exponential of a GTSAM-order tangent vector (rotation, translation)."""
    import gtsam

    return np.asarray(gtsam.Pose3.Expmap(np.asarray(xi, dtype=float)).matrix(), dtype=float)


def _reference_log(t: FloatArray) -> FloatArray:
    omega = Rotation.from_matrix(t[:, :3, :3]).as_rotvec()
    theta = np.linalg.norm(omega, axis=-1)
    w = skew(omega)
    # The closed form cancels badly for small angles: below 1e-2 rad its series is exact to 1e-16.
    small = theta < 1e-2
    safe = np.where(small, 1.0, theta)
    series = 1.0 / 12.0 + theta**2 / 720.0 + theta**4 / 30240.0
    coef = np.where(small, series, (1.0 - safe * np.sin(safe) / (2.0 * (1.0 - np.cos(safe)))) / safe**2)
    v_inv = np.eye(3) - 0.5 * w + coef[:, None, None] * (w @ w)
    v = np.einsum("nab,nb->na", v_inv, t[:, :3, 3])
    return np.concatenate([omega, v], axis=-1)


def _reference_interpolate(stamps: FloatArray, poses: FloatArray, query: FloatArray) -> FloatArray:
    """Return SE(3) poses at ``query`` times: translation linear, rotation slerped, clamped at the ends."""
    stamps = np.asarray(stamps, dtype=float)
    poses = np.asarray(poses, dtype=float)
    query = np.atleast_1d(np.asarray(query, dtype=float))
    if len(stamps) != len(poses) or len(stamps) == 0:
        raise DataError(f"interpolation needs one stamp per pose, got {len(stamps)} and {len(poses)}")
    if len(stamps) == 1:
        return np.repeat(poses[:1], len(query), axis=0)
    q = np.clip(query, stamps[0], stamps[-1])
    i = np.clip(np.searchsorted(stamps, q, side="right") - 1, 0, len(stamps) - 2)
    span = stamps[i + 1] - stamps[i]
    f = np.where(span > 0, (q - stamps[i]) / np.where(span > 0, span, 1.0), 0.0)
    r0 = poses[i, :3, :3]
    delta = Rotation.from_matrix(np.einsum("nji,njk->nik", r0, poses[i + 1, :3, :3])).as_rotvec()
    out = np.tile(np.eye(4), (len(q), 1, 1))
    out[:, :3, :3] = r0 @ Rotation.from_rotvec(delta * f[:, None]).as_matrix()
    out[:, :3, 3] = (1 - f)[:, None] * poses[i, :3, 3] + f[:, None] * poses[i + 1, :3, 3]
    return out


def _reference_filter_scan(points: FloatArray, config: ScanFilterConfig | None = None) -> FloatArray:
    """Return the scan cleaned and voxel-downsampled to about ``config.target_points`` points (float64).

    A scan that has no more than the target (within the tolerance) after cleaning is returned whole,
    in its original order. The result is deterministic: the same input gives the same output.
    """
    config = config or ScanFilterConfig()
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise DataError(f"a scan must be an (N, 3) array of points, got shape {pts.shape}")
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    distance = np.linalg.norm(pts, axis=1)
    pts = pts[(distance >= config.min_range_m) & (distance <= config.max_range_m)]
    if len(pts) > 4 * config.target_points:
        # A fine voxel grid first: the same surfaces, a third of the points, so the neighbour
        # search that finds isolated returns costs a third (it dominated a robot's step).
        pts = _reference_voxel_downsample(pts, 0.5 * config.voxel_m)
    pts = _reference_remove_isolated(pts, config.outlier_neighbours, config.outlier_radius_m)
    if len(pts) <= config.target_points * (1.0 + _TARGET_TOLERANCE):
        return np.ascontiguousarray(pts)
    return _reference_adaptive_voxel(pts, config.voxel_m, config.target_points)


def _reference_remove_isolated(points: FloatArray, neighbours: int, radius_m: float) -> FloatArray:
    """Return the points that have at least ``neighbours`` other points within ``radius_m``."""
    from scipy.spatial import cKDTree

    if neighbours <= 0 or len(points) == 0:
        return points
    if len(points) <= neighbours:
        return points[:0]
    # The k-th nearest neighbour (the point itself is the first hit) tells the same as counting the
    # whole ball, at a fixed cost per point: near the sensor a 1 m ball holds thousands of returns.
    far, _ = cKDTree(points).query(points, k=[neighbours + 1], distance_upper_bound=radius_m)
    return np.asarray(points[np.isfinite(far[:, 0])], dtype=np.float64)


def _reference_voxel_downsample(points: FloatArray, voxel_m: float) -> FloatArray:
    """Return the centroid of the points in each occupied voxel, in voxel order (deterministic)."""
    if voxel_m <= 0.0 or not np.isfinite(voxel_m):
        raise DataError(f"voxel size must be a positive number of metres, got {voxel_m}")
    if len(points) == 0:
        return np.empty((0, 3))
    cells = np.floor(points / voxel_m).astype(np.int64)
    cells -= cells.min(axis=0)
    span = cells.max(axis=0) + 1
    if float(span[0]) * float(span[1]) * float(span[2]) < 2.0**62:
        # One integer per cell, so that np.unique sorts scalars rather than rows (several times faster).
        flat = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]
        _, inverse, counts = np.unique(flat, return_inverse=True, return_counts=True)
    else:  # a cloud so wide for its voxel that one integer per cell would overflow
        _, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.stack([np.bincount(inverse, weights=points[:, k]) for k in range(3)], axis=1)
    return np.asarray(sums / counts[:, None], dtype=np.float64)


def _reference_adaptive_voxel(points: FloatArray, start_m: float, target: int) -> FloatArray:
    """Search the voxel size whose downsampled count is closest to ``target``.

    The count falls as the voxel grows (not strictly: the grid's alignment makes it jitter), so a
    bracket is grown from ``start_m`` and then halved in log space, keeping the best size seen.
    """
    low, high = target * (1.0 - _TARGET_TOLERANCE), target * (1.0 + _TARGET_TOLERANCE)
    # too_fine: a voxel size that leaves too many points; too_coarse: one that leaves too few.
    too_fine: float | None = None
    too_coarse: float | None = None
    best: FloatArray | None = None
    voxel = max(start_m, _MIN_VOXEL_M)
    for _ in range(_MAX_VOXEL_STEPS):
        sampled = _reference_voxel_downsample(points, voxel)
        if best is None or _closer(len(sampled), len(best), target):
            best = sampled
        if low <= len(sampled) <= high:
            return sampled
        if len(sampled) > high:
            too_fine = voxel
        else:
            too_coarse = voxel
        if too_fine is not None and too_coarse is not None:
            voxel = float(np.sqrt(too_fine * too_coarse))
        elif too_fine is not None:
            voxel = too_fine * 2.0
        else:
            assert too_coarse is not None
            voxel = too_coarse / 2.0
            if voxel < _MIN_VOXEL_M:
                break
    assert best is not None
    return best


def _reference_deskew(cloud: PointCloud, T_start_at: Callable[[FloatArray], FloatArray]) -> FloatArray:
    """Return the sweep's points moved into the sensor frame at ``cloud.stamp`` (motion-compensated).

    Point ``i`` was measured in the sensor frame at its firing time ``cloud.stamp + cloud.time_s[i]``.
    ``T_start_at(times)`` is called once with the distinct firing times (absolute stamps, seconds,
    ascending) and must return, for each, the (4, 4) pose ``T_start_point`` of the sensor at that time
    in the sensor frame at the sweep's start (from odometry, for instance).
    """
    pts = np.asarray(cloud.points, dtype=np.float64)
    offsets = np.asarray(cloud.time_s, dtype=np.float64).reshape(-1)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise DataError(f"a point cloud must hold (N, 3) points, got shape {pts.shape}")
    if offsets.shape[0] != pts.shape[0]:
        raise DataError(f"a point cloud has {pts.shape[0]} points but {offsets.shape[0]} firing times")
    if not np.all(np.isfinite(offsets)):
        raise DataError("a point cloud has non-finite firing times")
    if len(pts) == 0:
        return np.empty((0, 3))
    # A sweep has one firing time per azimuth column (about 1800), so the poses (an interpolation in
    # the caller, typically) are asked for once per column rather than once per point.
    unique, inverse = np.unique(offsets, return_inverse=True)
    poses = np.asarray(T_start_at(float(cloud.stamp) + unique), dtype=np.float64)
    if poses.shape != (len(unique), 4, 4):
        raise DataError(
            f"T_start_at returned shape {poses.shape} for {len(unique)} times; expected ({len(unique)}, 4, 4)"
        )
    if not np.all(np.isfinite(poses)):
        raise DataError("T_start_at returned non-finite poses")
    rotations = poses[inverse, :3, :3]
    moved = np.einsum("nij,nj->ni", rotations, pts) + poses[inverse, :3, 3]
    return np.asarray(moved, dtype=np.float64)


if __name__ == "__main__":
    main()
