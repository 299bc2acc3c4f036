"""Are two ``lamp run`` folders the same result? Loop-closure verdicts, graph poses and artifacts.

A refactor that must not change behaviour is checked with it: run the same mission with the old and
the new code, then ``python benchmarks/compare_runs.py OLD_RUN NEW_RUN``. It prints one line per
part and exits 1 when the accepted closures differ or a pose moved more than ``--tol-m``.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from openlamp.io.g2o import read_g2o


def closures(run: Path) -> dict[tuple[str, str, str], bool]:
    """(from, to, proposed_by) -> accepted, of a run's loop_closures.csv."""
    with (run / "loop_closures.csv").open() as handle:
        return {
            (r["from"], r["to"], r["proposed_by"]): r["accepted"] == "True" for r in csv.DictReader(handle)
        }


def poses(run: Path) -> dict[int, np.ndarray]:
    """Every node's translation in the run's pose_graph.g2o."""
    graph = read_g2o(run / "pose_graph.g2o")
    return {node.key: np.asarray(node.estimate.translation(), dtype=float) for node in graph.nodes()}


def artifacts(run: Path) -> dict[str, np.ndarray]:
    """Artifact id -> position, of a run's artifacts.csv."""
    with (run / "artifacts.csv").open() as handle:
        return {r["id"]: np.array([float(r[c]) for c in "xyz"]) for r in csv.DictReader(handle)}


def main() -> int:
    """Compare two run folders; exit 1 when they differ beyond the tolerance."""
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("old", type=Path)
    parser.add_argument("new", type=Path)
    parser.add_argument("--tol-m", type=float, default=1e-6)
    args = parser.parse_args()
    same = True
    old_c, new_c = closures(args.old), closures(args.new)
    accepted_old = {k for k, v in old_c.items() if v}
    accepted_new = {k for k, v in new_c.items() if v}
    print(
        f"closures: {len(old_c)} vs {len(new_c)} proposed, "
        f"{len(accepted_old)} vs {len(accepted_new)} accepted, "
        f"{len(accepted_old ^ accepted_new)} accepted in one run only, "
        f"{sum(old_c[k] != new_c[k] for k in old_c.keys() & new_c.keys())} verdicts differ"
    )
    same &= accepted_old == accepted_new
    old_p, new_p = poses(args.old), poses(args.new)
    common = old_p.keys() & new_p.keys()
    worst = max((float(np.linalg.norm(old_p[k] - new_p[k])) for k in common), default=0.0)
    print(f"poses: {len(old_p)} vs {len(new_p)} nodes, {len(common)} shared, largest move {worst:.3g} m")
    same &= old_p.keys() == new_p.keys() and worst <= args.tol_m
    old_a, new_a = artifacts(args.old), artifacts(args.new)
    shared = old_a.keys() & new_a.keys()
    moved = max((float(np.linalg.norm(old_a[k] - new_a[k])) for k in shared), default=0.0)
    print(f"artifacts: {len(old_a)} vs {len(new_a)}, largest move {moved:.3g} m")
    same &= old_a.keys() == new_a.keys() and moved <= args.tol_m
    print("same" if same else "DIFFERENT")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
