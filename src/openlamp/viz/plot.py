"""Report figures of pose graphs with matplotlib."""

from __future__ import annotations

import io
from collections.abc import Collection, Sequence
from pathlib import Path
from typing import Any

import gtsam
import numpy as np

from openlamp.core.geometry import FloatArray, translation_of
from openlamp.core.graph import EdgeKind, PoseGraph
from openlamp.core.keys import format_key
from openlamp.core.records import Trajectory
from openlamp.io.files import write_bytes
from openlamp.sim.mission import Mission
from openlamp.sim.world import World

_CANDIDATES = (EdgeKind.LOOP_CLOSURE, EdgeKind.LANDMARK)


def plot_top_view(
    graph: PoseGraph,
    path: str | Path,
    rejected: Collection[int] = (),
    title: str = "",
) -> Path:
    """Save a top view of the graph's trajectories with accepted and rejected loop closures as PNG."""
    plt = _pyplot()
    from matplotlib.collections import LineCollection

    fig, ax = plt.subplots(figsize=(8, 7), dpi=110)
    trajectories = graph.trajectories()
    # Landmarks (points) are drawn at their position; trajectories are the pose nodes.
    position = {
        n.key: (
            translation_of(n.estimate) if isinstance(n.estimate, gtsam.Pose2 | gtsam.Pose3) else n.estimate
        )[:2]
        for n in graph.nodes()
    }
    colours = plt.get_cmap("tab10")
    members: dict[int, list[int]] = {}
    for key, label in trajectories.items():
        members.setdefault(label, []).append(key)
    for i, (label, keys) in enumerate(sorted(members.items())):
        xy = np.array([position[k] for k in keys])
        ax.plot(
            xy[:, 0], xy[:, 1], "-", lw=1.2, color=colours(i % 10), label=f"trajectory {format_key(label)}"
        )
    segments: dict[bool, list[np.ndarray]] = {True: [], False: []}
    rejected_set = set(rejected)
    for edge_id in graph.edge_ids(*_CANDIDATES):
        a, b = graph.edge(edge_id).keys
        if a in position and b in position:
            segments[edge_id not in rejected_set].append(np.array([position[a], position[b]]))
    if segments[False]:
        ax.add_collection(
            LineCollection(
                segments[False],
                colors="tab:red",
                linewidths=0.5,
                alpha=0.35,
                linestyles="dashed",
                label=f"rejected ({len(segments[False])})",
            )
        )
    if segments[True]:
        ax.add_collection(
            LineCollection(
                segments[True],
                colors="tab:green",
                linewidths=0.8,
                alpha=0.9,
                label=f"accepted loop closures ({len(segments[True])})",
            )
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.3)
    _legend(ax, loc="best", fontsize=8)
    if title:
        ax.set_title(title)
    return _save(fig, path)


def _draw_floor_plan(ax: Any, world: World) -> None:
    """Fill a world's corridors in grey (holes white) and mark its featureless stretches."""
    from shapely.geometry import LineString
    from shapely.ops import unary_union

    plan = unary_union([LineString([s.start, s.end]).buffer(s.width_m / 2.0) for s in world.segments])
    for polygon in getattr(plan, "geoms", [plan]):
        ax.fill(*polygon.exterior.xy, color="0.85", zorder=0)
        for hole in polygon.interiors:
            ax.fill(*hole.xy, color="white", zorder=1)
    for s in world.segments:
        if s.featureless:
            ax.plot(
                *zip(s.start, s.end, strict=True),
                color="0.55",
                lw=6,
                alpha=0.5,
                zorder=1,
                label="featureless corridor",
            )


def plot_world_top_view(
    world: World,
    path: str | Path,
    trajectories: Sequence[Trajectory] = (),
    names: Sequence[str] = (),
    title: str = "",
    artifacts: Sequence[tuple[str, FloatArray]] = (),
    beacons: Sequence[FloatArray] = (),
    station: FloatArray | None = None,
) -> Path:
    """Save a top view of a world's floor plan with robots' paths, artifacts and beacons as PNG."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(9, 6), dpi=110)
    _draw_floor_plan(ax, world)
    colours = plt.get_cmap("tab10")
    for i, trajectory in enumerate(trajectories):
        label = names[i] if i < len(names) else f"robot {i}"
        # Robots share corridors: earlier ones are drawn wider so that later ones do not hide them.
        width = max(1.0, 1.0 + 1.1 * (len(trajectories) - 1 - i))
        ax.plot(
            trajectory.positions[:, 0],
            trajectory.positions[:, 1],
            lw=width,
            color=colours(i % 10),
            label=label,
        )
    if artifacts:
        xy = np.array([p[:2] for _, p in artifacts])
        ax.scatter(
            xy[:, 0],
            xy[:, 1],
            marker="*",
            s=90,
            color="crimson",
            edgecolor="black",
            lw=0.4,
            label="artifacts",
            zorder=4,
        )
        for cls, p in artifacts:
            ax.annotate(cls.replace("_", " "), p[:2], fontsize=5.5, xytext=(3, 3), textcoords="offset points")
    if beacons:
        xy = np.array([p[:2] for p in beacons])
        ax.scatter(
            xy[:, 0],
            xy[:, 1],
            marker="^",
            s=40,
            color="gold",
            edgecolor="black",
            lw=0.4,
            label="UWB beacons",
            zorder=4,
        )
    if station is not None:
        ax.plot(station[0], station[1], marker="P", color="purple", ms=8, label="total station", zorder=4)
    ax.plot(*world.gate_xy, marker="s", color="black", ms=8, label="gate", zorder=3)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title)
    return _save(fig, path)


def _pyplot() -> Any:
    """Import pyplot on the file-only Agg back-end (no screen here, and none needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _legend(ax: Any, **options: Any) -> None:
    """Draw the axes' legend, unless nothing in them has a label (an empty run: matplotlib warns)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(**options)


def _save(fig: Any, path: str | Path) -> Path:
    """Save a figure (in the format its suffix names, PNG by default), creating its folder, and free it.

    Rendered in memory and written whole (``io.files.write_bytes``): a plot stopped half-way never
    leaves half an image where an earlier one was.
    """
    out = Path(path)
    fig.tight_layout()
    image = io.BytesIO()
    fig.savefig(image, format=out.suffix[1:].lower() or "png")
    _pyplot().close(fig)
    write_bytes(out, image.getvalue())
    return out


def plot_mission(mission: Mission, path: str | Path, title: str = "") -> Path:
    """Save the top view of a simulated mission: world, true paths, artifacts, beacons, station."""
    names = list(mission.robots)
    return plot_world_top_view(
        mission.world,
        path,
        [mission.robots[n].trajectory for n in names],
        names,
        title
        or f"simulated mission: {mission.config.world}, {len(names)} robots, seed {mission.config.seed}",
        [(a.cls, a.position) for a in mission.artifacts],
        [b.position for b in mission.beacons],
        mission.station,
    )


def plot_run_map(
    path: str | Path,
    map_xyz: FloatArray,
    map_robot: np.ndarray,
    robots: Sequence[str],
    trajectories: dict[str, Trajectory],
    accepted: Sequence[tuple[FloatArray, FloatArray]] = (),
    rejected: Sequence[tuple[FloatArray, FloatArray]] = (),
    artifacts: Sequence[tuple[str, FloatArray]] = (),
    true_artifacts: Sequence[tuple[str, FloatArray]] = (),
    title: str = "",
) -> Path:
    """Save a top view of a run: map points coloured by robot, paths, loop closures, artifacts."""
    plt = _pyplot()
    from matplotlib.collections import LineCollection

    fig, ax = plt.subplots(figsize=(10, 7.5), dpi=110)
    colours = plt.get_cmap("tab10")
    xyz = np.asarray(map_xyz, dtype=float).reshape(-1, 3)
    owner = np.asarray(map_robot).reshape(-1)
    if len(xyz):
        # The floor and roof hide the walls from above: draw the points between them.
        z_lo, z_hi = np.percentile(xyz[:, 2], [8, 80])
        keep = (xyz[:, 2] > z_lo) & (xyz[:, 2] < z_hi)
        for i in range(len(robots)):
            sel = keep & (owner == i)
            ax.scatter(xyz[sel, 0], xyz[sel, 1], s=0.15, color=colours(i % 10), alpha=0.35, lw=0)
    for i, name in enumerate(robots):
        trajectory = trajectories.get(name)
        if trajectory is not None and len(trajectory):
            p = trajectory.positions
            ax.plot(p[:, 0], p[:, 1], "-", lw=1.0, color=colours(i % 10), label=name)
    for segments, colour, style, label in (
        (rejected, "tab:red", "dashed", "rejected loop closures"),
        (accepted, "black", "solid", "accepted loop closures"),
    ):
        if segments:
            lines = [np.array([a[:2], b[:2]]) for a, b in segments]
            ax.add_collection(
                LineCollection(
                    lines,
                    colors=colour,
                    linewidths=0.7,
                    linestyles=style,
                    alpha=0.7,
                    label=f"{label} ({len(lines)})",
                )
            )
    if true_artifacts:
        t = np.array([p for _, p in true_artifacts])
        ax.scatter(
            t[:, 0], t[:, 1], s=70, facecolors="none", edgecolors="0.2", lw=1.0, label="true artifacts"
        )
    if artifacts:
        a = np.array([p for _, p in artifacts])
        ax.scatter(
            a[:, 0], a[:, 1], s=22, marker="*", color="gold", edgecolors="k", lw=0.4, label="artifacts"
        )
    ax.set_aspect("equal", adjustable="datalim")
    ax.autoscale_view()
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.grid(alpha=0.25)
    _legend(ax, loc="best", fontsize=8, markerscale=1.5)
    if title:
        ax.set_title(title)
    return _save(fig, path)


def plot_error_over_distance(
    path: str | Path, curves: dict[str, dict[str, tuple[FloatArray, FloatArray]]], title: str = ""
) -> Path:
    """Save per-robot position error against distance travelled, one line per estimate."""
    plt = _pyplot()
    robots = list(curves)
    fig, axes = plt.subplots(len(robots), 1, figsize=(8, 2.4 * max(len(robots), 1)), dpi=110, squeeze=False)
    styles = {
        "odometry": ("0.55", "--"),
        "robot": ("tab:blue", "-"),
        "base station": ("tab:green", "-"),
        "run (original)": ("tab:red", "-"),
        "approximate ground truth (corrected)": ("tab:green", "-"),
    }
    for ax, robot in zip(axes[:, 0], robots, strict=True):
        for label, (distance, error) in curves[robot].items():
            colour, style = styles.get(label, ("tab:purple", "-"))
            ax.plot(distance, error, style, color=colour, lw=1.1, label=label)
        ax.set_ylabel(f"{robot}\nerror [m]")
        ax.grid(alpha=0.3)
        ax.legend(loc="upper left", fontsize=7)
    axes[-1, 0].set_xlabel("distance travelled [m]")
    if title:
        axes[0, 0].set_title(title)
    return _save(fig, path)


def plot_odometry_consistency(
    path: str | Path,
    windows: dict[str, tuple[FloatArray, FloatArray]],
    window_m: float,
    title: str = "",
    rotation: dict[str, FloatArray] | None = None,
) -> Path:
    """Save each robot's odometry NEES per window against distance, with an honest covariance's bounds.

    ``windows`` maps a robot to (distance at each window's end, translation NEES of the window);
    ``rotation`` to the rotation NEES of the same windows, drawn in a second panel below.
    """
    from openlamp.eval.truth_scores import CHI2_3_95, CHI2_3_MEDIAN

    plt = _pyplot()
    panels = [("translation", {r: n for r, (_, n) in windows.items()})]
    if rotation:
        panels.append(("rotation", rotation))
    size = (8, 3.2 * len(panels))
    fig, axes = plt.subplots(len(panels), 1, figsize=size, dpi=110, sharex=True, squeeze=False)
    for ax, (part, values) in zip(axes[:, 0], panels, strict=True):
        for robot, nees in values.items():
            ax.plot(windows[robot][0], nees, "o-", ms=3, lw=0.9, label=robot)
        ax.axhline(CHI2_3_MEDIAN, color="0.3", lw=0.9, ls="--", label="median of an honest covariance")
        ax.axhline(CHI2_3_95, color="tab:red", lw=0.9, ls=":", label="95 % of an honest covariance")
        ax.set_yscale("log")
        ax.set_ylabel(f"{part} NEES over {window_m:.0f} m")
        ax.grid(alpha=0.3, which="both")
        ax.legend(loc="upper left", fontsize=7, ncols=2)
    axes[-1, 0].set_xlabel("distance travelled [m]")
    axes[0, 0].set_title(title or "odometry: true error in units of its own covariance")
    return _save(fig, path)
