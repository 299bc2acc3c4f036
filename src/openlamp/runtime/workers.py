"""Real-time mode: the base station's registrations run in worker processes.

The base station stays a pure state machine. Each step this executor hands back the verdicts
that have finished, steps the base, and submits new jobs for the free worker slots, so the verifier
never holds up the merge and the solves. The budget adapts to the load by itself: a job is only
taken off the queue when a worker is free, and a full queue makes the base shrink its search
radius. Results arrive when they are done, so two runs need not give the same graph; replay mode
(``inline_verification``) is the deterministic one.
"""

from __future__ import annotations

import multiprocessing
import signal
from concurrent.futures import Future, ProcessPoolExecutor, wait

from openlamp.loop_closure.verification_job import VerificationJob, run_verification
from openlamp.loop_closure.verify import Verification
from openlamp.nodes.base_station import BaseOutput, BaseStationLamp


class WorkerVerifier:
    """Steps a base station whose candidates are registered by a pool of worker processes."""

    def __init__(self, base: BaseStationLamp, workers: int = 2, in_flight: int | None = None) -> None:
        """Run ``base`` with ``workers`` processes and at most ``in_flight`` jobs out (2 per worker)."""
        if base.config.inline_verification:
            raise ValueError("the base station verifies inline: make it with inline_verification=False")
        if workers < 1:
            raise ValueError(f"workers must be at least 1, got {workers}")
        self.base = base
        self.in_flight = in_flight or 2 * workers
        # Spawned, not forked: small_gicp's and GTSAM's threads do not survive a fork. Deaf to Ctrl-C,
        # which the terminal sends the whole process group: the parent decides when they stop.
        self._pool = ProcessPoolExecutor(
            workers, mp_context=multiprocessing.get_context("spawn"), initializer=_ignore_interrupt
        )
        self._pending: dict[Future[Verification], VerificationJob] = {}
        self.submitted = 0
        self.failed = 0

    def step(self, now: float) -> BaseOutput:
        """Take finished verdicts, step the base station, and fill the free worker slots."""
        self._collect(block=False)
        out = self.base.step(now)
        self._submit()
        return out

    def finish(self, now: float) -> BaseOutput:
        """Register every waiting candidate, then let the base station finish."""
        while True:
            self._collect(block=False)
            self.base.step(now)
            self._submit()
            if not self._pending:
                break
            self._collect(block=True)
        return self.base.finish(now)

    def close(self) -> None:
        """Stop the worker processes."""
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> WorkerVerifier:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def _submit(self) -> None:
        free = self.in_flight - len(self._pending)
        if free <= 0:
            return
        for job in self.base.verification_jobs(free, with_points=True):
            future = self._pool.submit(run_verification, job, self.base.config.gicp)
            self._pending[future] = job
            self.submitted += 1

    def _collect(self, block: bool) -> None:
        if not self._pending:
            return
        done, _ = wait(list(self._pending), timeout=None if block else 0, return_when="FIRST_COMPLETED")
        # In submission order, so the verdicts of one step are applied the same way every time.
        for future in sorted(done, key=lambda f: self._pending[f].key):
            job = self._pending.pop(future)
            try:
                result = future.result()
            except Exception as err:  # a crashed worker: count the job, keep the base running
                self.failed += 1
                self.base.counters.rejected[f"{job.how}: worker failed: {type(err).__name__}"] += 1
                continue
            self.base.take_verification(job, result)


def _ignore_interrupt() -> None:
    """In a worker: leave SIGINT to the parent process."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
