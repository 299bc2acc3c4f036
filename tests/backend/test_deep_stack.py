"""Solves run on a thread with a large stack: a long chain cannot overflow the main thread's."""

from __future__ import annotations

import math
import resource
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from openlamp.backend.deep_stack import STACK_BYTES, deep_stack, on_deep_stack
from openlamp.errors import SolverError
from openlamp.io.g2o import read_g2o

# 1 MiB of main-thread stack: GTSAM's solve of a one-loop chain fits in it at 10,000 poses, not at
# 20,000 (8 MiB, the usual ulimit, overflows at 100,000), so 20,000 reproduces lamp optimize's
# segfault in a few seconds.
_SMALL_STACK = 1 << 20
_CHAIN = 20_000


def _ring_chain(path: Path, n: int) -> None:
    """An SE(2) chain of ``n`` poses around a circle, with one loop from the last pose to the first."""
    step = 2 * math.pi / n
    chord = 2 * (n / (2 * math.pi)) * math.sin(step / 2)
    radius = n / (2 * math.pi)
    lines = [
        f"VERTEX_SE2 {i} {radius * math.cos(i * step)} {radius * math.sin(i * step)} {i * step + math.pi / 2}"
        for i in range(n)
    ]
    info = "100 0 0 100 0 1000"
    lines += [f"EDGE_SE2 {i} {i + 1} {chord} 0 {step} {info}" for i in range(n - 1)]
    lines.append(f"EDGE_SE2 {n - 1} 0 {chord} 0 {step} {info}")
    path.write_text("\n".join(lines) + "\n")


def _small_stack() -> None:
    resource.setrlimit(resource.RLIMIT_STACK, (_SMALL_STACK, _SMALL_STACK))


@pytest.mark.parametrize("robust", ["none", pytest.param("pcm+gnc", marks=pytest.mark.slow)])
def test_lamp_optimize_solves_a_chain_deeper_than_the_main_threads_stack(tmp_path: Path, robust: str) -> None:
    chain, out = tmp_path / "chain.g2o", tmp_path / "out.g2o"
    _ring_chain(chain, _CHAIN)
    lamp = [sys.executable, "-m", "openlamp", "optimize", str(chain), "-o", str(out), "--quiet"]
    done = subprocess.run(
        [*lamp, "--robust", robust], capture_output=True, text=True, preexec_fn=_small_stack, timeout=300
    )
    assert done.returncode == 0, f"exit {done.returncode}: {done.stderr[-2000:]}"
    assert len(read_g2o(out)) == _CHAIN


def test_deep_stack_runs_on_a_large_stack_thread_and_hands_back_result_and_errors() -> None:
    @deep_stack
    def where(fail: bool) -> tuple[str, bool]:
        if fail:
            raise SolverError("no")
        return threading.current_thread().name, on_deep_stack()

    name, deep = where(False)
    assert name != threading.current_thread().name and deep and not on_deep_stack()
    with pytest.raises(SolverError, match="no"):
        where(True)
    # A solve called from a solve stays on its thread.
    assert deep_stack(lambda: where(False))()[0] == "solve:<lambda>"
    assert STACK_BYTES >= 1 << 30


_MARGINALS_SCRIPT = """
import sys
from types import SimpleNamespace
import gtsam
import numpy as np
from openlamp.eval.anchoring import _summed_position_variance

n = int(sys.argv[1])
graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
step = gtsam.Pose3(gtsam.Rot3.Yaw(0.001), np.array([1.0, 0.0, 0.0]))
noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 1e-3, 0.1, 0.1, 0.1]))
graph.add(gtsam.PriorFactorPose3(0, gtsam.Pose3(), noise))
pose = gtsam.Pose3()
for i in range(n):
    values.insert(i, pose)
    if i:
        graph.add(gtsam.BetweenFactorPose3(i - 1, i, step, noise))
    pose = pose.compose(step)
anchored = SimpleNamespace(problem=SimpleNamespace(factors=graph), values=values)
if sys.argv[2] == "gtsam":
    marginals = gtsam.Marginals(graph, values)
    print(float(np.trace(marginals.marginalCovariance(n - 1)[3:, 3:])))
else:
    print(_summed_position_variance(anchored, [n - 1]))
"""


def test_the_evaluation_marginals_of_a_chain_deeper_than_the_main_threads_stack_do_not_crash() -> None:
    """``lamp evaluate``'s placement advice builds a Bayes tree of the anchored graph: on the deep stack."""

    def run(how: str) -> subprocess.CompletedProcess[str]:
        command = [sys.executable, "-c", _MARGINALS_SCRIPT, str(_CHAIN), how]
        return subprocess.run(command, capture_output=True, text=True, preexec_fn=_small_stack, timeout=300)

    direct = run("gtsam")
    # Negative: the stack overflow itself (SIGSEGV), not an error of the script.
    assert direct.returncode == -11, f"GTSAM's marginals did not overflow: exit {direct.returncode}"
    done = run("openlamp")
    assert done.returncode == 0, f"exit {done.returncode}: {done.stderr[-2000:]}"
    # The last pose's position variance grows along the chain (each step adds 0.01 m^2 a direction).
    assert float(done.stdout.strip()) > 0.01 * _CHAIN
