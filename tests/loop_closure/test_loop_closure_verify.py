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
        refusing = verify(target, source, guess, max_closure_sigma_m=0.5)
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
def test_a_guess_far_off_is_refused_by_the_fine_fit_and_found_by_the_coarse_one(real_pair, offset) -> None:
    target, source, reference = real_pair
    wrong = np.eye(4)
    wrong[:3, 3] = offset
    fine_only = verify(target, source, reference @ wrong, GicpConfig(coarse_correspondence_m=None))
    assert not fine_only.accepted and fine_only.reason != "accepted"
    # The coarse registration brings the guess within the fine one's reach: near the true fit
    # (from 5 and 8 m off, 1.8 cm and 1 deg from it, within two sigma of the closure's floor).
    result = verify(target, source, reference @ wrong)
    assert result.accepted, result.reason
    error = np.linalg.inv(reference) @ result.T_target_source
    assert np.linalg.norm(error[:3, 3]) < 0.05 and _angle_deg(error) < 1.5


def test_a_guess_turned_round_finds_no_fit(real_pair) -> None:
    target, source, reference = real_pair
    turned = reference @ np.diag([-1.0, -1.0, 1.0, 1.0])
    turned[:3, 3] += [2.0, -1.0, 0.0]
    result = verify(target, source, turned)
    assert not result.accepted and result.reason != "accepted"


def test_the_correction_limit_rejects_a_registration_that_moved_too_far(real_pair) -> None:
    target, source, reference = real_pair
    guess = reference.copy()
    guess[:3, 3] += [0.8, 0.0, 0.0]
    result = verify(target, source, guess, GicpConfig(max_correction_m=0.3))
    assert not result.accepted and "from the guess" in result.reason


def _corridor_scan(x: float, pillars_every_m: float | None = None) -> np.ndarray:
    """A scan in a smooth box corridor, lined with pillars every ``pillars_every_m`` when given."""
    box = trimesh.creation.box(extents=[300.0, 4.0, 3.0])
    box.apply_translation([0.0, 0.0, 1.5])
    box.invert()
    parts = [box]
    if pillars_every_m is not None:
        for along in np.arange(-50, 51) * pillars_every_m:
            for side in (-1.0, 1.0):
                pillar = trimesh.creation.box(extents=[0.4, 0.5, 3.0])
                pillar.apply_translation([along, side * 1.75, 1.5])
                parts.append(pillar)
    pose = np.eye(4)
    pose[:3, 3] = [x, 0.3, 1.2]
    config = LidarConfig(azimuth_resolution_deg=0.4, range_noise_m=0.005, dropout=0.0, max_range_m=30.0)
    world = World(trimesh.util.concatenate(parts) if len(parts) > 1 else box)
    return simulate_scan(world, pose, config, np.random.default_rng(int(x * 10))).points


def test_a_second_opinion_refuses_a_fit_that_a_repeating_scene_allows_twice() -> None:
    # Pillars every 3 m: from a guess 2.6 m off, GICP settles a whole period away and every test
    # passes, as it can where a real tunnel repeats itself (the next test).
    target, source = prepare_scan(_corridor_scan(0.0, 3.0)), prepare_scan(_corridor_scan(1.0, 3.0))
    doubting = GicpConfig(second_opinion_shift_m=2.0)
    for guess_x, lands_x in ((3.6, 4.0), (1.3, 1.0)):
        guess = np.eye(4)
        guess[0, 3] = guess_x
        plain = verify(target, source, guess, max_closure_sigma_m=0.5)
        assert plain.accepted, plain.reason
        assert abs(plain.T_target_source[0, 3] - lands_x) < 0.05
        doubted = verify(target, source, guess, doubting, max_closure_sigma_m=0.5)
        # The scans cannot tell the true fit from one a period off, so neither is a closure.
        assert not doubted.accepted
        assert doubted.reason == "ambiguous: a second fit 3.0 m away passes too"
        np.testing.assert_array_equal(doubted.T_target_source, plain.T_target_source)
        assert not doubted.degenerate
    # A second fit closer than ``ambiguity_m`` is the same minimum.
    lenient = GicpConfig(second_opinion_shift_m=2.0, ambiguity_m=3.5)
    assert verify(target, source, guess, lenient, max_closure_sigma_m=0.5).accepted


def test_a_second_opinion_keeps_the_real_mine_pair(real_pair) -> None:
    target, source, reference = real_pair
    guess = reference.copy()
    guess[:3, 3] += [0.8, -0.4, 0.1]
    plain = verify(target, source, guess, max_closure_sigma_m=0.5)
    for shift in (1.0, 2.0, 3.0):
        doubted = verify(
            target, source, guess, GicpConfig(second_opinion_shift_m=shift), max_closure_sigma_m=0.5
        )
        assert doubted.accepted, doubted.reason
        np.testing.assert_array_equal(doubted.T_target_source, plain.T_target_source)
    with pytest.raises(ValueError):
        GicpConfig(second_opinion_shift_m=0.0)


def _pose(xyz: list[float], roll_pitch_yaw_deg: list[float]) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_euler("xyz", roll_pitch_yaw_deg, degrees=True).as_matrix()
    pose[:3, 3] = xyz
    return pose


def test_a_second_opinion_refuses_the_mine_stretch_that_fits_itself_3_m_off(shared_data: Path) -> None:
    # Two places 3.2 m apart in the real Jinchuan stretch near (152, -20.7) of the seed-7 mine world,
    # and a drifted guess that puts them 0.28 m apart. From that guess GICP settles 3 m off with every
    # test passed: a closure the base station would accept, and PCM keep among others like it.
    from openlamp.sim.world import TunnelConfig
    from openlamp.sim.world_loader import load_world

    world = load_world("mine", TunnelConfig(), 7)
    target_pose = _pose([153.697, -20.853, -2.730], [0.0, -0.37, -6.01])
    source_pose = _pose([150.485, -20.515, -2.760], [0.0, -0.63, -6.01])
    scans = [
        prepare_scan(filter_scan(simulate_scan(world, p, LidarConfig(), np.random.default_rng(i)).points))
        for i, p in enumerate((target_pose, source_pose))
    ]
    true = np.linalg.inv(target_pose) @ source_pose
    drifted = _pose([-0.284, 0.041, -0.003], [-0.66, -0.03, 0.36])
    plain = verify(*scans, drifted, max_closure_sigma_m=0.5)
    assert plain.accepted, plain.reason
    assert abs(np.linalg.norm(plain.T_target_source[:3, 3] - true[:3, 3]) - 3.0) < 0.2
    doubted = verify(*scans, drifted, GicpConfig(second_opinion_shift_m=2.0), max_closure_sigma_m=0.5)
    assert not doubted.accepted and doubted.reason.startswith("ambiguous: a second fit")
    second = float(doubted.reason.split()[4])
    assert 2.5 < second < 3.5  # the other fit is about where the truth is
    # From the truth GICP stays there: the scans alone hold both fits.
    truthful = verify(*scans, true, max_closure_sigma_m=0.5)
    assert truthful.accepted and np.linalg.norm(truthful.T_target_source[:3, 3] - true[:3, 3]) < 0.05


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
    refused = verify(target, source, guess, max_closure_sigma_m=0.5)
    assert not refused.accepted and refused.iterations == 0 and "not registered" in refused.reason
    assert refused.degenerate and not registered.degenerate
    assert along >= 0.5  # the registration would have been as free along the corridor
    kept = verify(target, source, guess, max_closure_sigma_m=2 * along)  # below the bar: registered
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
    # A second opinion from 2 m along the corridor keeps the guess there too: a second fit that
    # the stretched covariance already admits is not an ambiguity.
    doubted = verify(target, source, guess, GicpConfig(second_opinion_shift_m=2.0))
    assert doubted.accepted, doubted.reason
    np.testing.assert_array_equal(doubted.T_target_source, kept.T_target_source)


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


def test_a_scans_spacing_is_the_median_nearest_other_distance_that_scipys_index_gives(real_pair) -> None:
    import small_gicp
    from scipy.spatial import cKDTree

    from openlamp.loop_closure.verify import _spacing

    def scipys(points: np.ndarray) -> float:
        return float(np.median(cKDTree(points).query(points, k=2)[0][:, 1]))

    blob = np.random.default_rng(3).normal(size=(2000, 3)) * [4.0, 2.0, 0.5]
    for scan in (*real_pair[:2], prepare_scan(blob), prepare_scan(_corridor_scan(0.0))):
        assert scan.spacing_m == scipys(scan.points) > 0.0
    # Points given twice (a downsampled scan has none): a twin is its point's nearest other, at 0 m.
    for points in (blob, np.vstack([blob, blob[:1500]])):
        assert _spacing(points, small_gicp.KdTree(points)) == scipys(points)
    assert prepare_scan(np.zeros((20, 3))).spacing_m == 0.0  # one point left: no spacing to speak of
