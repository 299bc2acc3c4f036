"""Artifacts of the DARPA Subterranean Challenge classes, placed in a world and detected in view.

A detection needs the artifact within range, inside the camera's horizontal field of view, and in
line of sight (no wall between the sensor and the artifact, checked by ray casting). It carries the
artifact's position in the sensor frame with range and bearing noise, sometimes the wrong class,
and there are occasional false detections of things that are not there.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from openlamp.core.geometry import FloatArray, checked_transform
from openlamp.errors import DataError
from openlamp.sim.world import Segment, World, length_weights

log = logging.getLogger(__name__)

CLASSES = ("survivor", "cell_phone", "backpack", "fire_extinguisher", "drill", "gas", "vent")


@dataclass(frozen=True)
class Artifact:
    """A true artifact: an id, its class and its world position."""

    id: str
    cls: str
    position: FloatArray


@dataclass(frozen=True)
class Detection:
    """What the detector reports: a class, a position in the sensor frame, and (truth) which artifact."""

    cls: str
    position_sensor: FloatArray
    truth_id: str | None  # None for a false detection


class DetectorConfig(BaseModel):
    """Range, field of view and error rates of the artifact detector."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_range_m: float = Field(12.0, gt=0.0, le=10_000.0)
    fov_deg: float = Field(120.0, gt=0.0, le=360.0)
    range_noise: float = Field(0.05, ge=0.0, le=10.0)
    """Relative range noise (a share of the range)."""
    bearing_noise_rad: float = Field(0.02, ge=0.0, le=3.15)
    confusion: float = Field(0.05, ge=0.0, le=1.0)
    """Probability that a detection reports a wrong class."""
    false_rate: float = Field(0.01, ge=0.0, le=1000.0)
    """Expected false detections per call (per camera frame)."""


# Draws per artifact before placement near the routes gives up: a corridor a route drives along has
# places within a few metres of it, so only a reach far below the corridors' widths runs out.
_PLACEMENT_ATTEMPTS = 1000


def place_artifacts(
    world: World,
    count: int,
    seed: int,
    height_m: float = 0.3,
    routes: Sequence[FloatArray] | None = None,
    reach_m: float = 6.0,
) -> list[Artifact]:
    """Put ``count`` artifacts near the walls of random corridors (not in the entrance corridor).

    With ``routes`` (each an (N, 2) or wider array of a robot's positions, x and y first), every
    artifact goes into a corridor that a route drives along, within ``reach_m`` of a position of that
    route inside the corridor. Without them (or when no route leaves the entrance corridor) an
    artifact can lie where no robot goes, and no map can place it.
    """
    corridors = [s for s in world.segments if not s.featureless]
    if not corridors or world.floor_z is None:
        raise DataError("artifacts are placed in procedural worlds (with corridors and a floor)")
    rng = np.random.default_rng(seed)
    # Long corridors get more artifacts: spread them per metre, not per corridor.
    lengths = length_weights(corridors)
    driven: list[FloatArray] | None = None
    if routes is not None:
        positions = np.vstack([np.asarray(r, dtype=float).reshape(len(r), -1)[:, :2] for r in routes])
        driven = [_inside(s, positions) for s in corridors]
        used = np.array([len(d) > 0 for d in driven], dtype=float)
        if used.any():
            lengths = lengths * used / float((lengths * used).sum())
        else:  # a mission too short to leave the entrance corridor
            log.warning("no route drives along a corridor: artifacts are placed anywhere in the world")
            driven = None
    out = []
    for i in range(count):
        for _ in range(_PLACEMENT_ATTEMPTS):
            k = int(rng.choice(len(corridors), p=lengths))
            s = corridors[k]
            a, b = np.asarray(s.start), np.asarray(s.end)
            along = a + rng.uniform(0.15, 0.85) * (b - a)
            normal = np.array([-(b - a)[1], (b - a)[0]]) / np.linalg.norm(b - a)
            xy = along + normal * rng.choice([-1.0, 1.0]) * rng.uniform(0.2, 0.35) * s.width_m
            if driven is None or float(np.min(np.hypot(*(driven[k] - xy).T))) <= reach_m:
                break
        else:
            raise DataError(f"found no place within {reach_m} m of a route for artifact {i}")
        z = float(world.floor_z(xy[None])[0]) + height_m
        out.append(Artifact(f"artifact_{i}", CLASSES[int(rng.integers(len(CLASSES)))], np.array([*xy, z])))
    return out


def _inside(corridor: Segment, positions: FloatArray) -> FloatArray:
    """The positions (x, y) that lie inside the corridor's rectangle."""
    a, b = np.asarray(corridor.start, dtype=float), np.asarray(corridor.end, dtype=float)
    length = float(np.linalg.norm(b - a))
    axis = (b - a) / length
    relative = positions - a
    along = relative @ axis
    across = np.abs(relative @ np.array([-axis[1], axis[0]]))
    keep = (along >= 0.0) & (along <= length) & (across <= 0.5 * corridor.width_m)
    return np.asarray(positions[keep], dtype=float)


def detect(
    world: World,
    T_world_sensor: FloatArray,
    artifacts: list[Artifact],
    config: DetectorConfig,
    rng: np.random.Generator,
) -> list[Detection]:
    """Return the detections of one camera frame taken at ``T_world_sensor``."""
    pose = checked_transform(T_world_sensor, "T_world_sensor")
    rot, origin = pose[:3, :3], pose[:3, 3]
    found = []
    for artifact in artifacts:
        local = rot.T @ (artifact.position - origin)
        distance = float(np.linalg.norm(local))
        if distance > config.max_range_m or distance < 1e-6:
            continue
        if abs(np.degrees(np.arctan2(local[1], local[0]))) > config.fov_deg / 2:
            continue
        if not world.line_of_sight(origin, artifact.position):
            continue  # something is in the way
        found.append(
            Detection(_maybe_confused(artifact.cls, config, rng), _noisy(local, config, rng), artifact.id)
        )
    for _ in range(int(rng.poisson(config.false_rate))):
        bearing = np.radians(rng.uniform(-config.fov_deg / 2, config.fov_deg / 2))
        reach = rng.uniform(1.0, config.max_range_m)
        fake = np.array([np.cos(bearing), np.sin(bearing), rng.uniform(-0.2, 0.2)]) * reach
        found.append(Detection(CLASSES[int(rng.integers(len(CLASSES)))], fake, None))
    return found


def _maybe_confused(cls: str, config: DetectorConfig, rng: np.random.Generator) -> str:
    if rng.random() >= config.confusion:
        return cls
    others = [c for c in CLASSES if c != cls]
    return others[int(rng.integers(len(others)))]


def _noisy(local: FloatArray, config: DetectorConfig, rng: np.random.Generator) -> FloatArray:
    distance = float(np.linalg.norm(local))
    direction = local / distance
    tilt = rng.normal(0.0, config.bearing_noise_rad, 2)
    basis = np.linalg.svd(direction[None, :])[2][1:]  # two unit vectors across the line of sight
    direction = direction + tilt @ basis
    direction /= np.linalg.norm(direction)
    return np.asarray(direction * distance * (1.0 + rng.normal(0.0, config.range_noise)), dtype=float)
