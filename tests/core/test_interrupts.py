"""A worker started while Ctrl-C is held off inherits the block: it never sees the command's Ctrl-C."""

from __future__ import annotations

import multiprocessing
import signal

import pytest

from openlamp.core.interrupts import held_interrupts


def _report_mask(queue: multiprocessing.Queue[bool]) -> None:
    queue.put(signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, []))


def _blocked_in_a_spawned_child(held: bool) -> bool:
    context = multiprocessing.get_context("spawn")
    queue: multiprocessing.Queue[bool] = context.Queue()
    child = context.Process(target=_report_mask, args=(queue,))
    if held:
        with held_interrupts():
            child.start()
    else:
        child.start()
    blocked = queue.get(timeout=60)
    child.join(timeout=60)
    return bool(blocked)


@pytest.mark.skipif(not hasattr(signal, "pthread_sigmask"), reason="no POSIX signal masks here")
def test_a_worker_started_while_interrupts_are_held_never_sees_ctrl_c() -> None:
    assert _blocked_in_a_spawned_child(held=True)
    assert not _blocked_in_a_spawned_child(held=False)
    # The parent gets its Ctrl-C back when the block ends.
    with held_interrupts():
        assert signal.SIGINT in signal.pthread_sigmask(signal.SIG_BLOCK, [])
    assert signal.SIGINT not in signal.pthread_sigmask(signal.SIG_BLOCK, [])
