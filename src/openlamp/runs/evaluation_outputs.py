"""What ``lamp evaluate`` reads and writes: the run, the truth, and the EVAL folder.

EVAL/
    summary.json                 per robot and overall (see ``openlamp.eval.evaluate``)
    report.md                    one page: the numbers and the figures
    nodes/<robot>.csv            per node: error per axis, horizontal, total, heading (and vs truth)
    corrected/<robot>.tum|.kitti the approximate ground truth (evo reads both; .times.txt: stamps)
    original/<robot>.tum         the run's estimates at the same nodes
    anchors.csv                  every surveyed point: where the corrected graph puts it
    kfold.csv, advice.csv        with --kfold, and the landmark-placement advice
    map_corrected.ply            the run's map moved onto the corrected graph (when the run has one)
    *.png                        the figures
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

import numpy as np

from openlamp.core.keys import format_key
from openlamp.core.records import Session, Trajectory
from openlamp.errors import DataError
from openlamp.eval.evaluate import Evaluation, corrected_points
from openlamp.io.files import json_safe, write_text
from openlamp.io.g2o import read_g2o
from openlamp.io.pointcloud import read_ply, write_ply
from openlamp.io.session import FILENAME as SESSION_FILE
from openlamp.io.session import read_session
from openlamp.io.trajectory import write_kitti, write_tum


def load_run(path: str | Path) -> tuple[Session, Path | None]:
    """A run to evaluate: a ``lamp run`` folder, a session file or a g2o file; and its map, if any."""
    path = Path(path)
    if path.is_dir():
        if (path / SESSION_FILE).is_file():
            ply = path / "map.ply"
            return read_session(path / SESSION_FILE), ply if ply.is_file() else None
        if (path / "pose_graph.g2o").is_file():
            raise DataError(
                f"{path} has a pose_graph.g2o but no {SESSION_FILE}: re-run it with this openlamp "
                f"(`lamp run`), or pass the g2o file itself (no stamps, so no fixes)"
            )
        raise DataError(f"{path} is not a lamp run folder (no {SESSION_FILE})")
    if path.name.endswith(".json.gz"):
        return read_session(path), None
    if path.suffix == ".g2o":
        graph = read_g2o(path)
        if graph.pose_dim != 3:
            raise DataError(f"{path}: lamp evaluate needs an SE(3) graph")
        return Session(graph), None
    raise DataError(f"{path}: expected a lamp run folder, a {SESSION_FILE} or a .g2o file")


def _csv(header: list[str], rows: list[list[Any]]) -> str:
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    writer.writerows(rows)
    return buffer.getvalue()


def _f(value: float, digits: int = 4) -> str:
    return "" if not np.isfinite(value) else f"{value:.{digits}f}"


def write_evaluation(
    evaluation: Evaluation, folder: str | Path, map_ply: Path | None = None, figures: bool = True
) -> dict[str, Any]:
    """Write the EVAL folder; return the summary (as written to summary.json)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for name, errors in evaluation.robots.items():
        header = ["key", "stamp", "distance_m", "error_x_m", "error_y_m", "error_z_m"]
        header += ["horizontal_m", "total_m", "heading_deg"]
        truth = evaluation.truth.get(name)
        if truth is not None:
            header += ["raw_vs_truth_m", "corrected_vs_truth_m"]
        rows = []
        exyz, dist = errors.error_xyz, errors.distance_m
        for i, key in enumerate(errors.keys):
            row = [format_key(key), _f(errors.stamps[i], 6), _f(dist[i], 3), *(_f(v) for v in exyz[i])]
            row += [_f(errors.horizontal_m[i]), _f(errors.total_m[i]), _f(errors.heading_deg[i], 3)]
            if truth is not None:
                row += [_f(truth.raw_m[i]), _f(truth.corrected_m[i])]
            rows.append(row)
        write_text(folder / "nodes" / f"{name}.csv", _csv(header, rows))
        stamps = (
            errors.stamps if np.all(np.isfinite(errors.stamps)) else np.arange(len(errors.keys), dtype=float)
        )
        write_tum(Trajectory(stamps, errors.corrected), folder / "corrected" / f"{name}.tum")
        write_kitti(Trajectory(stamps, errors.corrected), folder / "corrected" / f"{name}.kitti")
        write_text(folder / "corrected" / f"{name}.times.txt", "".join(f"{float(s)!r}\n" for s in stamps))
        write_tum(Trajectory(stamps, errors.original), folder / "original" / f"{name}.tum")
    residuals = evaluation.summary["anchors"]["residual_m"]
    seen: set[str] = set()
    anchor_rows = []
    for a in evaluation.anchors.anchors:
        if a.name in seen:
            continue
        seen.add(a.name)
        anchor_rows.append(
            [
                a.name,
                a.kind,
                format_key(a.key),
                *(_f(v) for v in a.surveyed),
                _f(a.sigma_m),
                _f(residuals[a.name]),
            ]
        )
    write_text(
        folder / "anchors.csv",
        _csv(["name", "kind", "key", "x", "y", "z", "sigma_m", "residual_m"], anchor_rows),
    )
    folds = evaluation.kfold
    if folds is not None:
        rows = [
            [name, str(fold), *(_f(v) for v in surveyed), *(_f(v) for v in predicted), _f(error)]
            for name, fold, surveyed, predicted, error in zip(
                folds.ids, folds.fold, folds.surveyed, folds.predicted, folds.errors_m, strict=True
            )
        ]
        header = ["id", "fold", "x", "y", "z", "predicted_x", "predicted_y", "predicted_z", "error_m"]
        write_text(folder / "kfold.csv", _csv(header, rows))
    rows = [
        [
            str(i + 1),
            a["robot"],
            a["key"],
            _f(a["x"]),
            _f(a["y"]),
            _f(a["z"]),
            _f(a["distance_m"], 1),
            _f(a["node_sigma_m"]),
            _f(a["sigma_before_m"]),
            _f(a["sigma_after_m"]),
        ]
        for i, a in enumerate(evaluation.summary["advice"])
    ]
    header = ["rank", "robot", "key", "x", "y", "z", "distance_m", "node_sigma_m"]
    write_text(folder / "advice.csv", _csv([*header, "rms_sigma_before_m", "rms_sigma_after_m"], rows))
    original_xyz = corrected_xyz = None
    if map_ply is not None:
        cloud = read_ply(map_ply)
        original_xyz = np.stack([cloud["x"], cloud["y"], cloud["z"]], axis=1).astype(float)
        corrected_xyz = corrected_points(original_xyz, evaluation.robots)
        columns = {"x": corrected_xyz[:, 0], "y": corrected_xyz[:, 1], "z": corrected_xyz[:, 2]}
        if "robot" in cloud:
            columns["robot"] = cloud["robot"]
        write_ply(columns, folder / "map_corrected.ply")
    pictures = _figures(evaluation, folder, original_xyz, corrected_xyz) if figures else []
    write_text(folder / "summary.json", json.dumps(json_safe(evaluation.summary), indent=2) + "\n")
    write_text(folder / "report.md", report_markdown(evaluation, pictures))
    return evaluation.summary


def _figures(
    evaluation: Evaluation,
    folder: Path,
    original_xyz: np.ndarray | None,
    corrected_xyz: np.ndarray | None,
) -> list[tuple[str, str]]:
    from openlamp.viz.evaluation_figures import (
        plot_error_histogram,
        plot_error_profile,
        plot_kfold,
        plot_map_overlay,
        plot_trajectory_overlay,
    )

    marks = [(item.id, item.xyz) for item in evaluation.landmarks]
    out: list[tuple[str, str]] = []
    if original_xyz is not None and corrected_xyz is not None:
        plot_map_overlay(
            folder / "map_overlay.png", original_xyz, corrected_xyz, marks, "original map over corrected map"
        )
        out.append(
            ("The run's map (original) over the map moved onto the corrected graph.", "map_overlay.png")
        )
    original = {n: e.original[:, :3, 3] for n, e in evaluation.robots.items()}
    corrected = {n: e.corrected[:, :3, 3] for n, e in evaluation.robots.items()}
    plot_trajectory_overlay(folder / "trajectories.png", original, corrected, marks, "original and corrected")
    out.append(
        ("Original (dashed) and corrected (solid) trajectories; surveyed points circled.", "trajectories.png")
    )
    for name, errors in evaluation.robots.items():
        picture = f"error_{name}.png"
        plot_error_profile(
            folder / picture,
            errors.distance_m,
            errors.error_xyz,
            errors.corrected[:, 2, 3],
            errors.rates(),
            f"{name}: error of the run against the corrected graph",
        )
        out.append((f"{name}: error per axis over distance, over the elevation profile.", picture))
    if evaluation.truth:
        from openlamp.viz.plot import plot_error_over_distance

        curves = {
            name: {
                "run (original)": (evaluation.robots[name].distance_m, truth.raw_m),
                "approximate ground truth (corrected)": (
                    evaluation.robots[name].distance_m,
                    truth.corrected_m,
                ),
            }
            for name, truth in evaluation.truth.items()
        }
        plot_error_over_distance(folder / "against_truth.png", curves, "error against the real ground truth")
        out.append(
            (
                "Against the real ground truth: the run, and the approximate ground truth from the survey.",
                "against_truth.png",
            )
        )
    plot_error_histogram(
        folder / "error_histogram.png",
        {n: e.total_m for n, e in evaluation.robots.items()},
        "error of the run at every node",
    )
    out.append(("Distribution of the error at every node.", "error_histogram.png"))
    folds = evaluation.kfold
    if folds is not None:
        plot_kfold(folder / "kfold.png", folds.ids, folds.errors_m, None, "k-fold: held-out landmarks")
        out.append(("Each landmark's prediction error when it was held out of the anchoring.", "kfold.png"))
    return out


def _m(value: Any) -> str:
    return "-" if value is None or not np.isfinite(value) else f"{value:.3f}"


def report_markdown(evaluation: Evaluation, pictures: list[tuple[str, str]]) -> str:
    """The one-page report: the setting, the table per robot, the checks and the figures."""
    s = evaluation.summary
    anchors = s["anchors"]
    truth = bool(evaluation.truth)
    lines = [
        "# lamp evaluate",
        "",
        f"The run was anchored to {anchors['landmarks']} surveyed landmark(s) and {anchors['fixes']} fix(es) "
        f"and re-optimised; the corrected graph is the approximate ground truth. The error of a node is "
        f"its original estimate minus its corrected one.",
        "",
    ]
    header = (
        "| robot | nodes | distance (m) | error rmse (m) | max (m) | horizontal rmse | vertical rmse "
        "| heading rmse (deg) |"
    )
    sep = "|---|---|---|---|---|---|---|---|"
    if truth:
        header += " original vs truth | corrected vs truth |"
        sep += "---|---|"
    lines += [header, sep]
    for name, r in [*s["robots"].items(), ("all", s["overall"])]:
        row = (
            f"| {name} | {r['nodes']} | {r['distance_m']:.0f} | {_m(r['raw_error_rmse_m'])} | "
            f"{_m(r['raw_error_m'].get('max'))} | {_m(r['horizontal_m'].get('rmse'))} | "
            f"{_m(r['vertical_m'].get('rmse'))} | {_m(r['heading_deg'].get('rmse'))} |"
        )
        if truth:
            row += f" {_m(r.get('raw_vs_truth_rmse_m'))} | {_m(r.get('corrected_vs_truth_rmse_m'))} |"
        lines.append(row)
    lines += ["", "## Surveyed points", "", "| point | residual (m) |", "|---|---|"]
    lines += [f"| {name} | {_m(value)} |" for name, value in anchors["residual_m"].items()]
    lines += [
        "",
        "A residual well above the survey's sigma means the graph cannot reach that point: a wrong id, "
        "a bad survey, or a graph that is wrong there.",
    ]
    if anchors["rejected"]:
        lines += ["", "Not used:", ""] + [f"- {why} ({n})" for why, n in anchors["rejected"].items()]
    if "kfold" in s:
        k = s["kfold"]
        lines += [
            "",
            "## How good is the approximation (k-fold)",
            "",
            f"Each landmark was held out in turn ({k['k']} folds) and predicted by the graph anchored to "
            f"the rest: RMSE {_m(k['kfold_heldout_rmse_m'])} m. It estimates the error of the corrected "
            "graph away from the anchors (with one fold fewer of them).",
            "",
            "| landmark | error when held out (m) |",
            "|---|---|",
        ]
        lines += [f"| {name} | {_m(e)} |" for name, e in k["heldout_m"].items()]
    if s["advice"]:
        lines += [
            "",
            "## Where to survey next",
            "",
            "| rank | robot | node | x | y | z | RMS sigma before (m) | after (m) |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for i, a in enumerate(s["advice"], start=1):
            lines.append(
                f"| {i} | {a['robot']} | {a['key']} | {a['x']:.1f} | {a['y']:.1f} | {a['z']:.1f} | "
                f"{_m(a['sigma_before_m'])} | {_m(a['sigma_after_m'])} |"
            )
    lines += ["", "## Figures", ""]
    for caption, picture in pictures:
        lines += [f"![{caption}]({picture})", "", caption, ""]
    return "\n".join(lines) + "\n"
