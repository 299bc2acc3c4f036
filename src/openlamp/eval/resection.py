"""Total-station resection: the station's pose in the world frame from surveyed prisms.

A total station measures each prism as a range, a horizontal angle (azimuth, counter-clockwise from
the station's x axis) and a vertical angle (elevation above the horizontal), or directly as xyz in
its own frame. With three or more prisms of known world position (on the fiducial gate), the rigid
transform ``T_world_station`` that best maps the measurements onto the surveyed positions is the
least-squares solution (Umeyama without scale). Its covariance follows from the Jacobian of the
residuals, scaled by the residuals' own variance, so a sloppy survey reports a large uncertainty.

Later measurements from the same station are converted into world coordinates with a first-order
uncertainty (``convert_measurements``), and tags of known map coordinates measured from the station
give the map-to-world transform (``calibrate_map``), with the same fit.
"""

from __future__ import annotations

import math

import numpy as np

from openlamp.core import lie
from openlamp.core.geometry import FloatArray
from openlamp.core.surveying import (
    DEFAULT_SIGMA_M,
    Conversion,
    MapCalibration,
    Resection,
)
from openlamp.errors import DataError
from openlamp.eval.metrics import umeyama


def _check_sigma(sigma_m: float) -> float:
    """``sigma_m`` as a float, or a DataError when it is not a positive finite number."""
    if not (math.isfinite(sigma_m) and sigma_m > 0.0):
        raise DataError(f"the measurement accuracy must be a positive number of metres, got {sigma_m}")
    return float(sigma_m)


def _point_jacobians(R: FloatArray, points: FloatArray) -> FloatArray:
    """(N, 3, 6) Jacobians of the world point ``R p + t`` under ``T exp(xi)``: ``[-R [p]x, R]``."""
    J = np.zeros((len(points), 3, 6))
    J[:, :, :3] = -np.einsum("ij,njk->nik", R, lie.skew(np.asarray(points, dtype=float)))
    J[:, :, 3:] = R
    return J


def _rigid_fit(
    source: FloatArray,
    target: FloatArray,
    ids: tuple[str, ...] | None,
    sigma_m: float,
    task: str,
    thing: str,
) -> tuple[FloatArray, FloatArray, float, FloatArray, tuple[str, ...]]:
    """Least-squares ``T`` with ``target ~ T source``: pose, residuals, rms, covariance and ids.

    One fit for the resection and the map calibration, so that both refuse the same bad input with
    the same words (``task`` and ``thing`` name them in the messages).
    """
    measured = np.asarray(source, dtype=float)
    surveyed = np.asarray(target, dtype=float)
    if measured.shape != surveyed.shape or measured.ndim != 2 or measured.shape[1] != 3:
        raise DataError(f"{task} needs two (N, 3) point sets, got {measured.shape} and {surveyed.shape}")
    n = len(measured)
    if n < 3:
        raise DataError(f"{task} needs at least 3 {thing}s, got {n}")
    if not (np.all(np.isfinite(measured)) and np.all(np.isfinite(surveyed))):
        raise DataError(f"{task} got NaN or infinite coordinates")
    names = ids if ids is not None else tuple(f"{thing}_{i}" for i in range(n))
    if len(names) != n:
        raise DataError(f"{len(names)} ids for {n} {thing}s")
    if len(set(names)) != n:
        twice = sorted({name for name in names if names.count(name) > 1})
        raise DataError(f"{task}: the {thing} id(s) {', '.join(twice)} appear more than once")
    sigma = _check_sigma(sigma_m)
    spread = np.linalg.svd(surveyed - surveyed.mean(axis=0), compute_uv=False)
    if spread[1] < 1e-3 * max(spread[0], 1e-12) or spread[1] < 0.01:
        raise DataError(
            f"the {thing}s are collinear (or coincide): they cannot fix the rotation about their line; "
            f"survey a {thing} off that line"
        )
    R, t, _ = umeyama(measured, surveyed, with_scale=False)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    residuals = surveyed - (measured @ R.T + t)
    rms = float(np.sqrt(np.mean(np.sum(residuals**2, axis=1))))
    J = _point_jacobians(R, measured).reshape(3 * n, 6)
    dof = 3 * n - 6
    # The residuals' own variance when it is larger: a knocked prism must widen the uncertainty.
    variance = max(sigma**2, float(np.sum(residuals**2)) / dof if dof > 0 else 0.0)
    covariance = np.asarray(variance * np.linalg.inv(J.T @ J), dtype=float)
    return T, residuals, rms, covariance, tuple(names)


def resect(
    station_xyz: FloatArray,
    world_xyz: FloatArray,
    ids: tuple[str, ...] | None = None,
    sigma_m: float = DEFAULT_SIGMA_M,
) -> Resection:
    """Fit ``T_world_station`` to three or more prisms; raise DataError when they cannot fix it.

    ``sigma_m`` is the a-priori accuracy of one coordinate; the covariance uses the larger of it and
    the residuals' own spread.
    """
    T, residuals, rms, covariance, names = _rigid_fit(
        station_xyz, world_xyz, ids, sigma_m, "resection", "prism"
    )
    return Resection(T, residuals, rms, covariance, names, float(sigma_m))


def convert_measurements(
    station: Resection, station_xyz: FloatArray, sigma_m: float | None = None
) -> Conversion:
    """World coordinates of later station measurements, with the station's uncertainty propagated.

    Per point, first order: ``J Σ_pose J' + σ² I``, with ``J = [-R [p]x, R]`` the point's Jacobian
    under the pose's right perturbation and ``σ`` the accuracy of one measured coordinate
    (``sigma_m``, by default the station's own). The measurement noise is taken isotropic, so a polar
    measurement far away should use the larger of its range accuracy and range times angle accuracy.
    """
    points = np.asarray(station_xyz, dtype=float)
    if points.ndim != 2 or points.shape[1] != 3:
        raise DataError(f"the measurements must be an (N, 3) point set, got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise DataError("the measurements hold NaN or infinite coordinates")
    sigma = _check_sigma(station.sigma_m if sigma_m is None else sigma_m)
    J = _point_jacobians(station.T_world_station[:3, :3], points)
    covariance = np.einsum("nij,jk,nlk->nil", J, station.covariance, J) + sigma**2 * np.eye(3)
    return Conversion(station.to_world(points), np.asarray(covariance, dtype=float))


def calibrate_map(
    station: Resection,
    station_xyz: FloatArray,
    map_xyz: FloatArray,
    ids: tuple[str, ...] | None = None,
    sigma_m: float | None = None,
) -> MapCalibration:
    """Fit ``T_world_map`` to three or more tags measured from the station; DataError when it cannot.

    The tags go into the world frame through the station, then the same rigid fit as ``resect`` maps
    their map coordinates onto them. Since that fit is ``T_world_station * T_station_map`` exactly,
    the covariance is, to first order, the fit's own (tag noise, as in ``resect``) plus the station's
    carried across: ``Ad(T_station_map^-1) Σ_station Ad(T_station_map^-1)'``, the two being
    independent (different measurements). ``sigma_m`` defaults to the station's accuracy.
    """
    measured = np.asarray(station_xyz, dtype=float)
    known = np.asarray(map_xyz, dtype=float)
    if measured.shape != known.shape or measured.ndim != 2 or measured.shape[1] != 3:
        raise DataError(
            f"map calibration needs two (N, 3) point sets, got {measured.shape} and {known.shape}"
        )
    sigma = station.sigma_m if sigma_m is None else sigma_m
    world = station.to_world(measured)
    T, residuals, rms, fit_covariance, names = _rigid_fit(known, world, ids, sigma, "map calibration", "tag")
    map_in_station = np.asarray(np.linalg.inv(T) @ station.T_world_station, dtype=float)  # T_station_map^-1
    carry = lie.adjoint(map_in_station)
    covariance = fit_covariance + carry @ station.covariance @ carry.T
    return MapCalibration(T, residuals, rms, np.asarray(covariance, dtype=float), names)
