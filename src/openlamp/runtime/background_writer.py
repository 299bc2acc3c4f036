"""The live base's outputs written beside its loop, in a forked child: the loop never waits for them.

``lamp base`` rewrites ``lamp run``'s outputs after its solves. They grow with the map (a second or
more on a large one), and written on the base's loop they hold up the merging, the acks and the
next solves. A forked child holds the base's state as it was at the fork (the pages are shared
copy-on-write), so it writes a consistent picture of that moment while the parent goes on at once,
on the machine's other core.

- One child at a time. A write asked for while a child still writes is held, and the newest one
  held is started as soon as the child is done (``poll``, called on the base's loop): so the outputs
  follow the solves as fast as they can be written, and no stale write overtakes a newer one.
- The child dies with its parent (Linux's parent-death signal), so a base killed and restarted never
  has an orphan of its last life overwriting the new outputs; and one that outlives ``timeout_s`` is
  killed. Every output file is replaced whole (``io.files``), so a killed child leaves whole files.
- The final write (at SIGTERM, with the report's figures) waits for the child and runs inline.
- Where there is no ``fork`` (or no parent-death signal: not Linux), every write runs inline.
"""

from __future__ import annotations

import ctypes
import logging
import math
import os
import signal
import sys
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, TypeVar

log = logging.getLogger(__name__)

State = TypeVar("State")

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


@dataclass
class WriterStats:
    """What the writer did: writes finished, held (superseded by a newer one), failed, their seconds."""

    written: int = 0
    superseded: int = 0
    failed: int = 0
    inline: int = 0
    seconds: float = 0.0
    """Wall seconds the children took, from fork to exit (finished writes)."""


def can_fork_writers() -> bool:
    """Whether writes can go to a forked child here (Linux: fork and a parent-death signal)."""
    return hasattr(os, "fork") and sys.platform.startswith("linux")


class BackgroundWriter(Generic[State]):
    """Calls ``write(state, final)`` in a forked child for every non-final write (see the module)."""

    def __init__(
        self,
        write: Callable[[State, bool], None],
        timeout_s: float = 600.0,
        fork: bool | None = None,
    ) -> None:
        """Write with ``write``; kill a child after ``timeout_s``; ``fork``: None is where it can."""
        if not (math.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"the writer's timeout must be a positive number of seconds, not {timeout_s}")
        self._write = write
        self.timeout_s = timeout_s
        self.fork = can_fork_writers() if fork is None else fork
        self.stats = WriterStats()
        self._child: int | None = None
        self._started = 0.0
        self._held: tuple[State] | None = None  # the write waiting (in a tuple: a state may be None)

    def __call__(self, state: State, final: bool) -> None:
        """Write ``state``: the final write inline (after the child), any other in a child."""
        if final or not self.fork:
            self.wait()
            self._write(state, final)
            self.stats.inline += 1
            return
        self.poll()
        if self._child is not None:
            if self._held is not None:
                self.stats.superseded += 1
            self._held = (state,)
            return
        self._start(state)

    @property
    def busy(self) -> bool:
        """Whether a child is writing now."""
        self.poll()
        return self._child is not None

    def poll(self) -> None:
        """Reap a finished child (or kill one past its timeout) and start the held write, if any."""
        if self._child is None:
            return
        try:
            pid, status = os.waitpid(self._child, os.WNOHANG)
        except ChildProcessError:  # reaped elsewhere (a SIGCHLD handler): its outcome is unknown
            pid, status = self._child, 1 << 8
        if pid == 0:
            if time.monotonic() - self._started > self.timeout_s:
                log.warning(
                    "an output writer ran %.0f s: killed (the files it replaced are whole)", self.timeout_s
                )
                self._kill()
            return
        self._finished(status)
        if self._held is not None:
            (state,), self._held = self._held, None
            self._start(state)

    def wait(self) -> None:
        """Wait for the child writing now (killed at its timeout); a held write is dropped."""
        self._held = None
        while self._child is not None:
            self.poll()
            if self._child is not None:
                time.sleep(0.02)

    def close(self) -> None:
        """Wait for the child, dropping a held write (the caller writes the final outputs itself)."""
        self.wait()

    # ------------------------------------------------------------------ internals
    def _start(self, state: State) -> None:
        parent = os.getpid()
        with warnings.catch_warnings():
            # Python 3.12 warns of fork in a threaded process: the child runs only the write, which
            # takes none of the locks the other threads (the link's) hold.
            warnings.simplefilter("ignore", DeprecationWarning)
            pid = os.fork()
        if pid == 0:  # the child: write, then leave without running the parent's exit handlers
            code = 1
            try:
                _die_with(parent)
                signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C: the parent writes the last
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
                self._write(state, False)
                code = 0
            except BaseException as err:  # the child must always reach _exit
                try:
                    log.warning("an output writer failed: %s", err)
                    logging.shutdown()
                except BaseException:
                    pass
            finally:
                os._exit(code)
        self._child, self._started = pid, time.monotonic()

    def _finished(self, status: int) -> None:
        seconds = time.monotonic() - self._started
        self._child = None
        if os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0:
            self.stats.written += 1
            self.stats.seconds += seconds
        else:
            self.stats.failed += 1

    def _kill(self) -> None:
        assert self._child is not None
        status = 9  # as killed by SIGKILL, should the child be gone already
        try:
            os.kill(self._child, signal.SIGKILL)
            _, status = os.waitpid(self._child, 0)
        except (ProcessLookupError, ChildProcessError):
            pass
        self._finished(status)


def _die_with(parent: int) -> None:
    """Make this (forked) process die when its parent does; exit now if the parent is gone already."""
    libc = ctypes.CDLL(None, use_errno=True)
    libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent:  # the parent died before the signal was set
        os._exit(1)
