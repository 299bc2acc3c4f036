"""Fixtures of the back-end tests: real graphs read once per session (tests must not modify them)."""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path

import pytest

# The suite runs with --import-mode=importlib, which puts no test folder on sys.path; the back-end
# tests share plain helpers (and parameter tables needed at collection) from backend_support.py.
sys.path.insert(0, str(Path(__file__).resolve().parent))


from openlamp.backend.solvers import SolverConfig, SolveResult, optimize_lm
from openlamp.core.graph import PoseGraph
from openlamp.eval.outliers import label_loop_closures
from openlamp.io.g2o import read_g2o


@pytest.fixture(scope="session")
def posegraph(shared_data: Path) -> Callable[[str], PoseGraph]:
    """Return a reader of ../shared/data/posegraphs files that reads each file once."""
    cache: dict[str, PoseGraph] = {}

    def read(name: str) -> PoseGraph:
        if name not in cache:
            cache[name] = read_g2o(shared_data / "posegraphs" / name)
        return cache[name]

    return read


@pytest.fixture(scope="session")
def given_lm(posegraph: Callable[[str], PoseGraph]) -> Callable[[str], SolveResult]:
    """Return LM from each file's own values (init='given'), solved once per file."""
    cache: dict[str, SolveResult] = {}

    def solve(name: str) -> SolveResult:
        if name not in cache:
            cache[name] = optimize_lm(posegraph(name), config=SolverConfig(init="given"))
        return cache[name]

    return solve


@pytest.fixture(scope="session")
def outliers_dir(shared_data: Path) -> Path:
    return shared_data / "outliers"


@pytest.fixture(scope="session")
def csail_single(outliers_dir: Path) -> PoseGraph:
    """CSAIL with the 128 true and 250 false loop closures in one robot's graph."""
    return read_g2o(outliers_dir / "CSAIL_outliers.g2o")


@pytest.fixture(scope="session")
def csail_two_robots(outliers_dir: Path) -> PoseGraph:
    """CSAIL split into two robots, with the file of true and false inter-robot loop closures."""
    return read_g2o(
        outliers_dir / "CSAIL_robot1.g2o",
        outliers_dir / "CSAIL_robot2.g2o",
        outliers_dir / "CSAIL_interrobot_loop_closures_outliers.g2o",
    )


@pytest.fixture(scope="session")
def csail_clean(outliers_dir: Path) -> PoseGraph:
    return read_g2o(outliers_dir / "CSAIL.g2o")


@pytest.fixture(scope="session")
def label(outliers_dir: Path) -> Callable[[PoseGraph], dict[int, bool]]:
    """Return the labeller: loop closure id -> True iff it is in CSAIL_interrobot_loop_closures.g2o."""
    truth = read_g2o(outliers_dir / "CSAIL_interrobot_loop_closures.g2o")
    assert len(truth.edges) == 128
    return lambda graph: label_loop_closures(graph, truth)


@pytest.fixture(scope="session")
def chordal_lm(posegraph: Callable[[str], PoseGraph]) -> Callable[[str], SolveResult]:
    """Return LM from openlamp's chordal start (the default), solved once per file."""
    cache: dict[str, SolveResult] = {}

    def solve(name: str) -> SolveResult:
        if name not in cache:
            cache[name] = optimize_lm(posegraph(name), config=SolverConfig(init="chordal"))
        return cache[name]

    return solve
