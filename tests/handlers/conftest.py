"""A fake HandlerContext for the handler tests: three pose nodes on a curving fused trajectory."""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from openlamp.core.graph import EdgeKind
from openlamp.core.keys import make_key
from openlamp.handlers.handler import FactorData


def odom(t: float) -> np.ndarray:
    """T_odom_base at ``t``: 1 m/s along a gently curving, slightly climbing path."""
    s = t - 100.0
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [0.05 * s, 0.01 * s, 0.0]).as_matrix()
    T[:3, 3] = [s, 0.2 * np.sin(s), 0.02 * s]
    return T


T_MAP_ODOM = np.eye(4)
T_MAP_ODOM[:3, :3] = Rotation.from_euler("z", 30, degrees=True).as_matrix()
T_MAP_ODOM[:3, 3] = [5.0, -2.0, 1.0]


class FakeContext:
    """What a RobotLamp shows its handlers, with nodes at 100, 101, 102 s and nothing else."""

    def __init__(self, stamps: tuple[float, ...] = (100.0, 101.0, 102.0)) -> None:
        self.stamps = list(stamps)
        self.keys = [make_key("a", i) for i in range(len(stamps))]
        self.extra_keys: set[int] = set()
        self.edges: set[tuple[EdgeKind, tuple[int, ...], int]] = set()
        self.labelled: dict[str, dict[int, np.ndarray]] = {}
        self.landmark_count = 0

    def node_before(self, stamp: float) -> int | None:
        if not self.keys:
            return None
        i = max(0, int(np.searchsorted(self.stamps, stamp, side="right")) - 1)
        return self.keys[i]

    def nearest_node(self, stamp: float) -> int | None:
        if not self.keys:
            return None
        return self.keys[int(np.argmin(np.abs(np.asarray(self.stamps) - stamp)))]

    def stamp_of(self, key: int) -> float:
        return self.stamps[self.keys.index(key)]

    def offset(self, key: int, stamp: float) -> np.ndarray:
        return np.linalg.inv(odom(self.stamp_of(key))) @ odom(stamp)

    def pose(self, key: int) -> np.ndarray:
        return T_MAP_ODOM @ odom(self.stamp_of(key))

    def has_key(self, key: int) -> bool:
        return key in self.keys or key in self.extra_keys

    def has_edge(self, kind: EdgeKind, keys: tuple[int, ...], index: int = 0) -> bool:
        return (kind, keys, index) in self.edges

    def next_parallel_index(self, kind: EdgeKind, keys: tuple[int, ...]) -> int:
        index = 0
        while (kind, keys, index) in self.edges:
            index += 1
        return index

    def landmarks(self, label: str) -> Mapping[int, np.ndarray]:
        return self.labelled.get(label, {})

    def next_landmark_key(self) -> int:
        return make_key("A", self.landmark_count)

    def apply(self, data: FactorData) -> None:
        """Take the data in, as the robot would (so repeated messages see what came before)."""
        for node in data.nodes:
            self.extra_keys.add(node.key)
        for edge in data.edges:
            self.edges.add(edge.identity)


@pytest.fixture
def context() -> FakeContext:
    return FakeContext()


@pytest.fixture
def empty_context() -> FakeContext:
    return FakeContext(())


def _assert_refused(data: FactorData, reason: str) -> None:
    """A refused message: its reason names the problem and nothing is to be added."""
    assert data.rejected is not None and reason in data.rejected, data.rejected
    assert data.empty and not data.absolute


@pytest.fixture
def refused() -> Callable[[FactorData, str], None]:
    return _assert_refused
