"""Trajectory comparison after a rigid alignment (Kabsch, no scale)."""

from __future__ import annotations

import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.errors import DataError


def aligned_rms(points: FloatArray, reference: FloatArray) -> float:
    """Return the RMS distance between two point sets after the best rigid alignment of ``points``."""
    p, q = np.asarray(points, dtype=float), np.asarray(reference, dtype=float)
    if p.shape != q.shape or p.ndim != 2 or p.shape[0] < 2:
        raise DataError(f"aligned_rms needs two equal (N, d) point sets, got {p.shape} and {q.shape}")
    p = p - p.mean(axis=0)
    q = q - q.mean(axis=0)
    u, _, vt = np.linalg.svd(p.T @ q)
    fix = np.ones(p.shape[1])
    fix[-1] = np.sign(np.linalg.det(u @ vt)) or 1.0
    rotation = ((u * fix) @ vt).T
    return float(np.sqrt(np.mean(np.sum((p @ rotation.T - q) ** 2, axis=1))))


def path_length(points: FloatArray) -> float:
    """Return the length of the polyline through ``points``."""
    return float(np.sum(np.linalg.norm(np.diff(np.asarray(points, dtype=float), axis=0), axis=1)))
