"""Total-station resection benchmark: how well the station and the points it converts are known.

A synthetic fiducial gate, five prisms on a frame 2.5 m wide and 2 m tall (the four corners and one
on top, 0.3 m proud so that the gate is not flat), is measured from a levelled station 15 m away (5
and 30 m too for two noise levels), seen from up to 50 degrees off the gate's normal. The noise is
Gaussian on each station-frame coordinate (0.5 to 10 mm), or on the polar readings: angle noise of
1, 3 or 10 arc seconds on both angles plus range noise of 1 mm + 1.5 ppm. Each row is 500 trials
with a fixed seed.

The columns are the recovered rotation error (deg) and translation error (mm) of ``T_world_station``
(median/95th percentile), then their RMS next to the predicted RMS from the covariance
(sqrt of the trace of its block, averaged over the trials), then the same for a point 50 m and 100 m
from the station in a random direction, converted with ``convert_measurements``: the error's norm
(median/95th percentile), and its RMS along the predicted worst direction next to the reported
``sigma_m`` (sqrt of the largest eigenvalue). A ratio near 1 is an honest covariance; above 1 a
conservative one. For polar input the covariance takes isotropic noise of one coordinate, the larger
of the range noise and the range times the angle noise, which overstates the transverse noise when
the range noise dominates. Finally collinear prisms must be refused.

Run: .venv/bin/python benchmarks/resection.py [--trials 500] [--seed 0]
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from common import table
from openlamp.core.surveying import polar_to_xyz
from openlamp.errors import DataError
from openlamp.eval.resection import convert_measurements, resect

GATE = np.array([[0.0, -1.25, 0.0], [0.0, 1.25, 0.0], [0.0, -1.25, 2.0], [0.0, 1.25, 2.0], [0.3, 0.0, 2.2]])
ARCSEC = np.radians(1.0 / 3600.0)
RANGE_NOISE_M, RANGE_PPM = 0.001, 1.5
POINT_RANGES_M = (50.0, 100.0)


@dataclass(frozen=True)
class Case:
    """One row: the measurement form, its noise and the station's distance from the gate."""

    form: str  # "xyz" or "polar"
    noise: float  # metres per coordinate (xyz) or radians per angle (polar)
    distance_m: float

    @property
    def label(self) -> str:
        """The noise as the table shows it."""
        if self.form == "xyz":
            return f"{self.noise * 1000:g} mm"
        return f'{self.noise / ARCSEC:g}" + 1 mm'

    def measure(self, points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Noisy station-frame readings of true station-frame points."""
        if self.form == "xyz":
            return points + rng.normal(0.0, self.noise, points.shape)
        r = np.linalg.norm(points, axis=1)
        h = np.arctan2(points[:, 1], points[:, 0])
        v = np.arcsin(points[:, 2] / r)
        r = r + rng.normal(0.0, 1.0, len(r)) * (RANGE_NOISE_M + RANGE_PPM * 1e-6 * r)
        h = h + rng.normal(0.0, self.noise, len(h))
        v = v + rng.normal(0.0, self.noise, len(v))
        return np.asarray(polar_to_xyz(r, h, v))

    def sigma(self, range_m: float) -> float:
        """The isotropic accuracy of one coordinate handed to the fit and the conversion."""
        if self.form == "xyz":
            return self.noise
        return max(RANGE_NOISE_M + RANGE_PPM * 1e-6 * range_m, range_m * self.noise)


def station_pose(distance_m: float, rng: np.random.Generator) -> np.ndarray:
    """A levelled station ``distance_m`` in front of the gate, facing anywhere."""
    bearing = rng.uniform(-np.radians(50.0), np.radians(50.0))
    T = np.eye(4)
    tilt = rng.normal(0.0, 0.002, 2)  # a levelled instrument is within a few mrad
    T[:3, :3] = Rotation.from_euler("zyx", [rng.uniform(-np.pi, np.pi), *tilt]).as_matrix()
    T[:3, 3] = [distance_m * np.cos(bearing), distance_m * np.sin(bearing), 1.0 + rng.uniform(-0.5, 0.5)]
    return T


def pair(values: list[float], scale: float, digits: int) -> str:
    """``median / p95`` of ``values`` times ``scale``."""
    v = np.asarray(values) * scale
    return f"{np.median(v):.{digits}f}/{np.percentile(v, 95):.{digits}f}"


def honesty(actual: list[float], predicted: list[float], scale: float, digits: int) -> str:
    """``actual RMS / mean predicted`` times ``scale``."""
    rms = float(np.sqrt(np.mean(np.square(actual)))) * scale
    return f"{rms:.{digits}f}/{np.mean(predicted) * scale:.{digits}f}"


def run_case(case: Case, trials: int, seed: int) -> list[str]:
    """The table row of one case over ``trials`` noisy surveys."""
    rng = np.random.default_rng(seed)
    rotation, rotation_sigma, translation, translation_sigma = [], [], [], []
    norms: dict[float, list[float]] = {d: [] for d in POINT_RANGES_M}
    along: dict[float, list[float]] = {d: [] for d in POINT_RANGES_M}
    sigmas: dict[float, list[float]] = {d: [] for d in POINT_RANGES_M}
    for _ in range(trials):
        T = station_pose(case.distance_m, rng)
        prisms = (GATE - T[:3, 3]) @ T[:3, :3]
        result = resect(case.measure(prisms, rng), GATE, sigma_m=case.sigma(case.distance_m))
        R_error = T[:3, :3].T @ result.T_world_station[:3, :3]
        rotation.append(float(Rotation.from_matrix(R_error).magnitude()))
        translation.append(float(np.linalg.norm(result.T_world_station[:3, 3] - T[:3, 3])))
        rotation_sigma.append(float(np.sqrt(np.trace(result.covariance[:3, :3]))))
        translation_sigma.append(float(np.sqrt(np.trace(result.covariance[3:, 3:]))))
        for d in POINT_RANGES_M:
            azimuth, elevation = rng.uniform(-np.pi, np.pi), rng.uniform(-0.1, 0.1)
            point = d * np.array(
                [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
            )
            conversion = convert_measurements(result, case.measure(point[None], rng), case.sigma(d))
            error = conversion.world[0] - (T[:3, :3] @ point + T[:3, 3])
            worst = np.linalg.eigh(conversion.covariance[0])[1][:, -1]
            norms[d].append(float(np.linalg.norm(error)))
            along[d].append(float(error @ worst))
            sigmas[d].append(float(conversion.sigma_m[0]))
    deg = float(np.degrees(1.0))
    row = [case.form, case.label, f"{case.distance_m:g} m"]
    row += [pair(rotation, deg, 3), honesty(rotation, rotation_sigma, deg, 3)]
    row += [pair(translation, 1000.0, 1), honesty(translation, translation_sigma, 1000.0, 1)]
    for d in POINT_RANGES_M:
        row += [pair(norms[d], 1000.0, 1), honesty(along[d], sigmas[d], 1000.0, 1)]
    return row


def cases() -> list[Case]:
    """Every noise level at 15 m, and two of them at 5 and 30 m as well."""
    out = []
    for form, levels, swept in (
        ("xyz", [0.0005, 0.001, 0.002, 0.005, 0.010], 0.002),
        ("polar", [1 * ARCSEC, 3 * ARCSEC, 10 * ARCSEC], 3 * ARCSEC),
    ):
        for noise in levels:
            distances = (5.0, 15.0, 30.0) if noise == swept else (15.0,)
            out += [Case(form, noise, d) for d in distances]
    return out


def degenerate() -> str:
    """What resect says about prisms on one line (the gate's bottom bar and its foot)."""
    line = np.array([[0.0, -1.25, 0.0], [0.0, 0.0, 0.0], [0.0, 1.25, 0.0], [0.0, 2.0, 0.0]])
    try:
        resect(line + np.array([10.0, 0.0, 0.0]), line)
    except DataError as err:
        return f"refused: {err}"
    return "ACCEPTED (a bug: collinear prisms leave the rotation about their line free)"


def main() -> None:
    """Print the resection accuracy table and the degenerate case."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--trials", type=int, default=500, help="noisy surveys per row")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first row (then +1 per row)")
    parser.add_argument("--markdown", action="store_true", help="print the table as Markdown (README)")
    args = parser.parse_args()
    rows = [run_case(case, args.trials, args.seed + i) for i, case in enumerate(cases())]
    columns = ["form", "noise", "at"]
    columns += ["rot deg med/p95", "rot rms/pred", "t mm med/p95", "t rms/pred"]
    for d in POINT_RANGES_M:
        columns += [f"{d:g} m: mm med/p95", f"{d:g} m: worst rms/sigma"]
    if args.markdown:
        for line in (columns, ["---"] * len(columns), *rows):
            print("| " + " | ".join(line) + " |")
    else:
        table(f"resection: 5 prisms on a 2.5 x 2 m gate, {args.trials} trials per row", columns, rows)
    print(f"collinear prisms: {degenerate()}")


if __name__ == "__main__":
    main()
