"""A robot's own estimate of how honest its odometry's sigmas are, kept up to date as it drives.

The robot registers every new keyed scan onto its previous one (for its match reference); each such
registration, against the odometry edge between the two nodes, is a step check, and steps composed
over 20 m are windows (``backend.odometry_honesty.window_checks``). Its accepted loop closures
within itself are checks against the odometry chain between their ends. From both,
``odometry_honesty`` estimates the factors on the odometry's rotation and translation sigmas that
would make them honest, with no ground truth.

The chains are composed from the odometry edges as the fusion gave them, before any factor: the
estimate is absolute, whatever factor the graph's edges carry.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from openlamp.backend.odometry_honesty import (
    ChainCheck,
    OdometryHonesty,
    chain_check,
    compose_chain,
    odometry_honesty,
    window_checks,
)
from openlamp.core.geometry import FloatArray
from openlamp.errors import DataError

log = logging.getLogger(__name__)

UPDATE_EVERY_M = 20.0
"""The estimate is made again after this much travel (a window's length): new evidence, not noise."""

APPLIED_RANGE = (0.5, 10.0)
"""An applied factor is held within this range (beyond it the estimate, not the sigmas, is wrong)."""


@dataclass(frozen=True)
class _Edge:
    previous: int
    T: FloatArray  # T_previous_key from the fused odometry
    covariance: FloatArray  # the fused covariance, before any factor
    travelled_m: float


class OdometryCalibration:
    """The robot's odometry edges as the fusion gave them, its step checks, and the latest estimate."""

    def __init__(self) -> None:
        """Start with no edges and no estimate."""
        self._edges: dict[int, _Edge] = {}
        self._order: dict[int, int] = {}
        self.steps: list[ChainCheck] = []
        self.estimate: OdometryHonesty | None = None
        self.skipped = 0
        self._estimated_at_m = 0.0

    def add_node(self, key: int) -> None:
        """Note a new pose node (in travel order), with or without an odometry edge to it."""
        self._order[key] = len(self._order)

    def add_edge(self, previous: int, key: int, T: FloatArray, covariance: FloatArray) -> None:
        """Keep the odometry edge into ``key`` as the fusion gave it (unscaled)."""
        travelled = float(np.linalg.norm(np.asarray(T)[:3, 3]))
        self._edges[key] = _Edge(
            previous, np.asarray(T, dtype=float), np.asarray(covariance, dtype=float), travelled
        )

    def add_step(self, key: int, T_registered: FloatArray, covariance: FloatArray) -> None:
        """A registration of ``key``'s scan onto its previous node's, against the odometry edge."""
        edge = self._edges.get(key)
        if edge is None:
            return
        try:
            check = chain_check(
                edge.T, edge.covariance, T_registered, covariance, edge.travelled_m, (edge.previous, key)
            )
        except DataError as err:  # a covariance that is not one: counted, the estimate goes on
            self.skipped += 1
            log.debug("no step check for %d: %s", key, err)
            return
        self.steps.append(check)

    def closure_check(self, a: int, b: int, T_a_b: FloatArray, covariance: FloatArray) -> ChainCheck | None:
        """A loop closure from node ``a`` to a later node ``b`` against the odometry chain between them."""
        if a not in self._order or b not in self._order:
            return None
        if self._order[a] > self._order[b]:
            return None  # the robot adds closures from the earlier node; anything else is not its own
        chain: list[_Edge] = []
        key = b
        while key != a:
            edge = self._edges.get(key)
            if edge is None:  # a node without an odometry edge (a gap): no chain
                return None
            chain.append(edge)
            key = edge.previous
        chain.reverse()
        T, parts = compose_chain(np.array([e.T for e in chain]), np.array([e.covariance for e in chain]))
        try:
            return chain_check(T, parts, T_a_b, covariance, sum(e.travelled_m for e in chain), (a, b))
        except DataError:
            self.skipped += 1
            return None

    def factors(self, estimate: OdometryHonesty, current: tuple[float, float]) -> tuple[float, float]:
        """The (rotation, translation) factors to apply: the estimate's, within ``APPLIED_RANGE``.

        Where the estimate has no factor, the ``current`` one stays."""
        low, high = APPLIED_RANGE
        estimated = (estimate.rotation_factor, estimate.translation_factor)
        return (
            current[0] if estimated[0] is None else float(min(max(estimated[0], low), high)),
            current[1] if estimated[1] is None else float(min(max(estimated[1], low), high)),
        )

    def due(self, travelled_m: float) -> bool:
        """Whether the robot has travelled far enough since the last estimate for a new one."""
        return travelled_m - self._estimated_at_m >= UPDATE_EVERY_M

    def estimate_now(self, closures: list[ChainCheck]) -> OdometryHonesty:
        """The estimate from the steps' windows and ``closures``, neither kept nor counted as made."""
        return odometry_honesty(closures + window_checks(self.steps))

    def update(self, closures: list[ChainCheck], travelled_m: float) -> OdometryHonesty:
        """Estimate again from the steps' windows and ``closures``; keep and return the estimate."""
        self._estimated_at_m = travelled_m
        self.estimate = self.estimate_now(closures)
        return self.estimate
