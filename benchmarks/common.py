"""Shared helpers of the benchmarks: where the data is, tables, timing, labelled CSAIL graphs."""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import gtsam
import numpy as np
from rich.console import Console
from rich.table import Table

from openlamp.core.geometry import translation_of
from openlamp.core.graph import PoseGraph
from openlamp.eval.alignment import aligned_rms, path_length

T = TypeVar("T")
DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"
console = Console(width=170)


def require_data() -> Path:
    """Return the shared data folder or exit with a clear message."""
    if not DATA.is_dir():
        console.print(f"[red]the benchmarks need the shared data folder at {DATA.resolve()}[/]")
        sys.exit(2)
    return DATA


def timed(fn: Callable[..., T], *args: Any, **kwargs: Any) -> tuple[T, float]:
    """Return ``fn(*args, **kwargs)`` and the seconds it took."""
    start = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - start


def table(title: str, columns: list[str], rows: list[list[str]]) -> None:
    """Print a rich table."""
    out = Table(title=title)
    for col in columns:
        out.add_column(col)
    for row in rows:
        out.add_row(*row)
    console.print(out)


def uniform_information_copy(graph: PoseGraph, value: float) -> PoseGraph:
    """Return a copy of ``graph`` whose every information matrix is ``value * I`` (uncalibrated)."""
    return graph.with_information(lambda info: np.eye(info.shape[0]) * value)


def positions(values: gtsam.Values, keys: list[int], dim: int) -> np.ndarray:
    """Return the positions of ``keys`` in ``values`` (poses of dimension ``dim``) as rows."""
    get = values.atPose2 if dim == 2 else values.atPose3
    return np.array([translation_of(get(k)) for k in keys])


def trajectory_deviation(values_a: gtsam.Values, values_b: gtsam.Values, keys: list[int], dim: int) -> float:
    """RMS position difference after a rigid alignment, as a fraction of the path length of ``b``."""
    a, b = positions(values_a, keys, dim), positions(values_b, keys, dim)
    return aligned_rms(a, b) / path_length(b)


def option(argv: list[str], name: str, default: str) -> str:
    """The value after ``name`` in ``argv``, or ``default``."""
    return argv[argv.index(name) + 1] if name in argv else default


VALUED_ROBOT_OPTIONS = ("--odometry-sigma-scale", "--odometry-rotation-sigma-scale", "--max-closure-sigma")
"""The robot options of the mission benchmarks that take a value; ``--settle`` is the other one."""


def robot_config(argv: list[str], defaults: dict[str, str] | None = None) -> Any:
    """The RobotConfig the robot options in ``argv`` name, or None when none is given.

    The options: ``--odometry-sigma-scale S``, ``--odometry-rotation-sigma-scale R``,
    ``--max-closure-sigma M`` (``VALUED_ROBOT_OPTIONS``) and ``--settle``.

    ``--max-closure-sigma none`` refuses nothing; ``--settle`` lets a closure refused as degenerate
    count for the reclosing matrix (``SearchConfig.degenerate_settles``). ``defaults`` gives values
    for options that are not in ``argv``.
    """
    from openlamp.loop_closure.search import SearchConfig
    from openlamp.nodes.config import RobotConfig

    given = dict(defaults or {})
    for name in VALUED_ROBOT_OPTIONS:
        if name in argv:
            given[name] = option(argv, name, "")
    settle = "--settle" in argv
    if not given and not settle:
        return None
    refuse = given.get("--max-closure-sigma", "none")
    rotation = given.get("--odometry-rotation-sigma-scale")
    return RobotConfig(
        odometry_sigma_scale=float(given.get("--odometry-sigma-scale", "1")),
        odometry_rotation_sigma_scale=None if rotation is None else float(rotation),
        max_closure_sigma_m=None if refuse == "none" else float(refuse),
        search=SearchConfig(degenerate_settles=settle),
    )


def base_config(argv: list[str], base: Any = None) -> Any:
    """``base`` (a BaseConfig, by default lamp run's) with the base options in ``argv`` applied.

    The one option: ``--second-opinion M`` re-registers every passing base closure from its result
    shifted M metres both ways and refuses it when a second fit passes too
    (``GicpConfig.second_opinion_shift_m``); ``--second-opinion none`` turns that off.
    """
    from openlamp.nodes.config import BaseConfig

    base = base if base is not None else BaseConfig()
    if "--second-opinion" not in argv:
        return base
    value = option(argv, "--second-opinion", "none")
    return base.with_second_opinion(None if value == "none" else float(value))


def describe_base_config(config: Any) -> str:
    """One line saying which base-station settings a benchmark runs with."""
    shift = config.gicp.second_opinion_shift_m
    opinion = "no second opinion" if shift is None else f"a second opinion from {shift:g} m both ways"
    return f"the base station: {opinion} on each closure"


def describe_robot_config(config: Any) -> str:
    """One line saying which robot settings a benchmark runs with."""
    if config is None:
        return "the robots: lamp run's defaults"
    refuse = config.max_closure_sigma_m
    refusal = "no closure refused" if refuse is None else f"closures refused past {refuse:g} m"
    settle = "settle" if config.search.degenerate_settles else "do not settle"
    return (
        f"the robots: odometry sigmas x{config.odometry_sigma_scale:g} "
        f"(rotation x{config.rotation_sigma_scale:g}), {refusal}, degenerate refusals {settle} a place"
    )


def simulate_folder(
    world: str,
    lidar: str,
    robots: int,
    duration: float,
    seed: int,
    folder: Path,
    full_rate: bool | None = None,
) -> None:
    """Write a mission as ``lamp simulate --world W --lidar L --robots N --duration S --seed K`` does
    (``full_rate``: every sweep, as ``--full-rate``; None: the lidar's own default)."""
    from openlamp.runs.run_mission import mission_config, simulated_mission
    from openlamp.sim.mission import MissionConfig
    from openlamp.sim.recording import write_mission

    chosen = mission_config(
        MissionConfig(),
        robots=robots,
        seed=seed,
        world=world,
        full_rate=full_rate,
        lidar=lidar,
        distance=None,
        duration=duration,
        gate_error_deg=None,
    )
    write_mission(simulated_mission(chosen), folder)
