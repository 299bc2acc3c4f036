"""Large graphs through ``lamp optimize``: a 1,000,000-node SE(2) chain with loops, a 100,000-node SE(3) one.

Each graph is a spiral walked lap after lap (1 m a step, a lap of 10,000 poses, 0.5 m wider each
lap), with noisy odometry and, every ``LOOP_EVERY`` poses after the first lap, a loop closure to the
pose one lap before (every closure is true). A ``one-loop`` case has one closure, from its last
pose: a chain whose elimination tree is as deep as the chain, the graph that overflowed the main
thread's stack (a graph with many closures eliminates into a shallow tree).

Each case runs in a child process of its own: it reads the g2o file (written to a temporary
folder) and runs lamp optimize's solve (``robust_optimize`` with the command's defaults: PCM + GNC
from a chordal start), then reports its times, its own peak memory (ru_maxrss) and how much of the
solve thread's stack it touched. The cases are printed as ratios against the baseline, the
100,000-node SE(2) chain run the same way in the same benchmark.

``--stack-mib N`` gives the solve thread N MiB of stack instead of ``deep_stack.STACK_BYTES`` (a
stack too small ends the child with SIGSEGV, reported as such). ``--quick`` (make bench) runs a
300,000-node one-loop chain instead of the 1,000,000-node ones.

Run: .venv/bin/python benchmarks/large_graph.py [--quick] [--stack-mib N] [--cases se2-100k,se2-1m,se3-100k]
"""

from __future__ import annotations

import multiprocessing
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from common import option, table

LAP = 10_000
LOOP_EVERY = 2_500
# name: (dimension, poses, loop closures every this many poses; 0: one closure, at the end)
CASES = {
    "se2-100k": (2, 100_000, LOOP_EVERY),
    "se2-1m": (2, 1_000_000, LOOP_EVERY),
    "se2-1m-one-loop": (2, 1_000_000, 0),
    "se3-100k": (3, 100_000, LOOP_EVERY),
}
QUICK = {
    "se2-100k": (2, 100_000, LOOP_EVERY),
    "se2-300k-one-loop": (2, 300_000, 0),
    "se3-100k": (3, 100_000, LOOP_EVERY),
}


def _truth(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Positions (n, 3) and headings (n,) of the spiral: 1 m a step, ``LAP`` steps a lap."""
    i = np.arange(n, dtype=float)
    angle = 2 * np.pi * i / LAP
    radius = LAP / (2 * np.pi) + 0.5 * i / LAP
    xyz = np.column_stack([radius * np.cos(angle), radius * np.sin(angle), 0.2 * i / LAP])
    return xyz, angle + np.pi / 2


def _se2_relative(xy: np.ndarray, yaw: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Relative SE(2) poses (dx, dy, dyaw) of poses ``b`` in the frames of poses ``a``."""
    d = xy[b] - xy[a]
    c, s = np.cos(yaw[a]), np.sin(yaw[a])
    dyaw = np.angle(np.exp(1j * (yaw[b] - yaw[a])))
    return np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], dyaw])


def _pairs(n: int, every: int) -> tuple[np.ndarray, np.ndarray]:
    """Edge ends: the odometry chain, then the loop closures one lap back (every ``every`` poses, or
    only from the last pose)."""
    loops = np.arange(LAP, n, every) if every else np.array([n - 1])
    return np.concatenate([np.arange(n - 1), loops - LAP]), np.concatenate([np.arange(1, n), loops])


def write_chain(path: Path, dim: int, n: int, every: int = LOOP_EVERY, seed: int = 0) -> int:
    """Write the spiral chain of ``n`` poses as a g2o file; return the number of loop closures."""
    rng = np.random.default_rng(seed)
    xyz, yaw = _truth(n)
    a, b = _pairs(n, every)
    with path.open("w") as out:
        if dim == 2:
            rel = _se2_relative(xyz[:, :2], yaw, a, b)
            rel += rng.normal(0.0, [0.01, 0.01, 0.001], rel.shape)
            np.savetxt(
                out, np.column_stack([np.arange(n), xyz[:, :2], yaw]), fmt="VERTEX_SE2 %d %.17g %.17g %.17g"
            )
            info = np.tile([1e4, 0, 0, 1e4, 0, 1e6], (len(a), 1))
            rows = np.column_stack([a, b, rel, info])
            np.savetxt(out, rows, fmt="EDGE_SE2 %d %d" + " %.17g" * 9)
        else:
            rot = Rotation.from_euler("z", yaw[:, None])
            quat = rot.as_quat()  # x y z w, g2o's order
            np.savetxt(
                out, np.column_stack([np.arange(n), xyz, quat]), fmt="VERTEX_SE3:QUAT %d" + " %.17g" * 7
            )
            rel_rot = rot[a].inv() * rot[b]
            noise = Rotation.from_rotvec(rng.normal(0.0, 0.001, (len(a), 3)))
            rel_t = rot[a].inv().apply(xyz[b] - xyz[a]) + rng.normal(0.0, 0.01, (len(a), 3))
            upper = np.eye(6)[np.triu_indices(6)] * np.array([1e4] * 3 + [1e6] * 3)[np.triu_indices(6)[0]]
            info = np.tile(upper, (len(a), 1))
            rows = np.column_stack([a, b, rel_t, (rel_rot * noise).as_quat(), info])
            np.savetxt(out, rows, fmt="EDGE_SE3:QUAT %d %d" + " %.17g" * 28)
    return len(a) - (n - 1)


def _case(path: str, stack_mib: int, queue: multiprocessing.Queue) -> None:  # type: ignore[type-arg]
    """Child process: read and solve one file; put (read s, solve s, peak MiB, accepted, rejected)."""
    from openlamp.backend import deep_stack
    from openlamp.backend.robust import RobustConfig, RobustResult, robust_optimize
    from openlamp.core.graph import EdgeKind
    from openlamp.io.g2o import read_g2o

    if stack_mib:
        deep_stack.STACK_BYTES = stack_mib << 20
    start = time.perf_counter()
    graph = read_g2o(path)
    read_s = time.perf_counter() - start

    @deep_stack.deep_stack
    def solve() -> tuple[RobustResult, float]:
        # On the solve's own thread (robust_optimize runs on it directly): measured before it ends.
        return robust_optimize(graph, RobustConfig()), _stack_touched_mib(deep_stack.STACK_BYTES)

    start = time.perf_counter()
    result, stack_mib_used = solve()
    solve_s = time.perf_counter() - start
    counts = result.candidate_counts(graph, EdgeKind.LOOP_CLOSURE)
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    queue.put((read_s, solve_s, peak_mib, stack_mib_used, counts["accepted"], counts["rejected"]))


def _stack_touched_mib(size: int) -> float:
    """MiB of the solve thread's stack ever touched (its resident pages): the deepest it went.

    The thread's stack is the one mapping of ``size`` bytes (plus a guard page) in the process.
    """
    found, touched = False, 0.0
    with open("/proc/self/smaps") as smaps:
        for line in smaps:
            if line.startswith("Size:"):
                found = abs(int(line.split()[1]) * 1024 - size) <= 1 << 16
            elif found and line.startswith("Rss:"):
                touched = max(touched, int(line.split()[1]) / 1024)
    return touched


def run_case(folder: Path, name: str, case: tuple[int, int, int], stack_mib: int) -> tuple[float, ...] | str:
    """Write the case's file, solve it in a child process; its numbers, or why the child failed."""
    path = folder / f"{name}.g2o"
    dim, n, every = case
    loops = write_chain(path, dim, n, every)
    ctx = multiprocessing.get_context("spawn")
    queue = ctx.Queue()
    child = ctx.Process(target=_case, args=(str(path), stack_mib, queue))
    child.start()
    child.join()
    path.unlink()
    if child.exitcode != 0:
        return f"child exit {child.exitcode}" + (
            " (SIGSEGV: stack overflow)" if child.exitcode == -11 else ""
        )
    return (float(loops), *queue.get())


def main() -> None:
    """Print time and peak memory of each case against the 100,000-node SE(2) baseline."""
    cases = QUICK if "--quick" in sys.argv else CASES
    names = option(sys.argv, "--cases", ",".join(cases)).split(",")
    chosen = {**CASES, **QUICK}
    stack_mib = int(option(sys.argv, "--stack-mib", "0"))
    rows, base = [], None
    with tempfile.TemporaryDirectory(prefix="large_graph_") as tmp:
        for name in names:
            n = chosen[name][1]
            got = run_case(Path(tmp), name, chosen[name], stack_mib)
            if isinstance(got, str):
                rows.append([name, f"{n:,}", "-", got, "", "", "", "", "", ""])
                continue
            loops, read_s, solve_s, peak, stack_used, accepted, rejected = got
            base = base or (read_s, solve_s, peak)
            rows.append(
                [
                    name,
                    f"{n:,}",
                    f"{int(loops)} ({int(accepted)} kept, {int(rejected)} rejected)",
                    f"{read_s:.1f}",
                    f"{solve_s:.1f}",
                    f"{peak:,.0f}",
                    f"{stack_used:,.1f}",
                    f"{read_s / base[0]:.2f}",
                    f"{solve_s / base[1]:.2f}",
                    f"{peak / base[2]:.2f}",
                ]
            )
    stack = f"{stack_mib} MiB" if stack_mib else "default"
    table(
        f"lamp optimize's read + solve (PCM + GNC, chordal start), stack {stack}; x: against {names[0]}",
        [
            "case",
            "poses",
            "loop closures",
            "read s",
            "solve s",
            "peak MiB",
            "stack MiB",
            "read x",
            "solve x",
            "peak x",
        ],
        rows,
    )


if __name__ == "__main__":
    main()
