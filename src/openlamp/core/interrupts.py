"""Ctrl-C held off while a worker process starts, so that it reaches the parent alone.

A terminal's Ctrl-C goes to every process of the command. A spawned worker caught while its parent
pickles its start-up state dies on a truncated pickle, and a running one raises KeyboardInterrupt
wherever it is: either prints a traceback under the command's one ``interrupted`` line. Started with
SIGINT blocked (``held_interrupts``), a worker inherits the blocked signal and never sees Ctrl-C;
the parent gets it once the start is over, and stops its workers itself.
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["held_interrupts"]


@contextmanager
def held_interrupts() -> Iterator[None]:
    """Block SIGINT in this thread for the block (processes started in it inherit the block)."""
    if not hasattr(signal, "pthread_sigmask") or threading.current_thread() is not threading.main_thread():
        yield
        return
    before = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, before)
