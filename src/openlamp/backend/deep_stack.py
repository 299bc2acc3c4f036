"""Run GTSAM's solves on a thread with a stack large enough for any graph openlamp solves.

GTSAM recurses once per level of its elimination and Bayes trees (building them, and freeing their
nodes through nested shared pointers), and a chain's trees are as deep as the chain is long: a
100,000-node SE(2) chain overflows the main thread's 8 MiB stack (``ulimit -s``) and the process
dies with SIGSEGV and no message. The main thread's stack is fixed by ``ulimit`` before Python
starts; a thread's is not. So every solve (``deep_stack`` on the back-end's entry points) runs on a
fresh thread created with ``STACK_BYTES`` of stack, and a solve started from inside one runs on it
directly.

The size: the stack a chain needs grows with its length, about 100 bytes a pose. A one-loop
chain's solve fits in 1 MiB at 10,000 poses but not at 20,000; at 1,000,000 poses (PCM + GNC,
``benchmarks/large_graph.py``) it had touched 92 MiB of its thread's stack. 4 GiB leaves room for
tens of millions of poses. The stack is reserved address space; only the pages a solve touches
take memory, and they are returned when the thread ends. A graph with many closures eliminates
into a shallow tree (a 1,000,000-pose spiral with 396 closures touched 0.5 MiB).
"""

from __future__ import annotations

import functools
import threading
from collections.abc import Callable
from typing import ParamSpec, TypeVar

__all__ = ["STACK_BYTES", "deep_stack", "on_deep_stack"]

STACK_BYTES = 4 << 30
"""The stack of a solve's thread (4 GiB of address space)."""

_P = ParamSpec("_P")
_R = TypeVar("_R")

# threading.stack_size is process-wide: held while a thread is created so that no other thread is
# created with (or resets) the large size in between.
_SIZE_LOCK = threading.Lock()
_local = threading.local()


def on_deep_stack() -> bool:
    """Whether the calling thread is a solve's thread (a solve called here needs no new thread)."""
    return bool(getattr(_local, "deep", False))


def deep_stack(func: Callable[_P, _R]) -> Callable[_P, _R]:
    """Make ``func`` run on a thread with ``STACK_BYTES`` of stack, handing back its result or exception."""

    @functools.wraps(func)
    def run(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        if on_deep_stack():
            return func(*args, **kwargs)
        outcome: list[_R] = []
        failure: list[BaseException] = []

        def work() -> None:
            _local.deep = True
            try:
                outcome.append(func(*args, **kwargs))
            except BaseException as err:  # handed to the caller's thread, which raises it
                failure.append(err)

        # A daemon thread: Ctrl-C in the caller ends the process without waiting for the solve.
        thread = threading.Thread(target=work, name=f"solve:{func.__name__}", daemon=True)
        with _SIZE_LOCK:
            previous = threading.stack_size(STACK_BYTES)
            try:
                thread.start()
            finally:
                threading.stack_size(previous)
        thread.join()
        if failure:
            raise failure[0]
        return outcome[0]

    return run
