"""Odometry sources along a ground-truth route, each with the failure mode it really has.

- ``lidar`` (lidar-inertial): drift that grows with distance; in a featureless corridor the scan
  cannot fix motion along the corridor axis and the estimate under-runs it (lidar slip). It reports
  a covariance that grows along that axis only when ``reports_degeneracy`` is set.
- ``visual`` (visual-inertial): small drift and a slow scale error; in dark or dusty stretches it
  loses tracking: the estimate stalls, then jumps, and its covariance blows up.
- ``wheel`` (wheel-inertial): good heading, poor z and pitch; on rough ground the wheels slip and the
  travelled distance is over-estimated.

Each source returns poses in its own odometry frame (starting at the route's first pose), the
covariance it reports for each increment (GTSAM order: rotation, then translation), and, as ground
truth for tests and evaluation, which increments were in a failure.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial.transform import Rotation

from openlamp.core import lie
from openlamp.core.geometry import FloatArray
from openlamp.core.noise import pose_covariances
from openlamp.core.ranges import Ratio, Share, SpanS
from openlamp.core.records import Trajectory
from openlamp.errors import DataError
from openlamp.sim.world import World, near_featureless

OdometryKind = Literal["lidar", "visual", "wheel"]


class OdometryConfig(BaseModel):
    """Noise and failure settings of one odometry source (defaults are a lidar-inertial one)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: OdometryKind = "lidar"
    rate_hz: float = Field(10.0, gt=0.0, le=10_000.0)
    translation_noise: float = Field(0.01, ge=0.0, le=10.0)
    """Translation noise per sqrt(metre) travelled."""
    rotation_noise: float = Field(0.002, ge=0.0, le=10.0)
    """Rotation noise (rad) per sqrt(metre) travelled."""
    slip_fraction: tuple[Share, Share] = (0.3, 0.6)
    """lidar: share of the along-corridor motion lost in a featureless corridor."""
    reports_degeneracy: bool = True
    """lidar: whether the reported covariance grows along the degenerate axis."""
    loss_per_100m: float = Field(0.8, ge=0.0, le=1000.0)
    """visual: tracking losses per 100 m travelled."""
    loss_duration_s: tuple[SpanS, SpanS] = (1.0, 4.0)
    jump_m: float = Field(0.5, ge=0.0, le=1000.0)
    """visual: size of the jump when tracking comes back."""
    scale_drift: float = Field(0.002, ge=0.0, le=1.0)
    """visual: random walk of the scale error per sqrt(metre)."""
    slip_events_per_100m: float = Field(2.0, ge=0.0, le=1000.0)
    """wheel: slip events per 100 m; each over-counts distance for a few metres."""
    wheel_overrun: tuple[Ratio, Ratio] = (0.1, 0.4)
    vertical_noise: float = Field(0.05, ge=0.0, le=10.0)
    """wheel: extra z and pitch noise per sqrt(metre)."""


@dataclass(frozen=True)
class OdometryStream:
    """What an odometry source reports, and which increments were in a failure (truth)."""

    kind: str
    trajectory: Trajectory  # poses in the source's odometry frame
    covariances: FloatArray  # (N - 1, 6, 6) reported covariance of each increment
    failing: np.ndarray  # (N - 1,) bool


def simulate_odometry(
    truth: Trajectory, world: World, config: OdometryConfig, rng: np.random.Generator
) -> OdometryStream:
    """Run one odometry source along the ground-truth route ``truth``."""
    if len(truth) < 2:
        raise DataError("odometry needs a route of at least two poses")
    step = max(1, round(1.0 / (config.rate_hz * float(np.median(np.diff(truth.stamps))))))
    stamps = truth.stamps[::step]
    poses = truth.poses[::step]
    rel = np.einsum("nij,njk->nik", lie.inverse(poses[:-1]), poses[1:])  # true T_k_k+1
    dist = np.linalg.norm(rel[:, :3, 3], axis=1)
    n = len(rel)
    failing = np.zeros(n, dtype=bool)
    scale = np.ones(n)
    extra = np.zeros((n, 6))  # tangent [rot, trans] added on top of the noise
    sigma_t = config.translation_noise * np.sqrt(np.maximum(dist, 1e-6))
    sigma_r = config.rotation_noise * np.sqrt(np.maximum(dist, 1e-6))
    reported = pose_covariances(sigma_r + 1e-6, sigma_t + 1e-6)
    if config.kind == "lidar":
        inside = near_featureless(poses[:-1, :2, 3], world.segments)
        failing = inside
        lost = rng.uniform(*config.slip_fraction, n)
        scale = np.where(inside, 1.0 - lost, 1.0)  # the along-axis motion the scan cannot see
        if config.reports_degeneracy:
            reported[inside, 3, 3] += (lost[inside] * dist[inside]) ** 2
    elif config.kind == "visual":
        failing = _episodes(rng, dist, stamps, config.loss_per_100m, config.loss_duration_s)
        scale = np.exp(np.cumsum(rng.normal(0.0, config.scale_drift * np.sqrt(np.maximum(dist, 1e-6)))))
        ends = np.flatnonzero(failing[:-1] & ~failing[1:]) + 1
        scale = np.where(failing, 0.0, scale)  # a stall: no motion while tracking is lost
        for end in ends:
            direction = rng.normal(size=3)
            extra[end, 3:] += config.jump_m * direction / np.linalg.norm(direction)
        reported[failing] *= 1e4
        reported[ends] *= 1e2
    elif config.kind == "wheel":
        failing = _episodes(rng, dist, stamps, config.slip_events_per_100m, (1.0, 3.0))
        scale = np.where(failing, 1.0 + rng.uniform(*config.wheel_overrun, n), 1.0)
        vertical = config.vertical_noise * np.sqrt(np.maximum(dist, 1e-6))
        extra[:, 1] += rng.normal(0.0, 1.0, n) * vertical  # pitch
        extra[:, 5] += rng.normal(0.0, 1.0, n) * vertical  # z
        reported[:, 1, 1] += vertical**2
        reported[:, 5, 5] += vertical**2
    measured = rel.copy()
    measured[:, 0, 3] *= scale  # forward axis of the body
    if config.kind != "lidar":
        measured[:, 1:3, 3] *= scale[:, None]
    noise = np.concatenate(
        [rng.normal(size=(n, 3)) * sigma_r[:, None], rng.normal(size=(n, 3)) * sigma_t[:, None]], 1
    )
    measured = measured @ _exp(noise + extra)
    odom = np.empty_like(poses)
    odom[0] = poses[0]
    for k in range(n):
        odom[k + 1] = odom[k] @ measured[k]
    return OdometryStream(config.kind, Trajectory(stamps.copy(), odom), reported, failing)


def _episodes(
    rng: np.random.Generator,
    dist: FloatArray,
    stamps: FloatArray,
    per_100m: float,
    duration_s: tuple[float, float],
) -> np.ndarray:
    """Mark random failure episodes: a Poisson number per distance, each lasting a random time."""
    flags = np.zeros(len(dist), dtype=bool)
    travelled = np.cumsum(dist)
    count = int(rng.poisson(per_100m * travelled[-1] / 100.0)) if len(dist) else 0
    for at in rng.uniform(0.0, travelled[-1], count):
        start = int(np.searchsorted(travelled, at))
        stop = int(np.searchsorted(stamps[:-1], stamps[min(start, len(dist) - 1)] + rng.uniform(*duration_s)))
        flags[start : max(stop, start + 1)] = True
    return flags


def _exp(xi: FloatArray) -> FloatArray:
    """First-order SE(3) exponential of [rot, trans] perturbations (small by construction)."""
    out = np.tile(np.eye(4), (len(xi), 1, 1))
    out[:, :3, :3] = Rotation.from_rotvec(xi[:, :3]).as_matrix()
    out[:, :3, 3] = xi[:, 3:]
    return out
