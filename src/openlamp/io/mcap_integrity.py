"""MCAP integrity: each chunk's CRC written after a bag is closed, and checked before it is read.

rosbags writes every chunk with a CRC of 0 ("not computed") and reads a chunk whose CRC fails by
ending the whole stream, so a flipped byte in a bag was either read as data or ended the reading.
Here each chunk of a file is found by a linear walk of its records (not through the summary, which
may be what is damaged), its bytes are decompressed and their CRC compared, and the chunks that fail
are listed with where they are and how many messages they held, so a reader can skip them alone.
"""

from __future__ import annotations

import struct
from binascii import crc32
from dataclasses import dataclass, field
from pathlib import Path

from openlamp.errors import DataError

MAGIC = b"\x89MCAP0\r\n"
_CHUNK, _MESSAGE_INDEX, _FOOTER, _DATA_END = 0x06, 0x07, 0x02, 0x0F
_CHUNK_FIXED = 8 + 8 + 8 + 4  # start time, end time, uncompressed size, CRC
_CRC_AT = 9 + 24  # a chunk's CRC: after its opcode, its length and three u64 fields


@dataclass
class Chunk:
    """One chunk record of an MCAP file: where it is, its times and how many messages each channel has."""

    offset: int
    start_ns: int
    end_ns: int
    crc: int
    compression: str
    data_offset: int
    compressed_size: int
    uncompressed_size: int
    counts: dict[int, int] = field(default_factory=dict)


@dataclass
class Damage:
    """A part of an MCAP file that cannot be read: a chunk whose bytes fail their check, or a cut end."""

    file: Path
    offset: int
    start_ns: int
    end_ns: int
    counts: dict[int, int]
    why: str

    @property
    def messages(self) -> int:
        """How many messages the damaged part held (from the file's own message indexes)."""
        return sum(self.counts.values())

    def where(self) -> str:
        """Where the damage is, in one phrase: the file, the byte offset and the time range."""
        span = ""
        if self.end_ns >= self.start_ns > 0:
            span = f", messages of {self.start_ns / 1e9:.3f} to {self.end_ns / 1e9:.3f} s"
        return f"{self.file}: {self.why} at byte {self.offset:,}{span}"


def _u64(data: bytes | memoryview, at: int) -> int:
    return int(struct.unpack_from("<Q", data, at)[0])


def _u32(data: bytes | memoryview, at: int) -> int:
    return int(struct.unpack_from("<I", data, at)[0])


def _chunk(data: memoryview, offset: int, length: int) -> Chunk:
    """The chunk record at ``offset`` (content ``length`` bytes); DataError when its fields overrun."""
    at = offset + 9
    if length < _CHUNK_FIXED + 12:
        raise DataError("a chunk record too short for its fields")
    start_ns, end_ns, size = _u64(data, at), _u64(data, at + 8), _u64(data, at + 16)
    crc = _u32(data, at + 24)
    name_len = _u32(data, at + 28)
    if _CHUNK_FIXED + 4 + name_len + 8 > length:
        raise DataError("a chunk's compression name overruns its record")
    compression = bytes(data[at + 32 : at + 32 + name_len]).decode("utf-8", "replace")
    compressed = _u64(data, at + 32 + name_len)
    data_offset = at + 32 + name_len + 8
    if data_offset + compressed > at + length:
        raise DataError("a chunk's data overruns its record")
    return Chunk(offset, start_ns, end_ns, crc, compression, data_offset, compressed, size)


def _add_index(chunk: Chunk | None, data: memoryview, at: int) -> None:
    """Count a message index record's entries against the chunk it follows (16 bytes an entry)."""
    if chunk is None:
        return
    channel = int(struct.unpack_from("<H", data, at)[0])
    chunk.counts[channel] = chunk.counts.get(channel, 0) + _u32(data, at + 2) // 16


def walk_chunks(path: Path) -> tuple[list[Chunk], Damage | None]:
    """Every chunk of an MCAP file in file order, and the cut end or broken record that stopped the walk."""
    data = memoryview(path.read_bytes())
    if bytes(data[:8]) != MAGIC:
        raise DataError(f"{path}: not an MCAP file (its first bytes are not the MCAP magic)")
    chunks: list[Chunk] = []
    at, last = 8, None
    while at < len(data):
        if at + 9 > len(data):
            return chunks, _cut(path, at, chunks, "cut short")
        op, length = data[at], _u64(data, at + 1)
        if at + 9 + length > len(data):
            return chunks, _cut(path, at, chunks, "cut short")
        try:
            if op == _CHUNK:
                last = _chunk(data, at, length)
                chunks.append(last)
            elif op == _MESSAGE_INDEX:
                _add_index(last, data, at + 9)
        except (DataError, struct.error):
            return chunks, _cut(path, at, chunks, "broken record")
        if op in (_DATA_END, _FOOTER):
            return chunks, None
        at += 9 + length
    return chunks, _cut(path, at, chunks, "cut short")


def _cut(path: Path, offset: int, chunks: list[Chunk], why: str) -> Damage:
    """The damage of a file whose records stop at ``offset``: after the last chunk read, nothing is known."""
    last_ns = chunks[-1].end_ns if chunks else 0
    return Damage(path, offset, last_ns, 0, {}, why)


def chunk_error(path: Path, chunk: Chunk, data: bytes) -> str | None:
    """Why a chunk's bytes (``data``, compressed) fail their check, or None when they pass."""
    from rosbags.rosbag2.storage_mcap import DECOMPRESSORS

    if chunk.compression not in DECOMPRESSORS:
        return f"unknown compression {chunk.compression!r}"
    try:
        raw = DECOMPRESSORS[chunk.compression](data, chunk.uncompressed_size)
    except Exception as err:  # lz4 and zstd raise their own types on corrupt data
        return f"cannot decompress: {err}"
    if len(raw) != chunk.uncompressed_size:
        return f"{len(raw)} bytes where the chunk says {chunk.uncompressed_size}"
    if chunk.crc and crc32(raw) != chunk.crc:
        return "CRC mismatch"
    return None


def write_chunk_crcs(path: Path) -> int:
    """Fill in the CRC of every chunk of an MCAP file written without them; return how many were set."""
    chunks, _ = walk_chunks(path)
    done = 0
    with path.open("r+b") as stream:
        for chunk in chunks:
            if chunk.crc:
                continue
            stream.seek(chunk.data_offset)
            raw = stream.read(chunk.compressed_size)
            if chunk.compression:  # rosbags writes uncompressed chunks; a compressed one is left as it is
                continue
            stream.seek(chunk.offset + _CRC_AT)
            stream.write(struct.pack("<I", crc32(raw)))
            done += 1
    return done


def write_readable_prefix(path: Path, cut: int, copy: Path) -> None:
    """Write the records of ``path`` before byte ``cut`` to ``copy``, closed as MCAP without summary."""
    with path.open("rb") as stream:
        head = stream.read(cut)
    data_end = struct.pack("<BQI", _DATA_END, 4, 0)
    footer = struct.pack("<BQQQI", _FOOTER, 20, 0, 0, 0)
    copy.write_bytes(head + data_end + footer + MAGIC)
