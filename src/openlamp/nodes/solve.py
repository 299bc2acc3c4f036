"""GraphSolver: the solve bookkeeping that the robot and the base station share, written once.

Both nodes solve their pose graph with the robust back-end (``backend.robust.robust_optimize``) and
carry the same state from one solve to the next:

- the verdicts: the edges the last solve rejected, with the reason (``rejected_edges``), of which
  GNC's and the warm tests' are held out of the next warm solve (``held_verdicts``), and the
  candidates it accepted (``settled``), whose leave-one-out test a warm solve skips;
- the kept PCM (``backend.pcm.KeptPcm``): given only the edges that came since; reset when it could
  not follow (a solve of part of the graph, a full solve, or, inside ``KeptPcm``, a landmark given
  another canonical key);
- the artifact association: the aliases (landmark -> canonical landmark) the graph is solved
  under, the landmarks' own estimates from the sightings the last solve kept, and the write-back
  of each aliased landmark's canonical position after a solve;
- one error handling: a solve that fails (a ``SolverError`` or anything else the back-end or the
  aliasing raises) is logged, counted as ``solve failed: <error type>`` and changes nothing, so
  the previous estimate and verdicts stay.

Each node keeps only its policy: when to solve, which part of the graph the back-end sees, when to
associate the artifacts again, what it records about its closures and what it publishes.

Composition, not a base class. LAMP's ``LampBase`` is a C++ base class that ``LampRobot`` and
``LampBaseStation`` derive from. Here the two nodes share only this bookkeeping (their inputs,
outputs and timing have nothing in common), so each owns a ``GraphSolver`` (``node.solver``): the
shared part is tested alone on small graphs, and no node method can override a piece of it.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable, Collection, Container, Mapping, Sequence

import numpy as np

from openlamp.backend.pcm import KeptPcm, PcmResult
from openlamp.backend.robust import RobustConfig, RobustResult, held_verdicts, robust_optimize
from openlamp.core.graph import EdgeKind, PoseGraph
from openlamp.core.keys import key_prefix
from openlamp.mapping.artifact_table import (
    Artifact,
    AssociationConfig,
    LandmarkEstimate,
    artifacts,
    associate,
    landmark_estimates,
)

log = logging.getLogger(__name__)

__all__ = ["GraphSolver"]


class GraphSolver:
    """The robust solve of one node's pose graph and what carries over from one solve to the next."""

    def __init__(
        self,
        name: str,
        robust: RobustConfig,
        association: AssociationConfig,
        *,
        keep_pcm: bool = True,
        failures: Counter[str] | None = None,
        robot_of: Callable[[int], str] | None = None,
    ) -> None:
        """Solve with ``robust``; associate artifacts with ``association``.

        ``name`` names the node in log lines. ``keep_pcm`` keeps one PCM between solves (when the
        mode runs PCM at all). Failed solves are counted into ``failures`` (the node's counter of
        rejections, so its report shows them). ``robot_of`` names the robot of a pose key for the
        association (default: the key's prefix).
        """
        self.name = name
        self.robust = robust
        self.association = association
        self.keep_pcm = keep_pcm and robust.uses_pcm
        self.failures: Counter[str] = failures if failures is not None else Counter()
        self.robot_of = robot_of
        self.pcm = KeptPcm(robust.pcm)
        self.rejected_edges: dict[int, str] = {}
        """Edges the last solve rejected, with the reason (ids of the node's graph)."""
        self.settled: set[int] = set()
        """Candidate edges the last solve accepted (a warm solve checks only their residual)."""
        self.aliases: dict[int, int] = {}
        """Landmark key -> the landmark that stands for it (one physical artifact), as last solved."""
        self.last_result: RobustResult | None = None
        self.solves = 0
        """Solves that succeeded."""

    # ------------------------------------------------------------- artifacts
    def landmark_estimates(
        self, graph: PoseGraph, ids: Sequence[int] | None = None
    ) -> dict[int, LandmarkEstimate]:
        """Each landmark's own estimate in ``graph`` from the sightings the last solve did not reject.

        ``ids`` gives, for each edge of ``graph``, its id in the node's graph (None: the same ids).
        """
        rejected: Container[int] = (
            self.rejected_edges if ids is None else {i for i, g in enumerate(ids) if g in self.rejected_edges}
        )
        return landmark_estimates(graph, rejected, self.robot_of)

    def associate(self, graph: PoseGraph, ids: Sequence[int] | None = None) -> dict[int, int]:
        """Which landmarks of ``graph`` are one artifact, from their own estimates (aliases)."""
        return associate(self.landmark_estimates(graph, ids), self.association)

    def artifacts(
        self,
        graph: PoseGraph,
        ids: Sequence[int] | None = None,
        *,
        revise: bool = True,
        min_observations: int = 1,
    ) -> list[Artifact]:
        """The artifacts of ``graph``: its landmarks merged by a fresh association (or none: ``revise``)."""
        estimates = self.landmark_estimates(graph, ids)
        aliases = associate(estimates, self.association) if revise else {}
        return artifacts(graph, aliases, estimates, min_observations)

    # ----------------------------------------------------------------- solve
    def solve(
        self,
        graph: PoseGraph,
        aliases: Mapping[int, int],
        *,
        part: PoseGraph | None = None,
        ids: Sequence[int] | None = None,
        warm: bool = True,
        full: bool = False,
        recheck: bool = False,
        doubtful: Collection[int] = (),
    ) -> RobustResult | None:
        """Solve ``part`` of ``graph`` (default: all of it) under ``aliases``; write the estimates back.

        ``ids`` gives each edge of ``part`` its id in ``graph`` (None: the same ids). ``full`` judges
        every candidate afresh (nothing settled, the kept PCM rebuilt); ``warm`` and ``recheck`` are
        ``robust_optimize``'s, and ``doubtful`` its trusted edges to judge (ids of ``part``). Returns
        the back-end's result (edge ids of ``part``), or None when the solve failed: then it was
        logged and counted and nothing changed.
        """
        part = graph if part is None else part
        try:
            last = held_verdicts(self.rejected_edges)
            held: Mapping[int, str]
            settled: Collection[int]
            if ids is None:
                held, settled = last, (() if full else self.settled)
            else:
                held = {i: last[g] for i, g in enumerate(ids) if g in last}
                settled = () if full else [i for i, g in enumerate(ids) if g in self.settled]
            # Edge ids of the aliased copy are those of ``part``: the verdicts need no mapping.
            solved = part.aliased(aliases) if aliases else part
            result = robust_optimize(
                solved,
                self.robust,
                warm=warm,
                held=held,
                settled=settled,
                recheck=recheck,
                doubtful=doubtful,
                pcm=self._pcm_decision(graph, part, solved, aliases, full),
            )
        except Exception as err:  # a failed solve must not stop the node; the estimate stays
            log.warning("%s: solve failed, the estimate stays: %s: %s", self.name, type(err).__name__, err)
            self.failures[f"solve failed: {type(err).__name__}"] += 1
            return None
        self.last_result = result
        self.aliases = dict(aliases)
        self.solves += 1
        graph.update_estimates(result.values)
        # An aliased landmark is not in the solved graph: it takes its canonical landmark's position.
        canonical = {
            a: np.asarray(result.values.atPoint3(c), dtype=float)
            for a, c in aliases.items()
            if result.values.exists(c)
        }
        if canonical:
            graph.update_estimates(canonical)
        if ids is None:
            self.rejected_edges = dict(result.rejected)
            self.settled = set(result.accepted)
        else:
            self.rejected_edges = {ids[i]: why for i, why in result.rejected.items()}
            self.settled = {ids[i] for i in result.accepted}
        return result

    def _pcm_decision(
        self, graph: PoseGraph, part: PoseGraph, solved: PoseGraph, aliases: Mapping[int, int], full: bool
    ) -> PcmResult | None:
        """The kept PCM's decision over ``solved`` (None: ``robust_optimize`` runs PCM afresh).

        Kept only while the whole graph is solved, so that edge ids stay put; a full solve starts
        it afresh.
        """
        if not (self.keep_pcm and part is graph):
            self.pcm.reset()
            return None
        return self.pcm.decide(graph, solved, aliases, afresh=full)


def doubtful_gate_priors(graph: PoseGraph) -> list[int]:
    """Edge ids (in ``graph``) of the gate priors the back-end may judge (``doubt_gate_priors``).

    With two gated robots one prior stays trusted (the lower prefix's), so the world frame holds;
    with three or more the back-end can outvote a wrong one among them.
    """
    gates = [i for i in graph.edge_ids(EdgeKind.PRIOR) if graph.edge(i).source == "fiducial"]
    prefixes = {key_prefix(graph.edge(i).keys[0]) for i in gates}
    if len(prefixes) < 2:
        return []
    if len(prefixes) >= 3:
        return gates
    reference = min(prefixes)
    return [i for i in gates if key_prefix(graph.edge(i).keys[0]) != reference]
