"""Point-cloud files: PCD (ascii, binary, binary_compressed), PLY (ascii, binary little endian), and
for single scans also numpy ``.npy`` arrays and KITTI-style raw float32 ``.bin`` files (``read_scan``).

A cloud is a dict of named 1-D numpy columns (``x``, ``y``, ``z`` and any others, such as
``intensity`` or ``robot``), all of one length. Readers accept paths or binary streams (``read_scan``
a path: it dispatches on the suffix); every malformed file is a DataError that names the file.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from openlamp.core.geometry import FloatArray
from openlamp.errors import ConfigError, DataError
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
        # Bytes beyond POINTS are left, as PCL leaves them: real files carry them (LOCUS's garage scans).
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
    _check_unique(name, fields, "PCD field")
    _check_pcd_counts(name, header, points, counts)
    dtypes: list[np.dtype] = []
    for field, t, s in zip(fields, types, sizes, strict=True):
        scalar = _PCD_TYPES.get((t, s))
        if scalar is None:
            raise DataError(f"{name}: field {field} has unsupported TYPE {t} SIZE {s}")
        dtypes.append(np.dtype(scalar))
    return fields, dtypes, counts, points, kind


def _check_unique(name: str, names: list[str], what: str) -> None:
    """Refuse a column named twice (numpy cannot make a record of it, and which one is x?)."""
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        raise DataError(f"{name}: {what} {', '.join(twice)} is given more than once")


def _check_pcd_counts(name: str, header: dict[str, list[str]], points: int, counts: list[int]) -> None:
    """Refuse a negative POINTS or COUNT, and a WIDTH x HEIGHT that is not POINTS."""
    if points < 0:
        raise DataError(f"{name}: PCD header says POINTS {points}: a point count is 0 or more")
    if any(c < 1 for c in counts):
        raise DataError(
            f"{name}: PCD header's COUNT {' '.join(map(str, counts))}: each field counts 1 or more"
        )
    try:
        width, height = int(header.get("WIDTH", [points])[0]), int(header.get("HEIGHT", [1])[0])
    except (IndexError, ValueError):
        raise DataError(f"{name}: PCD header has a bad WIDTH or HEIGHT") from None
    if width * height != points:
        raise DataError(f"{name}: PCD header's WIDTH {width} x HEIGHT {height} is not its POINTS {points}")


def _pcd_compressed(
    name: str, body: bytes, fields: list[str], dtypes: list[np.dtype], counts: list[int], points: int
) -> Cloud:
    """The columns of a binary_compressed PCD body (LZF, then column after column)."""
    if len(body) < 8:
        raise DataError(f"{name}: binary_compressed PCD has no size words")
    packed, unpacked = np.frombuffer(body[:8], dtype="<u4")
    if len(body) < 8 + int(packed):
        raise DataError(f"{name}: binary_compressed PCD is truncated")
    expected = sum(d.itemsize * c for d, c in zip(dtypes, counts, strict=True)) * points
    if int(unpacked) != expected:
        raise DataError(
            f"{name}: binary_compressed PCD unpacks to {int(unpacked):,} bytes, its POINTS {points:,} "
            f"and fields need {expected:,}"
        )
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
    fmt, vertices, props, more = _ply_header(name, raw[:end].decode("ascii", errors="replace").splitlines())
    body = raw[raw.find(b"\n", end) + 1 :]
    if fmt == "binary_little_endian":
        row = np.dtype([(p, d.newbyteorder("<")) for p, d in props])
        needed = row.itemsize * vertices
        if len(body) < needed:
            raise DataError(f"{name}: binary PLY is truncated ({len(body)} of {needed} bytes)")
        if not more and len(body) - needed >= row.itemsize:
            # No element follows the vertices: whole vertices beyond the count mean a wrong header.
            whole = (len(body) - needed) // row.itemsize
            raise DataError(
                f"{name}: binary PLY holds {whole:,} more vertices than its element vertex {vertices:,}"
            )
        table = np.frombuffer(body, dtype=row, count=vertices)
        return {p: np.array(table[p], dtype=d) for p, d in props}
    if fmt == "ascii":
        return _ply_ascii(name, body, vertices, props, more)
    raise DataError(f"{name}: unsupported PLY format {fmt!r}")


def _ply_ascii(name: str, body: bytes, vertices: int, props: list[tuple[str, np.dtype]], more: bool) -> Cloud:
    """The vertex columns of an ascii PLY body; with no element after the vertices, nothing may follow."""
    try:
        values = (
            np.loadtxt(io.BytesIO(body), dtype=np.float64, ndmin=2, max_rows=vertices)
            if vertices
            else np.zeros((0, len(props)))
        )
    except ValueError as err:
        raise DataError(f"{name}: ascii PLY has a bad number: {err}") from None
    if values.shape[0] != vertices or values.shape[1] < len(props):
        raise DataError(f"{name}: ascii PLY has {values.shape[0]} vertices, the header says {vertices}")
    if not more:
        rest = [line for line in body.splitlines()[vertices:] if line.strip()]
        if rest:
            raise DataError(
                f"{name}: ascii PLY has {len(rest):,} more lines than its element vertex {vertices:,}"
            )
    return {p: values[:, i].astype(d) for i, (p, d) in enumerate(props)}


def _ply_header(name: str, lines: list[str]) -> tuple[str, int, list[tuple[str, np.dtype]], bool]:
    """A PLY header's format, vertex count and vertex properties (the vertex element must come first),
    and whether another element follows the vertices."""
    fmt, vertices, props, more = "", -1, [], False
    current = ""
    for line in lines[1:]:
        tokens = line.split()
        if not tokens or tokens[0] in ("comment", "obj_info"):
            continue
        if len(tokens) < 2 or (tokens[0] in ("element", "property") and len(tokens) < 3):
            raise DataError(f"{name}: PLY header line {line.strip()!r} is incomplete")
        if tokens[0] == "format":
            fmt = tokens[1]
        elif tokens[0] == "element":
            current = tokens[1]
            vertices, other = _ply_element(name, tokens, vertices)
            more = more or other
        elif tokens[0] == "property" and current == "vertex":
            props.append((tokens[2], _ply_property(name, tokens)))
    if vertices < 0 or not props:
        raise DataError(f"{name}: PLY header has no vertex element with properties")
    _check_unique(name, [p for p, _ in props], "vertex property")
    return fmt, vertices, props, more


def _ply_element(name: str, tokens: list[str], vertices: int) -> tuple[int, bool]:
    """After an ``element`` line: the vertex count (-1 while none was read), and whether it is another
    element than the vertices (which must come first, and once)."""
    if tokens[1] != "vertex":
        if vertices < 0:
            raise DataError(f"{name}: openlamp reads PLY files whose first element is vertex")
        return vertices, True
    if vertices >= 0:
        raise DataError(f"{name}: PLY header has two vertex elements")
    return _ply_count(name, tokens[2]), False


def _ply_count(name: str, text: str) -> int:
    """A PLY element vertex count: a whole number, 0 or more."""
    try:
        count = int(text)
    except ValueError:
        raise DataError(f"{name}: PLY element vertex {text!r} is not a whole number") from None
    if count < 0:
        raise DataError(f"{name}: PLY element vertex {count}: a vertex count is 0 or more")
    return count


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


# ------------------------------------------------------------------------------------------ single scans

# A lidar sees no farther than a few hundred metres: a coordinate beyond this is not a float32 range
# but bytes of another layout read as float32 (a float64 file, a header, a wrong column count).
_MAX_COORDINATE_M = 1e5
# Per-column structure: in the true row layout the columns differ (x and y spread wide, z narrow,
# intensity smaller still), so the median magnitude of the columns differs by a factor of several;
# read with the wrong row length every column mixes all of them and the medians agree within a few %.
_DISTINCT_COLUMNS = 1.5
_COLUMN_NAMES = ("x", "y", "z", "intensity")


@dataclass
class ScanReport:
    """What ``read_scan`` found: the file's layout, its point count, and the rows without a finite point.

    Rows whose x, y or z is NaN or infinite are kept (so that side files such as per-point times stay
    aligned row for row) and counted in ``nonfinite``; ``filter_scan`` drops them.
    """

    layout: str = ""
    points: int = 0
    nonfinite: int = 0


def read_scan(path: str | Path, columns: int | None = None, report: ScanReport | None = None) -> Cloud:
    """Read one lidar scan (``.pcd``, ``.ply``, ``.npy`` or KITTI-style ``.bin``) into named columns.

    ``.npy``: an (N, K) float array, K >= 3 (x, y, z, then ``intensity``, then ``column4``, ...), or a
    structured array read by its field names (x, y and z needed). ``.bin``: raw little-endian float32
    rows of x, y, z or x, y, z, intensity; ``columns`` says how many, else the file's size and, when
    both fit, its data decide (see ``bin_columns``). ``report`` receives the layout read and the count
    of rows without a finite point (kept, see ``ScanReport``). Every bad file is a one-line DataError.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    reader = _SCAN_READERS.get(suffix)
    if reader is None:
        known = ", ".join(sorted(_SCAN_READERS))
        raise DataError(f"{path}: unknown scan file suffix {path.suffix!r}: openlamp reads {known}")
    if columns is not None and suffix != ".bin":
        raise ConfigError(f"{path}: columns= is for raw .bin scans; a {suffix} file says its own layout")
    if columns is not None and (isinstance(columns, bool) or not isinstance(columns, int) or columns < 3):
        raise ConfigError(
            f"{path}: columns must be a whole number, at least 3 (x, y, z, ...), got {columns!r}"
        )
    cloud, layout = reader(path, columns)
    try:
        points = _check_cloud(cloud)
    except DataError as err:
        raise DataError(f"{path}: {err}") from None
    finite = np.isfinite(cloud["x"]) & np.isfinite(cloud["y"]) & np.isfinite(cloud["z"])
    if report is not None:
        report.layout, report.points, report.nonfinite = layout, points, int(points - finite.sum())
    return cloud


def _scan_pcd(path: Path, columns: int | None) -> tuple[Cloud, str]:
    return read_pcd(path), "pcd"


def _scan_ply(path: Path, columns: int | None) -> tuple[Cloud, str]:
    return read_ply(path), "ply"


def _scan_npy(path: Path, columns: int | None) -> tuple[Cloud, str]:
    """The columns of an ``.npy`` scan: an (N, K) float array or a structured array with x, y, z."""
    try:
        array = np.load(path, allow_pickle=False)
    except OSError as err:
        raise DataError(f"cannot read point cloud {path}: {err.strerror or err}") from None
    except (ValueError, EOFError) as err:  # not an .npy, truncated, or holding Python objects
        raise DataError(f"{path}: not a readable .npy array: {err}") from None
    if array.dtype.names is not None:
        if array.ndim != 1:
            raise DataError(f"{path}: a structured scan array must be 1-D, got shape {array.shape}")
        return {name: np.array(array[name]) for name in array.dtype.names}, f"npy {array.dtype.names}"
    if array.ndim != 2 or array.shape[1] < 3:
        raise DataError(f"{path}: a scan array must be (N, K) with K >= 3 (x, y, z, ...), got {array.shape}")
    if array.dtype.kind != "f":
        raise DataError(f"{path}: a scan array must hold floats (x, y, z in metres), got {array.dtype}")
    return _named_columns(array), f"npy {array.shape[1]} {array.dtype} columns"


def _named_columns(table: np.ndarray) -> Cloud:
    """Columns of an (N, K) table: x, y, z, intensity, then ``column4``, ``column5``, ..."""
    names = [*_COLUMN_NAMES, *(f"column{k}" for k in range(len(_COLUMN_NAMES), table.shape[1]))]
    return {names[k]: np.ascontiguousarray(table[:, k]) for k in range(table.shape[1])}


def _scan_bin(path: Path, columns: int | None) -> tuple[Cloud, str]:
    """The columns of a raw float32 ``.bin`` scan, its row length given or guessed (``bin_columns``)."""
    name, raw = read_bytes(path, "point cloud")
    if not raw:
        raise DataError(f"{name}: the scan file is empty")
    if columns is not None:
        if len(raw) % (4 * columns):
            row = 4 * columns
            raise DataError(f"{name}: {len(raw)} bytes are not whole rows of {columns} float32 ({row} bytes)")
        how = "as given"
    else:
        columns, how = bin_columns(name, raw)
    table = np.frombuffer(raw, dtype="<f4").reshape(-1, columns)
    _check_float32_coordinates(name, table[:, :3], f"read as {columns} float32 columns it holds")
    return _named_columns(table), f"bin {columns} float32 columns ({how})"


def bin_columns(name: str, raw: bytes) -> tuple[int, str]:
    """How many float32 columns a raw ``.bin`` scan holds (3: x, y, z; 4: x, y, z, intensity), and why.

    The size decides when only one fits (a multiple of 12 bytes and not of 16 is 3 columns, and the
    reverse 4). When both fit (a multiple of 48 bytes) the data decide: a fourth column of KITTI
    intensities lies within [0, 1] or [0, 255] (a fourth "column" of a 3-column file is a third of the
    x, y and z, negative ones among them); and the columns of the true layout differ (x, y wide, z and
    intensity narrow) while read with the wrong row length every column mixes them all alike. The two
    tests must agree (4 columns: an intensity-like fourth column and no structure in rows of 3; 3
    columns: neither); otherwise DataError asks for ``columns=``.
    """
    size = len(raw)
    fits3, fits4 = size % 12 == 0, size % 16 == 0
    if not (fits3 or fits4):
        raise DataError(
            f"{name}: {size} bytes are not whole rows of 3 or 4 float32 (12 or 16 bytes): truncated, or "
            "not a raw float32 scan? (read_scan's columns= says the row length)"
        )
    values = np.frombuffer(raw, dtype="<f4")
    # Before any guess: bytes of another type read as float32 would make both tests below meaningless.
    _check_float32_coordinates(name, values, "it holds")
    if fits3 != fits4:
        return (3, "by size") if fits3 else (4, "by size")
    fourth = values[3::4]
    fourth = fourth[np.isfinite(fourth)]
    intensity_like = fourth.size > 0 and float(fourth.min()) >= 0.0 and float(fourth.max()) <= 255.0
    if intensity_like and not _distinct_columns(values, 3):
        return 4, "by data: a fourth column within [0, 255] and rows of 4 floats"
    if not intensity_like and not _distinct_columns(values, 4):
        return 3, "by data: no fourth column within [0, 255], rows of 3 floats"
    raise DataError(
        f"{name}: {size} bytes fit rows of 3 and of 4 float32 and the data do not tell which: pass "
        "columns=3 (x, y, z) or columns=4 (x, y, z, intensity)"
    )


def _check_float32_coordinates(name: str, values: np.ndarray, what: str) -> None:
    """DataError when finite ``values`` reach beyond any lidar's range: not float32 coordinates."""
    largest = float(np.max(np.abs(values), where=np.isfinite(values), initial=0.0))
    if largest > _MAX_COORDINATE_M:
        raise DataError(
            f"{name}: {what} values of {largest:.3g}: not a float32 x, y, z scan (float64? another layout?)"
        )


def _distinct_columns(values: np.ndarray, row: int) -> bool:
    """Whether ``values`` read in rows of ``row`` floats gives columns of clearly different magnitude."""
    medians = []
    for k in range(row):
        column = values[k::row]
        column = np.abs(column[np.isfinite(column)])
        if column.size == 0:
            return True  # a column of nothing but NaN is structure too
        medians.append(float(np.median(column)))
    return max(medians) > _DISTINCT_COLUMNS * max(min(medians), 1e-12)


_SCAN_READERS: dict[str, Callable[[Path, int | None], tuple[Cloud, str]]] = {
    ".bin": _scan_bin,
    ".npy": _scan_npy,
    ".pcd": _scan_pcd,
    ".ply": _scan_ply,
}
