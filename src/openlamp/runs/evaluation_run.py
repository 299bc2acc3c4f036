"""What ``lamp evaluate`` does: read a run and its survey, anchor the run to it, write the evaluation."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from openlamp.errors import OpenLampError
from openlamp.eval.anchoring import AnchorConfig
from openlamp.eval.evaluate import Evaluation, evaluate, odometry_only, without_closures
from openlamp.io.anchors import read_fixes, read_landmarks
from openlamp.io.ground_truth import read_true_trajectories
from openlamp.runs.evaluation_outputs import load_run, write_evaluation


@dataclass(frozen=True)
class EvaluationJob:
    """A run (folder, session or g2o file), its survey (landmarks and/or fixes) and how to evaluate it."""

    run: Path
    output: Path
    landmarks: Path | None = None
    fixes: Path | None = None
    truth: Path | None = None
    """A folder of true trajectories ``<robot>.tum`` (or a simulated mission), to score against."""
    kfold: int | None = None
    """Hold the landmarks out in this many folds to estimate the accuracy."""
    sigma_m: float = 0.01
    """The sigma of a surveyed point that gives none."""
    advice: int = 3
    """How many places to suggest for more surveyed points."""
    without_closures: bool = False
    """Evaluate the run with its loop closures left out."""
    odometry_only: bool = False
    """Evaluate the run as dead reckoning: odometry, gate priors and landmark sightings only."""
    figures: bool = True


def evaluate_run(job: EvaluationJob) -> tuple[Evaluation, dict[str, Any]]:
    """Evaluate ``job.run`` against its survey and write ``job.output``; return the result and summary."""
    if job.landmarks is None and job.fixes is None:
        raise OpenLampError("nothing to anchor to: give --landmarks and/or --fixes")
    if job.without_closures and job.odometry_only:
        raise OpenLampError("--odometry-only already leaves the loop closures out: give one of the two")
    session, map_ply = load_run(job.run)
    if job.odometry_only:
        session, map_ply = odometry_only(session), None
    elif job.without_closures:
        session, map_ply = without_closures(session), None
    result = evaluate(
        session,
        read_landmarks(job.landmarks) if job.landmarks is not None else [],
        read_fixes(job.fixes) if job.fixes is not None else [],
        read_true_trajectories(job.truth) if job.truth is not None else None,
        job.kfold,
        job.advice,
        AnchorConfig(sigma_m=job.sigma_m),
    )
    return result, write_evaluation(result, job.output, map_ply, job.figures)
