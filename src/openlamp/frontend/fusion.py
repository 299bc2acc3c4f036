"""Multi-odometry fusion with per-source failure detection (the part of LAMP's thesis LAMP never shipped).

Lidar-, visual- and wheel-inertial odometry each fail in their own way. On a common clock (ticks of
``tick_s``) every source's motion over the tick is read from its own pose history, and each is
checked against the others and against the gyro:

- **rotation** against the integrated gyro (the IMU does not slip, stall or lose tracking);
- **translation** against the median of all sources, over the tick and over a sliding window (a
  window sees a slow slip that one tick cannot); a source that disagrees beyond its own reported
  noise plus a floor is failing for that tick;
- **reported covariance blow-up** (visual tracking loss) and **silence** (a dead stream);
- **scan degeneracy**: translation directions that the lidar's surfaces leave free (a featureless
  corridor) remove the lidar's information along them, even before the disagreement shows.

The healthy sources are fused by their information in the tangent space of one of them. The fused
covariance is the inverse of their summed information, inflated when they disagree more than their
covariances allow, so it is honest: where only the poorer sources are left (a slipping corridor),
it is larger, and the pose graph is "stretchy" exactly there. A standing robot (gyro and
accelerometer at rest) gets a zero-motion increment.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from openlamp.core import lie
from openlamp.core.geometry import FloatArray
from openlamp.core.messages import ODOMETRY_SOURCES, Imu, Odometry
from openlamp.errors import DataError

GRAVITY_M_S2 = 9.80665


class MotionNoise(BaseModel):
    """An odometry source's increment covariance from its own motion, for messages that carry none.

    Many drivers publish ``nav_msgs/Odometry`` with an all-zero covariance (nav2's turtlebot does);
    taken at its word, such a source would be trusted to a floor of millimetres. The model treats
    the error as a random walk in the distance driven and the angle turned: an increment's variance
    is ``floor**2 + sigma**2 * metres`` (and ``... + sigma**2 * radians`` for the turn), so the
    sigmas below are those after one metre or one radian, over D metres they are sqrt(D) times
    that, and they do not depend on the message rate (but for the small floor per message).
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    translation_sigma_m: float = Field(0.05, gt=0.0, le=10.0)
    """Translation sigma on each axis after one metre of travel."""
    rotation_sigma_rad_per_m: float = Field(0.005, ge=0.0, le=1.0)
    """Rotation sigma on each axis after one metre of travel."""
    rotation_sigma_rad_per_rad: float = Field(0.05, ge=0.0, le=1.0)
    """Rotation sigma on each axis after turning one radian."""
    floor_m: float = Field(0.001, gt=0.0, le=10.0)
    """Translation sigma (m) of every message, however short its motion."""
    floor_rad: float = Field(0.0002, gt=0.0, le=1.0)
    """Rotation sigma (rad) of every message, however short its motion."""
    always: bool = False
    """Use the model for every message of the source, not only for those whose covariance is zero."""

    def covariance(self, T_previous_current: FloatArray) -> FloatArray:
        """The 6x6 covariance (GTSAM order: rotation, translation) of one increment."""
        moved = float(np.linalg.norm(T_previous_current[:3, 3]))
        turned = float(lie.rotation_angle(T_previous_current[None])[0])
        translation = self.floor_m**2 + self.translation_sigma_m**2 * moved
        rotation = self.floor_rad**2 + self.rotation_sigma_rad_per_m**2 * moved
        rotation += self.rotation_sigma_rad_per_rad**2 * turned
        return np.diag(np.r_[np.full(3, rotation), np.full(3, translation)])


def _default_motion_noise() -> dict[str, MotionNoise]:
    """Per source, what a covariance-less message of it is given: wheels drift fastest."""
    return {
        "lidar": MotionNoise(translation_sigma_m=0.02, rotation_sigma_rad_per_m=0.002),
        "visual": MotionNoise(translation_sigma_m=0.03, rotation_sigma_rad_per_m=0.003),
        "wheel": MotionNoise(translation_sigma_m=0.05, rotation_sigma_rad_per_m=0.01),
    }


class FusionConfig(BaseModel):
    """Settings of the odometry fusion (seconds, metres, radians unless named otherwise)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    tick_s: float = Field(0.1, ge=0.001, le=10.0)
    """The fusion's step: the sources' motions are compared and fused over each tick this long."""
    window_ticks: int = Field(10, ge=1, le=10_000)
    """Ticks in the sliding window of the translation check."""
    gate_sigma: float = Field(4.0, gt=0.0, le=1000.0)
    """Disagreement beyond this many of a source's own sigmas (plus the floor) is a failure."""
    floor_m: float = Field(0.03, ge=0.0, le=10.0)
    """Translation disagreement between sources always allowed in a tick (plus ``floor_fraction``)."""
    floor_fraction: float = Field(0.06, ge=0.0, le=1.0)
    """Disagreement always allowed: ``floor_m`` plus this share of the motion."""
    rotation_floor_deg: float = Field(1.0, ge=0.0, le=360.0)
    """Rotation disagreement with the gyro always allowed in a tick (plus ``gate_sigma`` sigmas)."""
    blowup_sigma_m_per_m: float = Field(0.5, gt=0.0, le=1000.0)
    """A reported translation sigma above this per metre of motion (and 0.2 m) means tracking is lost."""
    silence_s: float = Field(0.5, gt=0.0, le=86_400.0)
    """A source with no message this long after a tick is absent for it."""
    degenerate_sigma_m: float = Field(5.0, gt=0.0, le=10_000.0)
    """Extra lidar sigma per tick along a degenerate direction (its information there is gone)."""
    stationary_gyro_rad_s: float = Field(0.01, gt=0.0, le=10.0)
    """The robot stands still in a tick when the gyro turns slower than this, ..."""
    stationary_accel_m_s2: float = Field(0.1, gt=0.0, le=100.0)
    """... the accelerometer reads gravity within this, ..."""
    stationary_motion_m: float = Field(0.005, gt=0.0, le=10.0)
    """... and the median odometry source moved less than this in the tick."""
    stationary_sigma_m: float = Field(0.001, gt=0.0, le=10.0)
    """Translation sigma of a tick in which the robot stands still."""
    min_sigma_m: float = Field(0.002, gt=0.0, le=10.0)
    """Floor of a fused tick's translation sigma."""
    min_sigma_rad: float = Field(0.0005, gt=0.0, le=3.15)
    """Floor of a fused tick's rotation sigma."""
    # Up to 1e6 m/s, far past any robot: so large a bound is how a comparison turns it off.
    max_speed_m_s: float = Field(3.0, gt=0.0, le=1e6)
    """The robot's top speed: a tick's translation error along any direction is held to what it
    could travel at this speed in the tick. Without it, a tick whose sources all failed or left a
    direction free (a slipping lidar in a smooth corridor) says "anywhere within tens of metres",
    and a stretch of nodes between two such edges floats freely in the graph. Set it to the robot's
    top speed (ground robots of the SubT kind: 1 to 3 m/s; a drone: more)."""
    motion_noise: dict[str, MotionNoise] = Field(default_factory=_default_motion_noise)
    """Per source, the covariance model of messages that carry none (or of all, with ``always``)."""


@dataclass(frozen=True)
class FusedIncrement:
    """The fused motion of the base over one tick, its covariance, and what each source did."""

    start: float
    end: float
    T: FloatArray  # T_start_end, 4x4
    covariance: FloatArray  # 6x6, GTSAM order, in the frame at ``end``
    used: tuple[str, ...]
    failures: dict[str, str]
    stationary: bool = False


@dataclass
class _History:
    stamps: list[float] = field(default_factory=list)
    poses: list[FloatArray] = field(default_factory=list)
    covariances: list[FloatArray] = field(default_factory=list)  # of the increment ending at each stamp


class OdometryFusion:
    """Streams of odometry and IMU in, fused increments per tick out (a pure state machine)."""

    def __init__(
        self, config: FusionConfig | None = None, sources: tuple[str, ...] = ODOMETRY_SOURCES
    ) -> None:
        """Fuse the named sources (absent ones are simply never heard from)."""
        self.config = config or FusionConfig()
        self.sources = sources
        self._history = {s: _History() for s in sources}
        # The IMU as parallel lists (bisected, never scanned); readings before ``_imu_first`` are
        # forgotten, and physically dropped in chunks.
        self._imu_stamps: list[float] = []
        self._imu_gyro: list[FloatArray] = []
        self._imu_accel: list[FloatArray] = []
        self._imu_still: list[bool] = []  # this reading alone says the robot stands still
        self._imu_first = 0
        self._next_tick: float | None = None
        self._window: deque[dict[str, FloatArray]] = deque(maxlen=self.config.window_ticks)
        self._degenerate_stamps: list[float] = []
        self._degenerate: list[FloatArray] = []  # weak unit directions (k, 3) from each stamp on
        self.rejected: dict[str, int] = {}
        self.modelled: dict[str, int] = {}
        """Per source, the messages whose covariance came from ``FusionConfig.motion_noise``."""
        self.failing_ticks: dict[str, int] = dict.fromkeys(sources, 0)
        self.ticks = 0
        cfg = self.config
        self._floor = np.diag(np.r_[np.full(3, cfg.min_sigma_rad**2), np.full(3, cfg.min_sigma_m**2)])
        self._rotation_floor = math.radians(cfg.rotation_floor_deg)
        self._stationary_cov = np.diag(
            np.r_[np.full(3, cfg.min_sigma_rad**2), np.full(3, cfg.stationary_sigma_m**2)]
        )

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
        if T.shape != (4, 4) or not np.isfinite(T).all() or not math.isfinite(message.stamp):
            self._reject(f"{message.source}: non-finite pose")
            return False
        if cov.shape != (6, 6) or not np.isfinite(cov).all() or (cov.diagonal() < 0).any():
            self._reject(f"{message.source}: bad covariance")
            return False
        if history.stamps and message.stamp <= history.stamps[-1]:
            self._reject(f"{message.source}: stamp not after the previous one")
            return False
        model = self.config.motion_noise.get(message.source)
        if model is not None and (model.always or not cov.any()):
            # The first message's increment is from nothing: the model's floor.
            previous = history.poses[-1] if history.poses else T
            cov = model.covariance(lie.inverse(previous[None])[0] @ T)
            self.modelled[message.source] = self.modelled.get(message.source, 0) + 1
        history.stamps.append(float(message.stamp))
        history.poses.append(T)
        history.covariances.append(cov)
        if self._next_tick is None:
            self._next_tick = float(message.stamp)
        return True

    def add_imu(self, message: Imu) -> bool:
        """Take one IMU reading; return False (and count why) when it is rejected."""
        gyro = np.asarray(message.gyro, float)
        accel = np.asarray(message.accel, float)
        if not (np.isfinite(gyro).all() and np.isfinite(accel).all()):
            self._reject("imu: non-finite reading")
            return False
        if len(self._imu_stamps) > self._imu_first and message.stamp <= self._imu_stamps[-1]:
            self._reject("imu: stamp not after the previous one")
            return False
        self._imu_stamps.append(float(message.stamp))
        self._imu_gyro.append(gyro)
        self._imu_accel.append(accel)
        self._imu_still.append(
            _norm(gyro) < self.config.stationary_gyro_rad_s
            and abs(_norm(accel) - GRAVITY_M_S2) < self.config.stationary_accel_m_s2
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
            out.append(self._bounded(self._fuse(start, end)))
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
        # Keep the last reading before ``keep_from`` (it holds until the next one) and at least two.
        stamps = self._imu_stamps
        after = bisect.bisect_left(stamps, keep_from, lo=self._imu_first)
        self._imu_first = max(self._imu_first, min(after - 1, len(stamps) - 2))
        if self._imu_first > 1000:
            cut = self._imu_first
            del stamps[:cut], self._imu_gyro[:cut], self._imu_accel[:cut], self._imu_still[:cut]
            self._imu_first = 0

    def _increments(
        self, start: float, end: float, failures: dict[str, str]
    ) -> dict[str, tuple[FloatArray, FloatArray]]:
        """Each source's motion over [start, end] and its covariance; a source that has spoken but
        cannot say is "silent" (into ``failures``)."""
        ends: list[tuple[int, float]] = []  # (index in the history, fraction to the next pose)
        found: dict[str, FloatArray] = {}
        for source in self.sources:
            h = self._history[source]
            if len(h.stamps) < 2 or h.stamps[0] > start or h.stamps[-1] < end:
                if h.stamps:
                    failures[source] = "silent"
                continue
            # The poses just before and after the tick, as lie.interpolate would window them.
            lo = max(0, bisect.bisect_left(h.stamps, start) - 1)
            hi = min(len(h.stamps), bisect.bisect_left(h.stamps, end) + 1)
            ends += [bracket(h.stamps, lo, hi, start), bracket(h.stamps, lo, hi, end)]
            # Sum the reported increment covariances, each weighted by its overlap with the tick.
            cov: FloatArray | None = None
            for k in range(lo + 1, hi):
                t0, t1 = h.stamps[k - 1], h.stamps[k]
                overlap = max(0.0, min(t1, end) - max(t0, start)) / max(t1 - t0, 1e-9)
                if overlap > 0.0:  # adding zeros changes nothing but the time it takes
                    cov = overlap * h.covariances[k] if cov is None else cov + overlap * h.covariances[k]
            found[source] = np.zeros((6, 6)) if cov is None else cov
        if not found:
            return {}
        # Every source's pose at the start and at the end of the tick in one batch: a handful of
        # numpy calls for them all instead of a handful per pose.
        poses = [self._history[s].poses for s in found for _ in range(2)]
        before = np.array([p[k] for p, (k, _) in zip(poses, ends, strict=True)])
        after = np.array([p[k + 1] for p, (k, _) in zip(poses, ends, strict=True)])
        at = lie.interpolate_between(before, after, np.array([f for _, f in ends]))
        motions = lie.inverse(at[0::2]) @ at[1::2]
        return {s: (T, cov) for (s, cov), T in zip(found.items(), motions, strict=True)}

    def accelerations(self, start: float, end: float) -> list[FloatArray]:
        """The accelerometer readings kept between ``start`` and ``end`` (the last two seconds or so)."""
        lo = bisect.bisect_left(self._imu_stamps, start, lo=self._imu_first)
        hi = bisect.bisect_right(self._imu_stamps, end, lo=lo)
        return self._imu_accel[lo:hi]

    def _gyro(self, start: float, end: float) -> tuple[FloatArray | None, bool]:
        """Rotation over [start, end] from the gyro, and whether the IMU says the robot stands still."""
        stamps = self._imu_stamps
        lo = bisect.bisect_left(stamps, start - 0.05, lo=self._imu_first)
        hi = bisect.bisect_left(stamps, end, lo=lo)
        if hi - lo < 2 or stamps[lo] > start + 1e-6:
            return None, False
        # Each reading holds until the next one; integrate exactly the part inside [start, end].
        spans = [
            min(t1, end) - max(t0, start)
            for t0, t1 in zip(stamps[lo:hi], [*stamps[lo + 1 : hi], end], strict=True)
        ]
        used = [k for k, span in enumerate(spans) if span > 0]
        R = np.eye(3)
        if used:
            gyro = np.array([self._imu_gyro[lo + k] for k in used])
            steps = lie.so3_exp(gyro * np.array([spans[k] for k in used])[:, None])
            R = steps[0]
            for step in steps[1:]:
                R = R @ step
        return R, all(self._imu_still[lo:hi])

    def _weak_directions(self, stamp: float) -> FloatArray:
        i = bisect.bisect_right(self._degenerate_stamps, stamp) - 1
        return self._degenerate[i] if i >= 0 else np.zeros((0, 3))

    def _bounded(self, increment: FusedIncrement) -> FusedIncrement:
        """The increment with its translation covariance held to the robot's top speed."""
        bound = self.config.max_speed_m_s * (increment.end - increment.start)
        cov = increment.covariance
        if bound <= 0.0 or float(np.trace(cov[3:, 3:])) <= bound * bound:
            return increment  # no direction can exceed the bound (the usual case, no eigensolve)
        values, vectors = np.linalg.eigh(cov[3:, 3:])
        if values.max() <= bound * bound:
            return increment
        # Shrink along the too-wide directions only, keeping the correlations with the rotation.
        shrink = np.eye(6)
        shrink[3:, 3:] = (vectors * np.minimum(1.0, bound / np.sqrt(np.maximum(values, 1e-30)))) @ vectors.T
        bounded = shrink @ cov @ shrink.T
        return dataclasses.replace(increment, covariance=0.5 * (bounded + bounded.T))

    def _fuse(self, start: float, end: float) -> FusedIncrement:
        cfg = self.config
        self.ticks += 1
        failures: dict[str, str] = {}
        increments = self._increments(start, end, failures)
        gyro, still = self._gyro(start, end)
        # An IMU cannot tell rest from constant velocity: the odometry must agree that nothing moved.
        moving = [math.sqrt(T[:3, 3] @ T[:3, 3]) for T, _ in increments.values()]
        still = still and bool(moving) and median(moving) < cfg.stationary_motion_m
        if still:
            self._window.append({s: np.zeros(3) for s in increments})
            return FusedIncrement(start, end, np.eye(4), self._stationary_cov.copy(), (), failures, True)
        translations = {s: T[:3, 3] for s, (T, _) in increments.items()}
        self._window.append(translations)
        healthy = self._check(increments, moving, gyro, failures)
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
        motions: list[float],
        gyro: FloatArray | None,
        failures: dict[str, str],
    ) -> list[str]:
        """Flag failing sources (into ``failures``) and return the healthy ones, in source order."""
        cfg = self.config
        angles: list[float] = []
        if gyro is not None and increments:
            # One batched log for every source's rotation against the gyro's.
            rotations = np.array([T[:3, :3] for T, _ in increments.values()])
            angles = _row_norms(lie.so3_log(gyro.T @ rotations)).tolist()
        for k, (source, (_, cov)) in enumerate(increments.items()):
            variances = cov.diagonal().tolist()
            sigma = math.sqrt(max(*variances[3:], 0.0))
            if sigma > max(0.2, cfg.blowup_sigma_m_per_m * motions[k]):
                failures[source] = f"covariance blow-up ({sigma:.2f} m)"
            elif angles:
                sigma_r = math.sqrt(max(*variances[:3], 0.0))
                if angles[k] > self._rotation_floor + cfg.gate_sigma * sigma_r:
                    failures[source] = (
                        f"rotation disagrees with the gyro by {math.degrees(angles[k]):.1f} deg"
                    )
        candidates = [s for s in increments if s not in failures]
        if len(candidates) >= 3:
            # The median and the window sums are those of all candidates: the same for each of them.
            for source, reason in zip(candidates, self._disagrees(candidates, increments), strict=True):
                if reason:
                    failures[source] = reason
        return [s for s in candidates if s not in failures]

    def _disagrees(
        self, candidates: list[str], increments: dict[str, tuple[FloatArray, FloatArray]]
    ) -> list[str]:
        """Why each candidate's translation disagrees with the candidates' median (over the tick or the
        window), or "" where it agrees."""
        cfg = self.config
        translations = np.array([increments[s][0][:3, 3] for s in candidates])
        variances = np.array([increments[s][1].diagonal()[3:] for s in candidates])
        sigma = _row_norms(np.sqrt(np.maximum(variances, 0.0)))
        tick = median_rows(translations)
        gaps = _row_norms(translations - tick).tolist()
        tick_allowed = cfg.floor_m + cfg.floor_fraction * math.sqrt(tick @ tick) + cfg.gate_sigma * sigma
        rows = [
            [entry[s] for s in candidates] for entry in self._window if all(s in entry for s in candidates)
        ]
        # A running sum adds the window's entries one by one, in order, as a loop would.
        sums = np.cumsum(np.array(rows), axis=0)[-1] if rows else np.zeros((len(candidates), 3))
        reference = median_rows(sums)
        window_gaps = _row_norms(sums - reference).tolist()
        span = len(self._window)
        root = math.sqrt(span)
        window_allowed = (
            cfg.floor_m * root
            + cfg.floor_fraction * math.sqrt(reference @ reference)
            + cfg.gate_sigma * sigma * root
        )
        reasons = []
        for gap, allowed, window_gap, window_allow in zip(
            gaps, tick_allowed.tolist(), window_gaps, window_allowed.tolist(), strict=True
        ):
            if gap > allowed:
                reasons.append(f"translation off the others' median by {gap:.2f} m in one tick")
            elif window_gap > window_allow:
                reasons.append(
                    f"translation off the others' median by {window_gap:.2f} m over {span * cfg.tick_s:.1f} s"
                )
            else:
                reasons.append("")
        return reasons

    def _combine(
        self,
        start: float,
        end: float,
        increments: dict[str, tuple[FloatArray, FloatArray]],
        failures: dict[str, str],
    ) -> FusedIncrement:
        """Information-weighted mean in the tangent space of the most confident source."""
        names = list(increments)
        poses = np.array([T for T, _ in increments.values()])
        covariances = np.array([cov for _, cov in increments.values()])
        reference = int(covariances.trace(axis1=1, axis2=2).argmin())  # the first of equals
        T_ref = poses[reference]
        infos = np.linalg.inv(covariances + self._floor)
        xis = lie.log(lie.inverse(T_ref[None]) @ poses)
        total = infos[0]
        for info in infos[1:]:  # one by one, in source order, as the sums always were
            total = total + info
        covariance = np.linalg.inv(total)
        xi = covariance @ np.einsum("kij,kj->i", infos, xis)
        if len(names) > 1:
            # Sources that disagree more than their covariances allow make the fused one larger.
            d = xis - xi
            chi2 = sum(np.einsum("ki,kij,kj->k", d, infos, d).tolist())
            covariance = covariance * max(1.0, chi2 / (6.0 * (len(names) - 1)))
        T = T_ref @ _exp(xi)
        return FusedIncrement(start, end, T, 0.5 * (covariance + covariance.T), tuple(names), failures)


def bracket(stamps: list[float], lo: int, hi: int, t: float) -> tuple[int, float]:
    """The segment of ``stamps[lo:hi]`` holding ``t`` and the fraction of it at ``t``, located exactly
    as ``lie.interpolate`` locates its query times (clamped to the window)."""
    q = min(max(t, stamps[lo]), stamps[hi - 1])
    k = min(bisect.bisect_right(stamps, q, lo, hi) - 1, hi - 2)
    span = stamps[k + 1] - stamps[k]
    return k, (q - stamps[k]) / span if span > 0 else 0.0


def _exp(xi: FloatArray) -> FloatArray:
    """SE(3) exponential of a GTSAM-order tangent vector (rotation, translation)."""
    import gtsam

    # One pose: GTSAM's own call takes about a microsecond, far less than any batched numpy form.
    return np.asarray(gtsam.Pose3.Expmap(np.asarray(xi, dtype=float)).matrix(), dtype=float)


def _norm(v: FloatArray) -> float:
    """The norm of a small vector as np.linalg.norm(stack, axis=1) has it for a row: the same sums in
    the same order, so the same bits, without building an array."""
    return math.sqrt(sum(c * c for c in v.ravel().tolist()))


def _row_norms(rows: FloatArray) -> FloatArray:
    """np.linalg.norm(rows, axis=1), without its wrapper's overhead (the same sums)."""
    return np.asarray(np.sqrt((rows * rows).sum(1)), dtype=float)


def median(values: list[float]) -> float:
    """np.median of a few floats, without its array machinery (the same value, bit for bit)."""
    ordered = sorted(values)
    mid = len(ordered) // 2
    return ordered[mid] if len(ordered) % 2 else (ordered[mid - 1] + ordered[mid]) / 2


def median_rows(rows: FloatArray) -> FloatArray:
    """np.median(rows, axis=0) for a few rows, without its array machinery (the same values)."""
    ordered = np.sort(rows, axis=0)
    mid = len(ordered) // 2
    middle: FloatArray = ordered[mid] if len(ordered) % 2 else (ordered[mid - 1] + ordered[mid]) / 2
    return middle


def check_ready(increment: FusedIncrement) -> None:
    """Raise DataError if a fused increment is not finite (a bug upstream, never data)."""
    if not (np.isfinite(increment.T).all() and np.isfinite(increment.covariance).all()):
        raise DataError(f"fused increment {increment.start:.3f}-{increment.end:.3f} is not finite")
