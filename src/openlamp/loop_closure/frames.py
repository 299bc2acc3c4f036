"""Which robots' frames agree, so that the base station may compare their nodes by position.

The radius search proposes two robots' nodes that lie near each other in the current estimate. That
means something only when the two robots' estimates share a frame: LAMP's robots all start through
the fiducial gate, whose calibration puts each in the world frame. Robots that never saw a gate (a
KITTI sequence split into robots, robots switched on wherever they stood) each start at the origin of
a frame of their own, and near in the estimate is then nowhere near in the world: proposing such
pairs fed the back-end mutually consistent false closures, all agreeing that the robots had started
at one spot. Such robots are matched by place recognition alone, whose candidates do not depend on
the estimate, until an accepted closure between them (or through other robots) ties their frames.
"""

from __future__ import annotations

from collections.abc import Iterable


class FrameGroups:
    """Robots grouped by the frame their estimates share: the world (a gate put them there), or the
    one an accepted inter-robot closure gave two robots (through any chain of robots)."""

    _WORLD = ""
    """The group of the gate's world frame (no robot prefix is empty)."""

    def __init__(
        self, anchored: Iterable[str], links: Iterable[tuple[str, str]], shared: bool = False
    ) -> None:
        """Group robots (by key prefix) ``anchored`` in the world frame and joined by ``links``.

        ``shared``: every robot is taken to start in one frame (``BaseConfig.shared_start_frame``).
        """
        self.shared = shared
        self._parent: dict[str, str] = {}
        for robot in anchored:
            self._join(robot, self._WORLD)
        for a, b in links:
            self._join(a, b)

    def _find(self, robot: str) -> str:
        parent = self._parent.setdefault(robot, robot)
        if parent != robot:
            parent = self._parent[robot] = self._find(parent)
        return parent

    def _join(self, a: str, b: str) -> None:
        ra, rb = self._find(a), self._find(b)
        if ra != rb:
            # The world frame stays its group's root, so that every anchored robot reaches it.
            child, root = (ra, rb) if rb == self._WORLD or (ra != self._WORLD and ra > rb) else (rb, ra)
            self._parent[child] = root

    def root(self, robot: str) -> str:
        """The name of ``robot``'s group: "" (sorted first) for the world's, else its smallest prefix."""
        return self._find(robot)

    def group(self, robot: str, robots: Iterable[str]) -> list[str]:
        """Those of ``robots`` whose estimates share ``robot``'s frame."""
        return [r for r in robots if self.same(robot, r)]

    def same(self, a: str, b: str) -> bool:
        """Whether robots ``a`` and ``b`` (key prefixes) have estimates in one frame."""
        return self.shared or a == b or self._find(a) == self._find(b)
