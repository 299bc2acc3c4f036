"""Joint marginal covariances of factors' variables, from one Bayes tree, computed where asked.

The robust back-end's leave-one-out test needs, for each candidate, the joint marginal covariance
of the variables it connects. ``gtsam.Marginals.jointMarginalCovariance`` answers one such question
at a time and pays for the tree's large cliques near the root every time: on a 50 000-pose,
4-robot graph 0.1 to 1.3 s per closure.

Here the tree is swept from the root (the selected inversion of Takahashi et al., on cliques), but
only along the paths the questions need, and each clique's result is kept. A clique's conditional
is ``R x_F + S x_S = d`` (whitened), so with ``Sigma_SS`` known from its parent (the separator lies
in the parent's variables)::

    Sigma_FS = -R^-1 S Sigma_SS
    Sigma_FF = R^-1 R^-T - Sigma_FS S' R^-T

which gives a clique the joint covariance of its frontal and separator variables once its
ancestors have theirs. Two variables joined by a factor always meet in one clique: the one of
whichever is eliminated first. The first question pays for the root's region (the large cliques);
later ones only for the cliques below it not yet visited. ``benchmarks/marginals.py`` measures it
on the synthetic 4-robot grid graphs of ``benchmarks/base.py``: for 10 closures of a 50 000-pose
graph 2.2 s against 4.5 s for GTSAM, for 100 closures 2.1 s against 34 s, elimination included.
A set of keys found in no single clique is asked of the tree, as GTSAM's Marginals would.
"""

from __future__ import annotations

from collections.abc import Sequence

import gtsam
import numpy as np
from scipy.linalg.lapack import dtrtri

from openlamp.core.geometry import FloatArray
from openlamp.errors import SolverError


class CliqueMarginals:
    """Joint marginal covariances of the variables of one linearised problem, from one Bayes tree."""

    def __init__(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values) -> None:
        """Linearise ``factors`` at ``values`` and eliminate; SolverError if singular."""
        zero = values.zeroVectors()
        self._dim = {int(k): int(np.asarray(zero.at(k)).size) for k in values.keys()}
        try:
            self._tree = factors.linearize(values).eliminateMultifrontal()
        except RuntimeError as err:
            raise SolverError(f"the problem cannot be eliminated: {err}") from None
        self._offset: dict[int, dict[int, int]] = {}  # clique id -> key -> row in its joint
        self._joint: dict[int, FloatArray] = {}  # clique id -> joint of its frontals and separator

    @property
    def cliques_swept(self) -> int:
        """How many cliques the questions so far have needed (each is swept once)."""
        return len(self._joint)

    def joint(self, keys: Sequence[int]) -> FloatArray:
        """The joint covariance of ``keys`` in that order (tangent spaces, GTSAM's ordering)."""
        keys = [int(k) for k in keys]
        missing = [k for k in keys if k not in self._dim]
        if missing:
            raise SolverError(f"variable {missing[0]} is not in the problem")
        for key in keys:
            cid = self._reach(key)
            offsets = self._offset[cid]
            if all(k in offsets for k in keys):
                rows = [row for k in keys for row in range(offsets[k], offsets[k] + self._dim[k])]
                return np.asarray(self._joint[cid].take(rows, axis=0).take(rows, axis=1), dtype=float)
        try:
            block = self._tree.jointMarginalCovariance(keys)
        except RuntimeError as err:
            raise SolverError(f"no joint marginal of {keys}: {err}") from None
        return np.asarray(np.block([[block.at(a, b) for b in keys] for a in keys]), dtype=float)

    def _reach(self, key: int) -> int:
        """Sweep the cliques from the nearest swept ancestor down to ``key``'s own; return its id."""
        clique = self._tree[key]
        cid = int(clique.conditional().firstFrontalKey())  # a clique is named by its first frontal
        path: list[tuple[int, gtsam.GaussianBayesTreeClique, int | None]] = []
        while cid not in self._joint:
            up = None if clique.isRoot() else clique.parent()
            up_id = None if up is None else int(up.conditional().firstFrontalKey())
            path.append((cid, clique, up_id))
            if up is None or up_id is None:
                break
            clique, cid = up, up_id
        for member, member_clique, parent in reversed(path):
            self._sweep(member, member_clique, parent)
        return path[0][0] if path else cid

    def _sweep(self, cid: int, clique: gtsam.GaussianBayesTreeClique, parent: int | None) -> None:
        conditional = clique.conditional()
        keys = [int(k) for k in conditional.keys()]
        R = np.asarray(conditional.R(), dtype=float)
        frontal_dim, rows, offsets = R.shape[0], 0, {}
        for key in keys:
            offsets[key] = rows
            rows += self._dim[key]
        self._offset[cid] = offsets
        # LAPACK's triangular inverse: scipy's solve_triangular costs 40 times more on a 6 x 6.
        R_inv, info = dtrtri(R, lower=0)
        if info != 0:
            raise SolverError(f"a singular conditional on variable {cid} (its information is lost)")
        own = R_inv @ R_inv.T
        if rows == frontal_dim or parent is None:
            self._joint[cid] = 0.5 * (own + own.T)
            return
        S = np.asarray(conditional.S(), dtype=float)
        # Running intersection: the separator lies in the parent's variables.
        p_off = self._offset[parent]
        index = [
            row for k in keys if offsets[k] >= frontal_dim for row in range(p_off[k], p_off[k] + self._dim[k])
        ]
        # take() twice: np.ix_ cost more than the rest of a small clique's sweep.
        sigma_ss = self._joint[parent].take(index, axis=0).take(index, axis=1)
        sigma_fs = -R_inv @ (S @ sigma_ss)
        sigma_ff = own - sigma_fs @ S.T @ R_inv.T
        # Filled in place: np.block was most of a small clique's cost (49 550 cliques at 50 000 poses).
        joint = np.empty((rows, rows))
        joint[:frontal_dim, :frontal_dim] = 0.5 * (sigma_ff + sigma_ff.T)
        joint[:frontal_dim, frontal_dim:] = sigma_fs
        joint[frontal_dim:, :frontal_dim] = sigma_fs.T
        joint[frontal_dim:, frontal_dim:] = sigma_ss
        self._joint[cid] = joint
