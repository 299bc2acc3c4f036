"""Point-cloud files: PCD (ascii, binary, binary_compressed) and PLY (ascii, binary little endian).

A cloud is a dict of named 1-D numpy columns (``x``, ``y``, ``z`` and any others, such as
``intensity`` or ``robot``), all of one length. Readers accept paths or binary streams; every
malformed file is a DataError that names the file.
"""

from __future__ import annotations

import io
from collections.abc import Mapping
from pathlib import Path
from typing import BinaryIO

import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.errors import DataError
from openlamp.io.files import read_bytes, write_bytes

Cloud = dict[str, np.ndarray]
Source = str | Path | BinaryIO

_PCD_TYPES = {
    ("F", 4): np.float32, ("F", 8): np.float64,
    ("U", 1): np.uint8, ("U", 2): np.uint16, ("U", 4): np.uint32, ("U", 8): np.uint64,
    ("I", 1): np.int8, ("I", 2): np.int16, ("I", 4): np.int32, ("I", 8): np.int64,
}  # fmt: skip
_PLY_TYPES = {
    "char": np.int8, "int8": np.int8, "uchar": np.uint8, "uint8": np.uint8,
    "short": np.int16, "int16": np.int16, "ushort": np.uint16, "uint16": np.uint16,
    "int": np.int32, "int32": np.int32, "uint": np.uint32, "uint32": np.uint32,
    "float": np.float32, "float32": np.float32, "double": np.float64, "float64": np.float64,
}  # fmt: skip
_PLY_NAMES = {np.dtype(v): k for k, v in _PLY_TYPES.items() if not k[-1].isdigit()}


def lzf_decompress(data: bytes, expected: int) -> bytes:
    """Decompress LZF (liblzf's format, used by PCD's binary_compressed) to ``expected`` bytes."""
    out = bytearray()
    i, n = 0, len(data)
    while i < n:
        ctrl = data[i]
        i += 1
        if ctrl < 32:  # a literal run of ctrl + 1 bytes
            end = i + ctrl + 1
            if end > n:
                raise DataError("LZF data ends inside a literal run")
            out += data[i:end]
            i = end
            continue
        length = ctrl >> 5
        if length == 7:
            if i >= n:
                raise DataError("LZF data ends inside a back-reference")
            length += data[i]
            i += 1
        if i >= n:
            raise DataError("LZF data ends inside a back-reference")
        start = len(out) - ((ctrl & 0x1F) << 8) - data[i] - 1
        i += 1
        if start < 0:
            raise DataError("LZF back-reference points before the start of the data")
        for k in range(length + 2):  # may overlap what it writes, so byte by byte
            out.append(out[start + k])
    if len(out) != expected:
        raise DataError(f"LZF data decompressed to {len(out)} bytes, the header says {expected}")
    return bytes(out)


def read_pcd(source: Source) -> Cloud:
    """Read a PCD file (ascii, binary or binary_compressed) into named columns."""
    name, raw = read_bytes(source, "point cloud")
    header, offset = _pcd_header(name, raw)
    fields, dtypes, counts, points, kind = _pcd_layout(name, header)
    body = raw[offset:]
    if kind == "ascii":
        return _pcd_ascii(name, body, fields, dtypes, counts, points)
    if kind == "binary":
        layout = zip(fields, dtypes, counts, strict=True)
        row = np.dtype([(f"{f}_{k}", d) for f, d, c in layout for k in range(c)])
        if len(body) < row.itemsize * points:
            raise DataError(f"{name}: binary PCD is truncated ({len(body)} of {row.itemsize * points} bytes)")
        table = np.frombuffer(body, dtype=row, count=points)
        return _columns(table, fields, counts)
    if kind == "binary_compressed":
        return _pcd_compressed(name, body, fields, dtypes, counts, points)
    raise DataError(f"{name}: unsupported PCD DATA kind {kind!r}")


def _pcd_header(name: str, raw: bytes) -> tuple[dict[str, list[str]], int]:
    """A PCD header's lines by their upper-case keyword, and the offset of the data after DATA."""
    header: dict[str, list[str]] = {}
    offset = 0
    while True:
        end = raw.find(b"\n", offset)
        if end < 0:
            raise DataError(f"{name}: PCD header has no DATA line")
        line = raw[offset:end].decode("ascii", errors="replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        header[key.upper()] = values
        if key.upper() == "DATA":
            return header, offset


def _pcd_layout(
    name: str, header: dict[str, list[str]]
) -> tuple[list[str], list[np.dtype], list[int], int, str]:
    """Fields, their dtypes and counts, the point count and the DATA kind of a PCD header."""
    try:
        fields = header["FIELDS"]
        sizes = [int(v) for v in header["SIZE"]]
        types = header["TYPE"]
        counts = [int(v) for v in header.get("COUNT", ["1"] * len(fields))]
        points = int(header["POINTS"][0])
        kind = header["DATA"][0]
    except (KeyError, IndexError, ValueError) as err:
        raise DataError(f"{name}: PCD header is missing or has a bad {err}") from None
    if not len(fields) == len(sizes) == len(types) == len(counts):
        raise DataError(f"{name}: PCD header's FIELDS, SIZE, TYPE and COUNT differ in length")
    dtypes: list[np.dtype] = []
    for field, t, s in zip(fields, types, sizes, strict=True):
        scalar = _PCD_TYPES.get((t, s))
        if scalar is None:
            raise DataError(f"{name}: field {field} has unsupported TYPE {t} SIZE {s}")
        dtypes.append(np.dtype(scalar))
    return fields, dtypes, counts, points, kind


def _pcd_compressed(
    name: str, body: bytes, fields: list[str], dtypes: list[np.dtype], counts: list[int], points: int
) -> Cloud:
    """The columns of a binary_compressed PCD body (LZF, then column after column)."""
    if len(body) < 8:
        raise DataError(f"{name}: binary_compressed PCD has no size words")
    packed, unpacked = np.frombuffer(body[:8], dtype="<u4")
    if len(body) < 8 + int(packed):
        raise DataError(f"{name}: binary_compressed PCD is truncated")
    try:
        data = lzf_decompress(body[8 : 8 + int(packed)], int(unpacked))
    except DataError as err:
        raise DataError(f"{name}: {err}") from None
    # The decompressed data is column after column (all x, then all y, ...).
    cloud: Cloud = {}
    pos = 0
    for field, dtype, count in zip(fields, dtypes, counts, strict=True):
        nbytes = dtype.itemsize * count * points
        if pos + nbytes > len(data):
            raise DataError(f"{name}: binary_compressed PCD holds fewer points than POINTS says")
        column = np.frombuffer(data, dtype=dtype, count=count * points, offset=pos)
        cloud[field] = column.reshape(points, count)[:, 0].copy() if count > 1 else column.copy()
        pos += nbytes
    return cloud


def _pcd_ascii(
    name: str, body: bytes, fields: list[str], dtypes: list[np.dtype], counts: list[int], points: int
) -> Cloud:
    width = sum(counts)
    try:
        values = np.loadtxt(io.BytesIO(body), dtype=np.float64, ndmin=2)
    except ValueError as err:
        raise DataError(f"{name}: ascii PCD has a bad number: {err}") from None
    if values.shape != (points, width) and not (points == 0 and values.size == 0):
        raise DataError(f"{name}: ascii PCD has shape {values.shape}, the header says ({points}, {width})")
    cloud: Cloud = {}
    col = 0
    for field, dtype, count in zip(fields, dtypes, counts, strict=True):
        cloud[field] = values[:, col].astype(dtype) if values.size else np.zeros(0, dtype)
        col += count
    return cloud


def _columns(table: np.ndarray, fields: list[str], counts: list[int]) -> Cloud:
    return {f: np.array(table[f"{f}_0"]) for f, _ in zip(fields, counts, strict=True)}


def _check_cloud(cloud: Mapping[str, np.ndarray]) -> int:
    if not all(k in cloud for k in ("x", "y", "z")):
        raise DataError(f"a point cloud needs x, y and z columns, got {sorted(cloud)}")
    lengths = {np.asarray(v).shape for v in cloud.values()}
    if len(lengths) != 1 or len(next(iter(lengths))) != 1:
        raise DataError(f"point cloud columns must be 1-D and of one length, got shapes {sorted(lengths)}")
    return int(next(iter(lengths))[0])


def write_pcd(cloud: Mapping[str, np.ndarray], target: str | Path | BinaryIO) -> None:
    """Write a binary PCD file with every column of ``cloud``."""
    points = _check_cloud(cloud)
    names = list(cloud)
    codes = {v: k for k, v in _PCD_TYPES.items()}
    kinds = []
    for key in names:
        dtype = np.asarray(cloud[key]).dtype
        code = codes.get(dtype.type)
        if code is None:
            raise DataError(f"column {key} has dtype {dtype}, which PCD cannot hold")
        kinds.append(code)
    header = (
        "# .PCD v0.7 - Point Cloud Data file format (openlamp)\nVERSION 0.7\n"
        f"FIELDS {' '.join(names)}\nSIZE {' '.join(str(s) for _, s in kinds)}\n"
        f"TYPE {' '.join(t for t, _ in kinds)}\nCOUNT {' '.join('1' for _ in names)}\n"
        f"WIDTH {points}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA binary\n"
    )
    row = np.dtype([(k, np.asarray(cloud[k]).dtype) for k in names])
    table = np.empty(points, dtype=row)
    for key in names:
        table[key] = cloud[key]
    write_bytes(target, header.encode("ascii") + table.tobytes())


def read_ply(source: Source) -> Cloud:
    """Read the vertex element of a PLY file (ascii or binary little endian) into named columns."""
    name, raw = read_bytes(source, "point cloud")
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise DataError(f"{name}: not a PLY file (no 'ply' magic or no end_header)")
    fmt, vertices, props = _ply_header(name, raw[:end].decode("ascii", errors="replace").splitlines())
    body = raw[raw.find(b"\n", end) + 1 :]
    if fmt == "binary_little_endian":
        row = np.dtype([(p, d.newbyteorder("<")) for p, d in props])
        if len(body) < row.itemsize * vertices:
            needed = row.itemsize * vertices
            raise DataError(f"{name}: binary PLY is truncated ({len(body)} of {needed} bytes)")
        table = np.frombuffer(body, dtype=row, count=vertices)
        return {p: np.array(table[p], dtype=d) for p, d in props}
    if fmt == "ascii":
        try:
            values = np.loadtxt(io.BytesIO(body), dtype=np.float64, ndmin=2, max_rows=vertices)
        except ValueError as err:
            raise DataError(f"{name}: ascii PLY has a bad number: {err}") from None
        if values.shape[0] != vertices or values.shape[1] < len(props):
            raise DataError(f"{name}: ascii PLY has {values.shape[0]} vertices, the header says {vertices}")
        return {p: values[:, i].astype(d) for i, (p, d) in enumerate(props)}
    raise DataError(f"{name}: unsupported PLY format {fmt!r}")


def _ply_header(name: str, lines: list[str]) -> tuple[str, int, list[tuple[str, np.dtype]]]:
    """A PLY header's format, vertex count and vertex properties (the vertex element must come first)."""
    fmt, vertices, props = "", -1, []
    current = ""
    for line in lines[1:]:
        tokens = line.split()
        if not tokens or tokens[0] in ("comment", "obj_info"):
            continue
        if tokens[0] == "format":
            fmt = tokens[1]
        elif tokens[0] == "element":
            current = tokens[1]
            if current == "vertex":
                vertices = int(tokens[2])
            elif vertices < 0:
                raise DataError(f"{name}: openlamp reads PLY files whose first element is vertex")
        elif tokens[0] == "property" and current == "vertex":
            props.append((tokens[2], _ply_property(name, tokens)))
    if vertices < 0 or not props:
        raise DataError(f"{name}: PLY header has no vertex element with properties")
    return fmt, vertices, props


def _ply_property(name: str, tokens: list[str]) -> np.dtype:
    """The dtype of a vertex property line (``property float x``); lists are refused."""
    if tokens[1] == "list":
        raise DataError(f"{name}: vertex list properties are not supported")
    dtype = _PLY_TYPES.get(tokens[1])
    if dtype is None:
        raise DataError(f"{name}: unknown PLY property type {tokens[1]!r}")
    return np.dtype(dtype)


def write_ply(cloud: Mapping[str, np.ndarray], target: str | Path | BinaryIO) -> None:
    """Write a binary little-endian PLY file with every column of ``cloud`` as a vertex property."""
    points = _check_cloud(cloud)
    names = list(cloud)
    lines = ["ply", "format binary_little_endian 1.0", "comment openlamp", f"element vertex {points}"]
    for key in names:
        dtype = np.asarray(cloud[key]).dtype
        if dtype not in _PLY_NAMES:
            raise DataError(f"column {key} has dtype {dtype}, which PLY cannot hold")
        lines.append(f"property {_PLY_NAMES[dtype]} {key}")
    lines.append("end_header")
    row = np.dtype([(k, np.asarray(cloud[k]).dtype.newbyteorder("<")) for k in names])
    table = np.empty(points, dtype=row)
    for key in names:
        table[key] = cloud[key]
    write_bytes(target, ("\n".join(lines) + "\n").encode("ascii") + table.tobytes())


def xyz(cloud: Mapping[str, np.ndarray]) -> FloatArray:
    """Return the cloud's points as an (N, 3) float64 array."""
    _check_cloud(cloud)
    return np.stack([np.asarray(cloud[k], dtype=np.float64) for k in ("x", "y", "z")], axis=1)
