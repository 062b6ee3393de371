"""Raw LAS point records → :class:`PointChunk`: the LAS reader's decoding step, fast and exact.

A record array (laspy's structured dtype for the point format, memory-mapped from the file
or decompressed) is decoded in blocks of :data:`BLOCK` points that stay in the CPU cache, so
the record bytes come from memory once however many dimensions the format has: each block's
``X, Y, Z`` go into a preallocated ``(N, 3) float64`` as ``X * scale + offset`` (the same two
roundings as laspy's ``x``), and each field is copied into a contiguous array. Bit fields are
then split with one shift and mask per sub-field on the contiguous byte; scaled extra-bytes
dimensions are scaled. The per-axis range of the raw integers comes with the chunk, for the
reader's header-bounds check.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import laspy
import numpy as np
from laspy.point.dims import COMPOSED_FIELDS

from pcstream._typing import FloatArray
from pcstream.io.points import PointChunk

__all__ = ["BLOCK", "Decoded", "RecordDecoder", "raw_xyz", "sub_fields"]

BLOCK = 1 << 14  # points per block: 16 Ki records of the widest formats are ~1 MiB
_XYZ = ("X", "Y", "Z")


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


class RecordDecoder:
    """Decodes record arrays of ``point_format`` quantised by ``scale``, ``offset`` (``(3,) float64``).

    :attr:`dims` is every non-XYZ dimension in the point format's order, under laspy's name
    and dtype: bit sub-fields as ``uint8``, a scaled extra-bytes dimension as ``float64``.
    """

    def __init__(self, point_format: laspy.PointFormat, scale: FloatArray, offset: FloatArray) -> None:
        self.point_format = point_format
        self.scale, self.offset = np.asarray(scale, np.float64), np.asarray(offset, np.float64)
        record = point_format.dtype()
        self.dims: dict[str, np.dtype] = {}
        self._bits: dict[str, tuple[str, int, int]] = {}
        self._scaled: dict[str, laspy.point.dims.DimensionInfo] = {}
        for dim in point_format.dimensions:
            if dim.name in _XYZ:
                continue
            if dim.kind == laspy.DimensionKind.BitField:
                self._bits[dim.name] = sub_fields(point_format.id)[dim.name]
                self.dims[dim.name] = np.dtype(np.uint8)
            elif not dim.is_standard and dim.is_scaled:
                self._scaled[dim.name] = dim
                self.dims[dim.name] = np.dtype((np.float64, record[dim.name].shape))
            else:
                self.dims[dim.name] = record[dim.name]

    def decode(self, records: np.ndarray) -> Decoded:
        """``records: (N,)`` of ``point_format.dtype()`` → the chunk and its raw X/Y/Z range."""
        n = len(records)
        fields = {name: np.empty(n, records.dtype[name]) for name in records.dtype.names or () if name not in _XYZ}
        xyz = np.empty((n, 3))
        ints = raw_xyz(records)
        scale, offset = np.tile(self.scale, BLOCK), np.tile(self.offset, BLOCK)
        lo = np.full(3, np.iinfo(np.int32).max, dtype=np.int64)
        hi = np.full(3, np.iinfo(np.int32).min, dtype=np.int64)
        for start in range(0, n, BLOCK):
            part = records[start:start + BLOCK]
            flat = xyz[start:start + BLOCK].reshape(-1)  # a C-contiguous view: the multiply runs on flat memory
            flat.reshape(-1, 3)[...] = ints[start:start + BLOCK]
            np.multiply(flat, scale[:flat.size], out=flat)
            np.add(flat, offset[:flat.size], out=flat)
            for axis, name in enumerate(_XYZ):
                column = part[name]
                lo[axis], hi[axis] = min(lo[axis], column.min()), max(hi[axis], column.max())
            for name, out in fields.items():
                out[start:start + BLOCK] = part[name]
        return Decoded(PointChunk(xyz, self._attributes(fields)), lo, hi)

    def _attributes(self, fields: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        attrs = {}
        for name in self.dims:
            if name in self._bits:
                composed, shift, mask = self._bits[name]
                attrs[name] = (fields[composed] >> shift) & mask
            elif name in self._scaled:
                attrs[name] = fields[name] * self._scaled[name].scales + self._scaled[name].offsets
            else:
                attrs[name] = fields[name]
        return attrs
