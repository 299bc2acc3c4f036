"""What the surfaces hold of a relative pose: the rotation axes a scene leaves loose, and their floor."""

from __future__ import annotations

import numpy as np
import pytest

from openlamp.loop_closure.observability import (
    guess_kept,
    placed_in_source,
    rotation_floor,
    rotation_observability,
    translation_observability,
)


def _tube_in_a_cone(rng: np.random.Generator, radius: float = 2.0, cone_deg: float = 35.0) -> tuple:
    """A round drift along x, seen from its axis by a forward-looking lidar's cone: points and normals."""
    x = rng.uniform(radius / np.tan(np.radians(cone_deg)), 25.0, 4000)
    angle = rng.uniform(-np.pi, np.pi, 4000)
    points = np.c_[x, radius * np.cos(angle), radius * np.sin(angle)]
    normals = -np.c_[np.zeros(4000), np.cos(angle), np.sin(angle)]  # facing the sensor
    return points, normals


def _room(rng: np.random.Generator) -> tuple:
    """A 12 x 8 x 3 m room seen from inside, off its centre: points and normals on its six faces."""
    lows, highs = np.array([-5.0, -3.0, -1.0]), np.array([7.0, 5.0, 2.0])
    points, normals = [], []
    for axis in range(3):
        for side, value in ((1.0, lows[axis]), (-1.0, highs[axis])):
            p = rng.uniform(lows, highs, (800, 3))
            p[:, axis] = value
            n = np.zeros((800, 3))
            n[:, axis] = side
            points.append(p)
            normals.append(n)
    return np.vstack(points), np.vstack(normals)


def test_a_round_drift_seen_along_its_axis_leaves_the_roll_free() -> None:
    points, normals = _tube_in_a_cone(np.random.default_rng(0))
    shares, axes = rotation_observability(points, normals)
    assert shares[0] < 1e-6 and abs(axes[0, 0]) > 0.999  # about x, the view axis: nothing
    # A tilt of a round drift is a shift of it but for the walls' spread in depth: half the variance
    # of x over the mean of its square is what is left of pitch's and yaw's lever arms each.
    x = points[:, 0]
    assert shares[1:] == pytest.approx(np.full(2, x.var() / (2.0 * np.mean(x**2))), rel=0.05)


def test_a_floor_gives_the_roll_back_in_part_and_a_room_holds_every_axis() -> None:
    rng = np.random.default_rng(1)
    points, normals = _tube_in_a_cone(rng)
    floor = np.c_[rng.uniform(2.0, 15.0, 1500), rng.uniform(-1.5, 1.5, 1500), np.full(1500, -1.0)]
    with_floor, _ = rotation_observability(
        np.vstack([points, floor]), np.vstack([normals, [[0, 0, 1]] * 1500])
    )
    assert 1e-3 < with_floor[0] < 0.125  # held by the floor's lateral lever arms, still weakly
    room, _ = rotation_observability(*_room(rng))
    assert room.min() > 0.125  # a 12 x 8 x 3 m room: its long axis the least held, and still at the floor
    assert translation_observability(_room(rng)[1])[0].min() > 0.125


def test_the_floor_grows_about_the_weak_axis_only_as_its_share_falls() -> None:
    axes = np.eye(3)
    floor = np.radians(0.5)
    extra = rotation_floor(np.array([0.0125, 0.4, 0.5875]), axes, 0.125, floor)
    sigmas = np.degrees(np.sqrt(np.diag(extra) + floor**2))
    assert sigmas == pytest.approx([0.5 * np.sqrt(10.0), 0.5, 0.5])
    assert np.allclose(rotation_floor(np.full(3, 1 / 3), axes, 0.125, floor), 0.0)
    assert np.isfinite(rotation_floor(np.array([0.0, 0.5, 0.5]), axes, 0.125, floor)).all()


def test_non_finite_rows_are_left_out_and_nothing_at_all_holds_nothing() -> None:
    points, normals = _tube_in_a_cone(np.random.default_rng(2))
    normals[:10] = np.nan
    shares, _ = rotation_observability(points, normals)
    assert np.isfinite(shares).all()
    assert rotation_observability(np.zeros((0, 3)), np.zeros((0, 3)))[0].tolist() == [0.0, 0.0, 0.0]


def test_the_target_placed_in_the_source_frame_is_the_inverse_transform() -> None:
    T = np.eye(4)
    T[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [1.0, 2.0, 0.5]
    points, normals = np.array([[1.0, 3.0, 0.5]]), np.array([[0.0, 1.0, 0.0]])
    in_source, turned = placed_in_source(points, normals, T)
    assert in_source == pytest.approx(np.array([[1.0, 0.0, 0.0]]))
    assert turned == pytest.approx(np.array([[1.0, 0.0, 0.0]]))


def test_a_kept_guess_leaves_only_what_is_left_of_the_registrations_information() -> None:
    covariance = np.diag(np.radians([1.0, 0.5, 0.5]) ** 2)
    axes = np.eye(3)
    assert np.allclose(guess_kept(covariance, axes, np.zeros(3)), 0.0)
    total = covariance + guess_kept(covariance, axes, np.array([0.9, 0.0, 0.0]))
    assert np.degrees(np.sqrt(np.diag(total))) == pytest.approx([10.0, 0.5, 0.5])  # 1 / (1 - 0.9)
    fully = covariance + guess_kept(covariance, axes, np.array([1.0, 0.0, 0.0]))
    assert np.degrees(np.sqrt(fully[0, 0])) == pytest.approx(100.0)  # capped: never infinite


def _wall_ahead(rng: np.random.Generator) -> tuple:
    """A 1.5 m wide, 1 m high patch of wall 2 m ahead of the sensor, 1.5 m above it: points, normals."""
    points = np.c_[np.full(3000, 2.0), rng.uniform(-0.75, 0.75, 3000), rng.uniform(1.0, 2.0, 3000)]
    return points, np.tile([-1.0, 0.0, 0.0], (3000, 1))


def test_a_small_patch_ahead_holds_a_tilt_little_though_its_lever_arms_are_long() -> None:
    # Tilting the sensor about y moves the patch along x as a shift would, 1.5 m above the axis: what
    # tells the two apart is the patch's own height, 1 m, not its distance (a Mid-70's false
    # closure in a simulated mine: 0.38 of the lever arms about pitch, 0.09 with the shift solved out).
    points, normals = _wall_ahead(np.random.default_rng(3))
    shares, axes = rotation_observability(points, normals)
    z = points[:, 2]
    about_sensor = np.mean(z**2) / np.mean(z**2 + points[:, 1] ** 2)  # pitch's share, shift held fixed
    assert about_sensor > 0.6
    pitch = int(np.argmax(np.abs(axes[1])))
    assert shares[pitch] == pytest.approx(z.var() / np.mean(z**2 + points[:, 1] ** 2), rel=0.05)
    assert shares[pitch] < 0.125 < about_sensor
