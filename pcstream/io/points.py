"""The one chunk type every reader yields and every writer takes.

A :class:`PointChunk` holds ``xyz: (N, 3) float64`` in the source's units (metres for
projected LiDAR) plus every other per-point attribute under its own name and dtype, in a
:class:`Columns` mapping whose values a reader may hand over *deferred* (LAS, LAZ, PLY): the
chunk's attribute columns are decoded from its record bytes (copied out, bit fields split,
scaled, byte-swapped), all together in one pass, the first time any of them is read, and
cached — so a pass that needs only ``xyz`` never pays for the attributes. A
:class:`CloudHeader` describes the whole source: count, bounds, precision, CRS, and the
format-specific metadata a writer of the same format needs to reproduce it exactly.

Lifetime: a deferred column holds a read-only view of its chunk's own records (for LAS and
binary PLY, a memory map of just that chunk's byte range; for LAZ and ascii PLY, the
decompressed or parsed records), so until its columns are decoded a chunk keeps those bytes
— never the whole file, and independent of the reader, which may be closed or moved on.
A file replaced by ``os.replace`` keeps its old contents for such a chunk (Linux keeps the
unlinked inode); a file truncated in place under a mapped chunk is undefined (SIGBUS), which
is why writers never write in place. Sliced chunks (:meth:`PointChunk.take` with a slice)
keep their part mapped; masks, index arrays and :meth:`PointChunk.concat` copy. Decoded
columns are fresh writable arrays: nothing ever writes through a view of the file.
"""
from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator, Mapping, MutableMapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from pcstream._typing import FloatArray

__all__ = ["PointChunk", "CloudHeader", "Columns", "Deferred", "DEFAULT_CHUNK_POINTS"]

DEFAULT_CHUNK_POINTS = 1_000_000
DECODE_BLOCK = 1 << 14  # rows per block of deferred decoding: 16 Ki records of 40-60 bytes (~1 MiB) stay in L2


class Deferred(NamedTuple):
    """A column decoded on first access: ``decode(source, out)`` fills ``out``, a new array of
    ``len(source)`` rows of ``dtype`` (a sub-array dtype for ``(N, k)``).

    ``source``: ``(N, ...)`` array (typically a field view of the record buffer). ``decode``
    must work row by row — rows ``i`` of ``out`` depend on rows ``i`` of ``source`` only — so
    that a chunk can be sliced without decoding and decoded in blocks; it should be picklable
    (an instance of a module-level class) so that chunks cross processes still deferred.
    """

    decode: Callable[[np.ndarray, np.ndarray], None]
    source: np.ndarray
    dtype: np.dtype


class Columns(MutableMapping[str, np.ndarray]):
    """Attribute name → ``(N,)`` or ``(N, k)`` array, in insertion order. Values given as
    :class:`Deferred` are decoded the first time any of them is read (``[]``, ``values()``,
    ``items()``): all of them together, in one cache-friendly pass, then cached — so reading
    only ``xyz`` costs nothing for the attributes, and reading one attribute costs about what
    reading them all does.

    Built from a mapping of arrays and/or :class:`Deferred` s; built from another
    :class:`Columns` it shares the other's values as they are (decoded or not).
    """

    def __init__(self, columns: Mapping[str, np.ndarray | Deferred] | None = None) -> None:
        source = columns._data if isinstance(columns, Columns) else columns
        self._data: dict[str, np.ndarray | Deferred] = dict(source or {})

    def __getitem__(self, name: str) -> np.ndarray:
        if isinstance(self._data[name], Deferred):
            self._decode_pending()
        return self._data[name]  # type: ignore[return-value]  # decoded just above

    def __setitem__(self, name: str, value: np.ndarray) -> None:
        self._data[name] = value

    def __delitem__(self, name: str) -> None:
        del self._data[name]

    def __iter__(self) -> Iterator[str]:
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def __repr__(self) -> str:
        return "Columns({" + ", ".join(f"{k!r}: {'<deferred>' if isinstance(v, Deferred) else '<array>'}"
                                       for k, v in self._data.items()) + "})"

    def rows(self, name: str) -> int:
        """The length of column ``name``, without decoding it."""
        value = self._data[name]
        return len(value.source if isinstance(value, Deferred) else value)

    def deferred(self) -> list[str]:
        """Names of the columns not decoded yet."""
        return [k for k, v in self._data.items() if isinstance(v, Deferred)]

    def decode(self) -> None:
        """Decode every deferred column now (e.g. in a read-ahead thread, off the caller's)."""
        if self.deferred():
            self._decode_pending()

    def _decode_pending(self) -> None:
        """Decode every deferred column, :data:`DECODE_BLOCK` rows at a time, so that each block
        of a shared record buffer is read from memory once however many columns it holds."""
        pending = {k: v for k, v in self._data.items() if isinstance(v, Deferred)}
        decoded = {k: np.empty(len(v.source), v.dtype) for k, v in pending.items()}
        for start in range(0, max(len(v.source) for v in pending.values()), DECODE_BLOCK):
            for name, (decode, source, _) in pending.items():
                decode(source[start:start + DECODE_BLOCK], decoded[name][start:start + DECODE_BLOCK])
        self._data.update(decoded)

    def take(self, index: np.ndarray | slice) -> "Columns":
        """Rows ``index`` of every column; deferred columns stay deferred (their source is indexed)."""
        return Columns({k: v._replace(source=v.source[index]) if isinstance(v, Deferred) else v[index]
                        for k, v in self._data.items()})


@dataclass
class PointChunk:
    """``xyz: (N, 3) float64``; ``attrs``: name → ``(N,)`` or ``(N, k)`` array of any dtype,
    given as any mapping (values may be :class:`Deferred`) and kept as :class:`Columns`.
    ``packed``: ``(N,)`` the source's own point records these points were decoded from, set
    by ``Reader.chunks(n, packed=True)`` where the format has them (LAS), so that a consumer
    can move points without decoding them; None otherwise."""

    xyz: FloatArray
    attrs: MutableMapping[str, np.ndarray] = field(default_factory=dict)
    packed: np.ndarray | None = None

    def __post_init__(self) -> None:
        self.xyz = np.asarray(self.xyz, dtype=np.float64)
        if self.xyz.ndim != 2 or self.xyz.shape[1] != 3:
            raise ValueError(f"xyz: expected shape (N, 3), got {self.xyz.shape}")
        n = self.xyz.shape[0]
        columns = Columns(self.attrs)
        for name in columns:
            if columns.rows(name) != n:
                raise ValueError(f"attribute {name!r}: {columns.rows(name)} values for {n} points")
        self.attrs = columns

    def __len__(self) -> int:
        return int(self.xyz.shape[0])

    def take(self, index: np.ndarray | slice) -> "PointChunk":
        """The points at ``index`` (boolean mask, integer indices or a slice)."""
        return PointChunk(self.xyz[index], Columns(self.attrs).take(index),
                          None if self.packed is None else self.packed[index])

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
