"""Robust back-end benchmark on CSAIL with 250 labelled false loop closures.

For the single graph and the two-robot split, each with its honest information matrices and with a
copy whose every information matrix is one loose uniform value, it prints precision, recall and
false accepted closures of every mode (none, PCM with each test, GTSAM's GNC, PCM+GNC), the
deviation of the trajectory from the clean solution, and times as ratios to the GNC baseline
measured in the same run. It then times consistency checking plus clique alone for the ~400
closures, sweeps the ``auto`` test's ratio to show how sensitive it is, and counts what PCM keeps on
graphs that have no false closures at all (CSAIL, MIT, intel, M3500).

Run: .venv/bin/python benchmarks/robust.py
"""

from __future__ import annotations

from common import require_data, table, timed, trajectory_deviation, uniform_information_copy
from openlamp.backend.pcm import PcmConfig, run_pcm
from openlamp.backend.robust import RobustConfig, robust_optimize
from openlamp.backend.solvers import optimize_lm
from openlamp.core.graph import EdgeKind
from openlamp.eval.outliers import label_loop_closures, precision_recall
from openlamp.io.g2o import read_g2o

LOOSE = 1.0  # one information value for every edge: sigma 1 m and 1 rad, far looser than the data
MODES = [
    ("none", RobustConfig(mode="none")),
    ("pcm (chi2)", RobustConfig(mode="pcm", pcm=PcmConfig(test="chi2"))),
    ("pcm (metric)", RobustConfig(mode="pcm", pcm=PcmConfig(test="metric"))),
    ("pcm (auto)", RobustConfig(mode="pcm")),
    ("gnc (GTSAM)", RobustConfig(mode="gnc")),
    ("pcm+gnc", RobustConfig(mode="pcm+gnc")),
]


def main() -> None:
    """Print the robust back-end tables."""
    data = require_data() / "outliers"
    truth = read_g2o(data / "CSAIL_interrobot_loop_closures.g2o")
    clean = read_g2o(data / "CSAIL.g2o")
    reference = optimize_lm(clean)
    keys = clean.keys()
    cases = {
        "single": read_g2o(data / "CSAIL_outliers.g2o"),
        "two robots": read_g2o(
            data / "CSAIL_robot1.g2o",
            data / "CSAIL_robot2.g2o",
            data / "CSAIL_interrobot_loop_closures_outliers.g2o",
        ),
    }
    rows = []
    timing = []
    for case, honest in cases.items():
        for info_name, graph in (("honest", honest), ("loose", uniform_information_copy(honest, LOOSE))):
            labels = label_loop_closures(graph, truth)
            candidates = graph.edge_ids(EdgeKind.LOOP_CLOSURE)
            results = {name: timed(robust_optimize, graph, config) for name, config in MODES}
            base_time = results["gnc (GTSAM)"][1]
            for name, (result, seconds) in results.items():
                score = precision_recall(result.accepted, labels)
                precision, recall, false = score.precision, score.recall, score.false_positives
                deviation = trajectory_deviation(result.values, reference.values, keys, 2)
                rows.append(
                    [
                        case,
                        info_name,
                        name,
                        f"{precision:.3f}",
                        f"{recall:.3f}",
                        str(false),
                        f"{100 * deviation:.3f} %",
                        f"{seconds:.2f} s",
                        f"{seconds / base_time:.2f}",
                    ]
                )
            pcm_only, seconds = timed(run_pcm, graph)
            timing.append(
                [
                    case,
                    info_name,
                    str(len(candidates)),
                    f"{seconds:.3f} s",
                    f"{pcm_only.threshold:.3g}",
                    f"{pcm_only.noise_scale:.3g}",
                ]
            )
    table(
        "Robust back-end on CSAIL + 250 false loop closures (128 true)",
        [
            "graph",
            "information",
            "mode",
            "precision",
            "recall",
            "false accepted",
            "vs clean trajectory",
            "time",
            "time / GNC",
        ],
        rows,
    )
    table(
        "Consistency checking + maximum clique alone (PCM, auto test; target < 1 s for 400 closures)",
        ["graph", "information", "closures", "time", "threshold", "noise scale"],
        timing,
    )
    sweep = []
    for ratio in (20.0, 30.0, 50.0, 70.0, 100.0, 200.0):
        row = [f"{ratio:g}"]
        for honest in cases.values():
            for graph in (honest, uniform_information_copy(honest, LOOSE)):
                labels = label_loop_closures(graph, truth)
                result = run_pcm(graph, PcmConfig(auto_ratio=ratio))
                score = precision_recall(result.accepted, labels)
                row.append(f"{score.precision:.3f} / {score.recall:.3f}")
        sweep.append(row)
    table(
        "Sensitivity of the auto test to its ratio (precision / recall; default 70)",
        ["ratio", "single honest", "single loose", "two honest", "two loose"],
        sweep,
    )
    # What rejection costs on graphs without false closures: every closure should survive.
    clean_rows = []
    for name in ("CSAIL", "MIT", "intel", "M3500"):
        graph = read_g2o(require_data() / "posegraphs" / f"{name}.g2o")
        row = [name, str(len(graph.edge_ids(EdgeKind.LOOP_CLOSURE)))]
        for copy in (graph, uniform_information_copy(graph, LOOSE)):
            for test in ("chi2", "auto"):
                result, seconds = timed(run_pcm, copy, PcmConfig(test=test))
                row.append(f"{len(result.accepted)} ({seconds:.1f} s)")
        clean_rows.append(row)
    table(
        "Graphs without false closures: closures kept by PCM",
        ["graph", "closures", "honest chi2", "honest auto", "loose chi2", "loose auto"],
        clean_rows,
    )


if __name__ == "__main__":
    main()
