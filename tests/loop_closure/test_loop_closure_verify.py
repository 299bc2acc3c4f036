"""GICP verification on the real scan pair and on simulated corridor scans."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from openlamp.errors import DataError
from openlamp.frontend.scan_filter import filter_scan
from openlamp.io.pointcloud import read_ply, xyz
from openlamp.loop_closure.verify import GicpConfig, PreparedScan, prepare_scan, verify
from openlamp.sim.lidar import LidarConfig, simulate_scan
from openlamp.sim.world import TunnelConfig, World, procedural_tunnels


def _angle_deg(T: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3]) - 1) / 2, -1.0, 1.0))))


@pytest.fixture(scope="module")
def real_pair(shared_data: Path) -> tuple[PreparedScan, PreparedScan, np.ndarray]:
    scans = shared_data / "scans"
    target = prepare_scan(xyz(read_ply(scans / "target.ply")))
    source = prepare_scan(xyz(read_ply(scans / "source.ply")))
    return target, source, np.loadtxt(scans / "T_target_source.txt")


def test_the_real_pair_is_accepted_and_lands_near_small_gicps_own_estimate(real_pair) -> None:
    target, source, reference = real_pair
    for offset in ([0.0, 0.0, 0.0], [0.8, -0.4, 0.1]):
        guess = reference.copy()
        guess[:3, 3] += offset
        result = verify(target, source, guess)
        assert result.accepted, result.reason
        # The real mine scans hold every direction: the base's refusal of degenerate scenes
        # registers them all the same.
        refusing = verify(target, source, guess, refuse_sigma_m=0.5)
        np.testing.assert_array_equal(refusing.T_target_source, result.T_target_source)
        # Nor does any direction lie free, so GICP's result is kept as it is.
        unkept = verify(target, source, guess, GicpConfig(slide_m=None))
        np.testing.assert_array_equal(unkept.T_target_source, result.T_target_source)
        error = np.linalg.inv(reference) @ result.T_target_source
        assert np.linalg.norm(error[:3, 3]) < 0.01
        assert _angle_deg(error) < 0.2
        assert result.inlier_ratio > 0.7
        sigmas = np.sqrt(np.diag(result.covariance))
        assert np.all(sigmas[3:] >= 0.02 - 1e-9) and np.all(sigmas[:3] >= np.radians(0.2) - 1e-9)


@pytest.mark.parametrize("offset", [[8.0, 0.0, 0.0], [0.0, 5.0, 0.0], [0.0, 0.0, 2.0]])
def test_a_wrong_guess_is_rejected_with_a_reason(real_pair, offset) -> None:
    target, source, reference = real_pair
    wrong = np.eye(4)
    wrong[:3, 3] = offset
    result = verify(target, source, reference @ wrong)
    assert not result.accepted
    assert result.reason != "accepted"


def test_the_correction_limit_rejects_a_registration_that_moved_too_far(real_pair) -> None:
    target, source, reference = real_pair
    guess = reference.copy()
    guess[:3, 3] += [0.8, 0.0, 0.0]
    result = verify(target, source, guess, GicpConfig(max_correction_m=0.3))
    assert not result.accepted and "from the guess" in result.reason


def _corridor_scan(x: float) -> np.ndarray:
    box = trimesh.creation.box(extents=[300.0, 4.0, 3.0])
    box.apply_translation([0.0, 0.0, 1.5])
    box.invert()
    pose = np.eye(4)
    pose[:3, 3] = [x, 0.3, 1.2]
    config = LidarConfig(azimuth_resolution_deg=0.4, range_noise_m=0.005, dropout=0.0, max_range_m=30.0)
    return simulate_scan(World(box), pose, config, np.random.default_rng(int(x * 10))).points


def test_a_featureless_corridor_leaves_the_axis_along_it_uncertain() -> None:
    target, source = prepare_scan(_corridor_scan(0.0)), prepare_scan(_corridor_scan(1.0))
    guess = np.eye(4)
    guess[0, 3] = 1.0
    result = verify(target, source, guess)
    sigma = np.sqrt(np.diag(result.covariance))
    # Translation along the corridor (x) is unobservable in a box; across it (y) and z are not.
    assert sigma[3] > 20 * sigma[4]
    assert sigma[3] > 20 * sigma[5]


def test_bad_scans_are_clear_errors_or_rejections() -> None:
    with pytest.raises(DataError, match="shape"):
        prepare_scan(np.zeros(10))
    with pytest.raises(DataError, match="finite points"):
        prepare_scan(np.full((100, 3), np.nan))
    tiny = prepare_scan(np.random.default_rng(0).normal(size=(50, 3)))
    result = verify(tiny, tiny, np.eye(4))
    assert not result.accepted and result.reason == "too few points"
    with pytest.raises(DataError):
        verify(tiny, tiny, np.full((4, 4), np.nan))


def test_a_corridor_pair_can_be_refused_without_registering_it() -> None:
    target, source = prepare_scan(_corridor_scan(0.0)), prepare_scan(_corridor_scan(1.0))
    guess = np.eye(4)
    guess[0, 3] = 1.0
    registered = verify(target, source, guess)
    along = float(np.sqrt(registered.covariance[3, 3]))
    refused = verify(target, source, guess, refuse_sigma_m=0.5)
    assert not refused.accepted and refused.iterations == 0 and "not registered" in refused.reason
    assert refused.degenerate and not registered.degenerate
    assert along >= 0.5  # the registration would have been as free along the corridor
    kept = verify(target, source, guess, refuse_sigma_m=2 * along)  # below the bar: registered
    assert kept.iterations > 0 and kept.accepted == registered.accepted


def test_along_a_free_corridor_the_guess_is_kept_where_gicp_slides_onto_itself() -> None:
    # The nodes are truly 1 m apart along a corridor whose ends lie beyond the lidar's range.
    target, source = prepare_scan(_corridor_scan(0.0)), prepare_scan(_corridor_scan(1.0))
    guess = np.eye(4)
    guess[:3, 3] = [1.4, 0.15, 0.0]  # 0.4 m off along the corridor, 0.15 m across it
    slid = verify(target, source, guess, GicpConfig(slide_m=None))
    # Unchecked, GICP lays the range-limited scene onto itself: a perfect fit at zero offset.
    assert slid.accepted and abs(slid.T_target_source[0, 3]) < 0.05 and slid.rms_m < 0.03
    kept = verify(target, source, guess)
    assert kept.accepted, kept.reason
    x, y, z = kept.T_target_source[:3, 3]
    assert abs(x - 1.4) < 0.01  # the guess's, where the truth is 1.0 m: the scans cannot tell
    assert abs(y) < 0.02 and abs(z) < 0.02  # across the corridor the surfaces still decide
    np.testing.assert_allclose(kept.covariance, slid.covariance, atol=1e-3 * slid.covariance.max())


def test_where_gicp_finds_the_offset_along_a_smooth_corridor_it_is_kept() -> None:
    # The procedural world's featureless entrance: smooth walls, but its ends lie within the 60 m
    # crop, so GICP finds the offset along it although its share of normals makes it look free.
    world = procedural_tunnels(TunnelConfig(), 1)
    corridor = next(s for s in world.segments if s.featureless)
    start, end = np.asarray(corridor.start), np.asarray(corridor.end)
    along = (end - start) / np.linalg.norm(end - start)

    def pose(distance: float) -> np.ndarray:
        out = np.eye(4)
        out[:2, :2] = [[along[0], -along[1]], [along[1], along[0]]]
        out[:2, 3] = start + distance * along
        out[2, 3] = 1.0
        return out

    target_pose, source_pose = pose(40.0), pose(41.2)
    scans = [
        prepare_scan(filter_scan(simulate_scan(world, p, LidarConfig(), np.random.default_rng(i)).points))
        for i, p in enumerate((target_pose, source_pose))
    ]
    true = np.linalg.inv(target_pose) @ source_pose
    guess = true.copy()
    guess[:3, 3] += [0.5, 0.1, 0.0]
    result = verify(*scans, guess)
    assert result.accepted, result.reason
    assert np.sqrt(result.covariance[3, 3]) > 2.0  # stretched along the corridor all the same
    assert np.linalg.norm(result.T_target_source[:3, 3] - true[:3, 3]) < 0.05
    unchecked = verify(*scans, guess, GicpConfig(slide_m=None))
    np.testing.assert_array_equal(unchecked.T_target_source, result.T_target_source)
