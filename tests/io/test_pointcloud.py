"""PCD and PLY point clouds: the real mine map, real scans, round trips and every malformed input."""

from __future__ import annotations

import io
import re
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from openlamp.errors import ConfigError, DataError
from openlamp.io.pointcloud import (
    ScanReport,
    lzf_decompress,
    read_pcd,
    read_ply,
    read_scan,
    write_pcd,
    write_ply,
    xyz,
)


def test_the_real_mine_map_decompresses_to_176758_finite_points(shared_data: Path) -> None:
    cloud = read_pcd(shared_data / "worlds" / "mine_jinchuan_a.pcd")
    assert list(cloud) == ["x", "y", "z", "intensity"]
    points = xyz(cloud)
    assert points.shape == (176758, 3)
    assert np.isfinite(points).all()
    # A mine of about 130 m by 110 m by 130 m: the decoder reproduced liblzf's output byte for byte.
    np.testing.assert_allclose(points.min(axis=0), [-22.26, -96.68, -128.14], atol=0.01)
    np.testing.assert_allclose(points.max(axis=0), [108.41, 15.07, 4.07], atol=0.01)


def test_the_real_small_gicp_scan_reads_as_a_binary_ply(shared_data: Path) -> None:
    cloud = read_ply(shared_data / "scans" / "source.ply")
    assert list(cloud) == ["x", "y", "z", "scalar_intensity"]
    assert xyz(cloud).shape == (69792, 3)


def _cloud() -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    return {
        "x": rng.normal(size=50).astype(np.float32),
        "y": rng.normal(size=50).astype(np.float32),
        "z": rng.normal(size=50),
        "robot": rng.integers(0, 4, size=50).astype(np.uint8),
        "intensity": rng.random(50).astype(np.float32),
    }


@pytest.mark.parametrize(
    ("write", "read"), [(write_pcd, read_pcd), (write_ply, read_ply)], ids=["pcd", "ply"]
)
def test_a_written_cloud_reads_back_exactly_with_every_column(write, read) -> None:  # type: ignore[no-untyped-def]
    cloud = _cloud()
    buffer = io.BytesIO()
    write(cloud, buffer)
    back = read(io.BytesIO(buffer.getvalue()))
    assert list(back) == list(cloud)
    for key, column in cloud.items():
        assert back[key].dtype == column.dtype
        np.testing.assert_array_equal(back[key], column)


def test_ascii_pcd_and_ascii_ply_are_read() -> None:
    pcd = HEADER.replace("3", "2").encode() + b"DATA ascii\n1 2 3\n4 5 6\n"
    np.testing.assert_array_equal(xyz(read_pcd(io.BytesIO(pcd))), [[1, 2, 3], [4, 5, 6]])
    ply = (
        b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
        b"end_header\n1 2 3\n4 5 6\n"
    )
    np.testing.assert_array_equal(xyz(read_ply(io.BytesIO(ply))), [[1, 2, 3], [4, 5, 6]])


def test_lzf_back_references_may_overlap_what_they_write() -> None:
    # A literal "ab", then "copy 4 bytes starting 1 back": each copied byte feeds the next copy.
    assert lzf_decompress(bytes([1, ord("a"), ord("b"), 0x40, 0]), 6) == b"abbbbb"


@pytest.mark.parametrize(
    ("data", "expected", "message"),
    [
        (bytes([5, 1, 2]), 6, "ends inside a literal run"),
        (bytes([0, 1, 0x40]), 4, "ends inside a back-reference"),
        (bytes([0, 1, 0x40, 5]), 4, "points before the start"),
        (bytes([1, 1, 2]), 3, "decompressed to 2 bytes, the header says 3"),
    ],
)
def test_malformed_lzf_data_is_a_data_error(data: bytes, expected: int, message: str) -> None:
    with pytest.raises(DataError, match=message):
        lzf_decompress(data, expected)


HEADER = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 3\nHEIGHT 1\nPOINTS 3\n"


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"VERSION 0.7\nFIELDS x y z\n", "no DATA line"),
        (b"VERSION 0.7\nFIELDS x y z\nPOINTS 3\nDATA binary\n", "missing or has a bad"),
        (HEADER.replace("SIZE 4 4 4", "SIZE 4 4").encode() + b"DATA binary\n", "differ in length"),
        (HEADER.replace("TYPE F F F", "TYPE F F X").encode() + b"DATA binary\n", "unsupported TYPE X"),
        (HEADER.encode() + b"DATA binary\n" + b"\0" * 20, "truncated"),
        (HEADER.encode() + b"DATA binary_compressed\n" + b"\0" * 4, "no size words"),
        (HEADER.encode() + b"DATA binary_compressed\n" + np.array([50, 36], "<u4").tobytes(), "truncated"),
        (HEADER.encode() + b"DATA ascii\n1 2 3\n4 5 6\n", "shape"),
        (HEADER.encode() + b"DATA ascii\n1 2 3\n4 five 6\n7 8 9\n", "bad number"),
        (HEADER.encode() + b"DATA zipped\n", "unsupported PCD DATA kind"),
    ],
)
def test_malformed_pcd_is_a_data_error_naming_the_file(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "bad.pcd"
    path.write_bytes(content)
    with pytest.raises(DataError, match=rf"bad\.pcd.*{message}"):
        read_pcd(path)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"not a ply\n", "not a PLY file"),
        (
            b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nend_header\n\0\0",
            "truncated",
        ),
        (
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty list uchar int idx\nend_header\n",
            "list properties",
        ),
        (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n", "unknown PLY property"),
        (
            b"ply\nformat binary_big_endian 1.0\nelement vertex 1\nproperty float x\nend_header\n",
            "unsupported",
        ),
        (b"ply\nformat ascii 1.0\nelement face 1\nproperty float x\nend_header\n", "first element is vertex"),
    ],
)
def test_malformed_ply_is_a_data_error_naming_the_file(tmp_path: Path, content: bytes, message: str) -> None:
    path = tmp_path / "bad.ply"
    path.write_bytes(content)
    with pytest.raises(DataError, match=rf"bad\.ply.*{message}"):
        read_ply(path)


THREE = np.arange(9, dtype="<f4").tobytes()
PLY_X = b"ply\nformat binary_little_endian 1.0\nelement vertex {n}\nproperty float x\n{more}end_header\n"


@pytest.mark.parametrize(
    ("content", "message"),
    [
        # A negative count once read the whole body (numpy's count=-1).
        (
            HEADER.replace("POINTS 3", "POINTS -5").encode() + b"DATA binary\n" + THREE,
            "POINTS -5: a point count",
        ),
        (
            HEADER.replace("WIDTH 3", "WIDTH 2").encode() + b"DATA binary\n" + THREE,
            "WIDTH 2 x HEIGHT 1 is not",
        ),
        (HEADER.replace("COUNT 1 1 1", "COUNT 1 0 1").encode() + b"DATA binary\n", "each field counts 1"),
        (
            HEADER.encode() + b"DATA binary_compressed\n" + np.array([4, 4000], "<u4").tobytes() + b"\0" * 4,
            "unpacks to 4,000 bytes, its POINTS 3 and fields need 36",
        ),
    ],
)
def test_pcd_counts_are_checked_against_the_data(tmp_path: Path, content: bytes, message: str) -> None:
    _refused_in_one_line(tmp_path / "counts.pcd", content, read_pcd, message)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (
            PLY_X.replace(b"{n}", b"0").replace(b"{more}", b"") + THREE,
            "holds 9 more vertices than its element vertex 0",
        ),
        (PLY_X.replace(b"{n}", b"-2").replace(b"{more}", b"") + THREE, "element vertex -2: a vertex count"),
        (PLY_X.replace(b"{n}", b"many").replace(b"{more}", b"") + THREE, "'many' is not a whole number"),
        (b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nend_header\n1\n2\n", "2 more lines"),
        (b"ply\nformat ascii 1.0\nelement vertex\nproperty float x\nend_header\n", "is incomplete"),
    ],
)
def test_ply_counts_are_checked_against_the_data(tmp_path: Path, content: bytes, message: str) -> None:
    _refused_in_one_line(tmp_path / "counts.ply", content, read_ply, message)


def _refused_in_one_line(path: Path, content: bytes, reader: Callable[[Path], object], message: str) -> None:
    """Write ``content`` to ``path`` and check ``reader`` refuses it in one line naming the file."""
    path.write_bytes(content)
    with pytest.raises(DataError, match=rf"{re.escape(path.name)}: .*{message}") as err:
        reader(path)
    assert "\n" not in str(err.value)


def test_data_after_the_vertices_is_allowed_when_another_element_follows(tmp_path: Path) -> None:
    path = tmp_path / "faces.ply"
    path.write_bytes(
        PLY_X.replace(b"{n}", b"2").replace(b"{more}", b"element face 1\nproperty uchar k\n") + THREE
    )
    assert read_ply(path)["x"].tolist() == [0.0, 1.0]
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nend_header\n\n")
    assert read_ply(path)["x"].shape == (0,)


def test_a_missing_point_cloud_file_is_a_data_error(tmp_path: Path) -> None:
    with pytest.raises(DataError, match="cannot read point cloud"):
        read_pcd(tmp_path / "nope.pcd")


@pytest.mark.parametrize(
    ("cloud", "message"),
    [
        ({"x": np.zeros(3), "y": np.zeros(3)}, "needs x, y and z"),
        ({"x": np.zeros(3), "y": np.zeros(3), "z": np.zeros(4)}, "one length"),
        (
            {"x": np.zeros(3), "y": np.zeros(3), "z": np.zeros(3), "ok": np.zeros(3, dtype=bool)},
            "cannot hold",
        ),
    ],
)
def test_writing_a_bad_cloud_is_a_data_error(cloud: dict[str, np.ndarray], message: str) -> None:
    for write in (write_pcd, write_ply):
        with pytest.raises(DataError, match=message):
            write(cloud, io.BytesIO())


# ------------------------------------------------------------------------------------------ read_scan


def _lidar_rows(n: int, seed: int = 0) -> np.ndarray:
    """(n, 4) float32 rows a spinning lidar could give: x, y spread around it, z narrow, KITTI intensity."""
    rng = np.random.default_rng(seed)
    azimuth = rng.uniform(-np.pi, np.pi, n)
    distance = rng.uniform(2.0, 40.0, n)
    z = rng.uniform(-1.8, 1.0, n)
    intensity = rng.uniform(0.0, 1.0, n)
    return np.stack([distance * np.cos(azimuth), distance * np.sin(azimuth), z, intensity], 1).astype("<f4")


def _bin(tmp_path: Path, rows: np.ndarray, name: str = "scan.bin") -> Path:
    path = tmp_path / name
    path.write_bytes(np.ascontiguousarray(rows, dtype="<f4").tobytes())
    return path


@pytest.mark.parametrize(
    ("points", "columns", "how"),
    [
        (1001, 3, "by size"),  # 12 012 bytes: a multiple of 12, not of 16
        (1001, 4, "by size"),  # 16 016 bytes: a multiple of 16, not of 12
        (1200, 3, "by data"),  # 14 400 bytes: both fit, the data decide
        (1200, 4, "by data"),  # 19 200 bytes: both fit
    ],
)
def test_a_raw_bin_scan_is_read_with_its_true_column_count(
    tmp_path: Path, points: int, columns: int, how: str
) -> None:
    rows = _lidar_rows(points)[:, :columns]
    report = ScanReport()
    cloud = read_scan(_bin(tmp_path, rows), report=report)
    assert list(cloud) == ["x", "y", "z", "intensity"][:columns]
    for k, column in enumerate(cloud.values()):
        assert column.dtype == np.float32
        np.testing.assert_array_equal(column, rows[:, k])
    assert report.points == points and report.nonfinite == 0
    assert report.layout.startswith(f"bin {columns} float32 columns ({how}")


def test_an_intensity_in_0_to_255_is_read_as_a_fourth_column_too(tmp_path: Path) -> None:
    rows = _lidar_rows(1200)
    rows[:, 3] = np.round(rows[:, 3] * 255.0)
    assert list(read_scan(_bin(tmp_path, rows))) == ["x", "y", "z", "intensity"]


def test_columns_overrides_the_guess_and_extra_columns_are_numbered(tmp_path: Path) -> None:
    rows = np.concatenate([_lidar_rows(1200), np.ones((1200, 2), "<f4")], axis=1)  # 6 columns: 28 800 bytes
    cloud = read_scan(_bin(tmp_path, rows), columns=6)
    assert list(cloud) == ["x", "y", "z", "intensity", "column4", "column5"]
    np.testing.assert_array_equal(xyz(cloud), rows[:, :3])
    # Forced to a wrong but fitting row length, the reader does as told (the override is the user's word).
    assert len(read_scan(_bin(tmp_path, _lidar_rows(1200)), columns=3)["x"]) == 1600


def test_a_bin_scan_whose_layout_the_data_cannot_tell_asks_for_columns(tmp_path: Path) -> None:
    # A 3-column scan in the positive octant within 255 m, its columns alike: an intensity-like fourth
    # "column" but distinct columns in rows of 3, so the two tests disagree.
    rows = _lidar_rows(1200)[:, :3]
    rows = np.abs(rows) * np.array([1.0, 1.0, 0.1], "<f4")
    with pytest.raises(DataError, match=r"scan\.bin: 14400 bytes fit rows of 3 and of 4 .* pass columns=3"):
        read_scan(_bin(tmp_path, rows))


def test_non_finite_rows_are_kept_and_counted(tmp_path: Path) -> None:
    rows = _lidar_rows(1001)
    rows[[3, 10, 500], 0] = np.nan
    rows[7, 2] = np.inf
    report = ScanReport()
    cloud = read_scan(_bin(tmp_path, rows), report=report)
    assert len(cloud["x"]) == 1001  # kept: per-point side files (times) stay aligned row for row
    assert report.nonfinite == 4


@pytest.mark.parametrize(
    ("content", "columns", "error", "message"),
    [
        (b"", None, DataError, r"scan\.bin: the scan file is empty"),
        (b"\0" * 20, None, DataError, r"scan\.bin: 20 bytes are not whole rows of 3 or 4 float32"),
        (b"\0" * 36, 4, DataError, r"36 bytes are not whole rows of 4 float32 \(16 bytes\)"),
        (b"\0" * 48, 2, ConfigError, r"columns must be a whole number"),
        (b"\0" * 48, True, ConfigError, r"columns must be a whole number"),
    ],
)
def test_a_bad_bin_scan_is_one_data_error_naming_the_file(
    tmp_path: Path, content: bytes, columns: int | None, error: type[Exception], message: str
) -> None:
    path = tmp_path / "scan.bin"
    path.write_bytes(content)
    with pytest.raises(error, match=message):
        read_scan(path, columns=columns)


@pytest.mark.parametrize("points", [1001, 1200])  # 3 columns by size; both fit (the data would be asked)
def test_a_float64_bin_file_is_refused_as_not_float32(tmp_path: Path, points: int) -> None:
    path = tmp_path / "scan.bin"
    path.write_bytes(_lidar_rows(points)[:, :3].astype("<f8").tobytes())
    with pytest.raises(DataError, match=r"scan\.bin: it holds values of .*: not a float32 x, y, z scan"):
        read_scan(path)


def test_a_truncated_bin_scan_is_refused(tmp_path: Path) -> None:
    path = _bin(tmp_path, _lidar_rows(1001))
    path.write_bytes(path.read_bytes()[:-6])
    with pytest.raises(DataError, match="not whole rows"):
        read_scan(path)


def test_an_npy_scan_is_read_as_columns_or_by_its_field_names(tmp_path: Path) -> None:
    rows = _lidar_rows(50).astype(np.float64)
    np.save(tmp_path / "table.npy", rows)
    cloud = read_scan(tmp_path / "table.npy")
    assert list(cloud) == ["x", "y", "z", "intensity"]
    np.testing.assert_array_equal(np.stack(list(cloud.values()), axis=1), rows)

    table = np.zeros(50, dtype=[("ring", "<u2"), ("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("t", "<f8")])
    for k, name in enumerate("xyz"):
        table[name] = rows[:, k]
    table["ring"] = np.arange(50)
    np.save(tmp_path / "fields.npy", table)
    cloud = read_scan(tmp_path / "fields.npy")
    assert list(cloud) == ["ring", "x", "y", "z", "t"]
    assert cloud["ring"].dtype == np.uint16
    np.testing.assert_array_equal(xyz(cloud), rows[:, :3].astype(np.float32))


def test_npy_non_finite_rows_are_counted(tmp_path: Path) -> None:
    rows = _lidar_rows(20)
    rows[5] = np.nan
    np.save(tmp_path / "scan.npy", rows)
    report = ScanReport()
    assert len(read_scan(tmp_path / "scan.npy", report=report)["x"]) == 20
    assert (report.points, report.nonfinite, report.layout) == (20, 1, "npy 4 float32 columns")


@pytest.mark.parametrize(
    ("array", "message"),
    [
        (np.zeros((10, 2)), r"must be \(N, K\) with K >= 3"),
        (np.zeros(10), r"must be \(N, K\)"),
        (np.zeros((10, 3), dtype=np.int32), "must hold floats"),
        (np.zeros((2, 5), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4")]), "must be 1-D"),
        (np.zeros(5, dtype=[("x", "<f4"), ("y", "<f4")]), "needs x, y and z"),
    ],
)
def test_a_bad_npy_scan_is_a_data_error_naming_the_file(
    tmp_path: Path, array: np.ndarray, message: str
) -> None:
    np.save(tmp_path / "scan.npy", array)
    with pytest.raises(DataError, match=rf"scan\.npy: .*{message}"):
        read_scan(tmp_path / "scan.npy")


@pytest.mark.parametrize(
    "content",
    [b"", b"not an npy file at all", None],  # None: a real .npy cut short
    ids=["empty", "not-npy", "truncated"],
)
def test_an_unreadable_npy_scan_is_a_data_error(tmp_path: Path, content: bytes | None) -> None:
    path = tmp_path / "scan.npy"
    np.save(path, _lidar_rows(100))
    path.write_bytes(path.read_bytes()[:-100] if content is None else content)
    with pytest.raises(DataError, match=r"scan\.npy: not a readable \.npy array"):
        read_scan(path)


def test_an_npy_of_python_objects_is_refused(tmp_path: Path) -> None:
    np.save(tmp_path / "scan.npy", np.array([{"x": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(DataError, match=r"not a readable \.npy array"):
        read_scan(tmp_path / "scan.npy")


def test_read_scan_reads_pcd_and_ply_as_their_readers_do(tmp_path: Path) -> None:
    cloud = _cloud()
    cloud["x"][3] = np.nan
    for suffix, write, read in ((".pcd", write_pcd, read_pcd), (".ply", write_ply, read_ply)):
        path = tmp_path / f"scan{suffix.upper()}"  # the suffix in any case
        write(cloud, path)
        report = ScanReport()
        back = read_scan(path, report=report)
        assert list(back) == list(read(path))
        np.testing.assert_array_equal(xyz(back), xyz(cloud))
        assert (report.layout, report.points, report.nonfinite) == (suffix[1:], 50, 1)


def test_a_pcd_scan_without_xyz_names_the_file(tmp_path: Path) -> None:
    write_pcd(
        {"x": np.zeros(3, np.float32), "y": np.zeros(3, np.float32), "z": np.zeros(3)}, tmp_path / "a.pcd"
    )
    text = (tmp_path / "a.pcd").read_bytes().replace(b"FIELDS x y z", b"FIELDS a b c")
    (tmp_path / "a.pcd").write_bytes(text)
    with pytest.raises(DataError, match=r"a\.pcd: a point cloud needs x, y and z"):
        read_scan(tmp_path / "a.pcd")


def test_read_scan_refuses_unknown_suffixes_missing_files_and_misplaced_columns(tmp_path: Path) -> None:
    with pytest.raises(
        DataError, match=r"unknown scan file suffix '\.las': openlamp reads \.bin, \.npy, \.pcd"
    ):
        read_scan(tmp_path / "scan.las")
    with pytest.raises(DataError, match="cannot read point cloud"):
        read_scan(tmp_path / "missing.bin")
    with pytest.raises(DataError, match="cannot read point cloud"):
        read_scan(tmp_path / "missing.npy")
    with pytest.raises(ConfigError, match=r"columns= is for raw \.bin scans"):
        read_scan(tmp_path / "scan.pcd", columns=4)
