"""The rich tables the commands print, each narrow enough for an 80-column terminal.

A table holds what is read across robots; what does not fit (a share, a comparison with the
truth) is a cell's parenthesis, a second table, or a line below it.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
from rich.table import Table


def metres(value: Any, digits: int = 2) -> str:
    """``value`` in metres with ``digits`` decimals, or "-" when it is missing or not finite."""
    if value is None or not math.isfinite(value):
        return "-"
    return f"{value:.{digits}f} m"


def key_value_table(title: str, rows: list[tuple[str, str]]) -> Table:
    """A two-column table of what and its value (no header)."""
    table = Table(title=title, show_header=False)
    table.add_column("what", style="bold")
    table.add_column("value")
    for what, value in rows:
        table.add_row(what, value)
    return table


def optimize_table(inputs: list[Path], output: Path, summary: dict[str, Any], plot: Path | None) -> Table:
    """What ``lamp optimize`` did: the graph, its closures, the error before and after, the files."""
    rows = [
        ("input", ", ".join(str(p) for p in inputs)),
        ("nodes / edges", f"{summary['nodes']} / {summary['edges']}"),
    ]
    lc = summary["loop_closures"]
    rows.append(
        ("loop closures", f"{lc['total']} total, {lc['accepted']} accepted, {lc['rejected']} rejected")
    )
    lm = summary["landmark_edges"]
    if lm["total"]:
        rows.append(
            ("landmark edges", f"{lm['total']} total, {lm['accepted']} accepted, {lm['rejected']} rejected")
        )
    if "pcm" in summary:
        pcm = summary["pcm"]
        scale = pcm["noise_scale"]
        scale_text = f", noise scale {scale:.3g}" if isinstance(scale, float) and math.isfinite(scale) else ""
        rows.append(("pcm", f"test {pcm['test']}, threshold {pcm['threshold']:.3g}{scale_text}"))
    rows.append(("error", f"{summary['initial_error']:.6g} -> {summary['final_error']:.6g}"))
    rows.append(("iterations", str(summary["iterations"])))
    if "sesync_objective" in summary:
        rows.append(("SE-Sync objective", f"{summary['sesync_objective']:.6g}"))
    rows.append(("time", f"{summary['time_s']:.2f} s"))
    rows.append(("output", str(output)))
    if plot is not None:
        rows.append(("plot", str(plot)))
    return key_value_table(f"lamp optimize ({summary['mode']})", rows)


def mission_table(mission: Any, counts: dict[str, int]) -> Table:
    """Each simulated robot's route: distance, duration and the messages it left in the bag."""
    table = Table(title=f"lamp simulate: {mission.config.world}, seed {mission.config.seed}")
    for column in ("robot", "distance", "duration", "scans", "artifacts seen", "station fixes"):
        table.add_column(column)
    for name, truth in mission.robots.items():
        steps = truth.trajectory.positions
        length = float(np.linalg.norm(np.diff(steps, axis=0), axis=1).sum())
        table.add_row(
            name,
            f"{length:.0f} m",
            f"{truth.trajectory.stamps[-1] - truth.trajectory.stamps[0]:.0f} s",
            str(counts.get(f"/{name}/points", 0)),
            str(counts.get(f"/{name}/artifacts", 0)),
            str(counts.get(f"/{name}/total_station", 0)),
        )
    return table


def metric_table(title: str, unit: str, settings: dict[str, Any], stats: dict[str, Any]) -> Table:
    """A trajectory error's settings and statistics, one a row."""
    rows = [(key.replace("_", " "), str(value)) for key, value in settings.items() if value is not None]
    rows += [(key, f"{stats[key]:.6f} {unit}") for key in ("rmse", "mean", "median", "std", "min", "max")]
    rows.append(("count", str(stats["count"])))
    return key_value_table(title, rows)


def run_table(summary: dict[str, Any], title: str) -> Table:
    """The per-robot table of a full run: ATE without, with single-robot and with all loop closures."""
    table = Table(title=title, caption="(%): the multi-robot ATE as a share of the distance")
    for column in ("robot", "distance", "ATE odometry", "ATE single-robot", "ATE multi-robot"):
        table.add_column(column, justify="right" if column != "robot" else "left")
    for name, entry in summary["robots"].items():
        ate = entry.get("ate_m")
        table.add_row(
            name,
            f"{entry['distance_m']:.0f} m",
            metres(entry.get("ate_odometry_m")),
            metres(entry.get("ate_robot_only_m")),
            metres(ate) + ("" if ate is None else f" ({entry['ate_percent']:.2f} %)"),
        )
    return table


def robots_table(summaries: dict[str, dict[str, Any]], title: str) -> Table:
    """The per-robot table of ``lamp run --robots-only``: its graph, its closures and its ATE."""
    table = Table(title=title)
    for column in ("robot", "nodes", "distance", "closures", "artifacts", "ATE odometry", "ATE"):
        table.add_column(column, justify="right" if column != "robot" else "left")
    for name, summary in summaries.items():
        table.add_row(
            name,
            str(summary["nodes"]),
            f"{summary['distance_m']:.0f} m",
            str(summary["loop_closures"]["accepted"]),
            str(len(summary["artifacts"])),
            metres(summary.get("ate_odometry_m")),
            metres(summary.get("ate_m")),
        )
    return table


def evaluation_tables(summary: dict[str, Any], title: str, with_truth: bool) -> list[Table]:
    """The error of each robot against its anchors, and (with the truth) of the run before and after."""
    table = Table(title=title)
    for column in ("robot", "nodes", "distance", "error rmse", "max", "heading rmse"):
        table.add_column(column, justify="left" if column == "robot" else "right")
    entries = [*summary["robots"].items(), ("all", summary["overall"])]
    for name, entry in entries:
        table.add_row(
            name,
            str(entry["nodes"]),
            f"{entry['distance_m']:.0f} m",
            metres(entry["raw_error_rmse_m"], 3),
            metres(entry["raw_error_m"].get("max"), 3),
            f"{entry['heading_deg'].get('rmse', float('nan')):.2f} deg",
        )
    if not with_truth:
        return [table]
    truth = Table(title="against the truth (rmse)")
    for column in ("robot", "original vs truth", "corrected vs truth"):
        truth.add_column(column, justify="left" if column == "robot" else "right")
    for name, entry in entries:
        truth.add_row(
            name,
            metres(entry.get("raw_vs_truth_rmse_m"), 3),
            metres(entry.get("corrected_vs_truth_rmse_m"), 3),
        )
    return [table, truth]


def residual_table(title: str, label: str, ids: tuple[str, ...], residuals: Any) -> Table:
    """A table of each prism's or tag's residual in millimetres."""
    table = Table(title=title)
    for column in (label, "residual x", "residual y", "residual z", "|residual|"):
        table.add_column(column)
    for name, r in zip(ids, residuals, strict=True):
        table.add_row(name, *(f"{v * 1000:.1f} mm" for v in r), f"{np.linalg.norm(r) * 1000:.1f} mm")
    return table
