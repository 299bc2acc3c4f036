"""What ``lamp optimize`` does: read g2o files as one graph, optimise it robustly, write the result."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from openlamp.backend.report import optimize_report
from openlamp.backend.robust import RobustConfig, robust_optimize
from openlamp.backend.solve_memory import MAX_LINE_BYTES, check_fits
from openlamp.backend.solvers import Progress
from openlamp.errors import ConfigError
from openlamp.io.files import json_safe, write_text
from openlamp.io.g2o import read_g2o, write_g2o


def available_memory() -> int | None:
    """The memory (bytes) the machine can give a new allocation without swapping (None: not known).

    Linux's own estimate (``MemAvailable``: free memory plus the caches it can drop); elsewhere the
    free physical pages. ``OPENLAMP_AVAILABLE_MEMORY`` (bytes) overrides it, for a machine whose
    limits (a container's cgroup) the system does not report.
    """
    given = os.environ.get("OPENLAMP_AVAILABLE_MEMORY")
    if given:
        try:
            return max(int(float(given)), 0)
        except ValueError:
            raise ConfigError(f"OPENLAMP_AVAILABLE_MEMORY must be a number of bytes, got {given!r}") from None
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (OSError, ValueError, AttributeError):
        return None


def _size(path: Path) -> int:
    try:
        return path.stat().st_size
    except OSError:
        return 0  # the reader says what is wrong with it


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
    available = available_memory()
    name = str(inputs[0]) + (f" + {len(inputs) - 1} more" if len(inputs) > 1 else "")
    check_fits(name, sum(_size(path) for path in inputs) // MAX_LINE_BYTES, 2, available)
    graph = read_g2o(*inputs)
    check_fits(name, len(graph) + len(graph.edges), graph.pose_dim, available)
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
