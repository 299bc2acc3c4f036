"""The odometry sigma factors a run had, and the ones that would have made its robots' errors honest.

A run with ground truth measures, per robot, how its odometry's true error over a window compares
with the sigma the graph gave it (``odometry_consistency``: 1.0 is honest). Applied factor times
measured ratio is the factor on the sources' own sigmas that would have been honest.
"""

from __future__ import annotations

from typing import Any

import numpy as np

HONEST_WITHIN = 0.25
"""Factors within this share of the honest ones are left alone (no advice is given)."""


def self_calibrated(entry: dict[str, Any]) -> bool:
    """Whether a robot's summary says it applied its own odometry factors (``odometry_self_estimate``)."""
    return bool((entry.get("odometry_self_estimate") or {}).get("applied"))


def applied_factors(entry: dict[str, Any]) -> tuple[float, float]:
    """The (translation, rotation) factors a robot's summary says its odometry sigmas had.

    A robot that applied its own estimate (``odometry_self_estimate.applied``) gave its edges the
    estimate's factors from its first estimate on: those are the ones its graph has, but for the
    first 20 m of travel."""
    if self_calibrated(entry):
        own = entry["odometry_self_estimate"]
        return float(own["last_translation_factor"]), float(own["last_rotation_factor"])
    translation = float(entry.get("odometry_sigma_scale", 1.0))
    # a summary written before the rotation had its own factor scaled both alike
    return translation, float(entry.get("odometry_rotation_sigma_scale", translation))


def measured_robots(robots: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """The odometry consistency of each robot (sorted by name) whose odometry was measured."""
    return {
        name: entry["odometry_consistency"]
        for name, entry in sorted(robots.items())
        if entry.get("odometry_consistency", {}).get("windows")
    }


def honest_factors(
    robots: dict[str, dict[str, Any]], known: dict[str, dict[str, Any]]
) -> tuple[float, float] | None:
    """The factors on the sources' sigmas that would make the robots' median error honest, or None
    when the ones applied are within 25 % of them already (or the rotation was not measured)."""
    applied, honest = [], []
    for name, consistency in known.items():
        translation, rotation = applied_factors(robots[name])
        applied.append((translation, rotation))
        measured = (consistency["sigma_scale"], consistency.get("rotation_sigma_scale", float("nan")))
        honest.append((translation * measured[0], rotation * measured[1]))
    now, wanted = np.median(applied, axis=0), np.median(honest, axis=0)
    if not np.all(np.isfinite(wanted)) or np.all(np.abs(wanted / now - 1.0) <= HONEST_WITHIN):
        return None
    return float(wanted[0]), float(wanted[1])
