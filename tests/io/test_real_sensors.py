"""Real scans from seven lidars through openlamp's readers, the keyed-scan filter and deskew.

The data is ``../shared/data/real_sensors`` (its README says what each piece is and where it comes from)
plus the KITTI 00 frames and the small_gicp pair of ``../shared/data/scans``. Every test skips when the
folder is absent. What is known about each piece is checked against something independent of the
reader: the keyframes' poses overlay their scans, a driver's per-point fields agree with the geometry
of x, y, z, the beams of a decoded sweep lie at the sensor's datasheet angles.

The filter tests read what the filter promises from its config (the target count, the crop), not
today's numbers, so they hold when the defaults change. The deskew tests find out how the Newer
College sweeps were deskewed (gtsam_points' own tests only use them as a registration target) and then
ask openlamp's ``deskew`` to do the same.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial import cKDTree

from openlamp.core import lie
from openlamp.core.geometry import FloatArray
from openlamp.core.messages import Odometry, PointCloud
from openlamp.frontend.scan_filter import ScanFilterConfig, angular_spacing, deskew, filter_scan
from openlamp.io.pointcloud import ScanReport, read_pcd, read_ply, read_scan, xyz
from openlamp.io.ros import BagReport, read_bag
from openlamp.nodes.config import RobotConfig
from openlamp.runtime.replay import replay_robots
from openlamp.runtime.untimed_sweeps import with_sweep_times

KITTI07 = Path("real_sensors", "kitti07_keyframes")
NEWER = Path("real_sensors", "newer_college06")
ARGO = Path("real_sensors", "argoverse2_pair")
LOCUS = Path("real_sensors", "locus_garage")
DECODED = Path("real_sensors", "decoded_frames")
LUMINAR_BAG = Path("real_sensors", "bags", "embag_luminar_ros1.bag")
KITTI00 = Path("scans", "kitti00")


def _ranges(points: FloatArray) -> FloatArray:
    return np.asarray(np.linalg.norm(points, axis=1), dtype=float)


def _transform(T: FloatArray, points: FloatArray) -> FloatArray:
    return np.asarray(points @ T[:3, :3].T + T[:3, 3], dtype=float)


def _median_gap(points: FloatArray, reference: FloatArray) -> float:
    """The median distance from each of ``points`` to the nearest of ``reference``."""
    return float(np.median(cKDTree(reference).query(points)[0]))


# ------------------------------------------------------------------------------------------ readers


def test_the_kitti07_keyframes_are_three_column_bins_that_their_poses_overlay(shared_data: Path) -> None:
    folder = shared_data / KITTI07
    scans = []
    for index, count in enumerate([21562, 24703, 24573, 16911, 19872]):
        report = ScanReport()
        cloud = read_scan(folder / f"{index:06d}.bin", report=report)
        assert list(cloud) == ["x", "y", "z"] and report.points == count and report.nonfinite == 0
        # The last is 238 464 bytes, a multiple of both 12 and 16: its data, not its size, said 3 columns.
        assert ("by data" if index == 4 else "by size") in report.layout
        points = xyz(cloud)
        assert 70.0 < _ranges(points).max() < 120.0  # an HDL-64E on a car: returns out to ~80-120 m
        scans.append(points)
    rows = [line.split() for line in (folder / "graph.txt").read_text().splitlines() if line.strip()]
    assert [row[0] for row in rows] == ["v0", "v1", "v2", "v3", "v4"]
    values = np.array([[float(v) for v in row[1:]] for row in rows])
    T_world_key = np.tile(np.eye(4), (5, 1, 1))
    T_world_key[:, :3, :3] = lie.quaternion_to_rotation(values[:, 3:])  # qx qy qz qw
    T_world_key[:, :3, 3] = values[:, :3]
    steps = np.linalg.norm(np.diff(T_world_key[:, :3, 3], axis=0), axis=1)
    np.testing.assert_allclose(steps, [3.28, 5.51, 8.83, 11.90], atol=0.01)  # "about 3 to 12 m apart"
    for k in range(4):
        # Placed by their poses, consecutive keyframes overlay (0.17-0.29 m median gap between the
        # downsampled scans); in their own frames they do not (0.8-3.3 m).
        placed = _median_gap(
            _transform(T_world_key[k], scans[k]), _transform(T_world_key[k + 1], scans[k + 1])
        )
        assert placed < 0.35
        assert _median_gap(scans[k], scans[k + 1]) > 2 * placed


def test_the_newer_college_sweeps_raw_deskewed_and_times_line_up_row_for_row(shared_data: Path) -> None:
    for index, count in enumerate([25109, 20061, 24649]):
        raw = xyz(read_scan(shared_data / NEWER / f"raw_{index:02d}.bin"))
        deskewed = xyz(read_scan(shared_data / NEWER / f"deskewed_{index:02d}.bin"))
        times = np.fromfile(shared_data / NEWER / f"times_{index:02d}.bin", dtype="<f4")
        assert len(raw) == len(deskewed) == len(times) == count
        assert np.isfinite(raw).all() and np.isfinite(deskewed).all()
        assert (
            times[0] == 0.0 and 0.0998 < times[-1] < 0.1006 and np.all(np.diff(times) >= 0)
        )  # a 10 Hz sweep
        # Deskewing moves the sensor, not the points' distances: ranges agree to the ~3 cm offset between
        # the two frames (see the deskew tests) plus a sweep's translation.
        assert np.abs(_ranges(raw) - _ranges(deskewed)).max() < 0.1
        assert _ranges(raw).max() < 120.0  # an OS1-64: 120 m at most


def test_the_argoverse_pair_reads_as_npy_and_its_relative_pose_aligns_it(shared_data: Path) -> None:
    first, second = (
        read_scan(shared_data / ARGO / f"{stamp}.npy") for stamp in (315966265259836000, 315966265360032000)
    )
    for cloud, count in ((first, 99229), (second, 99466)):
        assert list(cloud) == ["x", "y", "z", "intensity"] and len(cloud["x"]) == count
        assert cloud["intensity"].min() >= 0 and cloud["intensity"].max() <= 255  # 8-bit intensity
        assert np.isfinite(xyz(cloud)).all() and _ranges(xyz(cloud)).max() < 250.0
    T_first_second = np.asarray(np.loadtxt(shared_data / ARGO / "T_first_second.txt"), dtype=float)
    near = _ranges(xyz(second)) < 30.0
    moved, still = _transform(T_first_second, xyz(second)[near]), xyz(second)[near]
    # The car moved 6.6 cm in the 0.1 s: with the pose the sweeps agree better than without, and better
    # than with the inverse (a reversed convention).
    gaps = [
        _median_gap(points, xyz(first))
        for points in (moved, still, _transform(np.linalg.inv(T_first_second), still))
    ]
    assert gaps[0] < 0.8 * gaps[1] and gaps[0] < 0.5 * gaps[2]


def test_the_locus_garage_pcds_read_with_their_intensity(shared_data: Path) -> None:
    for name, count in (("query_82_garage.pcd", 811), ("reference_82_garage.pcd", 8112)):
        report = ScanReport()
        cloud = read_scan(shared_data / LOCUS / name, report=report)
        assert list(cloud) == ["x", "y", "z", "intensity"]
        assert (report.points, report.nonfinite) == (count, 0)
        assert cloud["intensity"].dtype == np.float32 and cloud["intensity"].min() >= 0.0
        assert _ranges(xyz(cloud)).max() < 60.0


def _elevation_deg(points: FloatArray) -> FloatArray:
    return np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))


VLP16_FIELDS = {
    "x": "<f4", "y": "<f4", "z": "<f4", "intensity": "|u1", "return_type": "|u1", "channel": "<u2",
    "azimuth": "<f4", "elevation": "<f4", "distance": "<f4", "time_stamp": "<u4",
}  # fmt: skip


def test_the_vlp16_pcd_reads_every_field_with_its_type_and_each_channel_at_its_beam_angle(
    shared_data: Path,
) -> None:
    cloud = read_pcd(shared_data / DECODED / "velodyne_vlp16.pcd")
    assert {name: column.dtype.str for name, column in cloud.items()} == VLP16_FIELDS
    points = xyz(cloud)
    assert len(points) == 14831 and np.isfinite(points).all()
    channel = cloud["channel"].astype(int)
    assert channel.min() >= 0 and channel.max() <= 15
    # The driver numbers the channels by elevation: channel c is the beam at -15 + 2 c degrees
    # (the VLP-16's datasheet: -15 to +15 in 2 degree steps). x, y, z and channel must agree.
    beam = -15.0 + 2.0 * channel
    np.testing.assert_allclose(_elevation_deg(points), beam, atol=0.02)
    assert len(np.unique(channel)) >= 15  # channel 0 (-15 deg) saw nothing in this sweep
    # The other fields, each against the geometry: distance is the range, azimuth is clockwise from x,
    # elevation holds the sine of the beam's angle.
    np.testing.assert_allclose(cloud["distance"], _ranges(points), atol=1e-5)
    turn = np.angle(np.exp(1j * (cloud["azimuth"] + np.arctan2(points[:, 1], points[:, 0]))))
    assert np.abs(turn).max() < 1e-4
    np.testing.assert_allclose(np.degrees(np.arcsin(cloud["elevation"])), beam, atol=0.02)


def test_the_xt32_pcd_holds_x_y_z_and_its_points_lie_on_the_32_beams(shared_data: Path) -> None:
    # The README says "same layout" as the VLP-16's; the file holds x, y, z only (float32).
    cloud = read_pcd(shared_data / DECODED / "hesai_xt32.pcd")
    assert {name: column.dtype.str for name, column in cloud.items()} == {"x": "<f4", "y": "<f4", "z": "<f4"}
    points = xyz(cloud)
    assert len(points) == 63021 and np.isfinite(points).all() and _ranges(points).max() < 120.0
    # No channel field to read, so the beams are found from the geometry: every point's elevation lies
    # within 0.1 deg of a whole degree from -16 to +15 (the XT32's datasheet), and all 32 beams are seen.
    elevation = _elevation_deg(points)
    beam = np.round(elevation)
    assert np.abs(elevation - beam).max() < 0.1
    np.testing.assert_array_equal(np.unique(beam), np.arange(-16, 16))


def _pointcloud2_tables(bag: Path, topic: str) -> list[np.ndarray]:
    """Each PointCloud2 on ``topic`` as a structured array built from its own field table (not openlamp's)."""
    from rosbags.highlevel import AnyReader

    from openlamp.io.ros_codec import typestore

    kinds = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
    tables = []
    with AnyReader([bag], default_typestore=typestore()) as reader:
        wanted = [c for c in reader.connections if c.topic == topic]
        for connection, _, raw in reader.messages(connections=wanted):
            msg: Any = reader.deserialize(raw, connection.msgtype)
            layout: Any = {
                "names": [f.name for f in msg.fields],
                "formats": ["<" + kinds[f.datatype] for f in msg.fields],
                "offsets": [f.offset for f in msg.fields],
                "itemsize": msg.point_step,
            }
            tables.append(
                np.frombuffer(bytes(msg.data), dtype=np.dtype(layout), count=msg.width * msg.height)
            )
    return tables


def test_the_luminar_bag_decodes_to_five_point_clouds_of_the_driver(shared_data: Path) -> None:
    report = BagReport()
    # The bag's topics name no robot: the cloud is read as robot "luminar"'s points.
    topics = {"/luminar_pointcloud": "/luminar/points"}
    messages = list(read_bag(shared_data / LUMINAR_BAG, report=report, topics=topics))
    clouds = [m for m in messages if isinstance(m, PointCloud)]
    assert len(clouds) == len(messages)
    # The README's 35,707 is the first message; the five hold 180,822 points in all (is_dense: no NaN).
    counts = [len(m.points) for m in clouds]
    assert counts == [35707, 36055, 36267, 36457, 36336] and sum(counts) == 180822
    assert report.decoded == {"/luminar_pointcloud": 5}
    assert report.skipped["/base_scan: type sensor_msgs/msg/LaserScan not used"] == 5
    stamps = np.array([m.stamp for m in clouds])
    np.testing.assert_allclose(np.diff(stamps), 0.1, atol=0.002)  # a 10 Hz scan
    tables = _pointcloud2_tables(shared_data / LUMINAR_BAG, "/luminar_pointcloud")
    for cloud, table in zip(clouds, tables, strict=True):
        points = cloud.points.astype(np.float64)
        assert np.isfinite(points).all()
        ranges = _ranges(points)
        # A forward-looking long-range lidar: 6.7 m to 254 m, every return ahead of it (y > 0 here).
        assert ranges.min() > 5.0 and 240.0 < ranges.max() < 260.0
        assert points[:, 1].min() > 0.0
        # The driver's layout (x, y, z, a 4-byte gap, intensity at 16, time_sec, time_nsec, laser_id;
        # 32 bytes a point) read field by field agrees with openlamp's decoder exactly.
        for k, axis in enumerate("xyz"):
            np.testing.assert_array_equal(cloud.points[:, k], table[axis])
        np.testing.assert_array_equal(cloud.intensity, table["intensity"])
        assert cloud.intensity.min() >= 0.0 and cloud.intensity.max() < 2.0
        # Per-point clock readings (time_sec, time_nsec) become offsets from the stamp: the driver
        # stamps a sweep at its last firing, so they run from about -88 ms to 0, as the table's own.
        absolute = table["time_sec"].astype(np.float64) + 1e-9 * table["time_nsec"].astype(np.float64)
        np.testing.assert_allclose(cloud.time_s, absolute - cloud.stamp, atol=2e-6)
        assert -0.090 < cloud.time_s.min() < -0.085 and abs(cloud.time_s.max()) < 1e-6
        # laser_id is the beam: read as the ring.
        np.testing.assert_array_equal(cloud.ring, table["laser_id"])
        assert set(np.unique(cloud.ring)) == {0, 1}


def test_the_kitti00_frames_are_four_column_bins_with_kitti_intensity(shared_data: Path) -> None:
    counts = [124668, 124605, 124478, 124167, 123969, 123924]
    for index, count in enumerate(counts):
        report = ScanReport()
        cloud = read_scan(shared_data / KITTI00 / f"{index:06d}.bin", report=report)
        assert list(cloud) == ["x", "y", "z", "intensity"] and report.points == count
        # Five of the six are multiples of 48 bytes: their data, not their size, said 4 columns.
        assert ("by size" in report.layout) == (index == 2)
        assert cloud["intensity"].min() >= 0.0 and cloud["intensity"].max() <= 1.0
        assert np.isfinite(xyz(cloud)).all() and _ranges(xyz(cloud)).max() < 120.0


def test_the_small_gicp_pair_reads_through_read_scan_as_through_read_ply(shared_data: Path) -> None:
    for name, count in (("source.ply", 69792), ("target.ply", 69088)):
        cloud = read_scan(shared_data / "scans" / name)
        assert (
            list(cloud) == list(read_ply(shared_data / "scans" / name)) == ["x", "y", "z", "scalar_intensity"]
        )
        assert len(cloud["x"]) == count and np.isfinite(xyz(cloud)).all()


# ------------------------------------------------------------------------------------------ filter

# Every real scan, by a name: (file under ../shared/data, or the Luminar bag's message index).
REAL_SCANS = {
    **{f"kitti07-{k}": KITTI07 / f"{k:06d}.bin" for k in range(5)},
    **{f"newer-{kind}-{k}": NEWER / f"{kind}_{k:02d}.bin" for kind in ("raw", "deskewed") for k in range(3)},
    "argoverse-first": ARGO / "315966265259836000.npy",
    "argoverse-second": ARGO / "315966265360032000.npy",
    "locus-query": LOCUS / "query_82_garage.pcd",
    "locus-reference": LOCUS / "reference_82_garage.pcd",
    "vlp16": DECODED / "velodyne_vlp16.pcd",
    "xt32": DECODED / "hesai_xt32.pcd",
    **{f"kitti00-{k}": KITTI00 / f"{k:06d}.bin" for k in range(6)},
    "small-gicp-source": Path("scans", "source.ply"),
    "small-gicp-target": Path("scans", "target.ply"),
    **{f"luminar-{k}": LUMINAR_BAG / str(k) for k in range(5)},
}


@functools.cache
def _luminar(bag: Path) -> tuple[FloatArray, ...]:
    topics = {"/luminar_pointcloud": "/luminar/points"}
    messages = read_bag(bag, topics=topics)
    return tuple(m.points.astype(np.float64) for m in messages if isinstance(m, PointCloud))


def _real_scan(shared_data: Path, name: str) -> FloatArray:
    path = shared_data / REAL_SCANS[name]
    if path.parent.suffix == ".bag":
        return _luminar(path.parent)[int(path.name)]
    return xyz(read_scan(path))


def _promised_tolerance(config: ScanFilterConfig) -> float:
    """How close to ``target_points`` the filter promises to land: its config's tolerance when it has
    one, else the 15 % that scan_filter documents."""
    for name in type(config).model_fields:
        if "tolerance" in name:
            return float(getattr(config, name))
    return 0.15


def _rows_of(part: FloatArray, whole: FloatArray) -> np.ndarray | None:
    """The indices in ``whole`` of each row of ``part`` (exact bytes), or None when one is not a row."""
    row = np.dtype((np.void, whole.dtype.itemsize * whole.shape[1]))
    keys = np.ascontiguousarray(whole).view(row).ravel()
    order = np.argsort(keys)
    found = np.searchsorted(keys[order], np.ascontiguousarray(part).view(row).ravel())
    found = np.minimum(found, len(keys) - 1)
    index = order[found]
    if not np.array_equal(whole[index], part):
        return None
    return np.asarray(index)


@pytest.mark.parametrize("name", sorted(REAL_SCANS))
def test_filter_scan_keeps_the_surfaces_of_every_real_scan_at_the_promised_count(
    shared_data: Path, name: str
) -> None:
    points = _real_scan(shared_data, name)
    config = ScanFilterConfig()
    out = filter_scan(points)
    assert out.dtype == np.float64 and out.ndim == 2 and out.shape[1] == 3
    assert np.isfinite(out).all()
    np.testing.assert_array_equal(filter_scan(points.copy()), out)  # deterministic
    ranges = _ranges(points)
    cropped = points[(ranges >= config.min_range_m) & (ranges <= config.max_range_m)]
    kept = _ranges(out)
    # Voxel means of points inside the ball stay inside it; near the inner edge a mean may fall a
    # little closer than min_range_m, never many of them.
    assert kept.max() <= config.max_range_m + 1e-9
    assert np.mean(kept < config.min_range_m) < 0.01
    target, tolerance = config.target_points, _promised_tolerance(config)
    rows = _rows_of(out, cropped)
    if rows is not None:
        # No more than the target after cleaning: the scan comes back whole (less its isolated returns),
        # in its own order, not voxel-averaged.
        assert len(out) <= target * (1.0 + tolerance)
        assert np.all(np.diff(rows) > 0)
        # What it dropped are the isolated returns, as the config defines them (the (k + 1)-th nearest
        # point, the point itself the first, no closer than the point's radius: the near radius, or
        # the scan's own angular spacing times the range, farther out), and only those.
        k = config.outlier_neighbours
        spread = config.outlier_spacings * angular_spacing(cropped)
        radius = np.maximum(config.outlier_radius_m, spread * _ranges(cropped))
        far = cKDTree(cropped).query(cropped, k=[k + 1])[0][:, 0]
        dropped = np.ones(len(cropped), dtype=bool)
        dropped[rows] = False
        assert np.all(far[dropped] >= radius[dropped] * (1 - 1e-9))
        assert np.all(far[~dropped] <= radius[~dropped] * (1 + 1e-9))
        return
    assert abs(len(out) - target) <= tolerance * target, f"{len(out)} points for a target of {target}"
    # The surfaces are kept: every kept point lies within a voxel's diagonal of an original point (the
    # voxel size is read from the result: its points' median spacing), most far closer; and the kept
    # points span the original's extent (isolated returns may lie outside: at most a few %).
    spacing = float(np.median(cKDTree(out).query(out, k=2)[0][:, 1]))
    gap = cKDTree(cropped).query(out)[0]
    assert gap.max() <= math.sqrt(3.0) * spacing
    assert np.median(gap) <= 0.35 * spacing
    inside = np.all((cropped >= out.min(axis=0)) & (cropped <= out.max(axis=0)), axis=1)
    assert inside.mean() >= 0.97


# ------------------------------------------------------------------------------------------ deskew
# How the Newer College sweeps were deskewed is not said anywhere: gtsam_points' tests rotate raw by
# the quaternion (w, x, y, z) = (0, 0, 0, 1) (a half turn about z) and only ask its continuous-time ICP
# to land within 0.1 m RMS of deskewed. What the data shows (the tests below): deskewed_i = M(t_i) raw_i,
# row for row, in the frame of the sweep's START: M(t) is the fixed transform T0 (the half turn and an
# offset of (-6, 12, -29) mm, the same to 0.1 mm in all three sweeps) over the first 1.5 to 4.5 ms, then
# the sensor moves, and not at one constant velocity (as poses from IMU readings would).


def _newer_sweep(shared_data: Path, index: int) -> tuple[FloatArray, FloatArray, FloatArray]:
    raw = xyz(read_scan(shared_data / NEWER / f"raw_{index:02d}.bin"))
    deskewed = xyz(read_scan(shared_data / NEWER / f"deskewed_{index:02d}.bin"))
    times = np.fromfile(shared_data / NEWER / f"times_{index:02d}.bin", dtype="<f4").astype(np.float64)
    return raw, deskewed, times


def _rigid_fit(source: FloatArray, target: FloatArray) -> FloatArray:
    """The rigid T minimising |T source - target| (Kabsch)."""
    a, b = source.mean(axis=0), target.mean(axis=0)
    u, _, vt = np.linalg.svd((source - a).T @ (target - b))
    flip = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    T = np.eye(4)
    T[:3, :3] = vt.T @ flip @ u.T
    T[:3, 3] = b - T[:3, :3] @ a
    return T


def _se3_exp(xi: FloatArray) -> FloatArray:
    """exp of a stack of SE(3) tangents [omega, v] (GTSAM's order), as (N, 4, 4) matrices."""
    omega, v = xi[:, :3], xi[:, 3:]
    angle = np.linalg.norm(omega, axis=1)[:, None, None]
    K = lie.skew(omega)
    small = angle < 1e-9
    safe = np.where(small, 1.0, angle)
    a = np.where(small, 0.5, (1.0 - np.cos(safe)) / safe**2)
    b = np.where(small, 1.0 / 6.0, (safe - np.sin(safe)) / safe**3)
    V = np.eye(3) + a * K + b * (K @ K)
    T = np.tile(np.eye(4), (len(xi), 1, 1))
    T[:, :3, :3] = lie.so3_exp(omega)
    T[:, :3, 3] = np.einsum("nij,nj->ni", V, v)
    return T


def _apply(poses: FloatArray, points: FloatArray) -> FloatArray:
    return np.asarray(np.einsum("nij,nj->ni", poses[:, :3, :3], points) + poses[:, :3, 3], dtype=float)


def _start_frame(raw: FloatArray, deskewed: FloatArray, times: FloatArray) -> FloatArray:
    """The fixed transform from raw to deskewed of the sweep's first millisecond."""
    first = times < 1e-3
    return _rigid_fit(raw[first], deskewed[first])


# A sweep stamp of today's size: deskew adds it to the offsets and asks for poses at absolute times.
STAMP = 1_500_000_000.0


def _deskewed_by_openlamp(raw: FloatArray, times: FloatArray, T_start_point_at: object) -> FloatArray:
    """openlamp's deskew of the raw sweep, ``T_start_point_at(offsets)`` giving each offset's pose."""
    cloud = _newer_cloud(raw, times)
    return deskew(cloud, lambda stamps: T_start_point_at(stamps - STAMP))  # type: ignore[operator]


def _newer_cloud(raw: FloatArray, times: FloatArray) -> PointCloud:
    """A raw sweep and its point times as the point cloud a driver gives, stamped at ``STAMP``."""
    n = len(raw)
    zeros = np.zeros(n, np.float32)
    return PointCloud(
        "newer", STAMP, raw.astype(np.float32), zeros, np.zeros(n, np.uint16), times.astype(np.float32)
    )


def test_the_deskewed_newer_college_sweeps_are_in_the_frame_of_the_sweep_start(shared_data: Path) -> None:
    for index in range(3):
        raw, deskewed, times = _newer_sweep(shared_data, index)
        T0 = _start_frame(raw, deskewed, times)
        # The first millisecond needs nothing but one fixed transform (to float32 rounding): the frame is
        # the sweep's start. It is gtsam_points' half turn about z, and an offset of a few cm.
        first = times < 1e-3
        assert np.linalg.norm(_transform(T0, raw[first]) - deskewed[first], axis=1).max() < 1e-4
        np.testing.assert_allclose(T0[:3, :3], np.diag([-1.0, -1.0, 1.0]), atol=1e-5)
        np.testing.assert_allclose(T0[:3, 3], [-0.006, 0.012, -0.029], atol=5e-4)
        # The same transform is far off at the sweep's end (the sensor turned in between), and the end's
        # own transform is not the start's: the frame is neither the end nor the middle.
        last = times > times[-1] - 1e-3
        assert np.median(np.linalg.norm(_transform(T0, raw[last]) - deskewed[last], axis=1)) > 0.3
        T_end = _rigid_fit(raw[last], deskewed[last])
        assert lie.rotation_angle((np.linalg.inv(T0) @ T_end)[None])[0] > np.radians(1.0)


def _constant_velocity(
    raw: FloatArray, deskewed: FloatArray, times: FloatArray, T0: FloatArray
) -> FloatArray:
    """The twist xi (rad/s, m/s) that best moves point i by exp(t_i xi) T0 onto deskewed (least squares)."""
    unique, inverse = np.unique(times, return_inverse=True)
    start = _transform(T0, raw)

    def residual(xi: FloatArray) -> FloatArray:
        poses = _se3_exp(unique[:, None] * xi[None])
        return (_apply(poses[inverse], start) - deskewed).ravel()

    return np.asarray(least_squares(residual, np.zeros(6), x_scale="jac").x, dtype=float)


@pytest.mark.slow
def test_a_constant_velocity_deskew_explains_the_real_sweeps_to_centimetres_not_millimetres(
    shared_data: Path,
) -> None:
    for index in range(3):
        raw, deskewed, times = _newer_sweep(shared_data, index)
        T0 = _start_frame(raw, deskewed, times)
        xi = _constant_velocity(raw, deskewed, times, T0)

        def moving(offsets: FloatArray, xi: FloatArray = xi, T0: FloatArray = T0) -> FloatArray:
            return np.asarray(_se3_exp(offsets[:, None] * xi[None]) @ T0, dtype=float)

        def still(offsets: FloatArray, T0: FloatArray = T0) -> FloatArray:
            return np.repeat(T0[None], len(offsets), axis=0)

        error = np.linalg.norm(_deskewed_by_openlamp(raw, times, moving) - deskewed, axis=1)
        unmoved = np.linalg.norm(_deskewed_by_openlamp(raw, times, still) - deskewed, axis=1)
        # Measured: a handheld sweep turning at 35 to 99 deg/s and moving at 0.7 to 0.9 m/s. The best
        # constant velocity leaves 8 to 48 mm (median; 0.2 to 0.34 m at worst) where no motion leaves
        # 0.4 to 2.0 m (median): it explains most of the motion, not all of it (see the next test).
        assert 20.0 < np.degrees(np.linalg.norm(xi[:3])) < 150.0 and 0.2 < np.linalg.norm(xi[3:]) < 2.0
        assert np.median(error) < 0.1 and np.percentile(error, 99) < 0.5
        assert np.median(unmoved) > 0.3 and np.median(error) < 0.1 * np.median(unmoved)
        assert np.median(error) > 5e-3  # not millimetres: the sweep's motion is not one constant velocity


def _knot_trajectory(
    raw: FloatArray, deskewed: FloatArray, times: FloatArray, T0: FloatArray, step_s: float = 1e-3
) -> tuple[FloatArray, FloatArray]:
    """Poses every ``step_s`` through the sweep (interpolated as openlamp's lie.interpolate does) that
    move raw onto deskewed: Gauss-Newton on left perturbations of the knots, from T0 at every knot."""
    stamps = np.linspace(0.0, times[-1], round(times[-1] / step_s) + 1)
    knots = np.repeat(T0[None], len(stamps), axis=0)
    count = len(stamps)
    upper = np.minimum(stamps.searchsorted(times, side="right"), count - 1)
    lower = upper - 1
    share = (times - stamps[lower]) / (stamps[upper] - stamps[lower])
    for _ in range(10):
        moved = _apply(lie.interpolate(stamps, knots, times), raw)
        error = moved - deskewed
        # d(moved)/d(left twist [omega, v]) = [-skew(moved), I]; a knot's twist reaches a point by its share.
        jacobian = np.concatenate([-lie.skew(moved), np.broadcast_to(np.eye(3), (len(raw), 3, 3))], axis=2)
        normal = np.einsum("nki,nkj->nij", jacobian, jacobian)
        gradient = np.einsum("nki,nk->ni", jacobian, error)
        H = np.zeros((count, count, 6, 6))
        g = np.zeros((count, 6))
        for knot_a, weight_a in ((lower, 1.0 - share), (upper, share)):
            np.add.at(g, knot_a, weight_a[:, None] * gradient)
            for knot_b, weight_b in ((lower, 1.0 - share), (upper, share)):
                np.add.at(H, (knot_a, knot_b), (weight_a * weight_b)[:, None, None] * normal)
        system = H.transpose(0, 2, 1, 3).reshape(6 * count, 6 * count)
        step = np.asarray(np.linalg.solve(system + 1e-9 * np.eye(6 * count), -g.ravel()), dtype=float)
        step = step.reshape(count, 6)
        knots = _se3_exp(step) @ knots
        if np.abs(step).max() < 1e-9:
            break
    return stamps, knots


@pytest.mark.slow
def test_deskew_along_the_sweeps_own_motion_reproduces_the_deskewed_sweeps_to_millimetres(
    shared_data: Path,
) -> None:
    for index in range(3):
        raw, deskewed, times = _newer_sweep(shared_data, index)
        T0 = _start_frame(raw, deskewed, times)
        stamps, knots = _knot_trajectory(raw, deskewed, times, T0)

        def along(offsets: FloatArray, stamps: FloatArray = stamps, knots: FloatArray = knots) -> FloatArray:
            return lie.interpolate(stamps, knots, offsets)

        out = _deskewed_by_openlamp(raw, times, along)
        # deskew applies each point's own pose: exactly what the trajectory says, point by point (at the
        # times deskew asks for: absolute stamps, so rounded to 0.24 us, a few um at 40 m here)...
        asked = (STAMP + times) - STAMP
        np.testing.assert_allclose(out, _apply(lie.interpolate(stamps, knots, asked), raw), rtol=0, atol=1e-9)
        # ...and that reproduces the real deskewed sweep to millimetres (measured: 0.2 to 0.6 mm median,
        # 0.7 to 2.9 mm at the 90th percentile, at most 14 mm), where no motion leaves metres.
        error = np.linalg.norm(out - deskewed, axis=1)
        assert np.median(error) < 1.5e-3 and np.percentile(error, 90) < 5e-3 and error.max() < 0.03
        unmoved = np.linalg.norm(_transform(T0, raw) - deskewed, axis=1)
        assert np.median(unmoved) > 100 * np.median(error)
        # The motion it found turns as the constant velocity did (the same sense and about the same size).
        turned = lie.rotation_angle((np.linalg.inv(T0) @ knots[-1])[None])[0]
        assert np.radians(2.0) < turned < np.radians(12.0)


@pytest.mark.slow
@pytest.mark.parametrize("timed_by", ["driver", "azimuth"])
def test_a_robot_deskews_a_real_sweep_with_its_point_times_into_its_keyed_scan(
    shared_data: Path, timed_by: str
) -> None:
    # The real OS1-64 sweeps through a robot: each with an odometry that follows its own motion (the
    # knots above, at 100 Hz, still before and after), and nothing else. The keyed scan is the sweep
    # in the base frame at its start, deskewed by the robot's fused odometry (0.1 s ticks). "azimuth":
    # the sweep as a driver without a time field gives it, its times read from its azimuths over the
    # sweep's duration as a user sets it (one cloud has no rate to read it from).
    config = RobotConfig()
    for index in range(3):
        raw, deskewed, times = _newer_sweep(shared_data, index)
        T0 = _start_frame(raw, deskewed, times)
        stamps, knots = _knot_trajectory(raw, deskewed, times, T0)
        covariance = np.diag([1e-6] * 3 + [1e-4] * 3)
        messages: list[Any] = []
        for t in np.arange(-1.0, 1.2, 0.01):
            pose = lie.interpolate(stamps, knots, np.array([np.clip(t, 0.0, stamps[-1])]))[0]
            messages.append(Odometry("newer", STAMP + t, "lidar", pose, covariance))
        messages.append(_newer_cloud(raw, times if timed_by == "driver" else np.zeros_like(times)))
        messages.sort(key=lambda m: m.stamp)
        stream = iter(messages) if timed_by == "driver" else with_sweep_times(messages, 0.1)
        robot = replay_robots(stream, config=config)[0]["newer"]
        (key,) = robot.scans.keys()
        assert robot.node_trajectory()[0][0] == pytest.approx(STAMP)
        at_start = _transform(np.linalg.inv(T0), deskewed)  # the real deskewed sweep, in its start frame
        keyed = _median_gap(robot.scans.points(key), at_start)
        # The measure: the filter's own voxel means of the real deskewed sweeps lie 0.12 to 0.13 m
        # (median) from their points, of the raw sweeps 0.31 to 0.90 m. Measured: the keyed scans 0.14
        # to 0.16 m (the fused odometry's 0.1 s ticks follow the sweep's motion less closely).
        ideal = _median_gap(filter_scan(at_start, config.scan_filter), at_start)
        raw_gap = _median_gap(filter_scan(raw, config.scan_filter), at_start)
        assert keyed < ideal + 0.05 and keyed < 0.6 * raw_gap, (index, keyed, ideal, raw_gap)
