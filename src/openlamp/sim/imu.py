"""An IMU riding a ground-truth trajectory: gyro and accelerometer with noise, bias walk and gravity.

Measurements are built so that the matching integrator (``integrate_imu``) reproduces a noise-free
trajectory exactly: the gyro reading at step k is the rotation from pose k to pose k+1 divided by the
step, and the accelerometer reading is the specific force ``R_k^T (a_k - g)`` with ``a_k`` the
central second difference of the positions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial.transform import Rotation

from openlamp.core.geometry import FloatArray
from openlamp.core.records import Trajectory
from openlamp.errors import DataError

GRAVITY_M_S2 = 9.80665


class ImuConfig(BaseModel):
    """Noise of a MEMS IMU (continuous-time densities, as in Kalibr's imu.yaml)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    gyro_noise: float = Field(1.7e-4, ge=0.0, le=10.0)
    """Gyro white noise, rad/s/sqrt(Hz)."""
    gyro_bias_walk: float = Field(2.0e-5, ge=0.0, le=10.0)
    """Gyro bias random walk, rad/s^2/sqrt(Hz)."""
    accel_noise: float = Field(2.0e-3, ge=0.0, le=100.0)
    """Accelerometer white noise, m/s^2/sqrt(Hz)."""
    accel_bias_walk: float = Field(3.0e-3, ge=0.0, le=100.0)
    """Accelerometer bias random walk, m/s^3/sqrt(Hz)."""


@dataclass(frozen=True)
class ImuData:
    """Readings at the trajectory's stamps (the last is dropped), with the true biases."""

    stamps: FloatArray
    gyro: FloatArray  # (N, 3) rad/s, body frame
    accel: FloatArray  # (N, 3) m/s^2, body frame, specific force (reads +g at rest)
    gyro_bias: FloatArray
    accel_bias: FloatArray


def simulate_imu(trajectory: Trajectory, config: ImuConfig, rng: np.random.Generator) -> ImuData:
    """Return IMU readings along ``trajectory`` (uniformly sampled, at least 3 poses)."""
    stamps = trajectory.stamps
    if len(stamps) < 3:
        raise DataError("an IMU needs a trajectory of at least 3 poses")
    dt_all = np.diff(stamps)
    dt = float(np.median(dt_all))
    # Stamps near the Unix epoch carry ~0.2 us of rounding: allow jitter far below one step, no more.
    if np.any(np.abs(dt_all - dt) > 1e-3 * max(dt, 1e-9)):
        raise DataError("an IMU needs uniformly sampled poses")
    rot = trajectory.poses[:, :3, :3]
    pos = trajectory.positions
    relative = np.einsum("nji,njk->nik", rot[:-1], rot[1:])  # R_k^T R_{k+1}
    gyro = Rotation.from_matrix(relative).as_rotvec() / dt
    acc_world = np.zeros_like(pos)
    acc_world[1:-1] = (pos[2:] - 2 * pos[1:-1] + pos[:-2]) / dt**2
    acc_world[0] = acc_world[1]
    specific = np.einsum("nji,nj->ni", rot, acc_world + np.array([0.0, 0.0, GRAVITY_M_S2]))[:-1]
    n = len(gyro)
    rate = 1.0 / dt
    gyro_bias = np.cumsum(rng.normal(0.0, config.gyro_bias_walk * np.sqrt(dt), (n, 3)), axis=0)
    accel_bias = np.cumsum(rng.normal(0.0, config.accel_bias_walk * np.sqrt(dt), (n, 3)), axis=0)
    gyro_read = gyro + gyro_bias + rng.normal(0.0, config.gyro_noise * np.sqrt(rate), (n, 3))
    accel_read = specific + accel_bias + rng.normal(0.0, config.accel_noise * np.sqrt(rate), (n, 3))
    return ImuData(stamps[:-1].copy(), gyro_read, accel_read, gyro_bias, accel_bias)


def integrate_imu(imu: ImuData, initial: Trajectory) -> Trajectory:
    """Dead-reckon IMU readings from the first two poses of ``initial`` (the matching scheme)."""
    if len(initial) < 2 or len(imu.stamps) < 2:
        raise DataError("integration needs the first two poses and at least two readings")
    dt = float(imu.stamps[1] - imu.stamps[0])
    n = len(imu.stamps) + 1
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[0] = initial.poses[0]
    poses[1, :3, :3] = poses[0, :3, :3] @ Rotation.from_rotvec(imu.gyro[0] * dt).as_matrix()
    poses[1, :3, 3] = initial.poses[1, :3, 3]
    gravity = np.array([0.0, 0.0, -GRAVITY_M_S2])
    for k in range(1, n - 1):
        rot = poses[k, :3, :3]
        poses[k + 1, :3, :3] = rot @ Rotation.from_rotvec(imu.gyro[k] * dt).as_matrix()
        acc = rot @ imu.accel[k] + gravity
        poses[k + 1, :3, 3] = 2 * poses[k, :3, 3] - poses[k - 1, :3, 3] + acc * dt**2
    stamps = np.r_[imu.stamps, imu.stamps[-1] + dt]
    return Trajectory(stamps, poses)
