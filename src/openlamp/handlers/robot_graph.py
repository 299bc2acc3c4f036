"""The base station's robot-graph handler: incremental graphs and keyed scans of any number of robots.

Robots send what their graph gained between two versions. Over a radio link updates can repeat,
arrive out of order or go missing, so the handler orders them: an update that overlaps what it
already has is merged (the merge is idempotent, repeats are ignored), one that starts past it waits
until the gap is filled, and the gap is reported so the link can ask the robot to send it again.
Keyed scans that arrive before their node are kept until it does. Nothing already accepted is
dropped: a bad node or edge inside an update is rejected and counted by the graph's merge.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Container, Iterable, MutableMapping
from dataclasses import dataclass, field

import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.core.graph import EdgeKind, IncrementalGraph, Node
from openlamp.core.keys import RESERVED_PREFIXES, format_key, key_prefix
from openlamp.core.messages import GraphUpdate

SHARED_PREFIXES = RESERVED_PREFIXES
"""Key prefixes that several robots may use (UWB beacons are named by the beacon, not the robot)."""


@dataclass(frozen=True)
class Gap:
    """Versions of a robot's graph the base station has not received: (have, next held back)."""

    robot: str
    have: int
    next_since: int


@dataclass
class RobotGraphHandler:
    """Orders each robot's incremental graphs by version and holds early keyed scans."""

    versions: dict[str, int] = field(default_factory=dict)
    prefixes: dict[str, set[str]] = field(default_factory=dict)
    counters: Counter[str] = field(default_factory=Counter)
    _held: dict[str, list[IncrementalGraph]] = field(default_factory=dict)
    _early_scans: dict[int, tuple[str, float, np.ndarray]] = field(default_factory=dict)

    def take(self, update: GraphUpdate) -> list[IncrementalGraph]:
        """Accept one update; return the increments that are now ready to merge, in order."""
        inc = update.increment
        robot = update.robot
        have = self.versions.get(robot, 0)
        if inc.version < inc.since:
            self.counters[f"{robot}: update with version {inc.version} before its start {inc.since}"] += 1
            return []
        owners = {p: r for r, ps in self.prefixes.items() for p in ps if p not in SHARED_PREFIXES}
        clash = sorted({key_prefix(n.key) for n in inc.nodes} & {p for p, r in owners.items() if r != robot})
        if clash:
            self.counters[f"{robot}: update with keys of another robot (prefix {', '.join(clash)})"] += 1
            return []
        if inc.version <= have:
            self.counters["repeated update"] += 1
            return []
        held = self._held.setdefault(robot, [])
        held.append(inc)
        held.sort(key=lambda i: (i.since, i.version))
        ready: list[IncrementalGraph] = []
        while held and held[0].since <= have:
            nxt = held.pop(0)
            if nxt.version <= have:
                self.counters["repeated update"] += 1
                continue
            ready.append(nxt)
            have = nxt.version
        if held:
            self.counters["update held back for a gap"] += 1
        self.versions[robot] = have
        for increment in ready:
            self.prefixes.setdefault(robot, set()).update(key_prefix(n.key) for n in increment.nodes)
        return ready

    def gaps(self) -> list[Gap]:
        """The robots whose next update is missing, with the version the base station has."""
        out = []
        for robot, held in sorted(self._held.items()):
            if held:
                out.append(Gap(robot, self.versions.get(robot, 0), held[0].since))
        return out

    def hold_scan(self, robot: str, key: int, stamp: float, points: np.ndarray) -> None:
        """Keep a keyed scan whose node has not arrived yet (a later copy replaces an earlier one)."""
        if key in self._early_scans:
            self.counters[f"scan of {format_key(key)} held twice"] += 1
        self._early_scans[key] = (robot, stamp, points)

    def release_scans(self, arrived: set[int]) -> list[tuple[int, str, float, np.ndarray]]:
        """The held scans whose nodes are among ``arrived`` (removed from the hold)."""
        out = []
        for key in sorted(arrived & self._early_scans.keys()):
            robot, stamp, points = self._early_scans.pop(key)
            out.append((key, robot, stamp, points))
        return out

    @property
    def held_scans(self) -> int:
        """Keyed scans waiting for their node."""
        return len(self._early_scans)


def first_sighting(
    key: int, increment: IncrementalGraph, placed: Container[int], pose: Callable[[int], FloatArray]
) -> FloatArray | None:
    """Where a landmark or beacon of ``increment`` lies by its first observation, when that was made from
    a pose node the base station has ``placed`` (``pose`` gives its estimate); None otherwise."""
    for edge in increment.edges:
        if edge.kind in (EdgeKind.LANDMARK, EdgeKind.UWB_DROP) and edge.keys[1] == key:
            if edge.keys[0] not in placed:
                return None
            T = pose(edge.keys[0])
            return np.asarray(T[:3, :3] @ np.asarray(edge.measurement, dtype=float) + T[:3, 3], dtype=float)
    return None


def claim_prefixes(robot: str, pose_nodes: Iterable[Node], owners: MutableMapping[str, str]) -> str | None:
    """Let ``robot`` claim its pose keys' prefixes in ``owners`` (prefix -> robot: the first robot to use a
    prefix owns it); None when every key is its own, else the refusal of a key of another robot's prefix."""
    for node in pose_nodes:
        owner = owners.setdefault(key_prefix(node.key), robot)
        if owner != robot:
            return f"{robot}: key {format_key(node.key)} belongs to {owner}"
    return None
