"""Joint marginal covariances of every factor's variables at once, from one Bayes tree.

The robust back-end's leave-one-out test needs, for each candidate, the joint marginal covariance
of the variables it connects. ``gtsam.Marginals.jointMarginalCovariance`` answers one such question
at a time, and for two variables far apart in the Bayes tree (the two ends of a long loop
closure) each answer walks the tree between them: at 20 000 nodes about 50 ms per closure.

Here the tree is swept once from the root (the selected inversion of Takahashi et al., on cliques).
A clique's conditional is ``R x_F + S x_S = d`` (whitened), so with ``Sigma_SS`` known from its
parent (the separator lies in the parent's variables)::

    Sigma_FS = -R^-1 S Sigma_SS
    Sigma_FF = R^-1 R^-T - Sigma_FS S' R^-T

which gives every clique the joint covariance of its frontal and separator variables. Two
variables joined by a factor always meet in one clique: the one of whichever is eliminated first.
A set of keys found in no single clique is asked of the tree, as GTSAM's Marginals would. The sweep
costs about 0.15 ms per variable (3 s at 20 000 poses, where GTSAM took 27 ms per closure: 19 s for
685); for a few questions on a small graph asking the tree is cheaper (``sweep=False``).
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

    def __init__(self, factors: gtsam.NonlinearFactorGraph, values: gtsam.Values, sweep: bool = True) -> None:
        """Linearise ``factors`` at ``values`` and eliminate; SolverError if singular.

        With ``sweep`` the tree is swept at the first question and every question after it is a
        lookup; without, each question walks the tree as GTSAM's Marginals does (cheaper for a few
        questions).
        """
        zero = values.zeroVectors()
        self._dim = {int(k): int(np.asarray(zero.at(k)).size) for k in values.keys()}
        try:
            self._tree = factors.linearize(values).eliminateMultifrontal()
        except RuntimeError as err:
            raise SolverError(f"the problem cannot be eliminated: {err}") from None
        self._sweep_due = sweep  # False: every question is asked of the tree
        self._home: dict[int, int] = {}  # key -> id of the clique where it is frontal
        self._offset: dict[int, dict[int, int]] = {}  # clique id -> key -> row in its joint
        self._joint: dict[int, FloatArray] = {}

    def joint(self, keys: Sequence[int]) -> FloatArray:
        """The joint covariance of ``keys`` in that order (tangent spaces, GTSAM's ordering)."""
        keys = [int(k) for k in keys]
        missing = [k for k in keys if k not in self._dim]
        if missing:
            raise SolverError(f"variable {missing[0]} is not in the problem")
        if self._sweep_due:
            for cid, clique, parent in self._cliques(self._tree):
                self._sweep(cid, clique, parent)
            self._sweep_due = False
        for key in keys:
            offsets = self._offset.get(self._home.get(key, -1), {})
            if all(k in offsets for k in keys):
                rows = np.concatenate([np.arange(offsets[k], offsets[k] + self._dim[k]) for k in keys])
                return np.asarray(self._joint[self._home[key]][np.ix_(rows, rows)], dtype=float)
        try:
            block = self._tree.jointMarginalCovariance(keys)
        except RuntimeError as err:
            raise SolverError(f"no joint marginal of {keys}: {err}") from None
        return np.asarray(np.block([[block.at(a, b) for b in keys] for a in keys]), dtype=float)

    def _cliques(
        self, tree: gtsam.GaussianBayesTree
    ) -> list[tuple[int, gtsam.GaussianBayesTreeClique, int | None]]:
        """Every clique once with its parent's id, parents first (named by the first frontal key)."""
        cliques: dict[int, gtsam.GaussianBayesTreeClique] = {}
        parent: dict[int, int | None] = {}
        for key in self._dim:
            clique = tree[key]
            cid = int(clique.conditional().firstFrontalKey())
            self._home[key] = cid
            if cid not in cliques:
                cliques[cid] = clique
                up = clique.parent()
                parent[cid] = (
                    None if clique.isRoot() or up is None else int(up.conditional().firstFrontalKey())
                )
        depth: dict[int, int] = {}
        for cid in cliques:
            path = []
            node: int | None = cid
            while node is not None and node not in depth:
                path.append(node)
                node = parent[node]
            base = -1 if node is None else depth[node]
            for step, member in enumerate(reversed(path), start=1):
                depth[member] = base + step
        return [(cid, cliques[cid], parent[cid]) for cid in sorted(cliques, key=depth.__getitem__)]

    def _sweep(self, cid: int, clique: gtsam.GaussianBayesTreeClique, parent: int | None) -> None:
        conditional = clique.conditional()
        keys = [int(k) for k in conditional.keys()]
        R = np.asarray(conditional.R(), dtype=float)
        S = np.asarray(conditional.S(), dtype=float)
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
        if S.shape[1] == 0 or parent is None:
            self._joint[cid] = 0.5 * (own + own.T)
            return
        # Running intersection: the separator lies in the parent's variables.
        separator = [k for k in keys if offsets[k] >= frontal_dim]
        p_off = self._offset[parent]
        index = np.concatenate([np.arange(p_off[k], p_off[k] + self._dim[k]) for k in separator])
        sigma_ss = self._joint[parent][np.ix_(index, index)]
        sigma_fs = -R_inv @ (S @ sigma_ss)
        sigma_ff = own - sigma_fs @ S.T @ R_inv.T
        joint = np.block([[sigma_ff, sigma_fs], [sigma_fs.T, sigma_ss]])
        self._joint[cid] = 0.5 * (joint + joint.T)
