"""A registration job: one candidate taken off the queue with its initial guess, ready for GICP.

The base station makes the jobs (``BaseStationLamp.verification_jobs``) and takes their verdicts
back (``take_verification``). In replay it runs them itself; in real time a worker process runs
``run_verification`` on a job that carries both scans, so the registration never holds up the
merge and the solves.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.errors import DataError
from openlamp.loop_closure.descriptors import PlaceMatch
from openlamp.loop_closure.match_reference import MatchThresholds
from openlamp.loop_closure.verify import (
    GicpConfig,
    Verification,
    prepare_scan,
    verify_against_map,
)

__all__ = ["VerificationJob", "run_verification"]


@dataclass(frozen=True, eq=False)
class VerificationJob:
    """One candidate to register: scan ``key`` onto scan ``other_key`` from ``guess`` (T_other_key)."""

    key: int
    other_key: int
    how: str
    guess: FloatArray
    points: tuple[np.ndarray, np.ndarray] | None = None
    """(target = other_key's scan, source = key's scan), when the job leaves the process."""
    match: PlaceMatch | None = None
    """The descriptor match that proposed it (None: the estimate did)."""
    max_closure_sigma_m: float | None = None
    """Refuse a registration that leaves a direction this uncertain (``verify``); None for a manual
    closure, where the operator's word stands and the closure keeps its stretched covariance."""
    limits: MatchThresholds | None = None
    """What the fit must reach, from the two robots' match references (None: the prior's)."""
    around: tuple[tuple[int, FloatArray], ...] = ()
    """The target's neighbours in its local map (``ScanStore.around``; empty: no map)."""
    map_points: np.ndarray | None = None
    """That local map's points, when the job leaves the process (``ScanStore.local_map``)."""


def run_verification(job: VerificationJob, config: GicpConfig) -> Verification:
    """Run one registration job on its own points (in a worker process)."""
    if job.points is None:
        raise DataError("this verification job carries no scans (take it with with_points=True)")
    target, source = job.points
    map_points = job.map_points
    return verify_against_map(
        prepare_scan(target.astype(np.float64), config),
        prepare_scan(source.astype(np.float64), config),
        job.guess,
        config,
        job.max_closure_sigma_m,
        job.limits,
        None if map_points is None else (lambda: map_points),
    )
