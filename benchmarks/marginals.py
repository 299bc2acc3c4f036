"""Joint marginal covariances of loop closures: ``CliqueMarginals`` against GTSAM's Marginals.

The robust back-end's leave-one-out test asks, for every fresh candidate, the joint marginal
covariance of the two poses it joins. This script builds the synthetic 4-robot grid graphs of
``benchmarks/base.py`` (true closures only, solved by LM), picks closures at random and asks
about them three ways, in the same process:

* GTSAM: ``gtsam.Marginals.jointMarginalCovariance``, one question at a time;
* ours: ``CliqueMarginals.joint``, which sweeps the Bayes tree only along the paths the questions
  need and keeps what it swept;
* the whole tree: the same sweep over every clique first (what this module did before it swept
  only where asked), then the questions.

Each way linearises and eliminates the problem once; that time is included. The answers are
compared (largest difference relative to the largest entry). CPU seconds; nothing is asserted.

Run: .venv/bin/python benchmarks/marginals.py [--quick] (--quick: 5k and 20k poses only)
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from typing import Any, TypeVar

import gtsam
import numpy as np

import base as synthetic
from common import console, table
from openlamp.backend.factors import build_problem
from openlamp.backend.marginals import CliqueMarginals
from openlamp.backend.solvers import SolverConfig, run_lm
from openlamp.core.graph import EdgeKind, PoseGraph

T = TypeVar("T")
Answers = tuple[list[np.ndarray], int]


def grid_graph(poses: int) -> tuple[gtsam.NonlinearFactorGraph, gtsam.Values, list[tuple[int, int]]]:
    """The solved 4-robot grid graph of ``poses`` poses (true closures only) and its closures' keys."""
    mission = synthetic.Mission(4, poses // 4, seed=0)
    graph = PoseGraph()
    for robot in mission.robots:
        robot.scan = lambda k, templates: None  # type: ignore[method-assign,assignment,return-value]
        update, _ = robot.advance(robot.n, mission.templates)
        graph.merge(update.increment)
    mission.sender_pending = [c for found in mission.inter.values() for c in found if not c.false]

    class Sink:
        """Takes the loop-closure sender's update as the base station would."""

        def __init__(self) -> None:
            self.graph = graph

        def handle(self, update: object) -> None:
            graph.merge(update.increment)  # type: ignore[attr-defined]

    mission.flush(Sink(), 1.0)  # type: ignore[arg-type]
    keep = [
        i
        for i, e in enumerate(graph.edges)
        if not (e.kind == EdgeKind.LOOP_CLOSURE and tuple(e.keys) in mission.false)
    ]
    solve = run_lm(build_problem(graph, keep), SolverConfig())
    closures = [tuple(graph.edge(i).keys) for i in keep if graph.edge(i).kind == EdgeKind.LOOP_CLOSURE]
    return solve.problem.factors, solve.values, closures  # type: ignore[return-value]


def gtsam_joint(marginals: gtsam.Marginals, keys: list[int]) -> np.ndarray:
    """GTSAM's joint marginal covariance of ``keys``, as one dense matrix."""
    block = marginals.jointMarginalCovariance(gtsam.KeyVector(keys))
    return np.block([[block.at(a, b) for b in keys] for a in keys])


def cpu(fn: Callable[..., T], *args: Any) -> tuple[T, float]:
    """Call ``fn(*args)`` and return its result and the CPU seconds it took."""
    start = time.process_time()
    out = fn(*args)
    return out, time.process_time() - start


def ask_gtsam(factors: gtsam.NonlinearFactorGraph, values: gtsam.Values, asked: list[list[int]]) -> Answers:
    """GTSAM's Marginals, one question at a time."""
    reference = gtsam.Marginals(factors, values)
    return [gtsam_joint(reference, keys) for keys in asked], 0


def ask_ours(factors: gtsam.NonlinearFactorGraph, values: gtsam.Values, asked: list[list[int]]) -> Answers:
    """CliqueMarginals, swept where the questions need it; also how many cliques it swept."""
    marginals = CliqueMarginals(factors, values)
    answers = [marginals.joint(keys) for keys in asked]
    return answers, marginals.cliques_swept


def ask_whole(factors: gtsam.NonlinearFactorGraph, values: gtsam.Values, asked: list[list[int]]) -> Answers:
    """CliqueMarginals after a sweep of the whole tree (every variable asked about first)."""
    marginals = CliqueMarginals(factors, values)
    for key in values.keys():
        marginals.joint([int(key)])
    return [marginals.joint(keys) for keys in asked], marginals.cliques_swept


def main() -> None:
    """Print the table of question times for each graph size and question count."""
    sizes = [5000, 20000] if "--quick" in sys.argv else [5000, 20000, 50000]
    rows = []
    rng = np.random.default_rng(0)
    for size in sizes:
        factors, values, closures = grid_graph(size)
        for count in (10, 100):
            picked = rng.choice(len(closures), min(count, len(closures)), replace=False)
            asked = [list(closures[i]) for i in picked]
            (theirs, _), t_gtsam = cpu(ask_gtsam, factors, values, asked)
            (mine, swept), t_ours = cpu(ask_ours, factors, values, asked)
            _, t_whole = cpu(ask_whole, factors, values, asked)
            worst = max(
                float(np.abs(a - b).max() / np.abs(b).max()) for a, b in zip(mine, theirs, strict=True)
            )
            rows.append(
                [
                    f"{values.size():,}",
                    str(len(asked)),
                    f"{t_gtsam:.2f}",
                    f"{t_ours:.2f}",
                    f"{t_whole:.2f}",
                    f"{t_gtsam / t_ours:.1f}x",
                    f"{t_whole / t_ours:.1f}x",
                    f"{swept:,}",
                    f"{worst:.1e}",
                ]
            )
            console.print(f"  {values.size():,} poses, {len(asked)} closures done")
    table(
        "joint marginal covariances of random loop closures (4-robot grid graphs); CPU s",
        [
            "poses",
            "closures asked",
            "GTSAM Marginals",
            "ours (swept where asked)",
            "whole tree swept",
            "GTSAM / ours",
            "whole / ours",
            "cliques swept by ours",
            "largest difference",
        ],
        rows,
    )


if __name__ == "__main__":
    main()
