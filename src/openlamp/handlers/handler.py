"""The one interface of the data handlers: a message and a read-only view of the graph in, FactorData out.

LAMP's handlers each had a ``GetData`` that handed the node a bundle of new factors. Here a
handler is ``handle(message, context) -> FactorData``: it reads what it needs from a small
read-only ``HandlerContext`` (which node comes before or nearest a stamp, where the fused
odometry moved from that node to the stamp, the current pose of a node, whether a key or edge
exists) and returns the nodes and edges to add, or the reason it refused the message. It never
changes the graph itself, so the node that owns the graph applies the data, counts rejections
and decides when to solve; a handler is tested with a fake context and nothing else.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Protocol, TypeVar

import numpy as np
from numpy.typing import ArrayLike

from openlamp.core.geometry import FloatArray
from openlamp.core.graph import Edge, EdgeKind, Estimate


@dataclass(frozen=True)
class NewNode:
    """A node a handler wants added: its key, its first estimate (map frame) and its stamp."""

    key: int
    estimate: Estimate
    stamp: float


@dataclass(frozen=True)
class FactorData:
    """What a handler made of one message: new nodes and edges, or the reason it refused it.

    ``absolute`` says the data ties the graph to the world frame (a fix, a gate prior), so the
    owner should solve soon; an empty FactorData without a reason means "nothing to add".
    """

    nodes: tuple[NewNode, ...] = ()
    edges: tuple[Edge, ...] = ()
    rejected: str | None = None
    absolute: bool = False

    @classmethod
    def reject(cls, reason: str) -> FactorData:
        """Return the FactorData of a refused message."""
        return cls(rejected=reason)

    @property
    def empty(self) -> bool:
        """Return True when there is nothing to add (refused or not)."""
        return not self.nodes and not self.edges


class HandlerContext(Protocol):
    """What a handler may read of the node that owns the graph; nothing here changes it."""

    def node_before(self, stamp: float) -> int | None:
        """Return the key of the last pose node at or before ``stamp`` (the first one before it), None
        while there is no node."""
        ...

    def nearest_node(self, stamp: float) -> int | None:
        """Return the key of the pose node nearest in time to ``stamp``, None while there is no node."""
        ...

    def offset(self, key: int, stamp: float) -> FloatArray:
        """Return T_node_t (4x4): where the base is at ``stamp`` seen from pose node ``key``."""
        ...

    def pose(self, key: int) -> FloatArray:
        """Return the current estimate T_map_node (4x4) of pose node ``key``."""
        ...

    def has_key(self, key: int) -> bool:
        """Return True when the graph holds node ``key``."""
        ...

    def has_edge(self, kind: EdgeKind, keys: tuple[int, ...], index: int = 0) -> bool:
        """Return True when the graph holds the edge of this identity."""
        ...

    def next_parallel_index(self, kind: EdgeKind, keys: tuple[int, ...]) -> int:
        """Return the first free parallel index for a new edge of ``kind`` between ``keys``."""
        ...

    def landmarks(self, label: str) -> Mapping[int, FloatArray]:
        """Return the current map positions of the landmarks of class ``label`` that take sightings."""
        ...

    def next_landmark_key(self) -> int:
        """Return the key the next new landmark gets."""
        ...


MessageT_contra = TypeVar("MessageT_contra", contravariant=True)


class Handler(Protocol[MessageT_contra]):
    """One input kind's handler: turns a message into FactorData (never touches the graph)."""

    def handle(self, message: MessageT_contra, context: HandlerContext) -> FactorData:
        """Return the nodes and edges ``message`` adds, or why it was refused."""
        ...


def finite_array(value: object, shape: tuple[int, ...]) -> FloatArray | None:
    """Return ``value`` as a float array of ``shape`` when it is one and finite, else None."""
    try:
        array = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None
    if array.shape != shape or not np.all(np.isfinite(array)):
        return None
    return array


def finite_scalar(value: object) -> float | None:
    """Return ``value`` as a float when it is one finite real number, else None."""
    if isinstance(value, bool | str | bytes):
        return None
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return None
    return number if np.isfinite(number) else None


def is_covariance(matrix: FloatArray, tol: float = 1e-9) -> bool:
    """Return True for a symmetric positive semi-definite matrix (up to rounding)."""
    scale = max(float(np.max(np.abs(matrix))), 1.0)
    if not np.allclose(matrix, matrix.T, rtol=0.0, atol=tol * scale):
        return False
    return bool(np.min(np.linalg.eigvalsh(0.5 * (matrix + matrix.T))) >= -tol * scale)


def is_rigid(T: FloatArray, tol: float = 1e-6) -> bool:
    """Return True for a 4x4 rigid transform (orthonormal rotation, determinant one, last row 0 0 0 1)."""
    R = T[:3, :3]
    return bool(
        np.allclose(R.T @ R, np.eye(3), atol=tol)
        and np.linalg.det(R) > 0
        and np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=tol)
    )


def information(covariance: ArrayLike) -> FloatArray:
    """Return the information of a covariance, symmetrised, with a floor so that it is always invertible."""
    cov = np.asarray(covariance, dtype=float)
    cov = 0.5 * (cov + cov.T) + np.eye(cov.shape[0]) * 1e-9
    return np.asarray(np.linalg.inv(cov), dtype=float)


def apply_point(T: FloatArray, point: FloatArray) -> FloatArray:
    """Return ``T`` applied to a 3-vector."""
    return np.asarray(T[:3, :3] @ point + T[:3, 3], dtype=float)
