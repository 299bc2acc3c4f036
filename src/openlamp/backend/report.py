"""The summary of a robust optimisation as plain data (what ``lamp optimize --report`` writes)."""

from __future__ import annotations

from typing import Any

from openlamp.backend.objective import sesync_objective
from openlamp.backend.robust import RobustResult
from openlamp.core.graph import EdgeKind, PoseGraph
from openlamp.core.keys import format_key


def optimize_report(graph: PoseGraph, result: RobustResult, with_sesync: bool = True) -> dict[str, Any]:
    """Return the report of ``result``: errors, iterations, time, counts and every rejection."""
    rejected = sorted(result.rejected.items())
    report: dict[str, Any] = {
        "mode": result.mode,
        "nodes": len(graph),
        "edges": len(graph.edges),
        "initial_error": result.solve.initial_error,
        "final_error": result.solve.final_error,
        "iterations": result.solve.iterations,
        "time_s": result.time_s,
        "loop_closures": result.candidate_counts(graph, EdgeKind.LOOP_CLOSURE),
        "landmark_edges": result.candidate_counts(graph, EdgeKind.LANDMARK),
        "rejected_edges": [list(graph.edge(i).keys) for i, _ in rejected],
        "rejections": [
            {
                "from": format_key(graph.edge(i).keys[0]),
                "to": format_key(graph.edge(i).keys[-1]),
                "kind": graph.edge(i).kind.value,
                "reason": reason,
            }
            for i, reason in rejected
        ],
    }
    if result.pcm is not None:
        report["pcm"] = {
            "test": result.pcm.test,
            "threshold": result.pcm.threshold,
            "noise_scale": result.pcm.noise_scale,
            "groups": {
                name: {"candidates": g.candidates, "accepted": g.accepted, "exact": g.exact}
                for name, g in result.pcm.groups.items()
            },
        }
    if with_sesync and graph.pose_dim is not None:
        report["sesync_objective"] = sesync_objective(graph, result.values, result.accepted)
    return report
