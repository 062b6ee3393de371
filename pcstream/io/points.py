"""The one chunk type every reader yields and every writer takes.

A :class:`PointChunk` holds ``xyz: (N, 3) float64`` in the source's units (metres for
projected LiDAR) plus every other per-point attribute under its own name and dtype. A
:class:`CloudHeader` describes the whole source: count, bounds, precision, CRS, and the
format-specific metadata a writer of the same format needs to reproduce it exactly.
"""
from __future__ import annotations

from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from pcstream._typing import FloatArray

__all__ = ["PointChunk", "CloudHeader", "DEFAULT_CHUNK_POINTS"]

DEFAULT_CHUNK_POINTS = 1_000_000


@dataclass
class PointChunk:
    """``xyz: (N, 3) float64``; ``attrs``: name → ``(N,)`` or ``(N, k)`` array of any dtype."""

    xyz: FloatArray
    attrs: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.xyz = np.asarray(self.xyz, dtype=np.float64)
        if self.xyz.ndim != 2 or self.xyz.shape[1] != 3:
            raise ValueError(f"xyz: expected shape (N, 3), got {self.xyz.shape}")
        n = self.xyz.shape[0]
        for name, values in self.attrs.items():
            if len(values) != n:
                raise ValueError(f"attribute {name!r}: {len(values)} values for {n} points")

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def take(self, index: np.ndarray | slice) -> "PointChunk":
        """The points at ``index`` (boolean mask, integer indices or a slice)."""
        return PointChunk(self.xyz[index], {k: v[index] for k, v in self.attrs.items()})

    @staticmethod
    def empty(dims: Mapping[str, np.dtype]) -> "PointChunk":
        """A 0-point chunk with the attributes ``dims`` describes."""
        return PointChunk(
            np.empty((0, 3)),
            {k: np.empty((0,) + np.dtype(dt).shape, np.dtype(dt).base) for k, dt in dims.items()},
        )

    @staticmethod
    def concat(chunks: Iterable["PointChunk"], dims: Mapping[str, np.dtype] | None = None) -> "PointChunk":
        """All ``chunks`` end to end; ``dims`` gives the attributes when there is no chunk."""
        parts = list(chunks)
        if not parts:
            return PointChunk.empty(dims or {})
        names = list(parts[0].attrs)
        return PointChunk(
            np.concatenate([p.xyz for p in parts]),
            {k: np.concatenate([p.attrs[k] for p in parts]) for k in names},
        )

    @staticmethod
    def rechunk(chunks: Iterable["PointChunk"], n: int) -> Iterator["PointChunk"]:
        """The points of ``chunks``, in order, regrouped into chunks of exactly ``n`` points
        (the last may be shorter; none is empty). ``ValueError`` naming ``n`` unless ``n >= 1``."""
        if n < 1:
            raise ValueError(f"n: expected a positive number of points, got {n!r}")
        return _rechunk(chunks, n)


def _rechunk(chunks: Iterable[PointChunk], n: int) -> Iterator[PointChunk]:
    pending: list[PointChunk] = []
    size = 0
    for chunk in chunks:
        pending.append(chunk)
        size += len(chunk)
        if size < n:
            continue
        whole = PointChunk.concat(pending)
        whole_chunks = size - size % n
        for start in range(0, whole_chunks, n):
            yield whole.take(slice(start, start + n))
        pending, size = [whole.take(slice(whole_chunks, None))], size % n
    if size:
        yield PointChunk.concat(pending)


@dataclass
class CloudHeader:
    """What a reader knows about its source before reading points.

    ``dims`` maps each non-xyz attribute to its dtype (a sub-array dtype such as
    ``np.dtype(("f8", (3,)))`` for a multi-valued attribute). ``scale`` and ``offset`` are
    the LAS-style coordinate quantisation, ``(3,) float64``, or ``None`` when the source has
    none. ``xyz_dtype`` is how the source stores coordinates (float32 for most PLY/PCD).
    ``meta`` holds format-specific metadata (for LAS: the laspy header, VLRs, EVLRs) that a
    writer of the same format uses to reproduce the source exactly.
    """

    format: str
    count: int
    dims: dict[str, np.dtype] = field(default_factory=dict)
    bounds: tuple[FloatArray, FloatArray] | None = None
    scale: FloatArray | None = None
    offset: FloatArray | None = None
    crs_wkt: str | None = None
    xyz_dtype: np.dtype = field(default_factory=lambda: np.dtype(np.float64))
    source: Path | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def with_count(self, count: int) -> "CloudHeader":
        return replace(self, count=count)
