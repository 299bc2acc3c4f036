"""lamp evaluate benchmark: how good the approximate ground truth from a few surveyed points is.

Three parts (thesis chapter 4):

1. Uniform drift (the 4.5.1/4.5.2 analogues). The corridor-slip rectangle of ``openlamp.eval.corridor_slip``
   without slip and without its loop closure, with a gyro-like heading bias (0.02 and 0.05 deg/m):
   the drift grows along the route. 3 and 5 surveyed landmarks.
2. When it fails (4.5.3): lidar slip of 20 % in the 100 m featureless corridor plus the loop closure
   at home, with confident and with honest (stretchy) corridor covariances, with the 3 landmarks and
   with two more at the corridor's ends. The k-fold hold-out and the placement advice are shown.
3. A simulated mission (``--mission M --run R``: a ``lamp simulate`` folder and its ``lamp run``):
   the SLAM output and its dead reckoning (``--odometry-only``), with 3, 4 and 6 surveyed artifacts.

Every row: the raw error (original against truth), the approximate ground truth's error (corrected
against truth), their ratio (target under 25 % with uniform drift), the raw error as ``lamp
evaluate`` measures it (original against corrected), and the k-fold hold-out RMSE.

Run: .venv/bin/python benchmarks/evaluation.py [--mission M --run R] [--output DIR]
``--output`` writes the full EVAL folders (figures, report) of part 2 there.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from common import table, timed
from openlamp.eval.corridor_slip import corridor_slip
from openlamp.eval.evaluate import Evaluation, evaluate, odometry_only, without_closures
from openlamp.eval.simulated_survey import survey_landmarks
from openlamp.io.artifacts import read_artifacts
from openlamp.io.ground_truth import read_ground_truth, read_true_trajectories
from openlamp.runs.evaluation_outputs import load_run, write_evaluation


def _m(value: float | None) -> str:
    return "-" if value is None else f"{value:.3f}"


def _row(label: str, result: Evaluation, seconds: float) -> list[str]:
    overall = result.summary["overall"]
    kfold = result.summary.get("kfold", {}).get("kfold_heldout_rmse_m")
    fraction = overall.get("corrected_vs_truth_fraction")
    return [
        label,
        str(result.summary["anchors"]["landmarks"]),
        _m(overall.get("raw_vs_truth_rmse_m")),
        _m(overall.get("corrected_vs_truth_rmse_m")),
        "-" if fraction is None else f"{100 * fraction:.1f} %",
        _m(overall["raw_error_rmse_m"]),
        _m(kfold),
        f"{seconds:.1f}",
    ]


COLUMNS = [
    "case",
    "landmarks",
    "raw vs truth (m)",
    "corrected vs truth (m)",
    "ratio",
    "raw vs corrected (m)",
    "k-fold held-out (m)",
    "s",
]


def uniform_drift() -> None:
    """Part 1: drift that grows along the route, no loop closure."""
    rows = []
    for bias in (0.02, 0.05):
        s = corridor_slip(False, slip=0.0, heading_bias_deg_per_m=bias)
        drifting = without_closures(s.session)
        for landmarks in (s.survey, s.survey + s.corridor_ends):
            k = len(landmarks)
            result, seconds = timed(evaluate, drifting, landmarks, truth=s.truth, k=k, advice=0)
            rows.append(_row(f"heading bias {bias} deg/m", result, seconds))
    table("1. uniform drift (330 m rectangle, no loop closure)", COLUMNS, rows)


def corridor_failure(output: Path | None) -> None:
    """Part 2: the thesis' failure and its two remedies."""
    rows, advice = [], []
    for honest in (False, True):
        s = corridor_slip(honest)
        for extra in (False, True):
            landmarks = s.survey + (s.corridor_ends if extra else [])
            result, seconds = timed(evaluate, s.session, landmarks, truth=s.truth, k=len(landmarks), advice=1)
            label = (
                f"{'honest' if honest else 'confident'} corridor, {'+ both ends' if extra else '3 landmarks'}"
            )
            rows.append(_row(label, result, seconds))
            if result.advice:
                a = result.advice[0]
                first, last = s.corridor
                where = f"node {a.key & 0xFFFFFFFF} (corridor: nodes {first}-{last})"
                advice.append([label, where, f"{a.sigma_before_m:.3f} -> {a.sigma_after_m:.3f}"])
            if output is not None:
                name = f"{'honest' if honest else 'confident'}_{'5' if extra else '3'}"
                write_evaluation(result, output / name)
    table("2. lidar slip in a 100 m corridor + a loop closure (thesis 4.5.3)", COLUMNS, rows)
    table("   where to survey next", ["case", "advice", "RMS position sigma (m)"], advice)


def mission(mission_folder: Path, run_folder: Path) -> None:
    """Part 3: a simulated mission's lamp run, SLAM output and dead reckoning."""
    session, _ = load_run(run_folder)
    truth = read_true_trajectories(mission_folder)
    gt = read_ground_truth(mission_folder)
    reported = [(i, label, xyz) for i, label, xyz, _ in read_artifacts(run_folder / "artifacts.csv")]
    dead = odometry_only(session)
    rows = []
    for label, graph in (("SLAM output", session), ("dead reckoning", dead)):
        for count in (3, 4, 6):
            landmarks = survey_landmarks(reported, gt, count, noise_m=0.005)
            result, seconds = timed(evaluate, graph, landmarks, truth=truth, k=len(landmarks), advice=0)
            rows.append(_row(label, result, seconds))
    table(f"3. simulated mission {mission_folder} (run {run_folder})", COLUMNS, rows)


def main() -> None:
    """Run the parts asked for."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mission", type=Path, help="a lamp simulate folder (for part 3)")
    parser.add_argument("--run", type=Path, help="its lamp run folder (for part 3)")
    parser.add_argument("--output", type=Path, help="write part 2's EVAL folders here")
    args = parser.parse_args()
    uniform_drift()
    corridor_failure(args.output)
    if args.mission is not None and args.run is not None:
        mission(args.mission, args.run)


if __name__ == "__main__":
    main()
