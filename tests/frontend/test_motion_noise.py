"""Odometry messages without a covariance (real drivers publish zeros) get the motion model's."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError

from openlamp.core import lie
from openlamp.core.messages import Odometry
from openlamp.frontend.fusion import FusionConfig, MotionNoise, OdometryFusion
from openlamp.io.ros import read_bag


def _pose(x: float, yaw: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = lie.so3_exp(np.array([[0.0, 0.0, yaw]]))[0]
    T[0, 3] = x
    return T


def test_the_model_is_a_random_walk_in_distance_and_turn() -> None:
    model = MotionNoise(
        translation_sigma_m=0.05, rotation_sigma_rad_per_m=0.01, rotation_sigma_rad_per_rad=0.1
    )
    still = model.covariance(np.eye(4))
    np.testing.assert_allclose(np.sqrt(np.diag(still)), [model.floor_rad] * 3 + [model.floor_m] * 3)
    metre = np.diag(model.covariance(_pose(1.0)))
    np.testing.assert_allclose(metre[3:], model.floor_m**2 + 0.05**2)
    np.testing.assert_allclose(metre[:3], model.floor_rad**2 + 0.01**2)
    turn = np.diag(model.covariance(_pose(0.0, 0.5)))
    np.testing.assert_allclose(turn[:3], model.floor_rad**2 + 0.1**2 * 0.5)
    np.testing.assert_allclose(turn[3:], model.floor_m**2)
    # A metre in ten steps adds up to a metre in one, but for the floor of each message: the sigma
    # does not depend on the message rate.
    tenth = np.diag(model.covariance(_pose(0.1)))
    floors = np.r_[[model.floor_rad**2] * 3, [model.floor_m**2] * 3]
    np.testing.assert_allclose(10 * tenth - metre, 9 * floors)
    with pytest.raises(ValidationError):
        MotionNoise(translation_sigma_m=-0.1)


def _feed(fusion: OdometryFusion, messages: list[Odometry]) -> None:
    for message in messages:
        assert fusion.add_odometry(message)


def _wheel(covariance: np.ndarray, steps: int = 50, step_m: float = 0.1) -> list[Odometry]:
    return [Odometry("r", 100.0 + 0.1 * k, "wheel", _pose(step_m * k), covariance) for k in range(steps)]


def _history_sigmas(fusion: OdometryFusion) -> np.ndarray:
    return np.asarray(np.sqrt([np.diag(c) for c in fusion._history["wheel"].covariances]), dtype=float)


def test_only_zero_covariances_are_modelled_unless_always() -> None:
    given = np.diag(np.r_[np.full(3, 1e-4), np.full(3, 4e-4)])
    kept = OdometryFusion()
    _feed(kept, _wheel(given))
    assert kept.modelled == {}
    np.testing.assert_allclose(kept._history["wheel"].covariances[-1], given)
    zeros = OdometryFusion()
    _feed(zeros, _wheel(np.zeros((6, 6))))
    assert zeros.modelled == {"wheel": 50}
    model = zeros.config.motion_noise["wheel"]
    sigmas = _history_sigmas(zeros)
    np.testing.assert_allclose(sigmas[0, 3:], model.floor_m)  # the first message: nothing moved yet
    np.testing.assert_allclose(sigmas[1:, 3:] ** 2, model.floor_m**2 + model.translation_sigma_m**2 * 0.1)
    # ``always`` overrides a message's own covariance too; a source without a model keeps zeros
    always = FusionConfig(motion_noise={"wheel": MotionNoise(always=True)})
    forced = OdometryFusion(always)
    _feed(forced, _wheel(given))
    assert forced.modelled == {"wheel": 50}
    bare = OdometryFusion(FusionConfig(motion_noise={}))
    _feed(bare, _wheel(np.zeros((6, 6))))
    assert bare.modelled == {} and not np.any(bare._history["wheel"].covariances[-1])


def test_the_real_turtlebot_odometry_without_covariance_gets_honest_sigmas(shared_data: Path) -> None:
    path = shared_data / "trajectories" / "bags" / "nav2_turtlebot.mcap"
    if not path.is_file():
        pytest.skip(f"{path} is absent")
    messages = [
        m for m in read_bag(path, topics={"/odom": "/turtlebot/odometry/wheel"}) if isinstance(m, Odometry)
    ]
    assert len(messages) == 2639 and not any(np.any(m.covariance) for m in messages)
    fusion = OdometryFusion(sources=("wheel",))
    _feed(fusion, messages)
    assert fusion.modelled == {"wheel": len(messages)}
    # The increments' translation variance adds up to the model's for the path driven: 5 cm after a
    # metre, about 30 cm over the 34 m, where the zeros would have left the fusion's floor of 2 mm
    # per 0.1 s tick (6 cm over the 97 s, whatever the distance).
    poses = np.array([m.T_odom_base for m in messages])
    distance = float(np.sum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)))
    model = fusion.config.motion_noise["wheel"]
    expected = len(messages) * model.floor_m**2 + model.translation_sigma_m**2 * distance
    variance = np.sum([np.diag(c)[3] for c in fusion._history["wheel"].covariances])
    assert variance == pytest.approx(expected, rel=1e-9)
    assert 30.0 < distance < 40.0
    assert np.sqrt(variance) == pytest.approx(model.translation_sigma_m * np.sqrt(distance), rel=0.05)
