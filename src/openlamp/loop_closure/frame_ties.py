"""Closures between robots whose frames are unrelated, judged as frame alignments before any is used.

Two robots that no gate put in one frame (a KITTI sequence split into robots, robots switched on
wherever they stood) each estimate their poses in a frame of their own. A registration between a node
``a`` of one and a node ``b`` of the other, ``Z = T_a_b``, then says where one frame lies in the other:

    T_F_G = T_F_a @ Z @ inv(T_G_b)

Measured against the current estimates, tens of metres apart, the first such closure has a residual
so large that the robust back-end refuses it, true or not; and moving one robot onto the other's frame
on a single closure lets one look-alike place (a false descriptor match) carry a whole robot, and the
radius search then finds more false closures around it. So such closures are held here, per pair of
robots, as hypotheses. Two of them agree when the cycle

    a1 --odometry of A--> a2 --Z2--> b2 --odometry of B--> b1 --inv(Z1)--> a1

closes within its covariance (both closures' covariances and each robot's odometry drift between the
two nodes, a chi-square test as PCM's): their two frame transforms agree, up to the drift of each
robot's own path between the places. The cycle goes along the odometry, whose covariance it uses, so a
pair's verdict never changes and is computed once. The frames are tied once ``min_agreeing``
hypotheses from distinct places (``min_place_separation_m`` apart in travel on both robots) agree
pairwise: the largest such set is found (a maximum clique), the frame transform is their weighted
mean, and the caller moves the joined robots onto the other frame
and hands the agreeing closures to the back-end. Every other hypothesis between the two frames is then
judged against the tie (its residual against the moved estimates, within its covariance and the
odometry drift to the nearest node of a tying closure on each robot): those that agree go to the
back-end too, the others are refused. A single closure never moves a frame.

Measured on a ``--split 3`` of a simulated sequence in KITTI layout (issue 23): with three
agreeing places no false closure got in and kitti1 tied to kitti0; with two, two look-alike matches
30 m off tied kitti2 wrongly (11 false closures accepted); with three but no separation, three
closures from one look-alike place did (6 false).

Only closures whose scans fit each other both ways may tie frames (``HeldClosure.two_way``). A
closure accepted against the target's local map (its fit with the target's own scan having failed)
was judged the source's way only: it says the source's scan lies somewhere on a map several scans
wide, a test a look-alike stretch of corridor passes far more easily than a second scan does. Such
closures still join a tie once made, when they agree with it. Measured on the same split with the
fine-map-first odometry: a look-alike stretch 30 m and 96 deg off tied kitti2 on one two-way fit
(overlap 0.66, residual 0.555 against 0.556 allowed) and two local-map fits (overlaps 0.85 and 0.88,
residuals 0.48 to 0.50), and 11 false closures followed; the true tie of kitti0 and kitti1 rested
on three two-way fits (overlaps 0.86 to 0.91, residuals 0.38 to 0.42).
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Generic, TypeVar

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from openlamp.core import lie
from openlamp.core.geometry import FloatArray, pose_from_matrix, pose_to_matrix
from openlamp.core.graph import EdgeKind, Estimate, PoseGraph
from openlamp.core.keys import is_landmark, key_index, key_prefix, make_key
from openlamp.core.noise import chi2_quantile
from openlamp.loop_closure.frames import FrameGroups

log = logging.getLogger(__name__)

P = TypeVar("P")

HELD = "frame tie: held, the robots' frames are not tied"
"""The reason a held closure's record gives while it waits."""


class FrameTieConfig(BaseModel):
    """When closures between robots in unrelated frames tie the frames (``loop_closure.frame_ties``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    min_agreeing: int = Field(3, ge=2, le=1000)
    """Closures from distinct places that must agree on where one robot's frame lies in the other's.

    Two is the least that can agree at all. Three: look-alike places (two junctions, two corridor
    ends) give false matches that can agree with one another by chance, since each only says how
    one place lies from the other; a third independent place agreeing as well is far less likely,
    and a tie moves a whole robot, so a wrong one costs its whole map."""
    min_place_separation_m: float = Field(3.0, ge=0.0, le=100_000.0)
    """Two closures count as distinct places when their nodes lie this far apart in travel on both robots.

    Neighbouring nodes see the same structure: a look-alike place that fools one registration fools
    its neighbours too, so closures from it are one piece of evidence, not several."""
    confidence: float = Field(0.999, gt=0.5, lt=1.0)
    """Chi-square quantile (6 degrees of freedom) that two closures' cycle, or a closure's residual
    against a tie, must stay within."""
    max_held: int = Field(60, ge=2, le=10_000)
    """Hypotheses held per robot pair: beyond this the oldest is refused (the clique search stays small)."""


@dataclass(eq=False)
class HeldClosure(Generic[P]):
    """One verified closure between robots in unrelated frames: ``T_other_key`` and its covariance
    (6x6, rotation first, in ``key``'s frame), with what the caller needs back (``payload``)."""

    key: int
    other_key: int
    T_other_key: FloatArray
    covariance: FloatArray
    payload: P
    two_way: bool = True
    """Its fit was judged both ways (the two scans onto each other); False: the source's way only,
    against the target's local map. Only two-way closures may tie frames."""
    serial: int = field(default=-1, compare=False)
    """Its number in the order held (set by ``FrameTies.hold``)."""

    def oriented(self, first: str) -> tuple[int, int, FloatArray, FloatArray]:
        """(a, b, T_a_b, covariance in b's frame) with ``a`` on robot ``first``."""
        if key_prefix(self.other_key) == first:
            return self.other_key, self.key, self.T_other_key, self.covariance
        ad = lie.adjoint(self.T_other_key)
        return self.key, self.other_key, lie.inverse(self.T_other_key[None])[0], ad @ self.covariance @ ad.T


@dataclass
class Tie(Generic[P]):
    """Two robots' frames tied: ``T_first_second`` maps the second robot's frame into the first's.

    ``agreeing``: the closures that tied them (``members``, distinct places) and the others of the pair
    that agree with them; the caller hands them all to the back-end once it has moved the estimates.
    """

    first: str
    second: str
    T_first_second: FloatArray
    members: list[HeldClosure[P]]
    agreeing: list[HeldClosure[P]] = field(default_factory=list)


class FrameTies(Generic[P]):
    """The hypotheses between robots whose frames are not tied, and the test that ties them."""

    def __init__(self, config: FrameTieConfig | None = None) -> None:
        """Hold nothing yet."""
        self.config = config or FrameTieConfig()
        self._held: dict[tuple[str, str], list[HeldClosure[P]]] = {}
        self._anchors: dict[str, set[int]] = {}  # nodes of closures handed on after a tie, per robot
        self._threshold = chi2_quantile(self.config.confidence, 6)
        self._chains: dict[str, _Chain] = {}
        self._serials = 0
        # Squared distances of pairs' cycles by their serials: odometry alone, so they never change.
        self._d2: dict[tuple[int, int], float] = {}
        self._graph: PoseGraph | None = None
        self.moved: dict[int, FloatArray] = {}
        """The poses (4x4) that ties moved; the caller empties it."""

    def _odometry(self, graph: PoseGraph, start: int, end: int) -> tuple[FloatArray, FloatArray] | None:
        """``T_start_end`` along one robot's odometry and its covariance (None: the chain is broken)."""
        if graph is not self._graph:
            self._graph, self._chains = graph, {}
        prefix = key_prefix(start)
        return self._chains.setdefault(prefix, _Chain(prefix)).relative(graph, start, end)

    def __len__(self) -> int:
        return sum(len(h) for h in self._held.values())

    def held(self) -> list[HeldClosure[P]]:
        """Every closure still held, in the order they came."""
        return [h for pair in sorted(self._held) for h in self._held[pair]]

    def hold(self, closure: HeldClosure[P]) -> list[tuple[P, str]]:
        """Hold a closure; return the oldest of its pair, refused, when the pair holds too many."""
        held = self._held.setdefault(_pair(closure.key, closure.other_key), [])
        closure.serial, self._serials = self._serials, self._serials + 1
        held.append(closure)
        if len(held) <= self.config.max_held:
            return []
        return [(held.pop(0).payload, "frame tie: dropped, its robot pair held too many unconfirmed")]

    def unconfirmed(self, graph: PoseGraph, travel: Mapping[int, float]) -> list[tuple[P, str]]:
        """Every closure still held, with how many distinct places agreed with it (for its record)."""
        need = self.config.min_agreeing
        return [
            (
                h.payload,
                f"frame tie: unconfirmed, {self.counts(h, graph, travel)} of {need} distinct places agree",
            )
            for h in self.held()
        ]

    def counts(self, closure: HeldClosure[P], graph: PoseGraph, travel: Mapping[int, float]) -> int:
        """How many distinct places of its pair agree with ``closure`` (itself included when two-way) by
        two-way closures, the ones that may tie frames, for its record."""
        pair = _pair(closure.key, closure.other_key)
        held = self._held.get(pair, [])
        if closure not in held:
            return 0
        agree = self._agreement(pair, held, graph) & self._distinct(pair, held, travel)
        i = held.index(closure)
        others = [j for j, h in enumerate(held) if j != i and h.two_way and agree[i, j]]
        return int(closure.two_way) + len(_max_clique(others, agree))

    # -------------------------------------------------------------- decide
    def settle(
        self,
        graph: PoseGraph,
        travel: Mapping[int, float],
        robots: Iterable[str],
        frames: Callable[[], FrameGroups],
        accept: Callable[[P], None],
    ) -> list[tuple[P, str]]:
        """Tie every pair of frames that the held closures now agree on, then judge the rest.

        For each tie, the estimates of the robots (key prefixes among ``robots``) of one group are
        moved onto the other's frame in ``graph`` (the world's group stays, else the one of the smallest
        prefix), then each agreeing closure is handed to ``accept`` (which adds its edge, so that
        ``frames()``, the robots' groups now, ties them). Returns the refused closures, with the reason.
        """
        robots = list(robots)
        while (tie := self.tie(graph, travel, frames().same)) is not None:
            groups = frames()
            T, moving = tie.T_first_second, tie.second
            if groups.root(tie.second) < groups.root(tie.first):
                T, moving = lie.inverse(T[None])[0], tie.first
            log.info("frame tie: %s and %s on %d closures", tie.first, tie.second, len(tie.members))
            poses, points = moved_estimates(graph, groups.group(moving, robots), T)
            graph.update_estimates({**{k: pose_from_matrix(M) for k, M in poses.items()}, **points})
            self.moved.update(poses)
            for held in tie.members + tie.agreeing:
                accept(held.payload)
        agree, refused = self.judge(graph, frames().same)
        for held in agree:
            accept(held.payload)
        return [(h.payload, why) for h, why in refused]

    def tie(
        self, graph: PoseGraph, travel: Mapping[int, float], same: Callable[[str, str], bool]
    ) -> Tie[P] | None:
        """The first pair of robots whose hypotheses now tie their frames (None: none does).

        ``same(a, b)``: whether robots ``a`` and ``b`` (key prefixes) already share a frame. The tie's
        closures leave the held set; call ``judge`` for the rest once the caller has moved the frames.
        """
        for pair in sorted(self._held):
            held = self._held[pair]
            if len(held) < self.config.min_agreeing or same(*pair):
                continue
            agree = self._agreement(pair, held, graph)
            distinct = self._distinct(pair, held, travel)
            clique = _max_clique([i for i, h in enumerate(held) if h.two_way], agree & distinct)
            if len(clique) < self.config.min_agreeing:
                continue
            members = [held[i] for i in clique]
            agreeing = [h for i, h in enumerate(held) if i not in clique and all(agree[i, j] for j in clique)]
            taken = {id(h) for h in members + agreeing}
            self._held[pair] = [h for h in held if id(h) not in taken]
            for h in members + agreeing:
                self._anchor(h)
            return Tie(pair[0], pair[1], self._mean_transform(pair, members, graph), members, agreeing)
        return None

    def judge(
        self, graph: PoseGraph, same: Callable[[str, str], bool]
    ) -> tuple[list[HeldClosure[P]], list[tuple[HeldClosure[P], str]]]:
        """Judge the held closures between robots that now share a frame against the estimates.

        Returns those that agree (hand them to the back-end) and those that do not, with the reason.
        Each is tested by its residual against the estimates within its own covariance and each
        robot's odometry drift from the nearest node of a closure that tied its frame.
        """
        agree: list[HeldClosure[P]] = []
        refuse: list[tuple[HeldClosure[P], str]] = []
        for pair in sorted(self._held):
            if not same(*pair):
                continue
            for h in self._held.pop(pair):
                d2 = self._residual(pair, h, graph)
                if d2 <= self._threshold:
                    agree.append(h)
                    self._anchor(h)
                else:
                    why = "no odometry to a tying closure" if not np.isfinite(d2) else f"d2 {d2:.3g}"
                    refuse.append(
                        (h, f"frame tie: disagrees with the tie of {pair[0]} and {pair[1]} ({why})")
                    )
        return agree, refuse

    # ---------------------------------------------------------- statistics
    def _agreement(self, pair: tuple[str, str], held: list[HeldClosure[P]], graph: PoseGraph) -> np.ndarray:
        """Whether each two held closures of a pair agree (their cycle within the chi-square bound)."""
        n = len(held)
        oriented = [h.oriented(pair[0]) for h in held]
        agree = np.eye(n, dtype=bool)

        def odometry(start: int, end: int) -> tuple[FloatArray, FloatArray] | None:
            return self._odometry(graph, start, end)

        for i in range(n):
            for j in range(i + 1, n):
                known = (held[i].serial, held[j].serial)
                if known not in self._d2:
                    # The first-order distance depends a little on where the cycle starts: both, averaged.
                    self._d2[known] = 0.5 * (
                        _cycle_d2(odometry, oriented[i], oriented[j])
                        + _cycle_d2(odometry, oriented[j], oriented[i])
                    )
                agree[i, j] = agree[j, i] = self._d2[known] <= self._threshold
        return agree

    def _distinct(
        self, pair: tuple[str, str], held: list[HeldClosure[P]], travel: Mapping[int, float]
    ) -> np.ndarray:
        """Whether each two held closures of a pair come from distinct places (apart on both robots)."""
        sep = self.config.min_place_separation_m
        ends = np.array([[travel.get(k, np.nan) for k in h.oriented(pair[0])[:2]] for h in held], dtype=float)
        apart = np.abs(ends[:, None, :] - ends[None, :, :]) >= sep
        return np.asarray(apart[..., 0] & apart[..., 1], dtype=bool)

    def _mean_transform(
        self, pair: tuple[str, str], members: list[HeldClosure[P]], graph: PoseGraph
    ) -> FloatArray:
        """The members' transforms ``T_first_second`` averaged, each weighted by its closure's information."""
        transforms, informations = [], []
        for h in members:
            a, b, Z, cov = h.oriented(pair[0])
            T_b = _pose(graph, b)
            transforms.append(_pose(graph, a) @ Z @ lie.inverse(T_b[None])[0])
            ad = lie.adjoint(T_b)  # Z perturbed on the right moves the transform by Ad(T_b) xi
            informations.append(np.linalg.inv(ad @ cov @ ad.T + np.eye(6) * 1e-12))
        mean = transforms[0]
        for _ in range(3):
            inverse = lie.inverse(mean[None])[0]
            steps = lie.log(np.stack([inverse @ T for T in transforms]))
            total = np.sum(informations, axis=0)
            step = np.linalg.solve(
                total, np.sum([W @ s for W, s in zip(informations, steps, strict=True)], axis=0)
            )
            mean = mean @ gtsam.Pose3.Expmap(step).matrix()
        return np.asarray(mean, dtype=float)

    def _anchor(self, closure: HeldClosure[P]) -> None:
        for key in (closure.key, closure.other_key):
            self._anchors.setdefault(key_prefix(key), set()).add(key)

    def _residual(self, pair: tuple[str, str], closure: HeldClosure[P], graph: PoseGraph) -> float:
        """Squared distance of a closure's residual against the estimates, within its covariance and the
        drift from the nearest tying node of each robot (inf: a robot with no odometry to one)."""
        a, b, Z, cov = closure.oriented(pair[0])
        ends = []
        for key in (a, b):
            anchors = self._anchors.get(key_prefix(key), {make_key(key_prefix(key), 0)})
            nearest = min(anchors, key=lambda k: abs(key_index(k) - key_index(key)))
            drift = self._odometry(graph, nearest, key)
            if drift is None:
                return float("inf")
            ends.append((nearest, drift))
        (anchor_a, (X_a, S_a)), (anchor_b, (X_b, S_b)) = ends
        # E = inv(Z) inv(X_a) M X_b, with M = T_anchor_a^-1 T_anchor_b taken from the (tied) estimates.
        M = lie.inverse(_pose(graph, anchor_a)[None])[0] @ _pose(graph, anchor_b)
        inv_Xa = lie.inverse(X_a[None])[0]
        tail_z = inv_Xa @ M @ X_b
        error = lie.inverse(Z[None])[0] @ tail_z
        covariance = (
            _moved(lie.adjoint(Z) @ cov @ lie.adjoint(Z).T, tail_z)
            + _moved(lie.adjoint(X_a) @ S_a @ lie.adjoint(X_a).T, M @ X_b)
            + S_b
        )
        return _mahalanobis(lie.log(error[None])[0], covariance)


# ------------------------------------------------------------------ helpers
def moved_estimates(
    graph: PoseGraph, prefixes: list[str], T: FloatArray
) -> tuple[dict[int, FloatArray], dict[int, Estimate]]:
    """The poses (4x4) and landmark positions of some robots (key prefixes) moved by ``T``."""
    poses: dict[int, FloatArray] = {}
    points: dict[int, Estimate] = {}
    for key in graph.keys():
        prefix = key_prefix(key)
        if is_landmark(key) and prefix.lower() in prefixes:
            points[key] = T[:3, :3] @ np.asarray(graph.estimate(key), dtype=float) + T[:3, 3]
        elif not is_landmark(key) and prefix in prefixes:
            poses[key] = T @ _pose(graph, key)
    return poses, points


def _pair(a: int, b: int) -> tuple[str, str]:
    pa, pb = key_prefix(a), key_prefix(b)
    return (pa, pb) if pa <= pb else (pb, pa)


def _pose(graph: PoseGraph, key: int) -> FloatArray:
    return pose_to_matrix(graph.estimate(key))  # type: ignore[arg-type]


def _moved(covariance: FloatArray, tail: FloatArray) -> FloatArray:
    """A right-perturbation covariance carried past ``tail`` (X Exp(xi) tail = X tail Exp(Ad(tail^-1) xi))."""
    ad = lie.adjoint(lie.inverse(tail[None])[0])
    return np.asarray(ad @ covariance @ ad.T, dtype=float)


def _mahalanobis(error: FloatArray, covariance: FloatArray) -> float:
    cov = 0.5 * (covariance + covariance.T) + np.eye(6) * 1e-12 * max(float(np.trace(covariance)), 1e-300)
    try:
        return float(error @ np.linalg.solve(cov, error))
    except np.linalg.LinAlgError:
        return float("inf")


class _Chain:
    """One robot's odometry from its node 0: cumulative poses P_m and prefix sums S_m of the edges'
    covariances carried into node 0's frame, so that any stretch's covariance costs O(1) (as PCM's)."""

    def __init__(self, prefix: str) -> None:
        self.prefix = prefix
        self.poses: list[FloatArray] = [np.eye(4)]
        self.sums: list[FloatArray] = [np.zeros((6, 6))]

    def reach(self, graph: PoseGraph, index: int) -> bool:
        """Extend the chain to node ``index``; False when an odometry edge on the way is missing."""
        while len(self.poses) <= index:
            m = len(self.poses)
            eid = graph.find_edge(EdgeKind.ODOMETRY, (make_key(self.prefix, m - 1), make_key(self.prefix, m)))
            if eid is None:
                return False
            edge = graph.edge(eid)
            step = pose_to_matrix(edge.measurement)  # type: ignore[arg-type]
            pose = np.asarray(self.poses[-1] @ step, dtype=float)
            ad = lie.adjoint(pose)
            self.poses.append(pose)
            self.sums.append(self.sums[-1] + ad @ np.linalg.inv(edge.information) @ ad.T)
        return True

    def relative(self, graph: PoseGraph, start: int, end: int) -> tuple[FloatArray, FloatArray] | None:
        """``T_start_end`` by the odometry and its covariance (right perturbation at ``end``), or None."""
        i, j = key_index(start), key_index(end)
        if not self.reach(graph, max(i, j)):
            return None
        ad = lie.adjoint(lie.inverse(self.poses[j][None])[0])
        between = self.sums[max(i, j)] - self.sums[min(i, j)]
        return lie.inverse(self.poses[i][None])[0] @ self.poses[j], ad @ between @ ad.T


def _cycle_d2(
    odometry: Callable[[int, int], tuple[FloatArray, FloatArray] | None],
    one: tuple[int, int, FloatArray, FloatArray],
    two: tuple[int, int, FloatArray, FloatArray],
) -> float:
    """Squared distance of the cycle a1 -> a2 -> b2 -> b1 -> a1 of two closures (inf: no odometry path)."""
    a1, b1, Z1, C1 = one
    a2, b2, Z2, C2 = two
    along_a, along_b = odometry(a1, a2), odometry(b2, b1)
    if along_a is None or along_b is None:
        return float("inf")
    # Each robot's own path between the places by its odometry, whose covariance this is (as PCM's),
    # so that the verdict on a pair does not change when a solve moves the estimates.
    (X_a, S_a), (X_b, S_b) = along_a, along_b
    tail_2 = X_b
    tail_a = Z2 @ tail_2
    tail_1 = X_a @ tail_a
    error = lie.inverse(Z1[None])[0] @ tail_1
    ad1 = lie.adjoint(Z1)
    covariance = _moved(ad1 @ C1 @ ad1.T, tail_1) + _moved(S_a, tail_a) + _moved(C2, tail_2) + S_b
    return _mahalanobis(lie.log(error[None])[0], covariance)


def _max_clique(candidates: list[int], adjacent: np.ndarray) -> list[int]:
    """The largest set of ``candidates`` that are pairwise ``adjacent`` (Bron-Kerbosch with a pivot)."""
    best: list[int] = []
    adjacent = np.array(adjacent, dtype=bool)
    np.fill_diagonal(adjacent, False)  # a closure is not its own neighbour

    def expand(clique: list[int], pool: set[int], excluded: set[int]) -> None:
        nonlocal best
        if not pool and not excluded:
            if len(clique) > len(best):
                best = list(clique)
            return
        if len(clique) + len(pool) <= len(best):
            return
        pivot = max(pool | excluded, key=lambda u: sum(1 for v in pool if adjacent[u, v]))
        for v in [v for v in pool if not adjacent[pivot, v]]:
            neighbours = {u for u in pool if u != v and adjacent[v, u]}
            expand([*clique, v], neighbours, {u for u in excluded if adjacent[v, u]})
            pool = pool - {v}
            excluded = excluded | {v}

    expand([], set(candidates), set())
    return sorted(best)
