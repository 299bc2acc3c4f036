"""The commands' tables fit an 80-column terminal: no cell wraps onto a second line or is cut short."""

from __future__ import annotations

import io
from typing import Any

import numpy as np
import pytest
from rich.console import Console
from rich.table import Table

from openlamp.cli.tables import evaluation_tables, residual_table, robots_table, run_table

WIDTH = 80


def _rendered(table: Table) -> list[str]:
    console = Console(width=WIDTH, record=True, file=io.StringIO())
    console.print(table)
    return console.export_text().splitlines()


def _check_fits(table: Table, rows: dict[str, list[str]], headers: list[str]) -> None:
    """Every line within the width, nothing cut, each header whole and each row on one line."""
    lines = _rendered(table)
    assert all(len(line) <= WIDTH for line in lines), "\n".join(lines)
    text = "\n".join(lines)
    assert "…" not in text, text
    for header in headers:
        assert any(header in line for line in lines), (header, text)
    for name, cells in rows.items():
        (row,) = [line for line in lines if f" {name} " in line]
        for cell in cells:
            assert cell in row, (cell, row)


# A full run's robots as the 600 s mine demo summarises them, and one of long routes and large errors.
DEMO = {
    "alpha": (710.149, 7.0417, 0.6178, 0.1864, 0.0262),
    "bravo": (778.144, 9.7425, 0.8599, 0.7304, 0.0939),
    "charlie": (725.931, 8.1570, 1.2764, 0.5106, 0.0703),
}
LONG = {"turtlebot": (12345.6, 123.456, 45.678, 12.345, 0.1)}


@pytest.mark.parametrize("robots", [DEMO, LONG], ids=["demo", "long"])
def test_the_run_table_fits_80_columns(robots: dict[str, tuple[float, ...]]) -> None:
    keys = ("distance_m", "ate_odometry_m", "ate_robot_only_m", "ate_m", "ate_percent")
    summary = {"robots": {name: dict(zip(keys, values, strict=True)) for name, values in robots.items()}}
    rows = {
        name: [f"{d:.0f} m", f"{odo:.2f} m", f"{alone:.2f} m", f"{ate:.2f} m ({share:.2f} %)"]
        for name, (d, odo, alone, ate, share) in robots.items()
    }
    headers = ["ATE odometry", "ATE single-robot", "ATE multi-robot"]
    _check_fits(run_table(summary, "lamp demo: 3 robots, mine, 10 min"), rows, headers)


def test_a_robot_without_truth_shows_dashes_in_the_run_table() -> None:
    summary = {"robots": {"husky": {"distance_m": 120.0}}}
    _check_fits(run_table(summary, "lamp run: bag"), {"husky": ["120 m", "-"]}, ["ATE multi-robot"])


def test_the_robots_only_table_fits_80_columns() -> None:
    summaries: dict[str, dict[str, Any]] = {
        name: {
            "nodes": 10_744,
            "distance_m": d,
            "loop_closures": {"accepted": 1_234},
            "artifacts": [None] * 21,
            "ate_odometry_m": odo,
            "ate_m": alone,
        }
        for name, (d, odo, alone, *_) in {**DEMO, **LONG}.items()
    }
    rows = {
        name: ["10744", f"{s['distance_m']:.0f} m", "1234", "21", f"{s['ate_odometry_m']:.2f} m"]
        for name, s in summaries.items()
    }
    _check_fits(robots_table(summaries, "lamp run --robots-only: mission"), rows, ["ATE odometry"])


def test_the_evaluation_tables_fit_80_columns() -> None:
    def entry(scale: float) -> dict[str, Any]:
        return {
            "nodes": 1_234,
            "distance_m": 12_345.0,
            "raw_error_rmse_m": 12.345 * scale,
            "raw_error_m": {"max": 23.456 * scale},
            "heading_deg": {"rmse": 12.34},
            "raw_vs_truth_rmse_m": 10.123 * scale,
            "corrected_vs_truth_rmse_m": 1.234 * scale,
        }

    summary = {"robots": {"alpha": entry(1.0), "charlie": entry(0.1)}, "overall": entry(0.5)}
    anchored, truth = evaluation_tables(summary, "lamp evaluate: out/run", with_truth=True)
    _check_fits(
        anchored, {"charlie": ["1234", "12345 m", "1.235 m", "2.346 m", "12.34 deg"]}, ["heading rmse"]
    )
    _check_fits(truth, {"alpha": ["10.123 m", "1.234 m"]}, ["original vs truth", "corrected vs truth"])
    assert len(evaluation_tables(summary, "lamp evaluate: out/run", with_truth=False)) == 1


def test_the_residual_table_fits_80_columns() -> None:
    residuals = np.array([[0.0123, -0.0456, 0.1789], [1.0, -2.0, 3.0]])
    table = residual_table("lamp resection: 2 prisms", "prism", ("P1", "P22"), residuals)
    rows = {"P1": ["12.3 mm", "-45.6 mm", "178.9 mm"], "P22": ["1000.0 mm", "-2000.0 mm", "3000.0 mm"]}
    _check_fits(table, rows, ["|residual|"])
