"""Real-time mode: the base station's registrations, and the robots' solves, run in worker processes.

The base station stays a pure state machine. Each step this executor hands back the verdicts
that have finished, steps the base, and submits new jobs for the free worker slots, so the verifier
never holds up the merge and the solves. The budget adapts to the load by itself: a job is only
taken off the queue when a worker is free, and a full queue makes the base shrink its search
radius. Results arrive when they are done, so two runs need not give the same graph; replay mode
(``inline_verification``) is the deterministic one.

A robot's on-board solves go the same way (``WorkerSolver``, one worker process): each step the
result that has finished is taken back, the robot steps, and the solve it offers goes out, so a slow
solve never holds up its sensor loop (``nodes.robot_solve`` says how a late result is applied).
"""

from __future__ import annotations

import multiprocessing
import signal
from collections.abc import Callable
from concurrent.futures import Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool

from openlamp.loop_closure.verification_job import VerificationJob, run_verification
from openlamp.loop_closure.verify import Verification
from openlamp.nodes.base_station import BaseOutput, BaseStationLamp
from openlamp.nodes.robot import RobotLamp, StepOutput
from openlamp.nodes.robot_solve import SolveJob, SolveResult, run_solve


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
        self._pool = _spawn_pool(workers)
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


class WorkerSolver:
    """Steps robots (``inline_solve`` False) whose solves run in one worker process, one job per robot out."""

    def __init__(self, run: Callable[[SolveJob], SolveResult] = run_solve) -> None:
        """Start the worker; it runs ``run`` on each job (a picklable function: ``run_solve``)."""
        self._run = run
        self._pool = _spawn_pool()
        self._pending: dict[str, tuple[RobotLamp, SolveJob, Future[SolveResult]]] = {}
        self.submitted = 0
        self.taken = 0
        """Results the robots took back (solved or failed in the solver)."""
        self.failed = 0
        """Jobs whose worker raised: the robot kept its estimate."""

    def step(self, name: str, robot: RobotLamp, now: float) -> StepOutput:
        """Take ``robot``'s finished result, step it, and send out the solve it offers."""
        if robot.config.inline_solve:
            raise ValueError(f"{name} solves inline: make it with inline_solve=False")
        self._collect(name, block=False)
        out = robot.step(now)
        self._submit(name, robot)
        return out

    def finish(self, name: str, robot: RobotLamp) -> StepOutput:
        """Wait for ``robot``'s solve, let it finish, and wait for the solve its last data made due."""
        self._collect(name, block=True)
        out = robot.finish()
        self._submit(name, robot)
        self._collect(name, block=True)
        return out

    def close(self) -> None:
        """Stop the worker process."""
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> WorkerSolver:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def _submit(self, name: str, robot: RobotLamp) -> None:
        if name in self._pending:
            return
        job = robot.solve_job()
        if job is None:
            return
        try:
            future = self._pool.submit(self._run, job)
        except BrokenProcessPool:  # the worker died under an earlier job: a new one for the next
            self._renew()
            self.failed += 1
            robot.drop_solve(job, "worker process died")
            return
        self._pending[name] = (robot, job, future)
        self.submitted += 1

    def _collect(self, name: str, block: bool) -> None:
        pending = self._pending.get(name)
        if pending is None:
            return
        robot, job, future = pending
        if not block and not future.done():
            return
        del self._pending[name]
        try:
            result = future.result()
        except Exception as err:  # a crashed job: count it, keep the robot running
            if isinstance(err, BrokenProcessPool):
                self._renew()
            self.failed += 1
            robot.drop_solve(job, f"worker failed: {type(err).__name__}")
            return
        self.taken += 1
        robot.take_solve(job, result)

    def _renew(self) -> None:
        """Replace a pool whose worker died."""
        self._pool.shutdown(wait=False)
        self._pool = _spawn_pool()


def _spawn_pool(workers: int = 1) -> ProcessPoolExecutor:
    """A pool of ``workers`` processes for either executor."""
    # Spawned, not forked: small_gicp's and GTSAM's threads do not survive a fork. Deaf to Ctrl-C,
    # which the terminal sends the whole process group: the parent decides when they stop.
    return ProcessPoolExecutor(
        workers, mp_context=multiprocessing.get_context("spawn"), initializer=_ignore_interrupt
    )


def _ignore_interrupt() -> None:
    """In a worker: leave SIGINT to the parent process."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
