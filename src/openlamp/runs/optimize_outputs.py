"""What ``lamp optimize`` does: read g2o files as one graph, optimise it robustly, write the result."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from openlamp.backend.report import optimize_report
from openlamp.backend.robust import RobustConfig, robust_optimize
from openlamp.backend.solvers import Progress
from openlamp.io.files import json_safe, write_text
from openlamp.io.g2o import read_g2o, write_g2o


def optimize_files(
    inputs: list[Path],
    output: Path,
    config: RobustConfig,
    progress: Progress | None = None,
    report: Path | None = None,
    plot: Path | None = None,
) -> dict[str, Any]:
    """Optimise the graph of ``inputs`` and write it to ``output`` without its rejected closures.

    ``report`` gets the JSON report (``backend.report.optimize_report``, also returned) and ``plot``
    a top view with the accepted and rejected closures.
    """
    graph = read_g2o(*inputs)
    result = robust_optimize(graph, config, progress)
    graph.update_estimates(result.values)
    write_g2o(graph, output, result.accepted)
    summary = optimize_report(graph, result)
    if report is not None:
        write_text(report, json.dumps(json_safe(summary), indent=2) + "\n")
    if plot is not None:
        from openlamp.viz.plot import plot_top_view

        lc = summary["loop_closures"]
        name = inputs[0].stem + (f" + {len(inputs) - 1} more" if len(inputs) > 1 else "")
        title = f"{name}: {lc['accepted']} of {lc['total']} loop closures kept ({summary['mode']})"
        plot_top_view(graph, plot, result.rejected, title)
    return summary
