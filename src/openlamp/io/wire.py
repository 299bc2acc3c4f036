"""The one codec of the robots' link: every message a robot, the base station or an operator sends, to
bytes and back.

A message is a fixed 32-byte header, a UTF-8 JSON document (the small fields) and the raw
little-endian arrays it names (points, poses, information matrices), so a 3,000-point keyed scan
costs a copy, not a parse. Nothing is unpickled: a peer can send wrong numbers, never code. The
round trip is exact: arrays come back bit for bit, poses from their matrices, and a graph's nodes,
edges and versions as they were.

Header (little-endian, 32 bytes)::

    magic "OLMW" | version u16 | kind u8 | flags u8 (0) | seq u64 | meta length u32 |
    array bytes u64 | CRC-32 u32 of the header's first 28 bytes, the JSON and the arrays

``decode`` refuses whatever is not such a message with a ``WireError`` whose ``reason`` is a short
code to count (``docs/wire.md`` lists them): it never raises anything else, whatever the bytes.
"""

from __future__ import annotations

import itertools
import json
import math
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, NoReturn, get_args

import gtsam
import numpy as np

from openlamp.core.graph import Edge, EdgeKind, IncrementalGraph, Node
from openlamp.core.keys import key_prefix
from openlamp.core.messages import (
    Ack,
    GraphUpdate,
    KeyedScan,
    LoopSeed,
    ManualLoopClosure,
    MatchQuality,
    OperatorAction,
    OperatorCommand,
    RobotPose,
)
from openlamp.errors import OpenLampError, WireError

WIRE_VERSION = 1
"""The layout version this codec writes; it reads this one and refuses newer ones (``version``)."""
MAX_MESSAGE_BYTES = 64 * 1024 * 1024
"""No message is larger: a bigger one is refused before anything of it is read (``oversized``)."""
MAGIC = b"OLMW"
MAX_NAME_CHARS = 128

WireKind = Literal[
    "graph_update",
    "keyed_scan",
    "robot_pose",
    "loop_seed",
    "manual_loop_closure",
    "operator_command",
    "ack",
    "status",
]
WIRE_KINDS: tuple[WireKind, ...] = get_args(WireKind)
Body = (
    GraphUpdate
    | KeyedScan
    | RobotPose
    | LoopSeed
    | ManualLoopClosure
    | OperatorCommand
    | Ack
    | dict[str, Any]
)
REASONS = ("bad_magic", "version", "truncated", "oversized", "checksum", "schema", "non_finite")
"""Every reason ``decode`` refuses a message under."""

_HEADER = struct.Struct("<4sHBBQIQI")
HEADER_BYTES = _HEADER.size
_KIND_CODE = {kind: code for code, kind in enumerate(WIRE_KINDS, start=1)}
_EDGE_KINDS = tuple(EdgeKind)
_DTYPES = {name: np.dtype(name) for name in ("<f8", "<f4", "<u8", "<i8", "<u4", "u1")}
_ROBOT_KINDS = frozenset({"graph_update", "keyed_scan", "robot_pose", "loop_seed"})
"""Kinds whose body names its robot: on the wire that is the envelope's robot, written once."""
_ROTATION_TOL = 1e-6
_INDEX_LIMIT = 2**63

# A node's estimate and an edge's measurement: a code, and the float64 values that rebuild it.
_POSE3, _POSE2, _POINT2, _POINT3, _SCALAR, _VECTOR = range(6)
_NODE_WIDTH = np.array([12, 4, 2, 3], dtype=np.int64)  # Pose3: 3x4 of its matrix; Pose2: c, s, x, y


@dataclass(frozen=True)
class Envelope:
    """One decoded message: its kind, the robot that sent it ("" for the base or an operator), its
    sequence number in that robot's stream (0: not sequenced) and the message itself."""

    kind: WireKind
    robot: str
    seq: int
    body: Body


def _fail(reason: str, message: str) -> NoReturn:
    raise WireError(reason, message)


def kind_of(body: object) -> WireKind:
    """The wire kind of a message; a WireError (``schema``) for anything the link does not carry."""
    for kind, cls in BODY_TYPES.items():
        if isinstance(body, cls):
            return kind
    return _fail("schema", f"the link carries no {type(body).__name__}")


# =========================================================================================== encode
class _Arrays:
    """The arrays of one message being written: each gets an index into the JSON's ``arrays``."""

    def __init__(self) -> None:
        self.specs: list[list[Any]] = []
        self.chunks: list[bytes] = []

    def add(self, values: Any, dtype: str) -> int:
        arr = np.ascontiguousarray(values, dtype=_DTYPES[dtype])
        self.specs.append([dtype, list(arr.shape)])
        self.chunks.append(arr.tobytes())
        return len(self.specs) - 1


def encode(body: Body, robot: str, seq: int = 0) -> bytes:
    """The bytes of one message from ``robot`` (its ``seq``-th stream item; 0: not sequenced).

    Raises WireError for what the link cannot carry (``schema``: another type, a robot that is not
    the body's own) or a message over MAX_MESSAGE_BYTES (``oversized``). Non-finite numbers are
    written as they are: refusing them is the receiver's part.
    """
    kind = kind_of(body)
    owner = getattr(body, "robot", robot)
    if kind in _ROBOT_KINDS and owner != robot:
        _fail("schema", f"a {kind} of robot {owner!r} sent as robot {robot!r}")
    if not 0 <= int(seq) < 2**64:
        _fail("schema", f"sequence number {seq} is not a 64-bit unsigned integer")
    arrays = _Arrays()
    doc = {"robot": robot, "body": _ENCODERS[kind](body, arrays), "arrays": arrays.specs}
    try:
        meta = json.dumps(doc, separators=(",", ":")).encode()
    except (TypeError, ValueError) as err:
        _fail("schema", f"a {kind} holds what JSON cannot carry: {err}")
    data_len = sum(len(c) for c in arrays.chunks)
    total = HEADER_BYTES + len(meta) + data_len
    if total > MAX_MESSAGE_BYTES:
        _fail("oversized", f"a {kind} of {total} bytes is over the limit of {MAX_MESSAGE_BYTES}")
    head = _HEADER.pack(MAGIC, WIRE_VERSION, _KIND_CODE[kind], 0, int(seq), len(meta), data_len, 0)
    crc = zlib.crc32(head[:-4])
    crc = zlib.crc32(meta, crc)
    for chunk in arrays.chunks:
        crc = zlib.crc32(chunk, crc)
    return b"".join([head[:-4], struct.pack("<I", crc), meta, *arrays.chunks])


def _estimate_values(estimate: Any) -> tuple[int, np.ndarray]:
    """The code and values of a node estimate (a pose's from its matrix, so they rebuild it exactly)."""
    if isinstance(estimate, gtsam.Pose3):
        return _POSE3, np.asarray(estimate.matrix(), dtype=float)[:3].reshape(-1)
    if isinstance(estimate, gtsam.Pose2):
        m = np.asarray(estimate.matrix(), dtype=float)
        return _POSE2, m[[0, 1, 0, 1], [0, 0, 2, 2]]
    arr = np.asarray(estimate, dtype=float).reshape(-1)
    if arr.size not in (2, 3):
        _fail("schema", f"a node estimate of {arr.size} numbers is neither a pose nor a point")
    return (_POINT2 if arr.size == 2 else _POINT3), arr


def _measurement_values(measurement: Any) -> tuple[int, np.ndarray]:
    if isinstance(measurement, gtsam.Pose2 | gtsam.Pose3):
        return _estimate_values(measurement)
    arr = np.asarray(measurement, dtype=float)
    if arr.ndim == 0:
        return _SCALAR, arr.reshape(1)
    if arr.ndim != 1:
        _fail("schema", f"an edge measurement of shape {arr.shape} is not a pose, a number or a vector")
    return _VECTOR, arr


def _flat(parts: list[np.ndarray]) -> np.ndarray:
    return np.concatenate(parts) if parts else np.zeros(0)


def _encode_graph(update: GraphUpdate, arrays: _Arrays) -> dict[str, Any]:
    inc = update.increment
    nodes = [_estimate_values(node.estimate) for node in inc.nodes]
    measurements = [_measurement_values(edge.measurement) for edge in inc.edges]
    infos = [np.asarray(edge.information, dtype=float) for edge in inc.edges]
    for edge, info in zip(inc.edges, infos, strict=True):
        if info.ndim != 2 or info.shape[0] != info.shape[1]:
            _fail("schema", f"{edge!r} has an information matrix of shape {info.shape}")
    return {
        "stamp": update.stamp,
        "since": inc.since,
        "version": inc.version,
        "sources": [edge.source for edge in inc.edges],
        "node_keys": arrays.add([n.key for n in inc.nodes], "<u8"),
        "node_stamps": _stamps(arrays, [n.stamp for n in inc.nodes]),
        "node_codes": arrays.add([code for code, _ in nodes], "u1"),
        "node_values": arrays.add(_flat([values for _, values in nodes]), "<f8"),
        "edge_kinds": arrays.add([_EDGE_KINDS.index(e.kind) for e in inc.edges], "u1"),
        "edge_arity": arrays.add([len(e.keys) for e in inc.edges], "u1"),
        "edge_keys": arrays.add([key for e in inc.edges for key in e.keys], "<u8"),
        "edge_index": arrays.add([e.index for e in inc.edges], "<i8"),
        "edge_stamps": _stamps(arrays, [e.stamp for e in inc.edges]),
        "meas_codes": arrays.add([code for code, _ in measurements], "u1"),
        "meas_lens": arrays.add([len(values) for _, values in measurements], "<u4"),
        "meas_values": arrays.add(_flat([values for _, values in measurements]), "<f8"),
        "info_dims": arrays.add([len(info) for info in infos], "u1"),
        "info_values": arrays.add(_flat([info.reshape(-1) for info in infos]), "<f8"),
    }


def _stamps(arrays: _Arrays, stamps: list[float | None]) -> list[int]:
    """Optional stamps: their values (0 where there is none) and which ones there are."""
    values = [0.0 if s is None else s for s in stamps]
    return [arrays.add(values, "<f8"), arrays.add([s is not None for s in stamps], "u1")]


def _encode_scan(scan: KeyedScan, arrays: _Arrays) -> dict[str, Any]:
    points = np.asarray(scan.points)
    dtype = "<f4" if points.dtype == np.float32 else "<f8"
    match = None if scan.match is None else [scan.match.overlap, scan.match.residual, scan.match.inlier_m]
    return {"key": scan.key, "stamp": scan.stamp, "match": match, "points": arrays.add(points, dtype)}


def _encode_pose(pose: RobotPose, arrays: _Arrays) -> dict[str, Any]:
    return {
        "stamp": pose.stamp,
        "T_map_base": arrays.add(pose.T_map_base, "<f8"),
        "T_map_odom": arrays.add(pose.T_map_odom, "<f8"),
    }


def _encode_seed(seed: LoopSeed, arrays: _Arrays) -> dict[str, Any]:
    return {
        "stamp": seed.stamp,
        "other_robot": seed.other_robot,
        "other_stamp": seed.other_stamp,
        "score": seed.score,
    }


def _encode_manual(closure: ManualLoopClosure, arrays: _Arrays) -> dict[str, Any]:
    T = None if closure.T_other_key is None else arrays.add(closure.T_other_key, "<f8")
    return {"stamp": closure.stamp, "key": closure.key, "other_key": closure.other_key, "T_other_key": T}


def _encode_command(command: OperatorCommand, arrays: _Arrays) -> dict[str, Any]:
    return {
        "stamp": command.stamp,
        "action": command.action,
        "key": command.key,
        "other_key": command.other_key,
        "robot": command.robot,
    }


def _encode_ack(ack: Ack, arrays: _Arrays) -> dict[str, Any]:
    return {"robot": ack.robot, "upto": ack.upto}


def _encode_status(status: dict[str, Any], arrays: _Arrays) -> dict[str, Any]:
    return status


# =========================================================================================== decode
def decode(data: bytes | bytearray | memoryview) -> Envelope:
    """The message in ``data``; a WireError with a ``reason`` code for anything else (see REASONS)."""
    view = _as_view(data)
    kind, seq, meta, blob = _unframe(view)
    doc = _json(meta)
    try:
        robot = doc["robot"]
        if not isinstance(robot, str) or len(robot) > MAX_NAME_CHARS:
            _fail("schema", "the sender's name is not a short string")
        arrays = _read_arrays(doc["arrays"], blob)
        body = _DECODERS[kind](_dict(doc["body"]), arrays, robot)
    except WireError:
        raise
    except (OpenLampError, ValueError, TypeError, KeyError, IndexError, OverflowError, AttributeError) as err:
        # Whatever a malformed document trips over in the builders is a schema mismatch, named as such.
        _fail("schema", f"a {kind} that does not fit its schema ({type(err).__name__}: {err})")
    return Envelope(kind, robot, seq, body)


def _as_view(data: object) -> memoryview:
    if not isinstance(data, bytes | bytearray | memoryview):
        _fail("schema", f"a message is bytes, not {type(data).__name__}")
    view = memoryview(data)
    if view.ndim != 1 or view.itemsize != 1:
        view = view.cast("B") if view.c_contiguous else memoryview(view.tobytes())
    if view.nbytes > MAX_MESSAGE_BYTES:
        _fail("oversized", f"{view.nbytes} bytes is over the limit of {MAX_MESSAGE_BYTES}")
    return view


def _unframe(view: memoryview) -> tuple[WireKind, int, memoryview, memoryview]:
    """Check the header, the lengths and the checksum; the kind, seq, JSON and array bytes."""
    if view.nbytes >= len(MAGIC) and bytes(view[: len(MAGIC)]) != MAGIC:
        _fail("bad_magic", "not an openlamp wire message")
    if view.nbytes < HEADER_BYTES:
        _fail("truncated", f"{view.nbytes} bytes is shorter than the {HEADER_BYTES}-byte header")
    _, version, code, flags, seq, meta_len, data_len, crc = _HEADER.unpack_from(view)
    if version != WIRE_VERSION:
        newer = "newer: upgrade this openlamp" if version > WIRE_VERSION else "unknown"
        _fail("version", f"layout version {version} ({newer}); this one reads version {WIRE_VERSION}")
    total = HEADER_BYTES + meta_len + data_len
    if total > MAX_MESSAGE_BYTES:
        _fail("oversized", f"the header announces {total} bytes, over the limit of {MAX_MESSAGE_BYTES}")
    if view.nbytes < total:
        _fail("truncated", f"{view.nbytes} bytes of the {total} the header announces")
    if view.nbytes > total:
        _fail("schema", f"{view.nbytes - total} bytes after the end the header announces")
    check = zlib.crc32(view[HEADER_BYTES:], zlib.crc32(view[: HEADER_BYTES - 4]))
    if check != crc:
        _fail("checksum", "the bytes do not match their CRC-32 (damaged on the way)")
    if flags != 0 or not 1 <= code <= len(WIRE_KINDS):
        _fail("schema", f"unknown kind {code} or flags {flags}")
    meta = view[HEADER_BYTES : HEADER_BYTES + meta_len]
    return WIRE_KINDS[code - 1], seq, meta, view[HEADER_BYTES + meta_len :]


class _NonFinite(ValueError):
    """A NaN or an infinity in a message's JSON."""


def _no_constants(name: str) -> NoReturn:
    raise _NonFinite(name)


def _json(meta: memoryview) -> dict[str, Any]:
    try:
        doc = json.loads(bytes(meta).decode("utf-8"), parse_constant=_no_constants)
    except _NonFinite as err:
        _fail("non_finite", f"the message holds {err}")
    except (ValueError, RecursionError) as err:  # a deep nest of brackets is a RecursionError
        _fail("schema", f"the message's JSON cannot be read ({type(err).__name__})")
    return _dict(doc)


def _dict(value: Any) -> dict[str, Any]:
    if not isinstance(value, dict):
        _fail("schema", f"expected a JSON object, got {type(value).__name__}")
    return value


def _read_arrays(specs: Any, blob: memoryview) -> list[np.ndarray]:
    """The arrays the JSON announces, cut from the array bytes, which they must fill exactly."""
    if not isinstance(specs, list):
        _fail("schema", "the array list is not a list")
    out, offset = [], 0
    for spec in specs:
        dtype_name, shape = spec
        dtype = _DTYPES[dtype_name]
        if not isinstance(shape, list) or len(shape) > 3 or not all(_count(n) for n in shape):
            _fail("schema", f"array shape {shape!r} is not a list of up to 3 counts")
        size = math.prod(shape) * dtype.itemsize
        if size > blob.nbytes - offset:
            _fail("schema", "the arrays announce more bytes than the message holds")
        arr = np.frombuffer(blob, dtype=dtype, count=size // dtype.itemsize, offset=offset)
        out.append(arr.reshape(shape).copy())  # a copy: aligned, writable, not tied to the message
        offset += size
    if offset != blob.nbytes:
        _fail("schema", f"{blob.nbytes - offset} array bytes that no array announces")
    return out


def _count(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and 0 <= value < 2**40


def _array(arrays: list[np.ndarray], index: Any, dtype: str, shape: tuple[int | None, ...]) -> np.ndarray:
    """Array ``index`` of the message, which must be of ``dtype`` and ``shape`` (None: any size)."""
    arr = arrays[_int(index, len(arrays))]
    if arr.dtype != _DTYPES[dtype] or len(arr.shape) != len(shape):
        _fail("schema", f"array {index} is {arr.dtype}{arr.shape}, expected {dtype} of {len(shape)} dims")
    for got, want in zip(arr.shape, shape, strict=True):
        if want is not None and got != want:
            _fail("schema", f"array {index} has shape {arr.shape}, expected {shape}")
    if arr.dtype.kind == "f" and not np.isfinite(arr).all():
        _fail("non_finite", f"array {index} holds NaN or infinite values")
    return arr


def _int(value: Any, limit: int = _INDEX_LIMIT, low: int = 0) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or not low <= value < limit:
        _fail("schema", f"{value!r} is not an integer in [{low}, {limit})")
    return value


def _key(value: Any) -> int:
    key = _int(value, 2**64)
    key_prefix(key)  # a KeyFormatError for a prefix byte that is not a letter
    return key


def _keys(keys: np.ndarray) -> list[int]:
    """Keys as ints, each with a letter (or no) prefix byte: ``_key`` for a whole array at once."""
    code = keys >> np.uint64(56)
    letter = (code == 0) | ((code >= 65) & (code <= 90)) | ((code >= 97) & (code <= 122))
    if not np.all(letter):
        _fail("schema", "a key whose prefix byte is not an ASCII letter")
    out: list[int] = keys.tolist()
    return out


def _float(value: Any) -> float:
    if not isinstance(value, int | float) or isinstance(value, bool):
        _fail("schema", f"{value!r} is not a number")
    number = float(value)
    if not np.isfinite(number):
        _fail("non_finite", f"{value!r} is not finite")
    return number


def _str(value: Any) -> str:
    if not isinstance(value, str) or len(value) > MAX_NAME_CHARS:
        _fail("schema", f"{value!r} is not a short string")
    return value


def _optional(value: Any, read: Callable[[Any], Any]) -> Any:
    return None if value is None else read(value)


def _rotations(R: np.ndarray) -> None:
    """Refuse a batch of matrices (k, n, n) unless each is a rotation (orthonormal, determinant +1)."""
    if len(R) == 0:
        return
    eye = np.eye(R.shape[1])
    off = np.abs(np.einsum("kij,klj->kil", R, R) - eye).max()
    if off > _ROTATION_TOL or np.any(np.linalg.det(R) <= 0):
        _fail("schema", "a pose whose rotation is not a rotation matrix")


def _values_of(codes: np.ndarray, values: np.ndarray, ends: np.ndarray) -> list[Any]:
    """Node estimates or edge measurements from their codes and flat values (finite, sizes checked):
    the poses built from matrices checked all at once, points and vectors as copies."""
    out: list[Any] = [None] * len(codes)
    for code, width in ((_POSE3, 12), (_POSE2, 4)):
        where = np.flatnonzero(codes == code)
        if len(where) == 0:
            continue
        rows = values[ends[where][:, None] + np.arange(width)]
        if code == _POSE3:
            m = rows.reshape(-1, 3, 4)
            _rotations(m[:, :, :3])
            # Per-pose contiguous rotations and translations: pybind converts them twice as fast as a 4x4.
            rotations, translations = np.ascontiguousarray(m[:, :, :3]), np.ascontiguousarray(m[:, :, 3])
            poses: list[Any] = [
                gtsam.Pose3(gtsam.Rot3(R), t) for R, t in zip(rotations, translations, strict=True)
            ]
        else:
            c, s_ = rows[:, 0], rows[:, 1]
            _rotations(np.stack([np.stack([c, -s_], -1), np.stack([s_, c], -1)], 1))
            poses = [gtsam.Pose2(gtsam.Rot2.fromCosSin(*cs), np.array(xy)) for cs, xy in _pairs(rows)]
        for i, pose in zip(where.tolist(), poses, strict=True):
            out[i] = pose
    flat = values.tolist()
    for i in np.flatnonzero(codes > _POSE2).tolist():
        a, b = int(ends[i]), int(ends[i + 1])
        out[i] = flat[a] if codes[i] == _SCALAR else values[a:b].copy()
    return out


def _pairs(rows: np.ndarray) -> list[tuple[list[float], list[float]]]:
    return [(row[:2], row[2:]) for row in rows.tolist()]


def _offsets(sizes: np.ndarray, total: int, what: str) -> np.ndarray:
    """Where each item's values start in a flat array of ``total`` values (and where the last ends)."""
    ends = np.concatenate([[0], np.cumsum(sizes, dtype=np.int64)])
    if ends[-1] != total:
        _fail("schema", f"{what}: the sizes add up to {ends[-1]}, the values are {total}")
    return ends


def _stamps_of(arrays: list[np.ndarray], spec: Any, n: int) -> list[float | None]:
    values_at, flags_at = spec
    values = _array(arrays, values_at, "<f8", (n,))
    flags = _array(arrays, flags_at, "u1", (n,))
    if np.any(flags > 1):
        _fail("schema", "a stamp flag other than 0 or 1")
    return [float(v) if f else None for v, f in zip(values.tolist(), flags.tolist(), strict=True)]


def _decode_nodes(body: dict[str, Any], arrays: list[np.ndarray]) -> tuple[Node, ...]:
    keys = _keys(_array(arrays, body["node_keys"], "<u8", (None,)))
    n = len(keys)
    stamps = _stamps_of(arrays, body["node_stamps"], n)
    codes = _array(arrays, body["node_codes"], "u1", (n,))
    if np.any(codes > _POINT3):
        _fail("schema", "a node estimate of unknown kind")
    values = _array(arrays, body["node_values"], "<f8", (None,))
    estimates = _values_of(codes, values, _offsets(_NODE_WIDTH[codes], len(values), "node estimates"))
    return tuple(map(Node, keys, estimates, stamps))


def _edge_arrays(body: dict[str, Any], arrays: list[np.ndarray]) -> dict[str, np.ndarray]:
    """The per-edge arrays of a graph update, their lengths and codes checked against each other."""
    kinds = _array(arrays, body["edge_kinds"], "u1", (None,))
    m = len(kinds)
    a = {"kinds": kinds, "keys": _array(arrays, body["edge_keys"], "<u8", (None,))}
    for name, dtype in (("arity", "u1"), ("index", "<i8"), ("codes", "u1"), ("lens", "<u4"), ("dims", "u1")):
        a[name] = _array(
            arrays, body[f"edge_{name}" if name in ("arity", "index") else _EDGE_FIELDS[name]], dtype, (m,)
        )
    a["meas"] = _array(arrays, body["meas_values"], "<f8", (None,))
    a["info"] = _array(arrays, body["info_values"], "<f8", (None,))
    codes, dims, arity = a["codes"], a["dims"], a["arity"]
    if np.any(kinds >= len(_EDGE_KINDS)) or np.any((arity < 1) | (arity > 2)) or np.any(codes > _VECTOR):
        _fail("schema", "an edge of unknown kind, arity or measurement")
    fixed = np.choose(np.minimum(codes, _SCALAR), [12, 4, 2, 3, 1])
    if np.any((codes != _VECTOR) & (a["lens"] != fixed)) or np.any((dims < 1) | (dims > 6)):
        _fail("schema", "an edge measurement or information matrix of the wrong size")
    return a


_EDGE_FIELDS = {"codes": "meas_codes", "lens": "meas_lens", "dims": "info_dims"}


def _decode_edges(body: dict[str, Any], arrays: list[np.ndarray]) -> tuple[Edge, ...]:
    a = _edge_arrays(body, arrays)
    m = len(a["kinds"])
    stamps = _stamps_of(arrays, body["edge_stamps"], m)
    sources = body["sources"]
    if not isinstance(sources, list) or len(sources) != m:
        _fail("schema", "one source per edge")
    if set(map(type, sources)) - {str} or max(map(len, sources), default=0) > MAX_NAME_CHARS:
        _fail("schema", "an edge source that is not a short string")
    measurements = _values_of(a["codes"], a["meas"], _offsets(a["lens"], len(a["meas"]), "measurements"))
    kinds = [_EDGE_KINDS[k] for k in a["kinds"].tolist()]
    return tuple(
        map(
            Edge,
            kinds,
            _split_keys(a["keys"], a["arity"]),
            measurements,
            _split_information(a["info"], a["dims"]),
            a["index"].tolist(),
            stamps,
            sources,
        )
    )


def _split_keys(keys: np.ndarray, arity: np.ndarray) -> list[tuple[int, ...]]:
    """Each edge's keys as a tuple (every edge binary, the common case, without a loop of slices)."""
    flat = _keys(keys)
    ends = _offsets(arity, len(flat), "edge keys").tolist()
    if np.all(arity == 2):
        return list(zip(flat[0::2], flat[1::2], strict=True))
    return [tuple(flat[a:b]) for a, b in itertools.pairwise(ends)]


def _split_information(info: np.ndarray, dims: np.ndarray) -> list[np.ndarray]:
    """Each edge's information matrix, a view of the message's copy (one reshape when all share a size)."""
    sizes = dims.astype(np.int64)
    ends = _offsets(sizes**2, len(info), "information matrices").tolist()
    if len(sizes) and np.all(sizes == sizes[0]):
        d = int(sizes[0])
        return list(info.reshape(-1, d, d))
    return [info[a:b].reshape(d, d) for a, b, d in zip(ends[:-1], ends[1:], sizes.tolist(), strict=True)]


def _decode_graph(body: dict[str, Any], arrays: list[np.ndarray], robot: str) -> GraphUpdate:
    since, version = _int(body["since"]), _int(body["version"])
    increment = IncrementalGraph(since, version, _decode_nodes(body, arrays), _decode_edges(body, arrays))
    return GraphUpdate(robot, _float(body["stamp"]), increment)


def _decode_scan(body: dict[str, Any], arrays: list[np.ndarray], robot: str) -> KeyedScan:
    index = body["points"]
    dtype = arrays[_int(index, len(arrays))].dtype.str
    points = _array(arrays, index, dtype if dtype in ("<f4", "<f8") else "<f8", (None, 3))
    match = body["match"]
    quality = None
    if match is not None:
        overlap, residual, inlier_m = (_float(v) for v in match)
        quality = MatchQuality(overlap, residual, inlier_m)
    return KeyedScan(robot, _key(body["key"]), _float(body["stamp"]), points, quality)


def _decode_pose(body: dict[str, Any], arrays: list[np.ndarray], robot: str) -> RobotPose:
    T_map_base = _array(arrays, body["T_map_base"], "<f8", (4, 4))
    T_map_odom = _array(arrays, body["T_map_odom"], "<f8", (4, 4))
    return RobotPose(robot, _float(body["stamp"]), T_map_base, T_map_odom)


def _decode_seed(body: dict[str, Any], arrays: list[np.ndarray], robot: str) -> LoopSeed:
    other, other_stamp = _str(body["other_robot"]), _float(body["other_stamp"])
    return LoopSeed(robot, _float(body["stamp"]), other, other_stamp, _float(body["score"]))


def _decode_manual(body: dict[str, Any], arrays: list[np.ndarray], robot: str) -> ManualLoopClosure:
    T = body["T_other_key"]
    T_other_key = None if T is None else _array(arrays, T, "<f8", (4, 4))
    return ManualLoopClosure(_float(body["stamp"]), _key(body["key"]), _key(body["other_key"]), T_other_key)


_ACTIONS: tuple[OperatorAction, ...] = get_args(OperatorAction)


def _decode_command(body: dict[str, Any], arrays: list[np.ndarray], robot: str) -> OperatorCommand:
    action = body["action"]
    if action not in _ACTIONS:
        _fail("schema", f"unknown operator action {action!r}")
    return OperatorCommand(
        _float(body["stamp"]),
        action,
        _optional(body["key"], _key),
        _optional(body["other_key"], _key),
        _optional(body["robot"], _str),
    )


def _decode_ack(body: dict[str, Any], arrays: list[np.ndarray], robot: str) -> Ack:
    return Ack(_str(body["robot"]), _int(body["upto"], 2**64))


def _decode_status(body: dict[str, Any], arrays: list[np.ndarray], robot: str) -> dict[str, Any]:
    return body


BODY_TYPES: dict[WireKind, type] = {
    "graph_update": GraphUpdate,
    "keyed_scan": KeyedScan,
    "robot_pose": RobotPose,
    "loop_seed": LoopSeed,
    "manual_loop_closure": ManualLoopClosure,
    "operator_command": OperatorCommand,
    "ack": Ack,
    "status": dict,
}
"""The message type each kind of envelope carries (a dict for the base's status)."""
_ENCODERS: dict[WireKind, Callable[[Any, _Arrays], dict[str, Any]]] = {
    "graph_update": _encode_graph,
    "keyed_scan": _encode_scan,
    "robot_pose": _encode_pose,
    "loop_seed": _encode_seed,
    "manual_loop_closure": _encode_manual,
    "operator_command": _encode_command,
    "ack": _encode_ack,
    "status": _encode_status,
}
_DECODERS: dict[WireKind, Callable[[dict[str, Any], list[np.ndarray], str], Body]] = {
    "graph_update": _decode_graph,
    "keyed_scan": _decode_scan,
    "robot_pose": _decode_pose,
    "loop_seed": _decode_seed,
    "manual_loop_closure": _decode_manual,
    "operator_command": _decode_command,
    "ack": _decode_ack,
    "status": _decode_status,
}
