"""Raw LAS point records → :class:`PointChunk`: the LAS reader's decoding step, fast and exact.

A record array (laspy's structured dtype for the point format, memory-mapped from the file
or decompressed) is decoded in two parts. ``xyz`` is built at once, in blocks of
:data:`BLOCK` points that stay in the CPU cache: each block's raw ``X, Y, Z`` are cast into
a preallocated ``(N, 3) float64``, their per-axis range is folded in (for the reader's
header-bounds check), and the block becomes ``X * scale + offset`` in place (the same two
roundings as laspy's ``x``). Every other dimension is a :class:`~pcstream.io.points.Deferred`
column over a field view of the records, decoded when the chunk's attributes are first read
(:class:`~pcstream.io.points.Columns`): copied out contiguous, split from its bit-field byte
with one shift and mask, or scaled (extra bytes with a scale).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import NamedTuple

import laspy
import numpy as np
from laspy.point.dims import COMPOSED_FIELDS

from pcstream._typing import FloatArray
from pcstream.io.points import Columns, Deferred, PointChunk

__all__ = ["BLOCK", "Decoded", "RecordDecoder", "raw_xyz", "sub_fields", "Copied", "BitField", "Scaled"]

BLOCK = 1 << 13  # points per block: 8 Ki coordinates (192 KiB) and their records stay in L2
_ROW = 3 * 512  # raw coordinates per row of the range reduction: long rows vectorise, (N, 3) does not
_XYZ = ("X", "Y", "Z")
_INT32 = np.iinfo(np.int32)


class Decoded(NamedTuple):
    """``chunk``: the decoded points; ``raw_lo``, ``raw_hi``: ``(3,) int64`` per-axis minimum
    and maximum of the raw integer X, Y, Z (int32 max / min for an empty chunk)."""

    chunk: PointChunk
    raw_lo: np.ndarray
    raw_hi: np.ndarray


@functools.lru_cache(maxsize=None)
def sub_fields(point_format_id: int) -> dict[str, tuple[str, int, int]]:
    """Bit sub-field name → (the byte field holding it, its shift, its mask after the shift)."""
    out = {}
    for composed, subs in COMPOSED_FIELDS[point_format_id].items():
        for sub in subs:
            shift = (sub.mask & -sub.mask).bit_length() - 1
            out[sub.name] = (composed, shift, sub.mask >> shift)
    return out


def raw_xyz(records: np.ndarray) -> np.ndarray:
    """``(N, 3) int32`` view of the X, Y, Z that open every record of ``records: (N,)``."""
    view = np.dtype({"names": ["xyz"], "formats": [("<i4", (3,))], "offsets": [0], "itemsize": records.itemsize})
    return records.view(view)["xyz"]


@dataclass(frozen=True, eq=False)
class Copied:
    """Decoder of a plain field: ``source`` copied into ``out`` (same dtype)."""

    def __call__(self, source: np.ndarray, out: np.ndarray) -> None:
        np.copyto(out, source)


@dataclass(frozen=True, eq=False)
class BitField:
    """Decoder of a bit sub-field: ``(byte >> shift) & mask`` of ``source: (N,) uint8`` into ``uint8``."""

    shift: int
    mask: int

    def __call__(self, source: np.ndarray, out: np.ndarray) -> None:
        np.right_shift(source, self.shift, out=out)
        np.bitwise_and(out, self.mask, out=out)


@dataclass(frozen=True, eq=False)
class Scaled:
    """Decoder of a scaled extra-bytes dimension: ``source * scales + offsets`` in ``float64``."""

    scales: np.ndarray
    offsets: np.ndarray

    def __call__(self, source: np.ndarray, out: np.ndarray) -> None:
        np.multiply(source, self.scales, out=out, dtype=np.float64)
        np.add(out, self.offsets, out=out)


class RecordDecoder:
    """Decodes record arrays of ``point_format`` quantised by ``scale``, ``offset`` (``(3,) float64``).

    :attr:`dims` is every non-XYZ dimension in the point format's order, under laspy's name
    and dtype: bit sub-fields as ``uint8``, a scaled extra-bytes dimension as ``float64``.
    """

    def __init__(self, point_format: laspy.PointFormat, scale: FloatArray, offset: FloatArray) -> None:
        self.point_format = point_format
        self.scale, self.offset = np.asarray(scale, np.float64), np.asarray(offset, np.float64)
        self._scale, self._offset = np.tile(self.scale, BLOCK), np.tile(self.offset, BLOCK)
        record = point_format.dtype()
        self.dims: dict[str, np.dtype] = {}
        self._columns: dict[str, tuple[str, Copied | BitField | Scaled]] = {}  # name → (record field, decoder)
        for dim in point_format.dimensions:
            if dim.name in _XYZ:
                continue
            if dim.kind == laspy.DimensionKind.BitField:
                composed, shift, mask = sub_fields(point_format.id)[dim.name]
                self._columns[dim.name] = composed, BitField(shift, mask)
                self.dims[dim.name] = np.dtype(np.uint8)
            elif not dim.is_standard and dim.is_scaled:
                self._columns[dim.name] = dim.name, Scaled(dim.scales, dim.offsets)
                self.dims[dim.name] = np.dtype((np.float64, record[dim.name].shape))
            else:
                self._columns[dim.name] = dim.name, Copied()
                self.dims[dim.name] = record[dim.name]

    def decode(self, records: np.ndarray) -> Decoded:
        """``records: (N,)`` of ``point_format.dtype()`` → the chunk (``xyz`` decoded, every other
        dimension deferred over a view of ``records``) and its raw X/Y/Z range."""
        records = np.asarray(records)  # a plain view: np.memmap's subclass must not leak into columns
        xyz, raw_lo, raw_hi = self.coordinates(records)
        columns = Columns({name: Deferred(decode, records[field], self.dims[name])
                           for name, (field, decode) in self._columns.items()})
        return Decoded(PointChunk(xyz, columns), raw_lo, raw_hi)

    def coordinates(self, records: np.ndarray) -> tuple[FloatArray, np.ndarray, np.ndarray]:
        """``records: (N,)`` with fields X, Y, Z → ``xyz: (N, 3) float64`` and the raw X/Y/Z
        range, ``(3,) int64`` lowest and highest."""
        records = np.asarray(records)  # np.memmap's subclass makes every block's slicing slower
        n = len(records)
        xyz = np.empty((n, 3))
        ints = raw_xyz(records)
        lo, hi = np.full(_ROW, float(_INT32.max)), np.full(_ROW, float(_INT32.min))
        for start in range(0, n, BLOCK):
            block, part = xyz[start:start + BLOCK], ints[start:start + BLOCK]
            for axis in range(3):  # one axis at a time: twice as fast as casting (b, 3) rows
                block[:, axis] = part[:, axis]
            flat = block.reshape(-1)  # a C-contiguous view: the rest runs on flat memory
            _fold_range(flat, lo, hi)
            with np.errstate(over="ignore"):  # a corrupt header's huge scale: infinite coordinates, refused later
                np.multiply(flat, self._scale[:flat.size], out=flat)
                np.add(flat, self._offset[:flat.size], out=flat)
        raw_lo, raw_hi = lo.reshape(-1, 3).min(axis=0), hi.reshape(-1, 3).max(axis=0)
        return xyz, raw_lo.astype(np.int64), raw_hi.astype(np.int64)


def _fold_range(flat: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
    """Fold ``flat: (3b,) float64`` (x, y, z interleaved) into the running per-slot minimum
    ``lo`` and maximum ``hi``, ``(_ROW,) float64`` also interleaved."""
    whole = flat.size - flat.size % _ROW
    if whole:
        rows = flat[:whole].reshape(-1, _ROW)
        np.minimum(lo, np.minimum.reduce(rows, axis=0), out=lo)
        np.maximum(hi, np.maximum.reduce(rows, axis=0), out=hi)
    tail = flat[whole:]  # a multiple of 3 shorter than a row
    np.minimum(lo[:tail.size], tail, out=lo[:tail.size])
    np.maximum(hi[:tail.size], tail, out=hi[:tail.size])
