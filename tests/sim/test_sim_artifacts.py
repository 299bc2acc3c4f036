"""Artifacts: placed inside the tunnels, detected only in range, in view and in line of sight."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from openlamp.errors import DataError
from openlamp.sim.artifact_placement import CLASSES, Artifact, DetectorConfig, detect, place_artifacts
from openlamp.sim.world import TunnelConfig, World, procedural_tunnels

EXACT = DetectorConfig(range_noise=0.0, bearing_noise_rad=0.0, confusion=0.0, false_rate=0.0)


def corridor() -> World:
    box = trimesh.creation.box(extents=[60.0, 4.0, 3.0])
    box.apply_translation([0.0, 0.0, 1.5])
    box.invert()
    return World(box)


def at(x: float, y: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    pose = np.eye(4)
    pose[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    pose[:3, 3] = [x, y, 1.0]
    return pose


def test_an_artifact_ahead_in_range_is_detected_where_it_is() -> None:
    ahead = Artifact("a", "backpack", np.array([8.0, 0.5, 0.3]))
    (found,) = detect(corridor(), at(0.0), [ahead], EXACT, np.random.default_rng(0))
    assert found.cls == "backpack" and found.truth_id == "a"
    np.testing.assert_allclose(found.position_sensor, [8.0, 0.5, -0.7], atol=1e-9)


def test_an_artifact_behind_a_wall_out_of_range_or_behind_the_camera_is_not_detected() -> None:
    behind_wall = Artifact("w", "drill", np.array([5.0, 3.0, 1.0]))  # beyond the wall at y = 2
    too_far = Artifact("f", "drill", np.array([20.0, 0.0, 1.0]))
    behind = Artifact("b", "drill", np.array([-5.0, 0.0, 1.0]))
    found = detect(corridor(), at(0.0), [behind_wall, too_far, behind], EXACT, np.random.default_rng(0))
    assert found == []
    # Turned around, the robot sees the one behind it.
    turned = detect(corridor(), at(0.0, yaw=np.pi), [behind], EXACT, np.random.default_rng(0))
    assert [d.truth_id for d in turned] == ["b"]


def test_detection_noise_confusion_and_false_detections_have_the_configured_rates() -> None:
    ahead = Artifact("a", "survivor", np.array([10.0, 0.0, 1.0]))
    config = DetectorConfig(range_noise=0.05, confusion=0.2, false_rate=0.5)
    rng = np.random.default_rng(1)
    frames = [detect(corridor(), at(0.0), [ahead], config, rng) for _ in range(2000)]
    true = [d for f in frames for d in f if d.truth_id == "a"]
    false = [d for f in frames for d in f if d.truth_id is None]
    ranges = np.array([np.linalg.norm(d.position_sensor) for d in true])
    assert len(true) == 2000
    assert np.std(ranges) == pytest.approx(0.5, rel=0.1)
    assert np.mean([d.cls != "survivor" for d in true]) == pytest.approx(0.2, abs=0.03)
    assert len(false) / 2000 == pytest.approx(0.5, abs=0.05)


def test_placed_artifacts_lie_inside_the_tunnels_and_are_reproducible() -> None:
    world = procedural_tunnels(TunnelConfig(resolution_m=2.0), seed=6)
    artifacts = place_artifacts(world, 20, seed=6)
    assert [a.position.tolist() for a in artifacts] == [
        a.position.tolist() for a in place_artifacts(world, 20, seed=6)
    ]
    assert {a.cls for a in artifacts} <= set(CLASSES)
    points = np.array([a.position for a in artifacts])
    up = world.raycast(points, np.tile([0.0, 0.0, 1.0], (20, 1)), 20.0)
    down = world.raycast(points, np.tile([0.0, 0.0, -1.0], (20, 1)), 20.0)
    assert np.isfinite(up).all() and np.isfinite(down).all()


def test_artifacts_need_a_procedural_world_and_detection_a_finite_pose() -> None:
    with pytest.raises(DataError, match="procedural worlds"):
        place_artifacts(corridor(), 3, seed=0)
    with pytest.raises(DataError, match="finite 4x4"):
        detect(corridor(), np.full((4, 4), np.nan), [], EXACT, np.random.default_rng(0))


def test_artifacts_near_routes_lie_in_a_driven_corridor_within_reach_of_the_route() -> None:
    world = procedural_tunnels(TunnelConfig(resolution_m=2.0), seed=6)
    corridor_driven = max((s for s in world.segments if not s.featureless), key=lambda s: s.width_m)
    a, b = np.asarray(corridor_driven.start), np.asarray(corridor_driven.end)
    route = a + np.linspace(0.0, 1.0, 200)[:, None] * (b - a)  # along the corridor's centre line
    near = place_artifacts(world, 12, seed=6, routes=[route], reach_m=4.0)
    anywhere = place_artifacts(world, 12, seed=6)
    gaps = [float(np.min(np.linalg.norm(route - art.position[:2], axis=1))) for art in near]
    assert max(gaps) <= 4.0
    # Only the driven corridor holds them (within its half-width of its centre line) ...
    axis = (b - a) / np.linalg.norm(b - a)
    across = [abs(float((art.position[:2] - a) @ np.array([-axis[1], axis[0]]))) for art in near]
    assert max(across) <= 0.5 * corridor_driven.width_m
    # ... where, placed anywhere, most would be far from it.
    far = [float(np.min(np.linalg.norm(route - art.position[:2], axis=1))) > 4.0 for art in anywhere]
    assert sum(far) >= 6
    assert [x.position.tolist() for x in near] == [
        x.position.tolist() for x in place_artifacts(world, 12, seed=6, routes=[route], reach_m=4.0)
    ]


def test_a_route_along_no_corridor_places_artifacts_anywhere_and_says_so(
    caplog: pytest.LogCaptureFixture,
) -> None:
    world = procedural_tunnels(TunnelConfig(resolution_m=2.0), seed=6)
    outside = np.array([[1e4, 1e4], [1e4 + 1.0, 1e4]])
    with caplog.at_level("WARNING", logger="openlamp.sim.artifact_placement"):
        placed = place_artifacts(world, 3, seed=0, routes=[outside])
    assert "no route drives along a corridor" in caplog.text
    assert [a.position.tolist() for a in placed] == [
        a.position.tolist() for a in place_artifacts(world, 3, seed=0)
    ]
