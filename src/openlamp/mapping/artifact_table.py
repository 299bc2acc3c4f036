"""Revisable artifact association: which landmark nodes are one object, decided again after every solve.

Why. A detection carries a class but no identity. The robot gates it to the nearest landmark of
its class in the current estimate (``handlers.artifact_detections``) and never reconsiders: on a 600 s
three-robot simulated mission each robot held 39-54 landmark nodes for 13-19 true artifacts in
view. Counted against the truth, the surplus per robot was about 20 misclassified sightings (the
detector calls an object by another class 5 % of the time, and such a sighting starts a landmark
of its own half a metre from the right one), about 12 false detections seen once, and a few
objects split in two at a revisit whose drift was beyond the gate.

How. The graph keeps every landmark node and every sighting as it was made. After every solve:

1. ``landmark_estimates``: every landmark's own position, from its own accepted sightings only
   (those the robust back-end did not reject), each composed with the current estimate of the
   pose it was seen from, fused by information. A landmark's estimate never depends on which
   other landmarks it was merged with.
2. ``associate``: two landmarks are candidates when they are closer than ``gate_m`` and their
   Mahalanobis distance, under the sum of their covariances plus ``sigma_floor_m`` squared on each
   axis, is below ``chi2_gate``. The floor stands for what the covariances leave out: they hold
   only the detector's noise, while the poses a landmark was seen from still err by decimetres
   after the solve, the same for all its sightings. Candidates are joined nearest first with
   union-find (single link), and a union is refused

   - when a camera frame (pose node and detection stamp) saw both sides: two objects seen at
     once are two objects. One pose node is not one look: the camera takes about two frames per
     node, and a misclassification shares its node with a right sighting 40 % of the time, so
     refusing on the pose node kept that share of the misclassifications apart;
   - when the two sides' classes (the class most of a cluster's sightings give) differ, unless
     the weaker side has at most ``confusion_share`` of the other's sightings: a few sightings
     of another class at a well-seen artifact are that artifact misread, two well-seen objects
     of two classes stay two.

   Each cluster's canonical key is its smallest key.
3. The solver sees ``PoseGraph.aliased(aliases)``, where each aliased landmark's sightings point
   at the canonical node (so a merged artifact ties two visits together like a loop closure, and
   PCM checks all its sightings as one group), and the canonical estimate is written back to the
   aliased nodes.

Because the aliases are recomputed from scratch from the per-node estimates, a merge is undone as
soon as later estimates separate the two landmarks; nothing is ever rewritten in the graph. A
robot and the base station use the same functions: the robot sends its raw graph, and the base
station associates again across robots.

``artifacts`` reports each cluster once: the information-weighted fusion of its members' own
estimates, the class most of its sightings give, the robots that saw it and how often; with
``min_observations`` 2 the false detections seen once are left out. On the mission above the
robots then reported 19, 13 and 19 artifacts for 19, 13 and 19 in view, all within 5 m of a true
one of their class (before: 37-41 % were), with the same trajectory error.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable, Container, Mapping
from dataclasses import dataclass

import gtsam
import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from openlamp.core.geometry import FloatArray, pose_to_matrix
from openlamp.core.graph import EdgeKind, PoseGraph
from openlamp.core.keys import format_key, key_prefix

ARTIFACT_SOURCE = "artifact:"
"""The source of an artifact sighting edge: ``artifact:<class>``, as the artifact handler writes it."""


class AssociationConfig(BaseModel):
    """Gates of the artifact association: Euclidean, Mahalanobis, and the floor under the covariances."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    gate_m: float = Field(3.0, gt=0.0, le=10_000.0)
    """Two landmarks farther apart than this are never one artifact."""
    chi2_gate: float = Field(11.34, gt=0.0, le=1e6)
    """Squared Mahalanobis distance bound (chi-square, 3 degrees of freedom, 99 %)."""
    sigma_floor_m: float = Field(0.3, ge=0.0, le=1000.0)
    """Added (squared) on each axis of the summed covariance: the pose error the covariances omit."""
    confusion_share: float = Field(0.25, ge=0.0, le=1.0)
    """Artifacts of two classes join when the weaker has at most this share of the other's
    sightings (it is a misclassification of the other); 0 keeps classes apart."""


@dataclass(frozen=True, eq=False)
class LandmarkEstimate:
    """One landmark node's own position from its own accepted sightings, with its covariance."""

    key: int
    label: str
    position: FloatArray  # (3,), map frame
    covariance: FloatArray  # (3, 3)
    sightings: int
    robots: frozenset[str]
    poses: frozenset[int]
    """The pose nodes it was sighted from."""
    frames: frozenset[tuple[int, float | None]]
    """The camera frames it was seen in: (pose key, detection stamp)."""


@dataclass(frozen=True, eq=False)
class Artifact:
    """One reported artifact: a cluster of landmark nodes, fused."""

    id: str
    """The canonical landmark key, formatted (``A3``)."""
    label: str
    position: FloatArray  # (3,), map frame
    sigma_m: float
    """Square root of the largest eigenvalue of the position covariance (the detector's noise
    fused over the sightings; the error of the poses is not in it)."""
    robots: frozenset[str]
    observations: int
    key: int
    members: tuple[int, ...]
    """The landmark keys of the cluster, canonical first."""


def artifact_label(source: str) -> str | None:
    """Return the class of an artifact sighting edge's source, None for any other source."""
    return source[len(ARTIFACT_SOURCE) :] if source.startswith(ARTIFACT_SOURCE) else None


def landmark_estimates(
    graph: PoseGraph,
    rejected: Container[int] = (),
    robot_of: Callable[[int], str] | None = None,
) -> dict[int, LandmarkEstimate]:
    """Return every artifact landmark's own estimate from its accepted sightings and the current poses.

    ``rejected`` holds edge ids the robust back-end rejected; ``robot_of`` names the robot of a
    pose key (default: the key's prefix). A landmark none of whose sightings is accepted has no
    estimate.
    """
    name_of = robot_of or key_prefix
    pose_rows: dict[int, int] = {}
    landmark_rows: dict[int, int] = {}
    rows: list[tuple[int, int]] = []
    measurements: list[FloatArray] = []
    informations: list[FloatArray] = []
    labels: dict[int, Counter[str]] = {}
    frames: dict[int, set[tuple[int, float | None]]] = {}
    poses: list[FloatArray] = []
    for edge_id, edge in enumerate(graph.edges):
        if edge.kind != EdgeKind.LANDMARK or edge_id in rejected:
            continue
        label = artifact_label(edge.source)
        if label is None or np.asarray(edge.measurement).shape != (3,):
            continue
        pose_key, landmark = edge.keys
        if pose_key not in pose_rows:
            estimate = graph.estimate(pose_key)
            if not isinstance(estimate, gtsam.Pose3):
                continue
            pose_rows[pose_key] = len(poses)
            poses.append(pose_to_matrix(estimate))
        landmark_rows.setdefault(landmark, len(landmark_rows))
        labels.setdefault(landmark, Counter())[label] += 1
        frames.setdefault(landmark, set()).add((pose_key, edge.stamp))
        rows.append((pose_rows[pose_key], landmark_rows[landmark]))
        measurements.append(np.asarray(edge.measurement, dtype=float))
        informations.append(edge.information)
    if not rows:
        return {}
    T = np.stack(poses)
    pose_idx, land_idx = (np.array(column, dtype=np.intp) for column in zip(*rows, strict=True))
    R, t = T[pose_idx, :3, :3], T[pose_idx, :3, 3]
    world = np.einsum("nab,nb->na", R, np.stack(measurements)) + t
    info_world = R @ np.stack(informations) @ np.transpose(R, (0, 2, 1))  # information turns with the frame
    total = np.zeros((len(landmark_rows), 3, 3))
    eta = np.zeros((len(landmark_rows), 3))
    np.add.at(total, land_idx, info_world)
    np.add.at(eta, land_idx, np.einsum("nab,nb->na", info_world, world))
    covariance = _inverse(total)
    position = np.einsum("nab,nb->na", covariance, eta)
    counts = np.bincount(land_idx, minlength=len(landmark_rows))
    out: dict[int, LandmarkEstimate] = {}
    for key, row in sorted(landmark_rows.items()):
        seen_from = frozenset(pose for pose, _ in frames[key])
        out[key] = LandmarkEstimate(
            key,
            labels[key].most_common(1)[0][0],
            position[row],
            covariance[row],
            int(counts[row]),
            frozenset(name_of(k) for k in seen_from),
            seen_from,
            frozenset(frames[key]),
        )
    return out


@dataclass
class _Cluster:
    """A growing artifact during association: its frames and its sightings per class."""

    frames: set[tuple[int, float | None]]
    votes: Counter[str]

    def label(self) -> str:
        return min(self.votes.items(), key=lambda kv: (-kv[1], kv[0]))[0]


def associate(
    estimates: Mapping[int, LandmarkEstimate], config: AssociationConfig | None = None
) -> dict[int, int]:
    """Return the aliases (landmark key -> canonical key, the smallest of its cluster) of ``estimates``."""
    config = config or AssociationConfig()
    items = sorted(estimates.values(), key=lambda e: e.key)
    if len(items) < 2:
        return {}
    p = np.stack([e.position for e in items])
    cov = np.stack([e.covariance for e in items])
    pairs = cKDTree(p).query_pairs(config.gate_m, output_type="ndarray")
    i, j = pairs[:, 0], pairs[:, 1]
    d = p[i] - p[j]
    # Strictly inside the gate, as the detection-time gate is.
    inside = np.linalg.norm(d, axis=1) < config.gate_m
    i, j, d = i[inside], j[inside], d[inside]
    S = cov[i] + cov[j] + np.eye(3) * config.sigma_floor_m**2
    d2 = np.einsum("na,na->n", d, np.linalg.solve(S, d[..., None])[..., 0]) if len(d) else np.zeros(0)
    keep = d2 < config.chi2_gate
    mixed = config.confusion_share > 0.0
    candidates = sorted(
        (float(m), items[a].key, items[b].key)
        for a, b, m in zip(i[keep].tolist(), j[keep].tolist(), d2[keep].tolist(), strict=True)
        if mixed or items[a].label == items[b].label
    )
    parent = {e.key: e.key for e in items}
    clusters = {e.key: _Cluster(set(e.frames), Counter({e.label: e.sightings})) for e in items}

    def find(key: int) -> int:
        while parent[key] != key:
            parent[key] = parent[parent[key]]
            key = parent[key]
        return key

    # Nearest pairs first, so that a refused union keeps the better match.
    for _, a, b in candidates:
        ra, rb = find(a), find(b)
        if ra == rb or not _may_join(clusters[ra], clusters[rb], config.confusion_share):
            continue
        root, other = min(ra, rb), max(ra, rb)
        parent[other] = root
        joined = clusters.pop(other)
        clusters[root].frames |= joined.frames
        clusters[root].votes += joined.votes
    return {e.key: find(e.key) for e in items if find(e.key) != e.key}


def _may_join(a: _Cluster, b: _Cluster, confusion_share: float) -> bool:
    """Two objects seen in one camera frame are two; two classes join only to absorb a misclassification."""
    if not a.frames.isdisjoint(b.frames):
        return False
    if a.label() == b.label():
        return True
    weak, strong = sorted((a.votes.total(), b.votes.total()))
    return weak <= confusion_share * strong


def artifacts(
    graph: PoseGraph,
    aliases: Mapping[int, int],
    estimates: Mapping[int, LandmarkEstimate] | None = None,
    min_observations: int = 1,
) -> list[Artifact]:
    """Return one Artifact per cluster of ``aliases`` seen at least ``min_observations`` times.

    ``estimates`` are computed from ``graph`` (all sightings accepted) when not given.
    """
    if estimates is None:
        estimates = landmark_estimates(graph)
    clusters: dict[int, list[LandmarkEstimate]] = {}
    for key in sorted(estimates):
        clusters.setdefault(aliases.get(key, key), []).append(estimates[key])
    out = []
    for canonical, members in sorted(clusters.items()):
        observations = sum(m.sightings for m in members)
        if observations < min_observations:
            continue
        information = _inverse(np.stack([m.covariance for m in members]))
        covariance = _inverse(information.sum(axis=0)[None])[0]
        position = covariance @ np.einsum("nab,nb->a", information, np.stack([m.position for m in members]))
        votes: Counter[str] = Counter()
        for m in members:
            votes[m.label] += m.sightings
        out.append(
            Artifact(
                format_key(canonical),
                _Cluster(set(), votes).label(),
                position,
                float(np.sqrt(max(float(np.max(np.linalg.eigvalsh(covariance))), 0.0))),
                frozenset().union(*(m.robots for m in members)),
                observations,
                canonical,
                tuple(m.key for m in sorted(members, key=lambda m: (m.key != canonical, m.key))),
            )
        )
    return out


def _inverse(matrices: FloatArray) -> FloatArray:
    """Inverses of a stack of symmetric positive definite 3x3 matrices (pseudo-inverse where singular)."""
    sym = 0.5 * (matrices + np.transpose(matrices, (0, 2, 1)))
    try:
        return np.asarray(np.linalg.inv(sym), dtype=float)
    except np.linalg.LinAlgError:
        return np.asarray(np.linalg.pinv(sym, hermitian=True), dtype=float)
