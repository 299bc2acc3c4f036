"""A simulated survey: what a total station would have measured on a simulated mission.

A real evaluation starts from a survey; a simulated one can make it from the mission's ground
truth. Landmarks are the run's reported artifacts that match a true artifact (same class, within
DARPA's 5 m), placed at the true position (so the id is the run's and the position the truth's, as
a surveyor would record it); ``count`` of them are picked spread out (farthest-point order from the
first one). Fixes are the true positions of each robot every ``fix_every_s`` seconds. Both get
Gaussian noise of ``noise_m`` per axis.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.core.records import GroundTruth, RobotFix, SurveyedLandmark
from openlamp.errors import DataError
from openlamp.eval.truth_scores import score_artifacts, truth_at


def spread_order(points: FloatArray, count: int) -> list[int]:
    """Indices of ``count`` points picked farthest-first, starting from the first point."""
    pts = np.asarray(points, dtype=float).reshape(-1, 3)
    if not len(pts) or count <= 0:
        return []
    chosen = [0]
    nearest = np.linalg.norm(pts - pts[0], axis=1)
    while len(chosen) < min(count, len(pts)):
        pick = int(np.argmax(nearest))
        if nearest[pick] <= 0.0:
            break
        chosen.append(pick)
        nearest = np.minimum(nearest, np.linalg.norm(pts - pts[pick], axis=1))
    return chosen


def survey_landmarks(
    reported: Sequence[tuple[str, str, FloatArray]],
    truth: GroundTruth,
    count: int,
    noise_m: float = 0.0,
    seed: int = 0,
    sigma_m: float | None = None,
) -> list[SurveyedLandmark]:
    """Survey ``count`` of the run's artifacts ``(id, class, xyz)`` at their true, noisy positions."""
    true = [(label, xyz) for _, label, xyz in truth.artifacts]
    score = score_artifacts([(label, xyz) for _, label, xyz in reported], true)
    if not score.matches:
        raise DataError("no reported artifact matches a true one: nothing to survey")
    # Order by the run's id so the first pick does not depend on the matching's order.
    matches = sorted(score.matches, key=lambda m: reported[m[0]][0])
    positions = np.array([true[j][1] for _, j, _ in matches])
    rng = np.random.default_rng(seed)
    out = []
    for index in spread_order(positions, count):
        i, j, _ = matches[index]
        xyz = np.asarray(true[j][1], dtype=float) + rng.normal(0.0, noise_m, 3) * (noise_m > 0)
        out.append(SurveyedLandmark(reported[i][0], xyz, sigma_m))
    return out


def survey_fixes(
    truth: GroundTruth,
    every_s: float,
    noise_m: float = 0.0,
    seed: int = 0,
    robots: Sequence[str] | None = None,
    sigma_m: float | None = None,
) -> list[RobotFix]:
    """True positions of each robot every ``every_s`` seconds from its start (not at the start)."""
    if every_s <= 0:
        raise DataError(f"the fix interval must be positive, got {every_s}")
    rng = np.random.default_rng(seed)
    out = []
    for name in robots or sorted(truth.trajectories):
        if name not in truth.trajectories:
            raise DataError(f"no true trajectory for robot {name!r}")
        trajectory = truth.trajectories[name]
        stamps = np.arange(trajectory.stamps[0] + every_s, trajectory.stamps[-1], every_s)
        if not len(stamps):
            continue
        positions = truth_at(trajectory, stamps)[:, :3, 3]
        for stamp, xyz in zip(stamps, positions, strict=True):
            noisy = xyz + rng.normal(0.0, noise_m, 3) * (noise_m > 0)
            out.append(RobotFix(name, float(stamp), noisy, sigma_m))
    return out
