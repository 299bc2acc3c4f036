"""PCD and PLY point clouds: the real mine map, real scans, round trips and every malformed input."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest

from openlamp.errors import DataError
from openlamp.io.pointcloud import lzf_decompress, read_pcd, read_ply, write_pcd, write_ply, xyz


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
