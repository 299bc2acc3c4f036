"""Optimiser benchmark: openlamp against GTSAM's own LM and GTSAM's chordal start, on real graphs.

For every graph of ../shared/data/posegraphs it prints
- the final error of openlamp's LM and of GTSAM's LM from the same initial values (and the time ratio),
- the final error from openlamp's chordal start and from GTSAM's (InitializePose3 / LAGO),
- the SE-Sync objective of the chordal result against the published optimum,
- what GTSAM's 6-digit g2o writer costs: the error of the solution written and read back.

Run: .venv/bin/python benchmarks/optimize.py [--skip-cubicle]
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import gtsam

from common import require_data, table, timed
from openlamp.backend.factors import anchor_factor, build_problem
from openlamp.backend.initialization import gtsam_chordal_initialization
from openlamp.backend.objective import sesync_objective, sesync_weighted_graph
from openlamp.backend.solvers import SolverConfig, optimize_lm
from openlamp.errors import SolverError
from openlamp.io.g2o import read_g2o, read_g2o_information, write_g2o

PUBLISHED = {"intel": 52.35, "CSAIL": 31.70, "sphere2500": 1687.0, "parking-garage": 1.263, "cubicle": 717.1}


def gtsam_lm(path: Path, graph_values: gtsam.Values, is3d: bool, initial: gtsam.Values | None = None):
    """GTSAM's own pipeline: readG2o, an anchor on the smallest key, default LM."""
    factors, values = gtsam.readG2o(str(path), is3d)
    if values.size() == 0:
        values = graph_values
    start = values if initial is None else initial
    first = min(values.keys())
    pose = start.atPose3(first) if is3d else start.atPose2(first)
    factors = gtsam.NonlinearFactorGraph(factors)
    factors.add(anchor_factor(first, pose))
    result = gtsam.LevenbergMarquardtOptimizer(factors, start, gtsam.LevenbergMarquardtParams()).optimize()
    return factors, result


def main() -> None:
    """Print the optimiser tables."""
    data = require_data()
    skip = {"cubicle"} if "--skip-cubicle" in sys.argv else set()
    same_rows, chordal_rows, io_rows = [], [], []
    for path in sorted((data / "posegraphs").glob("*.g2o")):
        name = path.stem
        if name in skip:
            continue
        graph = read_g2o(path)
        is3d = graph.pose_dim == 3
        ours, t_ours = timed(optimize_lm, graph, config=SolverConfig(init="given"))
        (factors, theirs), t_theirs = timed(gtsam_lm, path, graph.values(), is3d)
        e_theirs = factors.error(theirs)
        rel = abs(ours.final_error - e_theirs) / max(e_theirs, 1e-300)
        same_rows.append(
            [
                name,
                f"{len(graph)}/{len(graph.edges)}",
                f"{ours.final_error:.9g}",
                f"{e_theirs:.9g}",
                f"{rel:.1e}",
                f"{t_ours / t_theirs:.2f}",
            ]
        )
        chordal, t_chordal = timed(optimize_lm, graph, config=SolverConfig(init="chordal"))
        try:
            start, t_ginit = timed(gtsam_chordal_initialization, graph)
            (_, g_res), t_glm = timed(gtsam_lm, path, graph.values(), is3d, start)
            g_text = f"{factors.error(g_res):.9g}"
            ratio = f"{t_chordal / (t_ginit + t_glm):.2f}"
            verdict = "ok" if chordal.final_error <= factors.error(g_res) * (1 + 1e-6) else "HIGHER"
        except SolverError as err:
            first = next(
                (line for line in str(err).splitlines() if "ndeterminant" in line or "ndeterminate" in line),
                str(err),
            )
            g_text, ratio = f"fails: {first.strip()[:50]}", "-"
            verdict = "ok" if chordal.final_error <= e_theirs * (1 + 1e-6) else "HIGHER"
        raw = read_g2o_information(path)
        sesync = sesync_objective(graph, chordal.values, information=raw)
        weighted = optimize_lm(sesync_weighted_graph(graph, raw), config=SolverConfig(init="chordal"))
        sesync_w = sesync_objective(graph, weighted.values, information=raw)
        published = PUBLISHED.get(name)
        gap = f"{100 * (sesync / published - 1):+.1f} %" if published else "-"
        gap_w = f"{100 * (sesync_w / published - 1):+.1f} %" if published else "-"
        chordal_rows.append(
            [
                name,
                f"{chordal.final_error:.9g}",
                g_text,
                verdict,
                ratio,
                f"{sesync:.5g}",
                f"{sesync_w:.5g}",
                f"{published}" if published else "-",
                f"{gap} / {gap_w}",
            ]
        )
        # What 6 significant digits cost: write the solution with GTSAM's writer and with ours.
        with tempfile.TemporaryDirectory() as tmp:
            graph.update_estimates(chordal.values)
            problem = build_problem(graph)
            exact = problem.factors.error(graph.values())
            gtsam.writeG2o(problem.factors, graph.values(), f"{tmp}/g.g2o")
            reread = read_g2o(f"{tmp}/g.g2o")
            rounded = build_problem(reread).factors.error(reread.values())
            write_g2o(graph, f"{tmp}/o.g2o")
            mine = read_g2o(f"{tmp}/o.g2o")
            full = build_problem(mine).factors.error(mine.values())
        io_rows.append(
            [name, f"{exact:.9g}", f"{full:.9g}", f"{rounded:.9g}", f"{100 * (rounded / exact - 1):+.3f} %"]
        )
    table(
        "LM from the same initial values: openlamp vs GTSAM",
        ["graph", "nodes/edges", "openlamp", "GTSAM", "rel. diff", "time ratio"],
        same_rows,
    )
    table(
        "Robust start: openlamp chordal + LM vs GTSAM chordal + LM (SE-Sync objective vs published)",
        [
            "graph",
            "openlamp",
            "GTSAM",
            "no higher",
            "time ratio",
            "SE-Sync of it",
            "SE-Sync weighted",
            "published",
            "gap (it / weighted)",
        ],
        chordal_rows,
    )
    table(
        "Written and read back: error of the solution (openlamp writer vs GTSAM writeG2o)",
        ["graph", "in memory", "openlamp file", "GTSAM file", "GTSAM's rounding cost"],
        io_rows,
    )


if __name__ == "__main__":
    main()
