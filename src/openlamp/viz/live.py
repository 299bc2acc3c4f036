"""Live view in rerun: the base station's trajectories, loop closures, artifacts and map, over mission time.

``LiveView`` is a ``replay_mission`` base listener: after every base step it logs what changed,
on two timelines: ``mission_time`` (seconds since the first step) and ``stamp`` (the message
stamps). ``view_run`` logs a finished run folder from its files, as static data (no timeline).
rerun is an optional extra (``pip install 'openlamp[viz]'``) and is imported only in here, inside
the functions that need it, so that ``import openlamp`` never pays for it.

Entities (one per kind, so the viewer's tree toggles them):

- ``world/robots/<robot>/trajectory``: the pose nodes' current estimates as one line strip;
- ``world/robots/<robot>/position``: its latest node, labelled with the robot's name;
- ``world/robots/<robot>/now``, ``.../now/heading`` and ``.../trail``: live only (``lamp base --view``),
  where the robot is now by its pose messages (placed in the base's frame), a 1 m arrow along its
  heading, and the line of its last ``TRAIL_POSES`` such places;
- ``world/loop_closures/accepted`` and ``.../rejected``: one two-point strip per closure;
- ``world/artifacts``: one labelled point per reported artifact (class, id, sigma);
- ``world/map``: the voxel map, one point per voxel, coloured by the robot that owns it.

Robots are coloured in matplotlib's tab10 order, as in the report figures.
"""

from __future__ import annotations

import csv
import json
import math
import os
import sys
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType, TracebackType
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.errors import OpenLampError

if TYPE_CHECKING:
    from openlamp.nodes.base_station import BaseOutput, BaseStationLamp

Sink = Literal["spawn", "save", "connect"]
SINKS: tuple[Sink, ...] = ("spawn", "save", "connect")
TIMELINE = "mission_time"
"""Seconds since the mission started (a duration); the ``stamp`` timeline holds the stamps themselves."""
STAMP_TIMELINE = "stamp"

# matplotlib's tab10, as RGB: the report figures colour robot i with tab10(i % 10).
TAB10 = np.array(
    [
        (31, 119, 180),
        (255, 127, 14),
        (44, 160, 44),
        (214, 39, 40),
        (148, 103, 189),
        (140, 86, 75),
        (227, 119, 194),
        (127, 127, 127),
        (188, 189, 34),
        (23, 190, 207),
    ],
    dtype=np.uint8,
)
# The report draws accepted closures black, which vanishes on rerun's dark background.
ACCEPTED = (0, 230, 118)
REJECTED = (255, 45, 45)
ARTIFACT = (255, 215, 0)
TRAIL_POSES = 600
"""The robot poses a live trail keeps: a minute of poses at 10 Hz."""


def require_rerun() -> ModuleType:
    """Import rerun, or raise an OpenLampError that says how to install it."""
    try:
        import rerun
    except ImportError:
        raise OpenLampError(
            "the live view needs rerun, which is not installed: pip install 'openlamp[viz]'"
        ) from None
    module: ModuleType = rerun  # typed here: without rerun installed mypy sees Any
    return module


def has_display() -> bool:
    """Whether a viewer window can open here (an X or Wayland display on Linux; always elsewhere)."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def default_sink(save: Path | None, fallback: Path) -> tuple[Sink, Path | None]:
    """Choose where a CLI view goes: ``save`` if given, else a viewer, else ``fallback`` without a display."""
    if save is not None:
        return "save", save
    if has_display():
        return "spawn", None
    return "save", fallback


def robot_colour(index: int) -> tuple[int, int, int]:
    """The tab10 colour of the robot with this index (the report figures' colour)."""
    r, g, b = TAB10[index % len(TAB10)]
    return int(r), int(g), int(b)


class LiveView:
    """A rerun recording of one mission; call it as a ``replay_mission`` base listener.

    What it logs after each base step, and why it is throttled:

    - trajectories and robot positions when nodes arrived or a solve moved them;
    - loop closures when a new one was recorded or a solve changed poses or verdicts;
    - artifacts after every solve (the fused estimates only change then, and computing them costs a
      graph copy);
    - the whole map after every solve and otherwise at most every ``map_period_s`` of mission time,
      subsampled to ``max_map_points``: re-sending a large map every second would flood the viewer.

    ``close`` logs whatever the last step left unsent and flushes the recording.
    """

    def __init__(
        self,
        sink: Sink = "spawn",
        path: str | Path | None = None,
        url: str | None = None,
        *,
        map_period_s: float = 10.0,
        max_map_points: int = 500_000,
        start_s: float | None = None,
        application_id: str = "openlamp",
    ) -> None:
        """Start a recording: spawn a viewer, save to ``path`` (.rrd), or connect to ``url`` (gRPC).

        ``start_s`` is the stamp where mission time 0 is (default: the first step's stamp).
        """
        if sink not in SINKS:
            raise OpenLampError(f"bad live-view sink {sink!r}: use one of {', '.join(SINKS)}")
        if sink == "save" and path is None:
            raise OpenLampError("the live view needs a file to save to")
        if map_period_s <= 0 or max_map_points < 1:
            raise OpenLampError("the live view needs map_period_s > 0 and max_map_points >= 1")
        rr = require_rerun()
        self._rr = rr
        self.map_period_s = map_period_s
        self.max_map_points = max_map_points
        self.path = None if path is None else Path(path)
        self.recording: Any = rr.RecordingStream(application_id)
        if sink == "spawn":
            self.recording.spawn()
        elif sink == "save":
            assert self.path is not None
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.recording.save(self.path)
        else:
            self.recording.connect_grpc(url)
        self.recording.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._colours: dict[str, int] = {}
        self._base: BaseStationLamp | None = None
        self._stamp = 0.0
        self._start = start_s
        self._closures_sent = -1
        self._map_sent_at = -math.inf
        self._map_state: tuple[int, int, int] | None = None
        self._artifacts_stale = False
        self._closed = False
        self._trails: dict[str, deque[FloatArray]] = {}

    # ------------------------------------------------------------ listener
    def __call__(self, stamp: float, base: BaseStationLamp, out: BaseOutput) -> None:
        """Log what one base step changed, at ``stamp`` (on the mission_time and stamp timelines)."""
        self._base = base
        self._set_time(stamp)
        self._assign_colours(base)
        moved = out.solved or bool(out.moved)
        if out.merged_nodes or moved:
            for name in base.robots():
                _, poses = base.trajectory(name)
                self.log_trajectory(name, poses[:, :3, 3])
        if moved or len(base.closures) != self._closures_sent:
            self._log_base_closures(base)
        if out.solved:
            self._log_base_artifacts(base)
        elif out.merged_nodes:
            self._artifacts_stale = True  # new sightings wait for the next solve (or close)
        state = _map_state(base)
        due = stamp - self._map_sent_at >= self.map_period_s
        if state != self._map_state and (out.solved or due):
            self._log_base_map(base, state)

    def close(self) -> None:
        """Log what the last step left unsent (map, artifacts), then flush and end the recording."""
        if self._closed:
            return
        self._closed = True
        base = self._base
        if base is not None:
            self._set_time(self._stamp)
            state = _map_state(base)
            if state != self._map_state:
                self._log_base_map(base, state)
            if self._artifacts_stale:
                self._log_base_artifacts(base)
        self.recording.flush()
        self.recording.disconnect()

    def __enter__(self) -> LiveView:
        """Use the view as a context manager that closes it."""
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        """Close the recording, also after an error (what was logged so far stays viewable)."""
        self.close()

    # ------------------------------------------------------------- logging
    def colour_of(self, robot: str) -> tuple[int, int, int]:
        """The colour of a robot: tab10 in the order robots were first seen."""
        return robot_colour(self._colours.setdefault(robot, len(self._colours)))

    def log_trajectory(self, robot: str, positions: FloatArray) -> None:
        """Log one robot's path as a line strip and its last position as a labelled point."""
        rr = self._rr
        where = f"world/robots/{rr.escape_entity_path_part(robot)}"
        xyz = np.asarray(positions, dtype=np.float32).reshape(-1, 3)
        colour = self.colour_of(robot)
        self.recording.log(f"{where}/trajectory", rr.LineStrips3D([xyz], colors=[colour], radii=[0.06]))
        if len(xyz):
            self.recording.log(
                f"{where}/position", rr.Points3D(xyz[-1:], colors=[colour], radii=[0.35], labels=[robot])
            )

    def log_closures(
        self,
        accepted: Sequence[tuple[FloatArray, FloatArray]],
        rejected: Sequence[tuple[FloatArray, FloatArray]],
    ) -> None:
        """Log accepted (green) and rejected (red) loop closures as segments; an empty list clears them."""
        rr = self._rr
        for name, pairs, colour in (("accepted", accepted, ACCEPTED), ("rejected", rejected, REJECTED)):
            strips = [np.array([a, b], dtype=np.float32).reshape(2, 3) for a, b in pairs]
            self.recording.log(
                f"world/loop_closures/{name}", rr.LineStrips3D(strips, colors=[colour], radii=[0.04])
            )

    def log_artifacts(
        self, ids: Sequence[str], labels: Sequence[str], xyz: FloatArray, sigmas: FloatArray
    ) -> None:
        """Log artifacts as points labelled with class, id and sigma."""
        rr = self._rr
        positions = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
        text = [
            f"{label} {id_} ±{sigma:.2f} m" for id_, label, sigma in zip(ids, labels, sigmas, strict=True)
        ]
        self.recording.log(
            "world/artifacts", rr.Points3D(positions, colors=[ARTIFACT], radii=[0.4], labels=text)
        )

    def log_map(self, xyz: FloatArray, owner: np.ndarray, robots: Sequence[str], radius: float = 0.1) -> int:
        """Log the map coloured by owner robot (``robots[owner]``), subsampled; return the points sent."""
        points = np.asarray(xyz, dtype=np.float32).reshape(-1, 3)
        owners = np.asarray(owner, dtype=np.int64).reshape(-1)
        # A regular stride keeps the subsample spread over the whole map, and the same from send to send.
        stride = max(1, math.ceil(len(points) / self.max_map_points))
        points, owners = points[::stride], owners[::stride]
        lut = np.array([self.colour_of(r) for r in robots] or [robot_colour(0)], dtype=np.uint8)
        colours = lut[np.clip(owners, 0, len(lut) - 1)]
        self.recording.log("world/map", self._rr.Points3D(points, colors=colours, radii=[radius]))
        return len(points)

    def log_robot_pose(self, robot: str, stamp: float, T_base: FloatArray) -> None:
        """Log where a robot is now (its live pose, in the base's frame): a labelled point, a 1 m arrow
        along its heading and its trail of recent such places, at ``stamp``."""
        rr = self._rr
        T = np.asarray(T_base, dtype=float)
        trail = self._trails.setdefault(robot, deque(maxlen=TRAIL_POSES))
        trail.append(T[:3, 3].copy())
        self._set_time(stamp)
        where = f"world/robots/{rr.escape_entity_path_part(robot)}"
        colour, points = self.colour_of(robot), np.array(trail, dtype=np.float32)
        now = rr.Points3D(points[-1:], colors=[colour], radii=[0.5], labels=[f"{robot} (now)"])
        self.recording.log(f"{where}/now", now)
        heading = T[:3, 0].astype(np.float32)[None]
        self.recording.log(
            f"{where}/now/heading", rr.Arrows3D(origins=points[-1:], vectors=heading, colors=[colour])
        )
        self.recording.log(f"{where}/trail", rr.LineStrips3D([points], colors=[colour], radii=[0.03]))

    # ------------------------------------------------------- base station
    def _set_time(self, stamp: float) -> None:
        # Bag stamps are often Unix times: a duration from the start reads better in the viewer.
        if self._start is None:
            self._start = stamp
        self._stamp = stamp
        self.recording.set_time(TIMELINE, duration=stamp - self._start)
        self.recording.set_time(STAMP_TIMELINE, timestamp=stamp)

    def _assign_colours(self, base: BaseStationLamp) -> None:
        # The report colours robot i of the map's robot list with tab10(i): assign those first.
        for name in [*base.map.robots, *base.robots()]:
            self.colour_of(name)

    def _log_base_closures(self, base: BaseStationLamp) -> None:
        accepted: list[tuple[FloatArray, FloatArray]] = []
        rejected: list[tuple[FloatArray, FloatArray]] = []
        for record in base.closures:
            a, b = base.pose_or_none(record.key), base.pose_or_none(record.other_key)
            if a is not None and b is not None:
                (accepted if record.accepted else rejected).append((a[:3, 3], b[:3, 3]))
        self.log_closures(accepted, rejected)
        self._closures_sent = len(base.closures)

    def _log_base_artifacts(self, base: BaseStationLamp) -> None:
        found = base.artifacts()
        xyz = np.array([a.position for a in found], dtype=float).reshape(-1, 3)
        self.log_artifacts(
            [a.id for a in found], [a.label for a in found], xyz, np.array([a.sigma_m for a in found])
        )
        self._artifacts_stale = False

    def _log_base_map(self, base: BaseStationLamp, state: tuple[int, int, int]) -> None:
        xyz, owner, robots = base.map.points()
        self.log_map(xyz, owner, robots, radius=base.map.config.voxel_m / 2)
        self._map_sent_at, self._map_state = self._stamp, state


def _map_state(base: BaseStationLamp) -> tuple[int, int, int]:
    """Inserted, removed and re-rendered nodes so far: the map changed when this did."""
    counters = base.map.counters
    return counters.inserted, counters.removed, counters.rendered


# ---------------------------------------------------------------------------------------------------
# A finished run folder.


def view_run(
    folder: str | Path,
    sink: Sink = "spawn",
    path: str | Path | None = None,
    url: str | None = None,
    *,
    max_map_points: int = 2_000_000,
) -> dict[str, int]:
    """Log a finished ``lamp run`` folder (map, trajectories, closures, artifacts); return what was logged."""
    from openlamp.io.pointcloud import read_ply
    from openlamp.io.trajectory import read_tum

    folder = Path(folder)
    if not folder.is_dir():
        raise OpenLampError(f"{folder}: no such run folder")
    tums = sorted((folder / "trajectories").glob("*.tum"))
    map_file, artifact_file = folder / "map.ply", folder / "artifacts.csv"
    if not tums and not map_file.is_file():
        raise OpenLampError(f"{folder}: not a lamp run folder (no map.ply and no trajectories/*.tum)")
    # Every file is read before the recording starts, so a bad file opens no viewer and writes no .rrd.
    robots = _robot_order(folder, [p.stem for p in tums])
    paths = {tum.stem: read_tum(tum).positions for tum in tums}
    cloud = read_ply(map_file) if map_file.is_file() else None
    artifacts = _artifacts(artifact_file) if artifact_file.is_file() else None
    accepted, rejected = _closure_segments(folder)
    counts = {
        "trajectories": len(paths),
        "trajectory_poses": sum(len(p) for p in paths.values()),
        "map_points": 0,
        "artifacts": 0 if artifacts is None else len(artifacts[0]),
        "accepted_closures": len(accepted),
        "rejected_closures": len(rejected),
    }
    with LiveView(sink, path, url, max_map_points=max_map_points) as view:
        for name in robots:
            view.colour_of(name)
        for name, positions in paths.items():
            view.log_trajectory(name, positions)
        if cloud is not None:
            xyz = np.stack([np.asarray(cloud[k], dtype=float) for k in ("x", "y", "z")], axis=1)
            owner = np.asarray(cloud.get("robot", np.zeros(len(xyz))), dtype=np.int64)
            counts["map_points"] = view.log_map(xyz, owner, robots)
        if artifacts is not None:
            view.log_artifacts(*artifacts)
        if accepted or rejected:
            view.log_closures(accepted, rejected)
    return counts


def _artifacts(table: Path) -> tuple[list[str], list[str], FloatArray, FloatArray]:
    """Ids, classes, positions and sigmas of artifacts.csv."""
    from openlamp.io.artifacts import read_artifacts

    rows = read_artifacts(table)
    xyz = np.array([r[2] for r in rows], dtype=float).reshape(-1, 3)
    sigmas = np.array([r[3] for r in rows], dtype=float)
    return [r[0] for r in rows], [r[1] for r in rows], xyz, sigmas


def _robot_order(folder: Path, names: list[str]) -> list[str]:
    """Robots in the order of summary.json (the map's robot column indexes it), else the TUM names sorted."""
    try:
        listed = list(json.loads((folder / "summary.json").read_text())["robots"])
    except (OSError, ValueError, KeyError, TypeError):
        return names
    return [*listed, *(n for n in names if n not in listed)]


def _csv_rows(path: Path, needed: tuple[str, ...]) -> list[dict[str, str]]:
    """The rows of a CSV file whose header has every column of ``needed``; a short row is an error."""
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        missing = [c for c in needed if c not in (reader.fieldnames or [])]
        if missing:
            raise OpenLampError(f"{path}: no column {', '.join(missing)}")
        rows = list(reader)
    for number, row in enumerate(rows, start=2):
        if any(row[c] is None for c in needed):  # DictReader fills the columns a short row lacks with None
            raise OpenLampError(f"{path}:{number}: the row has fewer columns than the header")
    return rows


def _closure_segments(
    folder: Path,
) -> tuple[list[tuple[FloatArray, FloatArray]], list[tuple[FloatArray, FloatArray]]]:
    """Accepted and rejected closures of loop_closures.csv at the poses of pose_graph.g2o."""
    # The CSV names nodes by key and only the g2o file has every node's pose; without it, no closures.
    table, graph_file = folder / "loop_closures.csv", folder / "pose_graph.g2o"
    if not (table.is_file() and graph_file.is_file()):
        return [], []
    from openlamp.core.geometry import translation_of
    from openlamp.core.keys import parse_key
    from openlamp.errors import KeyFormatError
    from openlamp.io.g2o import read_g2o

    graph = read_g2o(graph_file)
    where = {
        n.key: translation_of(n.estimate) for n in graph.nodes() if not isinstance(n.estimate, np.ndarray)
    }
    accepted: list[tuple[FloatArray, FloatArray]] = []
    rejected: list[tuple[FloatArray, FloatArray]] = []
    for row in _csv_rows(table, ("from", "to", "accepted")):
        try:
            a, b = parse_key(row["from"]), parse_key(row["to"])
        except KeyFormatError as err:
            raise OpenLampError(f"{table}: {err}") from None
        if a in where and b in where:
            (accepted if row["accepted"].strip().lower() == "true" else rejected).append((where[a], where[b]))
    return accepted, rejected
