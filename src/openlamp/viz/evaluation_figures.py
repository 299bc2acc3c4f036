"""Figures of `lamp evaluate`: a SLAM run against the graph anchored to surveyed landmarks."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.viz.plot import _pyplot, _save

# Enough points to show the map's structure while keeping a 500k-point figure within seconds.
_MAX_PLOT_POINTS = 200_000
_ORIGINAL_COLOUR = "tab:red"
_CORRECTED_COLOUR = "tab:blue"


def plot_map_overlay(
    path: str | Path,
    original_xyz: FloatArray,
    corrected_xyz: FloatArray,
    landmarks: Sequence[tuple[str, FloatArray]],
    title: str = "",
) -> Path:
    """Save a top view of the original map over the corrected map, with surveyed landmarks, as PNG."""
    plt = _pyplot()
    from matplotlib.lines import Line2D

    fig, ax = plt.subplots(figsize=(10, 7.5), dpi=110)
    handles: list[Any] = []
    # The corrected map goes underneath: it is the reference the drifted original is compared with.
    for cloud, colour, label, z in (
        (corrected_xyz, _CORRECTED_COLOUR, "corrected (anchored)", 1),
        (original_xyz, _ORIGINAL_COLOUR, "original (SLAM)", 2),
    ):
        xy = _top_view_points(cloud)
        if len(xy):
            ax.scatter(xy[:, 0], xy[:, 1], s=0.2, color=colour, alpha=0.3, lw=0, zorder=z, rasterized=True)
        # Map points are too small to be seen in the legend: show a larger proxy marker instead.
        handles.append(
            Line2D([], [], ls="", marker="o", ms=5, color=colour, label=f"{label} ({len(xy)} pts)")
        )
    handles.extend(_draw_landmarks(ax, landmarks))
    _finish_top_view(ax, handles, title)
    return _save(fig, path)


def plot_trajectory_overlay(
    path: str | Path,
    original: Mapping[str, FloatArray],
    corrected: Mapping[str, FloatArray],
    landmarks: Sequence[tuple[str, FloatArray]],
    title: str = "",
) -> Path:
    """Save a top view of each robot's original (dashed) and corrected (solid) trajectory as PNG."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(10, 7.5), dpi=110)
    colours = plt.get_cmap("tab10")
    # A robot keeps one colour in both estimates, even when it is missing from one of them.
    robots = list(dict.fromkeys([*original, *corrected]))
    handles: list[Any] = []
    for i, robot in enumerate(robots):
        for estimates, style, kind in ((original, "--", "original"), (corrected, "-", "corrected")):
            if robot not in estimates:
                continue
            p = np.asarray(estimates[robot], dtype=float).reshape(-1, 3)
            (line,) = ax.plot(p[:, 0], p[:, 1], style, lw=1.2, color=colours(i % 10), label=f"{robot} {kind}")
            handles.append(line)
    handles.extend(_draw_landmarks(ax, landmarks))
    _finish_top_view(ax, handles, title)
    return _save(fig, path)


def plot_error_profile(
    path: str | Path,
    distance_m: FloatArray,
    error_xyz: FloatArray,
    elevation_m: FloatArray,
    overlays: Mapping[str, FloatArray] | None = None,
    title: str = "",
) -> Path:
    """Save the per-axis error against distance travelled over the elevation profile, plus overlays."""
    plt = _pyplot()
    distance = np.asarray(distance_m, dtype=float).reshape(-1)
    error = np.asarray(error_xyz, dtype=float).reshape(-1, 3)
    elevation = np.asarray(elevation_m, dtype=float).reshape(-1)
    extra = {name: np.asarray(v, dtype=float).reshape(-1) for name, v in (overlays or {}).items()}
    n = len(distance)
    if len(error) != n or len(elevation) != n or any(len(v) != n for v in extra.values()):
        raise ValueError(
            f"distance ({n}), error ({len(error)}), elevation ({len(elevation)}) and overlays "
            f"({', '.join(f'{k}: {len(v)}' for k, v in extra.items()) or 'none'}) must have equal lengths"
        )
    if n < 2:
        # A single node has no profile to draw; an empty figure still tells the reader why.
        fig, ax = plt.subplots(figsize=(9, 4.5), dpi=110)
        _note(ax, f"no nodes to profile ({n})")
        ax.set_xlabel("distance travelled [m]")
        ax.set_ylabel("error [m]")
        if title:
            ax.set_title(title)
        return _save(fig, path)

    fig, axes = plt.subplots(
        1 + len(extra),
        1,
        figsize=(9, 4.5 + 1.3 * len(extra)),
        dpi=110,
        sharex=True,
        squeeze=False,
        gridspec_kw={"height_ratios": [3.0] + [1.0] * len(extra)},
    )
    ax = axes[0, 0]
    terrain = ax.twinx()
    finite = np.isfinite(elevation)
    if finite.any():
        lo, hi = float(elevation[finite].min()), float(elevation[finite].max())
        span = max(hi - lo, 1.0)
        terrain.fill_between(
            distance, elevation, lo - 0.05 * span, where=finite, color="0.85", lw=0, label="elevation"
        )
        # Keep the terrain in the lower part of the plot so it does not hide the error lines.
        terrain.set_ylim(lo - 0.05 * span, lo + 1.8 * span)
    terrain.set_ylabel("elevation (m)")
    # The twin axis is drawn on top by default; the error lines must be in front of the terrain.
    ax.set_zorder(terrain.get_zorder() + 1)
    ax.patch.set_visible(False)

    horizontal = np.hypot(error[:, 0], error[:, 1])
    total = np.linalg.norm(error, axis=1)
    for values, label, colour, width in (
        (error[:, 0], "x", "tab:red", 0.9),
        (error[:, 1], "y", "tab:green", 0.9),
        (error[:, 2], "z", "tab:blue", 0.9),
        (horizontal, "horizontal", "tab:purple", 1.8),
        (total, "total", "black", 2.0),
    ):
        ax.plot(distance, values, "-", color=colour, lw=width, label=label)
    ax.axhline(0.0, color="0.4", lw=0.6)
    ax.set_ylabel("error [m]")
    ax.grid(alpha=0.3)
    lines, labels = ax.get_legend_handles_labels()
    area, area_labels = terrain.get_legend_handles_labels()
    ax.legend(lines + area, labels + area_labels, loc="upper left", fontsize=8, ncol=3)
    if title:
        ax.set_title(title)

    for sub, (name, values) in zip(axes[1:, 0], extra.items(), strict=True):
        sub.plot(distance, values, "-", color="tab:gray", lw=0.9)
        sub.set_ylabel(name, fontsize=7)
        sub.tick_params(labelsize=7)
        sub.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("distance travelled [m]")
    return _save(fig, path)


def plot_error_histogram(path: str | Path, errors: Mapping[str, FloatArray], title: str = "") -> Path:
    """Save per-robot step histograms of the total error magnitude with each robot's RMSE as PNG."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 5), dpi=110)
    colours = plt.get_cmap("tab10")
    magnitudes = {robot: _magnitudes(values) for robot, values in errors.items()}
    pooled = np.concatenate([m[np.isfinite(m)] for m in magnitudes.values()] or [np.empty(0)])
    if len(pooled) == 0:
        _note(ax, "no errors")
    else:
        # Shared bins make the robots' histograms comparable bar for bar.
        bins = np.histogram_bin_edges(pooled, bins=min(40, max(5, int(math.sqrt(len(pooled))))))
        for i, (robot, m) in enumerate(magnitudes.items()):
            m = m[np.isfinite(m)]
            if len(m) == 0:
                ax.plot([], [], color=colours(i % 10), label=f"{robot} (no data)")
                continue
            rmse = float(np.sqrt(np.mean(m**2)))
            ax.hist(
                m,
                bins=bins,
                histtype="step",
                lw=1.6,
                color=colours(i % 10),
                label=f"{robot} (rmse {rmse:.2f} m)",
            )
        ax.legend(loc="best", fontsize=8)
    ax.set_xlabel("error magnitude [m]")
    ax.set_ylabel("nodes")
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title)
    return _save(fig, path)


def plot_kfold(
    path: str | Path,
    ids: Sequence[str],
    heldout_error_m: FloatArray,
    truth_error_m: FloatArray | None = None,
    title: str = "",
) -> Path:
    """Save a bar chart of each landmark's error when held out of the anchoring, with their RMSE, as PNG."""
    plt = _pyplot()
    heldout = np.asarray(heldout_error_m, dtype=float).reshape(-1)
    truth = None if truth_error_m is None else np.asarray(truth_error_m, dtype=float).reshape(-1)
    if len(heldout) != len(ids) or (truth is not None and len(truth) != len(ids)):
        raise ValueError(
            f"{len(ids)} ids but {len(heldout)} held-out errors"
            + ("" if truth is None else f" and {len(truth)} truth errors")
        )
    fig, ax = plt.subplots(figsize=(max(6.0, 0.6 * len(ids) + 3.0), 4.5), dpi=110)
    if not ids:
        _note(ax, "no held-out landmarks")
    else:
        x = np.arange(len(ids))
        width = 0.4 if truth is not None else 0.7
        offset = width / 2 if truth is not None else 0.0
        ax.bar(x - offset, heldout, width, color="tab:orange", label="held-out prediction error")
        if truth is not None:
            ax.bar(x + offset, truth, width, color="tab:blue", label="corrected graph's true error")
        finite = heldout[np.isfinite(heldout)]
        if len(finite):
            rmse = float(np.sqrt(np.mean(finite**2)))
            ax.axhline(rmse, color="black", ls="--", lw=1.0, label=f"held-out rmse {rmse:.2f} m")
        ax.set_xticks(
            x, list(ids), rotation=45 if len(ids) > 8 else 0, ha="right" if len(ids) > 8 else "center"
        )
        ax.legend(loc="best", fontsize=8)
    ax.set_xlabel("held-out landmark")
    ax.set_ylabel("error [m]")
    ax.grid(axis="y", alpha=0.3)
    if title:
        ax.set_title(title)
    return _save(fig, path)


def _top_view_points(cloud: FloatArray) -> FloatArray:
    """Return the (x, y) of a cloud's wall points, deterministically thinned for plotting."""
    xyz = np.asarray(cloud, dtype=float).reshape(-1, 3)
    xyz = xyz[np.isfinite(xyz).all(axis=1)]
    if len(xyz) >= 100:
        # The floor and roof hide the walls from above: keep the points between them.
        z_lo, z_hi = np.percentile(xyz[:, 2], [8, 80])
        xyz = xyz[(xyz[:, 2] > z_lo) & (xyz[:, 2] < z_hi)]
    # A fixed stride, not a random sample, so that the same run always gives the same figure.
    stride = max(1, math.ceil(len(xyz) / _MAX_PLOT_POINTS))
    xy: FloatArray = xyz[::stride, :2]
    return xy


def _draw_landmarks(ax: Any, landmarks: Sequence[tuple[str, FloatArray]]) -> list[Any]:
    """Draw surveyed landmarks as labelled rings and return their legend handle, if any."""
    if not landmarks:
        return []
    xy = np.array([np.asarray(p, dtype=float).reshape(-1)[:2] for _, p in landmarks])
    ring = ax.scatter(
        xy[:, 0],
        xy[:, 1],
        s=12.0**2,
        facecolors="none",
        edgecolors="black",
        lw=1.6,
        zorder=5,
        label=f"surveyed landmarks ({len(landmarks)})",
    )
    for (name, _), p in zip(landmarks, xy, strict=True):
        ax.annotate(
            name,
            p,
            fontsize=8,
            xytext=(7, 7),
            textcoords="offset points",
            zorder=6,
            bbox={"boxstyle": "round,pad=0.15", "fc": "white", "ec": "none", "alpha": 0.7},
        )
    return [ring]


def _finish_top_view(ax: Any, handles: list[Any], title: str) -> None:
    """Give a top view equal aspect, metre axes, a grid, a legend and its title."""
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.25)
    if handles:
        ax.legend(handles=handles, loc="best", fontsize=8)
    if title:
        ax.set_title(title)


def _magnitudes(values: FloatArray) -> FloatArray:
    """Return error magnitudes from either magnitudes (N,) or error vectors (N, 3)."""
    a = np.asarray(values, dtype=float)
    m: FloatArray = np.linalg.norm(a, axis=1) if a.ndim == 2 else a.reshape(-1)
    return m


def _note(ax: Any, text: str) -> None:
    """Write a note in the middle of an axis that has nothing else to show."""
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", fontsize=12, color="0.3")
