"""Lidar models by name: their datasheets' beam patterns, what they see, and lamp simulate --lidar."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from pydantic import ValidationError
from typer.testing import CliRunner

from openlamp.cli.main import app
from openlamp.errors import DataError
from openlamp.io.ros import read_bag
from openlamp.sim.lidar import LIDAR_MODELS, LidarConfig, beam_directions, lidar_model, simulate_scan
from openlamp.sim.recording import read_mission_config
from openlamp.sim.world import World

# name -> (beams, lowest and highest elevation in deg, columns per sweep, max range in m)
DATASHEETS = {
    "vlp16": (16, -15.0, 15.0, 1800, 100.0),
    "vlp32c": (32, -25.0, 15.0, 1800, 200.0),
    "os1-64": (64, -16.6, 16.6, 1024, 120.0),
    "os0-128": (128, -45.0, 45.0, 1024, 50.0),
}


@pytest.mark.parametrize("name", sorted(DATASHEETS))
def test_a_model_has_its_datasheets_beams_columns_and_range(name: str) -> None:
    beams, low, high, columns, reach = DATASHEETS[name]
    model = lidar_model(name)
    dirs, ring, azimuth = beam_directions(model)
    elevation = np.degrees(np.arcsin(dirs[:, 2]))
    assert len(np.unique(ring)) == beams and int(azimuth.max()) + 1 == columns
    assert elevation.min() == pytest.approx(low, abs=1e-9) and elevation.max() == pytest.approx(
        high, abs=1e-9
    )
    assert model.max_range_m == reach and model.rate_hz == 10.0
    assert lidar_model(name.upper()) == model


def test_the_vlp32c_beams_are_densest_at_the_horizon() -> None:
    beams = np.array(LIDAR_MODELS["vlp32c"].beam_elevations_deg)
    gaps = np.diff(beams)
    assert gaps.min() == pytest.approx(1 / 3, abs=1e-3) and gaps.max() > 9.0
    # From -4 to +1.667 deg every third of a degree; wider steps below and above.
    near = (beams[:-1] >= -4.0) & (beams[:-1] < 1.667)
    assert near.sum() == 17 and np.allclose(gaps[near], 1 / 3, atol=1e-3) and gaps[~near].min() > 0.66


def test_more_beams_see_more_of_the_same_place(tunnels_world: Callable[[int], World]) -> None:
    world = tunnels_world(0)
    start = world.segments[1].start
    T = np.eye(4)
    T[:2, 3] = start
    T[2, 3] = float(world.floor_z(np.array([start]))[0]) + 0.6
    counts = {}
    for name in DATASHEETS:
        model = LIDAR_MODELS[name]
        scan = simulate_scan(world, T, model, np.random.default_rng(0))
        counts[name] = len(scan.points)
        ranges = np.linalg.norm(scan.points, axis=1)
        assert ranges.min() >= model.min_range_m - 0.1 and ranges.max() <= model.max_range_m + 0.1
        assert len(np.unique(scan.ring)) > 0.5 * model.channels
        elevation = np.degrees(np.arcsin(scan.points[:, 2] / ranges))
        low, high = model.vertical_fov_deg
        assert low - 1.0 <= elevation.min() and elevation.max() <= high + 1.0
    assert counts["vlp16"] < counts["vlp32c"] < counts["os1-64"] < counts["os0-128"]


def test_an_unknown_model_or_a_bad_beam_table_is_refused() -> None:
    with pytest.raises(
        DataError, match="unknown lidar 'hdl-64': the models are vlp16, vlp32c, os1-64, os0-128"
    ):
        lidar_model("hdl-64")
    with pytest.raises(ValidationError, match="3 angles for 4 channels"):
        LidarConfig(channels=4, vertical_fov_deg=(-1.0, 1.0), beam_elevations_deg=(-1.0, 0.0, 1.0))
    with pytest.raises(ValidationError, match="rise strictly"):
        LidarConfig(channels=3, vertical_fov_deg=(-1.0, 1.0), beam_elevations_deg=(-1.0, 1.0, 0.5))
    with pytest.raises(ValidationError, match="not vertical_fov_deg"):
        LidarConfig(channels=3, vertical_fov_deg=(-2.0, 1.0), beam_elevations_deg=(-1.0, 0.0, 1.0))


def test_lamp_simulate_lidar_writes_that_sensors_sweeps_and_records_it(tmp_path: Path) -> None:
    out = tmp_path / "mission"
    args = ["simulate", "-o", str(out), "--robots", "1", "--duration", "20", "--lidar", "os1-64", "-q"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert read_mission_config(out / "mission.yaml").lidar == LIDAR_MODELS["os1-64"]
    clouds = [m for m in read_bag(out / "bag") if hasattr(m, "ring")]
    assert clouds and max(int(c.ring.max()) for c in clouds) == 63
    bad = CliRunner().invoke(app, ["simulate", "-o", str(tmp_path / "other"), "--lidar", "hdl-64"])
    assert bad.exit_code == 1 and "unknown lidar 'hdl-64'" in bad.output and "Traceback" not in bad.output


def _elevations_deg(xyz: np.ndarray) -> np.ndarray:
    return np.degrees(np.arcsin(xyz[:, 2] / np.linalg.norm(xyz, axis=1)))


def test_the_vlp16_beams_are_those_of_a_real_vlp16_sweep(shared_data: Path) -> None:
    from openlamp.io.pointcloud import read_pcd, xyz

    cloud = read_pcd(shared_data / "real_sensors" / "decoded_frames" / "velodyne_vlp16.pcd")
    channel, elevation = cloud["channel"].astype(int), _elevations_deg(xyz(cloud))
    dirs, ring, _ = beam_directions(lidar_model("vlp16"))
    modelled = np.degrees(np.arcsin(dirs[:, 2]))
    seen = np.unique(channel)
    assert len(seen) >= 15  # the lowest beam may see nothing of the ground in a sweep
    for k in seen:
        beam = float(np.median(modelled[ring == k]))
        assert np.median(elevation[channel == k]) == pytest.approx(beam, abs=0.1), k


def test_the_os1_64_field_of_view_is_that_of_a_real_os1_64_sweep(shared_data: Path) -> None:
    raw = np.fromfile(shared_data / "real_sensors" / "newer_college06" / "raw_00.bin", dtype=np.float32)
    low, high = np.percentile(_elevations_deg(raw.reshape(-1, 3).astype(float)), [0.1, 99.9])
    model = lidar_model("os1-64")
    # The sensor sits tilted by about a degree on its rig: compare the span, and the centre loosely.
    span = model.vertical_fov_deg[1] - model.vertical_fov_deg[0]
    assert high - low == pytest.approx(span, abs=1.0)
    assert abs((high + low) / 2 - sum(model.vertical_fov_deg) / 2) < 1.5
