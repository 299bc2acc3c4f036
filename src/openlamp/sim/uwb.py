"""UWB beacons that robots drop at junctions, and the ranges robots measure to them.

A robot drops a beacon at each junction it passes that has none yet (up to its supply). A range is
measured to every beacon within radio range: in line of sight it is the true distance with a few
centimetres of noise; without line of sight the signal goes around or through rock, so the range
is longer by a positive bias (the outliers a robust back-end must survive), or lost.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from openlamp.core.geometry import FloatArray
from openlamp.core.ranges import OffsetM
from openlamp.core.records import Trajectory
from openlamp.errors import DataError
from openlamp.sim.routes import network_graph
from openlamp.sim.world import World


class UwbConfig(BaseModel):
    """Beacon supply, radio range and range errors."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    beacons_per_robot: int = Field(4, ge=0, le=1000)
    drop_radius_m: float = Field(2.0, gt=0.0, le=1000.0)
    """A robot drops a beacon when it comes this close to a junction without one."""
    min_spacing_m: float = Field(20.0, ge=0.0, le=100_000.0)
    """... and no beacon lies closer than this (a bend or a cluster of junctions needs only one)."""
    radio_range_m: float = Field(40.0, gt=0.0, le=100_000.0)
    antenna_height_m: float = Field(0.3, ge=0.0, le=100.0)
    """Height of a dropped beacon's antenna above the floor."""
    range_noise_m: float = Field(0.05, ge=0.0, le=1000.0)
    nlos_bias_m: tuple[OffsetM, OffsetM] = (0.3, 3.0)
    """Extra length of a non-line-of-sight range."""
    nlos_loss: float = Field(0.5, ge=0.0, le=1.0)
    """Probability that a non-line-of-sight range is not received at all."""


@dataclass(frozen=True)
class Beacon:
    """A dropped beacon: id, who dropped it, when, and where its antenna is."""

    id: str
    robot: str
    stamp: float
    position: FloatArray


@dataclass(frozen=True)
class UwbRange:
    """One range measurement, with the truth of whether the beacon was in line of sight."""

    stamp: float
    beacon_id: str
    range_m: float
    line_of_sight: bool


def drop_beacons(
    world: World, routes: dict[str, Trajectory], config: UwbConfig, taken: set[int] | None = None
) -> list[Beacon]:
    """Return the beacons robots drop at junctions, in time order across robots."""
    if world.floor_z is None:
        raise DataError("beacons are dropped in procedural worlds (with junctions and a floor)")
    junctions, adjacency = network_graph(world)
    used = set() if taken is None else set(taken)
    # Junctions are where three or more corridors meet; bends of a corridor do not count.
    used |= {j for j in range(len(junctions)) if len(adjacency.get(j, ())) < 3}
    used.add(0)  # the gate: everything can be seen from the entrance anyway
    events = []
    for robot, route in routes.items():
        xy = route.positions[:, :2]
        for j, junction in enumerate(junctions):
            close = np.flatnonzero(np.linalg.norm(xy - junction, axis=1) < config.drop_radius_m)
            if close.size:
                events.append((float(route.stamps[close[0]]), robot, j, route.positions[close[0]]))
    beacons: list[Beacon] = []
    supply = dict.fromkeys(routes, config.beacons_per_robot)
    for stamp, robot, j, where in sorted(events, key=lambda e: (e[0], e[1])):
        if j in used or supply[robot] == 0:
            continue
        if any(np.linalg.norm(b.position[:2] - where[:2]) < config.min_spacing_m for b in beacons):
            continue
        used.add(j)
        supply[robot] -= 1
        # It stands a little above the floor, so that the floor's roughness does not hide it.
        z = float(world.floor_z(where[None, :2])[0]) + config.antenna_height_m
        beacons.append(Beacon(f"beacon_{len(beacons)}", robot, stamp, np.array([where[0], where[1], z])))
    return beacons


def measure_ranges(
    world: World,
    stamp: float,
    position: FloatArray,
    beacons: list[Beacon],
    config: UwbConfig,
    rng: np.random.Generator,
) -> list[UwbRange]:
    """Return the ranges a robot at ``position`` measures at ``stamp`` to beacons already dropped."""
    position = np.asarray(position, dtype=float)
    if position.shape != (3,) or not np.all(np.isfinite(position)):
        raise DataError("a UWB antenna position must be a finite 3-vector")
    out = []
    for beacon in beacons:
        if beacon.stamp > stamp:
            continue
        offset = beacon.position - position
        distance = float(np.linalg.norm(offset))
        if distance > config.radio_range_m or distance < 1e-6:
            continue
        clear = world.line_of_sight(position, beacon.position)
        measured = distance + rng.normal(0.0, config.range_noise_m)
        if not clear:
            if rng.random() < config.nlos_loss:
                continue
            measured += rng.uniform(*config.nlos_bias_m)
        out.append(UwbRange(stamp, beacon.id, max(measured, 0.0), clear))
    return out
