"""Tests of openlamp.core.noise: covariance order, information checks and the g2o <-> GTSAM reorder."""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from openlamp.core.noise import (
    check_information,
    covariance_from_information,
    effective_information,
    g2o_information_to_gtsam,
    gtsam_information_to_g2o,
    information_from_covariance,
    is_positive_semidefinite,
    isotropic_covariance,
    noise_model,
    pose_covariance,
)
from openlamp.errors import DataError


def _random_spd(rng: np.random.Generator, n: int) -> np.ndarray:
    a = rng.normal(size=(n, n))
    return a @ a.T + n * np.eye(n)


# ---- pose_covariance ------------------------------------------------------------------------------


def test_pose_covariance_3d_puts_rotation_first_in_gtsam_order() -> None:
    cov = pose_covariance(3, 0.01, 0.5)
    np.testing.assert_array_equal(np.diag(cov), [0.01**2] * 3 + [0.5**2] * 3)
    np.testing.assert_array_equal(cov, np.diag(np.diag(cov)))


def test_pose_covariance_3d_takes_per_axis_sigmas() -> None:
    cov = pose_covariance(3, [0.1, 0.2, 0.3], [1.0, 2.0, 3.0])
    np.testing.assert_allclose(np.diag(cov), np.square([0.1, 0.2, 0.3, 1.0, 2.0, 3.0]))


def test_pose_covariance_2d_is_x_y_theta() -> None:
    cov = pose_covariance(2, 0.05, [1.0, 2.0])
    np.testing.assert_allclose(cov, np.diag(np.square([1.0, 2.0, 0.05])))


@pytest.mark.parametrize("dim", [0, 1, 4, 6])
def test_pose_covariance_rejects_a_dimension_other_than_2_or_3(dim: int) -> None:
    with pytest.raises(DataError, match=f"pose dimension must be 2 or 3, got {dim}"):
        pose_covariance(dim, 0.1, 0.1)


@pytest.mark.parametrize("sigma", [0.0, -1.0, np.nan, np.inf])
def test_pose_covariance_rejects_a_sigma_that_is_not_finite_and_positive(sigma: float) -> None:
    with pytest.raises(DataError, match="rotation sigmas must be finite and positive"):
        pose_covariance(3, sigma, 1.0)
    with pytest.raises(DataError, match="translation sigmas must be finite and positive"):
        pose_covariance(2, 1.0, sigma)


def test_pose_covariance_rejects_the_wrong_number_of_sigmas() -> None:
    with pytest.raises(ValueError):
        pose_covariance(3, [0.1, 0.2], 1.0)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_between_factor_pose3_weights_a_rotation_perturbation_by_the_rotation_sigma(axis: int) -> None:
    rot_sigma, trans_sigma, delta = 0.01, 2.0, 1e-3
    model = noise_model(information_from_covariance(pose_covariance(3, rot_sigma, trans_sigma)))
    factor = gtsam.BetweenFactorPose3(1, 2, gtsam.Pose3(), model)
    rotvec = np.zeros(3)
    rotvec[axis] = delta
    values = gtsam.Values()
    values.insert(1, gtsam.Pose3())
    values.insert(2, gtsam.Pose3(gtsam.Rot3.Expmap(rotvec), np.zeros(3)))
    expected = np.zeros(6)
    expected[axis] = delta / rot_sigma
    np.testing.assert_allclose(factor.whitenedError(values), expected, atol=1e-12)
    assert factor.error(values) == pytest.approx(0.5 * (delta / rot_sigma) ** 2, rel=1e-9)


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_between_factor_pose3_weights_a_translation_perturbation_by_the_translation_sigma(axis: int) -> None:
    rot_sigma, trans_sigma, delta = 0.01, 2.0, 0.3
    model = noise_model(information_from_covariance(pose_covariance(3, rot_sigma, trans_sigma)))
    factor = gtsam.BetweenFactorPose3(1, 2, gtsam.Pose3(), model)
    shift = np.zeros(3)
    shift[axis] = delta
    values = gtsam.Values()
    values.insert(1, gtsam.Pose3())
    values.insert(2, gtsam.Pose3(gtsam.Rot3(), shift))
    expected = np.zeros(6)
    expected[3 + axis] = delta / trans_sigma
    np.testing.assert_allclose(factor.whitenedError(values), expected, atol=1e-12)


def test_between_factor_pose2_weights_theta_by_the_rotation_sigma_and_xy_by_the_translation_sigmas() -> None:
    model = noise_model(information_from_covariance(pose_covariance(2, 0.01, [1.0, 4.0])))
    factor = gtsam.BetweenFactorPose2(1, 2, gtsam.Pose2(), model)
    values = gtsam.Values()
    values.insert(1, gtsam.Pose2())
    values.insert(2, gtsam.Pose2(0.0, 0.0, 0.002))
    np.testing.assert_allclose(factor.whitenedError(values), [0.0, 0.0, 0.2], atol=1e-12)
    values.update(2, gtsam.Pose2(0.5, 2.0, 0.0))
    np.testing.assert_allclose(factor.whitenedError(values), [0.5, 0.5, 0.0], atol=1e-12)


# ---- g2o <-> GTSAM reorder ------------------------------------------------------------------------


def test_g2o_information_to_gtsam_moves_the_translation_block_after_the_rotation_block() -> None:
    tt = np.diag([1.0, 2.0, 3.0])
    rr = np.diag([10.0, 20.0, 30.0])
    tr = np.arange(9.0).reshape(3, 3) / 100.0
    g2o = np.block([[tt, tr], [tr.T, rr]])
    gtsam_info = g2o_information_to_gtsam(g2o)
    np.testing.assert_array_equal(gtsam_info[:3, :3], rr)
    np.testing.assert_array_equal(gtsam_info[3:, 3:], tt)
    np.testing.assert_array_equal(gtsam_info[:3, 3:], tr.T)
    np.testing.assert_array_equal(gtsam_info[3:, :3], tr)


def test_g2o_and_gtsam_information_reorders_invert_each_other_exactly() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        info = _random_spd(rng, 6)
        assert np.array_equal(gtsam_information_to_g2o(g2o_information_to_gtsam(info)), info)
        assert np.array_equal(g2o_information_to_gtsam(gtsam_information_to_g2o(info)), info)


def test_g2o_reorder_of_an_asymmetric_matrix_is_a_symmetric_permutation() -> None:
    info = np.arange(36.0).reshape(6, 6)
    out = g2o_information_to_gtsam(info)
    perm = [3, 4, 5, 0, 1, 2]
    np.testing.assert_array_equal(out, info[perm][:, perm])
    np.testing.assert_array_equal(gtsam_information_to_g2o(out), info)


# ---- check_information ----------------------------------------------------------------------------


def test_check_information_returns_a_symmetric_copy() -> None:
    info = np.array([[2.0, 0.1], [0.3, 1.0]])
    out = check_information(info, 2)
    np.testing.assert_allclose(out, [[2.0, 0.2], [0.2, 1.0]])
    np.testing.assert_array_equal(out, out.T)


def test_check_information_accepts_a_positive_semidefinite_singular_matrix() -> None:
    np.testing.assert_array_equal(check_information(np.diag([1.0, 0.0, 2.0]), 3), np.diag([1.0, 0.0, 2.0]))


@pytest.mark.parametrize("shape", [(2, 2), (3, 2), (4, 4), (9,)])
def test_check_information_rejects_a_wrong_shape(shape: tuple[int, ...]) -> None:
    with pytest.raises(DataError, match=r"edge info must be 3x3, got shape"):
        check_information(np.ones(shape), 3, "edge info")


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_check_information_rejects_non_finite_entries(bad: float) -> None:
    info = np.eye(3)
    info[1, 1] = bad
    with pytest.raises(DataError, match="information matrix has non-finite entries"):
        check_information(info, 3)


@pytest.mark.parametrize(
    "info",
    [np.diag([1.0, -1.0, 1.0]), np.array([[1.0, 2.0], [2.0, 1.0]]), -np.eye(6)],
    ids=["diag", "2x2", "neg"],
)
def test_check_information_rejects_an_indefinite_matrix(info: np.ndarray) -> None:
    with pytest.raises(DataError, match="is not positive semi-definite"):
        check_information(info, info.shape[0])


# ---- effective_information ------------------------------------------------------------------------


def test_effective_information_leaves_a_positive_definite_matrix_unchanged() -> None:
    rng = np.random.default_rng(0)
    for n in (3, 6):
        info = _random_spd(rng, n)
        assert np.array_equal(effective_information(info), info)


def test_effective_information_leaves_a_positive_semidefinite_matrix_unchanged() -> None:
    info = np.diag([1.0, 0.0, 3.0])
    assert np.array_equal(effective_information(info), info)


@pytest.mark.parametrize(
    "info",
    [
        np.array([[1.0, 2.0], [2.0, 1.0]]),
        np.array([[2.0, 0.0, 0.0], [0.0, 1.0, 1.2], [0.0, 1.2, 1.0]]),
        np.array([[4.0, 3.0, 0.0], [3.0, 2.0, 0.0], [0.0, 0.0, 5.0]]),
    ],
    ids=["2x2", "3x3-lower-block", "3x3-upper-block"],
)
def test_effective_information_makes_an_indefinite_matrix_positive_semidefinite(info: np.ndarray) -> None:
    assert not is_positive_semidefinite(info)
    out = effective_information(info)
    assert np.all(np.isfinite(out))
    np.testing.assert_allclose(out, out.T, atol=1e-12)
    assert is_positive_semidefinite(out)
    check_information(out, info.shape[0])
    # It is what GTSAM optimises with: the noise model built from it has the same square-root factor.
    r_in = np.asarray(gtsam.noiseModel.Gaussian.Information(info).R())
    r_out = np.asarray(gtsam.noiseModel.Gaussian.Information(out).R())
    np.testing.assert_allclose(r_out.T @ r_out, r_in.T @ r_in, atol=1e-9)


@pytest.mark.parametrize("diagonal", [[1.0, 1.0, -1.0], [-1.0, 1.0, 1.0], [1.0, 1.0, -1e-3]])
def test_effective_information_rejects_a_negative_diagonal_entry(diagonal: list[float]) -> None:
    with pytest.raises(DataError, match="negative diagonal entry"):
        effective_information(np.diag(diagonal))


# ---- covariance <-> information, noise models -----------------------------------------------------


def test_information_and_covariance_invert_each_other() -> None:
    rng = np.random.default_rng(0)
    cov = _random_spd(rng, 6)
    info = information_from_covariance(cov)
    np.testing.assert_allclose(info @ cov, np.eye(6), atol=1e-12)
    np.testing.assert_array_equal(info, info.T)
    np.testing.assert_allclose(covariance_from_information(info), cov, rtol=1e-10)


def test_information_from_covariance_rejects_a_non_positive_definite_covariance() -> None:
    with pytest.raises(DataError, match="covariance is not positive definite"):
        information_from_covariance(np.diag([1.0, 0.0, 1.0]))


@pytest.mark.parametrize("cov", [np.ones(3), np.ones((2, 3)), np.array([[np.nan, 0.0], [0.0, 1.0]])])
def test_information_from_covariance_rejects_a_non_square_or_non_finite_matrix(cov: np.ndarray) -> None:
    with pytest.raises(DataError, match="covariance must be a finite square matrix"):
        information_from_covariance(cov)


def test_isotropic_covariance_is_sigma_squared_identity() -> None:
    np.testing.assert_allclose(isotropic_covariance(3, 0.2), 0.04 * np.eye(3))
    with pytest.raises(DataError, match="isotropic sigmas must be finite and positive"):
        isotropic_covariance(3, -0.2)


def test_noise_model_has_the_given_information() -> None:
    rng = np.random.default_rng(0)
    info = _random_spd(rng, 6)
    model = noise_model(info)
    np.testing.assert_allclose(np.asarray(model.information()), info, rtol=1e-10)


def test_effective_information_of_a_negative_definite_matrix_raises_data_error() -> None:
    with pytest.raises(DataError, match="negative diagonal entry"):
        effective_information(-np.eye(3))
