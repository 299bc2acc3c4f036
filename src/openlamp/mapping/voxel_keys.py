"""Voxel keys and the open-addressing hash from keys to slots that ``VoxelMap`` is built on.

A voxel's three integer indices, offset by 2^20, are packed into one non-negative int64 (21 bits each).
The table maps keys to slots with linear probing, a whole array of keys at a time in numpy; see
``openlamp.mapping.voxel_map`` for how the map uses it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from openlamp.errors import DataError

IntArray = NDArray[np.int64]


KeyArray = NDArray[np.int64]


class MapInputError(DataError, ValueError):
    """Bad input to the voxel map: a wrong shape, a non-finite pose, a key inserted twice."""


_BITS = 21


AXIS_OFFSET = 1 << (_BITS - 1)


_AXIS_MASK = (1 << _BITS) - 1


EMPTY = -1


_TOMBSTONE = -2  # a deleted entry: probes go on past it (keys are never negative)


_GOLDEN = np.uint64(0x9E3779B97F4A7C15)  # Fibonacci hashing: the top bits of key * golden


MIN_TABLE_BITS = 10


_WINDOW = 8


_WINDOW_OFFSETS = np.arange(_WINDOW)


# The hash is rebuilt (tombstones dropped, resized) once keys and tombstones fill MAX_LOAD of it, to
# at most REBUILD_LOAD full: the gap is what an update may add before the next rebuild.
MAX_LOAD = 0.6


REBUILD_LOAD = 0.3


def pack_voxel_keys(ijk: ArrayLike) -> KeyArray:
    """Pack integer voxel indices (K, 3) into one int64 key each (21 bits per axis)."""
    idx = np.asarray(ijk, dtype=np.int64).reshape(-1, 3)
    if idx.size and (idx.min() < -AXIS_OFFSET or idx.max() >= AXIS_OFFSET):
        raise MapInputError(f"voxel indices must lie in [-{AXIS_OFFSET}, {AXIS_OFFSET}) on every axis")
    return pack_indices(idx)


def pack_indices(idx: IntArray) -> KeyArray:
    """Pack voxel indices already known to be in range."""
    shifted = idx + AXIS_OFFSET
    packed: KeyArray = (shifted[:, 0] << (2 * _BITS)) | (shifted[:, 1] << _BITS) | shifted[:, 2]
    return packed


def unpack_voxel_keys(keys: ArrayLike) -> IntArray:
    """Return the integer voxel indices (K, 3) of packed voxel keys."""
    k = np.asarray(keys, dtype=np.int64).reshape(-1)
    out: IntArray = (
        np.stack([(k >> (2 * _BITS)) & _AXIS_MASK, (k >> _BITS) & _AXIS_MASK, k & _AXIS_MASK], axis=1)
        - AXIS_OFFSET
    )
    return out


def sorted_unique(keys: KeyArray) -> KeyArray:
    """Sorted distinct keys (by sorting: numpy's hash-based ``unique`` is slower on int64 keys)."""
    ordered = np.sort(keys)
    first = np.ones(ordered.size, dtype=bool)
    first[1:] = ordered[1:] != ordered[:-1]
    out: KeyArray = ordered[first]
    return out


class VoxelKeyTable:
    """Open-addressing hash (linear probing, tombstones) from packed voxel keys to slots, probed by arrays."""

    def __init__(self, bits: int = MIN_TABLE_BITS) -> None:
        self._bits = bits
        self._keys: KeyArray = np.full(1 << bits, EMPTY, dtype=np.int64)
        self._slots: NDArray[np.int32] = np.zeros(1 << bits, dtype=np.int32)
        self.size = 0
        """Entries in use: keys and tombstones."""

    @property
    def bits(self) -> int:
        """log2 of the capacity."""
        return self._bits

    @property
    def capacity(self) -> int:
        """Number of entries (a power of two)."""
        return int(self._keys.size)

    @property
    def nbytes(self) -> int:
        """Bytes of the table's arrays."""
        return int(self._keys.nbytes + self._slots.nbytes)

    def home(self, keys: KeyArray) -> NDArray[np.intp]:
        """Where the probe of each key starts."""
        mixed = keys.astype(np.uint64) * _GOLDEN  # wraps modulo 2^64, as Fibonacci hashing wants
        return (mixed >> np.uint64(64 - self._bits)).astype(np.intp)

    def lookup(self, keys: KeyArray) -> tuple[IntArray, NDArray[np.intp]]:
        """Slot of each key (-1 when absent) and the entry its probe stopped at (its own, or an empty one)."""
        out = np.full(keys.size, -1, dtype=np.int64)
        mask = self.capacity - 1
        stop = self.home(keys)
        # Most probes end at their home entry: one cheap gather settles them.
        found = self._keys[stop]
        hit = found == keys
        out[hit] = self._slots[stop[hit]]
        idx = np.flatnonzero(~hit & (found != EMPTY))
        pos = (stop[idx] + 1) & mask
        wanted = keys[idx]
        while idx.size:
            window = (pos[:, None] + _WINDOW_OFFSETS) & mask
            found_w = self._keys[window]
            # A probe ends at the key or at the first empty entry, whichever comes first.
            ends = (found_w == wanted[:, None]) | (found_w == EMPTY)
            ended = np.flatnonzero(ends.any(axis=1))
            at = window[ended, ends[ended].argmax(axis=1)]
            is_hit = self._keys[at] == wanted[ended]
            out[idx[ended[is_hit]]] = self._slots[at[is_hit]]
            stop[idx[ended]] = at
            more = np.ones(idx.size, dtype=bool)
            more[ended] = False
            idx, pos, wanted = idx[more], (pos[more] + _WINDOW) & mask, wanted[more]
        return out, stop

    def insert(self, keys: KeyArray, slots: NDArray[np.int32], start: NDArray[np.intp]) -> None:
        """Add distinct keys not in the table, probing from ``start`` (``home``, or where ``lookup`` stopped).

        The caller keeps the table at most ``MAX_LOAD`` full.
        """
        mask = self.capacity - 1
        idx = np.arange(keys.size)
        pos = start.copy()
        window_rounds = False
        while idx.size:
            if window_rounds:
                window = (pos[:, None] + _WINDOW_OFFSETS) & mask
                empty = self._keys[window] == EMPTY
                rows = np.flatnonzero(empty.any(axis=1))
                target = window[rows, empty[rows].argmax(axis=1)]
                skip = _WINDOW
            else:
                # The first round tries the start entry alone: usually empty, and a 1-D gather is cheap.
                rows = np.flatnonzero(self._keys[pos] == EMPTY)
                target = pos[rows]
                skip = 1
                window_rounds = True
            # Keys aiming at the same empty entry all write it and one wins: read back to see which.
            self._keys[target] = keys[idx[rows]]
            won = self._keys[target] == keys[idx[rows]]
            self._slots[target[won]] = slots[idx[rows[won]]]
            # Losers probe on from the entry they lost (now taken); keys that saw no empty entry skip
            # what they read.
            pos = (pos + skip) & mask
            pos[rows] = target
            more = np.ones(idx.size, dtype=bool)
            more[rows[won]] = False
            idx, pos = idx[more], pos[more]
        self.size += int(keys.size)

    def build(self, keys: KeyArray, slots: NDArray[np.int32]) -> None:
        """Fill an empty table with distinct keys, all at once.

        Sorted by home entry, key ``i`` lands at ``max(home_i, position_{i-1} + 1)``: linear probing's
        placement as a running maximum, with no probing at all. Keys pushed past the end wrap around
        with an ordinary insert.
        """
        home = self.home(keys)
        order = np.argsort(home)
        ranks = np.arange(order.size)
        at = np.maximum.accumulate(home[order] - ranks) + ranks
        inside = at < self.capacity
        placed = order[inside]
        self._keys[at[inside]] = keys[placed]
        self._slots[at[inside]] = slots[placed]
        self.size += int(placed.size)
        spill = order[~inside]
        if spill.size:
            self.insert(keys[spill], slots[spill], home[spill])

    def clear(self) -> None:
        """Empty the table, keeping its memory."""
        self._keys.fill(EMPTY)
        self.size = 0

    def delete(self, keys: KeyArray) -> None:
        """Replace the entries of keys that are in the table by tombstones."""
        slots, at = self.lookup(keys)
        self._keys[at[slots >= 0]] = _TOMBSTONE
