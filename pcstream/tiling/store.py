"""The Zarr v3 tile store: every point in its core tile and in each halo that contains it.

Layout of the store directory (a Zarr v3 group)::

    zarr.json              attrs: grid, columns, sources, fingerprint, tiled flag
    points/records         (M, R) uint8: one R-byte record per row, rows sorted by tile (stable:
                           reading order within a tile, per read chunk its owned points before
                           its halo copies). A record holds halo (bool, True for a copy whose
                           owner is another tile), source (uint16 input file number), index
                           (int64 point index in that file), then either the input's own LAS
                           point record, as read (attrs["packing"], when every input is LAS
                           with one record layout: decoded by each input's scale and offset
                           when a tile is loaded) or xyz (3 float64) and every attribute as
                           c000, c001 ... (names in attrs["columns"]). One array, so loading a
                           tile is one read; zarr 3.1 cannot store structured dtypes, hence the
                           bytes.
    index/offsets          (T + 1,) int64, tile t's rows are offsets[t]:offsets[t + 1]
    results/tile-000007/part-000-attempt-<uuid>.npy   one file per task attempt (write_result)
    results/tile-000007/part-000.done.json   completion marker naming the winning attempt
    pcstream-tile-store.json   the marker that proves the directory is a tile store: only a
                           directory holding it is ever removed, and then only the entries
                           above (and the engine's carry/, spacing/ and dask-worker-space/)

The store may be a local directory or a prefix at an fsspec URL (:mod:`pcstream.tiling.location`);
only the spill file is always local.

The store is built by an external sort in two sequential passes. Pass 1 packs each read
chunk (owners plus halo copies) into records, sorts them by tile and appends them to one
spill file as a single write (in a background thread, while the next chunk is sorted), noting
where each tile's run lies. Pass 2 reads the runs back
tile by tile straight into a slab buffer whose length is a whole number of Zarr chunks, and
writes each full slab with one Zarr call, so every chunk is written once, whole, by this one
process. Memory is one read chunk (with its records) in pass 1 and one slab in pass 2; the
spill file is read with ``preadv``, never mapped, so the page cache does not count as ours.
"""
from __future__ import annotations

import functools
import json
import os
import uuid
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple, TypeVar

import numpy as np
import zarr

from pcstream._typing import BoolArray, FloatArray, IntArray
from pcstream.io.points import CloudHeader, Columns, PointChunk
from pcstream.tiling.boxes import Tiling, tiling_from_dict
from pcstream.tiling.location import Location, as_location

if TYPE_CHECKING:
    from pcstream.io.las_points import RecordDecoder

__all__ = ["TileData", "TileStore", "create_store", "remove_store", "is_store", "is_tiled", "strangers", "las_packing", "write_points",
           "write_result", "read_result", "read_marker", "read_extra", "stored_bytes", "mark_started", "count_started",
           "CHUNK_BYTES", "SLAB_BYTES", "STORE_MARKER"]

CHUNK_BYTES = 4 * 2**20  # largest Zarr chunk of the records array
SLAB_BYTES = 16 * 2**20  # pass 2's write buffer (rounded down to whole Zarr chunks)
MIN_ROW_CHUNK = 4_096
STORE_MARKER = "pcstream-tile-store.json"
# every entry a tile store may hold: its own, the engine's per-task files, the Dask workers' scratch space
STORE_ENTRIES = ("zarr.json", "points", "index", "results", "spill.bin", "carry", "spacing", "dask-worker-space",
                 STORE_MARKER)
PACK_BLOCK = 1 << 14  # records packed per block: the block stays in cache while every column is copied in
_Item = TypeVar("_Item")


class TileData(NamedTuple):
    """Rows of one tile: xyz (N, 3) float64 global, attrs name → (N,...) arrays,
    halo (N,) bool, source (N,) uint16 input file, source_index (N,) int64 point index in that
    file (-1 for generated points)."""

    xyz: FloatArray
    attrs: dict[str, np.ndarray]
    halo: BoolArray
    source: np.ndarray
    source_index: IntArray

    def take(self, sel: np.ndarray) -> "TileData":
        return TileData(self.xyz[sel], {k: v[sel] for k, v in self.attrs.items()},
                        self.halo[sel], self.source[sel], self.source_index[sel])


def _array(group: zarr.Group, name: str) -> zarr.Array:
    node = group[name]
    assert isinstance(node, zarr.Array), name
    return node


def _attrs(group: zarr.Group) -> dict[str, Any]:
    return dict(group.attrs)


def _columns(dims: dict[str, np.dtype]) -> list[tuple[str, str, list[int]]]:
    return [(name, np.dtype(dt).base.str, list(np.dtype(dt).shape)) for name, dt in dims.items()]


def _record_dtype(columns: list[Any], packing: dict[str, Any] | None) -> np.dtype:
    """The row record: halo, source, index, then the source's own point record (``packing``)
    or xyz and ``columns`` ((name, dtype, shape))."""
    fields: list[Any] = [("halo", "?"), ("source", "<u2"), ("index", "<i8")]
    if packing is not None:
        return np.dtype(fields + [("las", f"V{packing['record_size']}")])
    fields += [("xyz", "<f8", (3,))] + [(f"c{i:03d}", dt, tuple(shape)) for i, (_, dt, shape) in enumerate(columns)]
    return np.dtype(fields)


def las_packing(headers: Sequence[CloudHeader], dims: dict[str, np.dtype]) -> dict[str, Any] | None:
    """Whether the store keeps these sources' rows as their own LAS point records (moved as
    opaque bytes, decoded when a task loads its tile: a third fewer bytes through the sort than
    decoded columns, and no decoding while tiling): ``{"record_size": B, "sources": [{"pcstream_las",
    "scale", "offset"}, ...]}`` when every source is LAS with one record layout whose decoding
    is exactly ``dims``; None otherwise (decoded columns)."""
    if any(h.format not in ("las", "laz") for h in headers):
        return None
    from pcstream.io.las import record_decoder  # laspy, imported for LAS inputs alone

    wanted = [(k, np.dtype(v)) for k, v in dims.items()]
    decoders = [d for d in map(record_decoder, headers) if d is not None and list(d.dims.items()) == wanted]
    layouts = {d.point_format.dtype() for d in decoders}
    if len(decoders) != len(headers) or len(layouts) != 1:
        return None
    return {"record_size": layouts.pop().itemsize,
            "sources": [{"pcstream_las": h.meta["pcstream_las"], "scale": np.asarray(h.scale).tolist(),
                         "offset": np.asarray(h.offset).tolist()} for h in headers]}


@dataclass(frozen=True)
class TileStore:
    """An opened, fully tiled store (read side, used by tasks and the stitcher)."""

    path: Location
    grid: Tiling
    offsets: IntArray
    names: tuple[str, ...]
    attrs: dict[str, Any]

    @staticmethod
    def open(path: Location | str | os.PathLike[str]) -> "TileStore":
        where = as_location(path)
        group = zarr.open_group(where.zarr_store(read_only=True), mode="r")
        attrs = _attrs(group)
        offsets = np.asarray(_array(group, "index/offsets")[:], dtype=np.int64)
        return TileStore(where, tiling_from_dict(attrs["grid"]), offsets, tuple(c[0] for c in attrs["columns"]),
                         attrs)

    def load(self, tile: int) -> TileData:
        """All rows (core and halo) of ``tile``."""
        group = zarr.open_group(self.path.zarr_store(read_only=True), mode="r")
        a, b = int(self.offsets[tile]), int(self.offsets[tile + 1])
        packing = self.attrs.get("packing")
        dtype = _record_dtype(self.attrs["columns"], packing)
        rec = np.ascontiguousarray(_array(group, "points/records")[a:b]).view(dtype).reshape(-1)
        if packing is None:
            xyz, attrs = rec["xyz"], {name: rec[f"c{i:03d}"] for i, name in enumerate(self.names)}
        else:
            xyz, attrs = self._unpack(rec["las"], rec["source"])
        return TileData(xyz, attrs, rec["halo"], rec["source"], rec["index"])

    @functools.cached_property
    def _decoders(self) -> list[RecordDecoder]:
        from pcstream.io.las import template_decoder  # laspy: only for a store of LAS records

        return [template_decoder(s["pcstream_las"], s["scale"], s["offset"]) for s in self.attrs["packing"]["sources"]]

    def _unpack(self, records: np.ndarray, source: np.ndarray) -> tuple[FloatArray, dict[str, np.ndarray]]:
        """(N, 3) float64 xyz and the attributes of ``records: (N,)`` packed LAS records of the
        inputs ``source: (N,)``, each decoded by its own input's decoder (scale and offset)."""
        present = np.unique(source).tolist() or [0]
        if len(present) == 1:
            decoder = self._decoders[present[0]]
            chunk = decoder.decode(records.view(decoder.point_format.dtype())).chunk
            return chunk.xyz, {name: chunk.attrs[name] for name in self.names}
        xyz = np.empty((len(records), 3))
        attrs = {name: np.empty((len(records),) + dt.shape, dt.base) for name, dt in self._decoders[0].dims.items()}
        for number in present:
            sel = source == number
            decoder = self._decoders[number]
            chunk = decoder.decode(records[sel].view(decoder.point_format.dtype())).chunk
            xyz[sel] = chunk.xyz
            for name, values in attrs.items():
                values[sel] = chunk.attrs[name]
        return xyz, attrs


def is_store(path: Location | str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a directory holding a tile store's marker."""
    return (as_location(path) / STORE_MARKER).is_file()


def is_tiled(path: Location | str | os.PathLike[str]) -> bool:
    """Whether the store at ``path`` holds every point (its tiling pass finished)."""
    try:
        return bool(zarr.open_group(as_location(path).zarr_store(read_only=True), mode="r").attrs.get("tiled"))
    except (OSError, ValueError, KeyError):
        return False


def strangers(path: Location | str | os.PathLike[str]) -> list[str]:
    """The names in the directory ``path`` that no tile store holds (:data:`STORE_ENTRIES`)."""
    return [name for name in as_location(path).names() if name not in STORE_ENTRIES]


def remove_store(path: Location | str | os.PathLike[str]) -> list[str]:
    """Delete the tile store at ``path``: only the entries a store holds (:data:`STORE_ENTRIES`),
    then the directory once empty. Returns the names of what else was there, kept (with the
    directory and its marker). ``ValueError`` when ``path`` holds no store marker: nothing is deleted."""
    where = as_location(path)
    if not is_store(where):
        raise ValueError(f"{where}: not a pcstream tile store (no {STORE_MARKER}): nothing removed")
    kept = strangers(where)
    for name in where.names():
        if name not in kept and name != STORE_MARKER:
            (where / name).remove()
    if not kept:
        (where / STORE_MARKER).remove()
        if where.local is not None:
            where.local.rmdir()
    return kept


def create_store(path: Location | str | os.PathLike[str], *, grid: Tiling, dims: dict[str, np.dtype],
                 attrs: dict[str, Any], packing: dict[str, Any] | None = None) -> None:
    """Create an empty store at ``path`` (an old store there is removed first; an empty
    directory is used) recording ``grid``, columns, ``attrs`` and the rows' ``packing`` (see
    :func:`las_packing`; None: decoded columns). ``ValueError`` when ``path`` holds other files."""
    where = as_location(path)
    if is_store(where):
        remove_store(where)
    if (where.local is not None and where.local.exists() and not where.local.is_dir()) or where.names():
        raise ValueError(f"{where}: exists and is not an empty directory or a pcstream tile store")
    where.makedirs()
    (where / STORE_MARKER).write_bytes(json.dumps({"pcstream_tile_store": 1}).encode() + b"\n")
    # mode "a" creates the group in the empty directory (mode "w" would clear whatever is there)
    zarr.open_group(where.zarr_store(read_only=False), mode="a",  # the attributes in one write of zarr.json
                    attributes={**attrs, "grid": grid.as_dict(), "columns": _columns(dims), "packing": packing,
                                "tiled": False})


class _Runs:
    """Where pass 1 put each tile's rows: per chunk, the tiles present and their spill rows."""

    def __init__(self) -> None:
        self.tiles: list[IntArray] = []
        self.starts: list[IntArray] = []
        self.lengths: list[IntArray] = []

    def add(self, counts: IntArray, first_row: int) -> None:
        present = np.flatnonzero(counts)
        self.tiles.append(present)
        self.starts.append(first_row + (np.cumsum(counts) - counts)[present])
        self.lengths.append(counts[present])

    def in_tile_order(self) -> tuple[IntArray, IntArray]:
        """(R,) int64 spill row starts and lengths of the runs in store order, runs that follow
        each other in the spill file merged."""
        if not self.tiles:
            return np.empty(0, np.int64), np.empty(0, np.int64)
        order = np.argsort(np.concatenate(self.tiles), kind="stable")  # chunks stay in reading order
        starts, lengths = np.concatenate(self.starts)[order], np.concatenate(self.lengths)[order]
        new = np.ones(len(starts), bool)
        new[1:] = starts[1:] != starts[:-1] + lengths[:-1]
        first = np.flatnonzero(new)
        return starts[first], np.add.reduceat(lengths, first)


def _pack(chunk: PointChunk, source: int, first: int, dtype: np.dtype, names: list[str]) -> np.ndarray:
    """(N,) records of ``chunk`` in reading order, halo False, a cache-sized block at a time."""
    n = len(chunk)
    rec = np.empty(n, dtype)
    columns = [("xyz", chunk.xyz)] + [(f"c{i:03d}", chunk.attrs[name]) for i, name in enumerate(names)]
    for a in range(0, n, PACK_BLOCK):
        block = rec[a:a + PACK_BLOCK]
        block["halo"], block["source"], block["index"] = False, source, np.arange(first + a, first + a + len(block))
        for name, values in columns:
            block[name] = values[a:a + PACK_BLOCK]
    return rec


def _sorted_records(grid: Tiling, chunk: PointChunk, source: int, first: int, dtype: np.dtype,
                    names: list[str]) -> tuple[np.ndarray, IntArray, IntArray]:
    """Records of ``chunk`` (each point once for its owner, once per halo it is in) sorted by
    tile, stably; their (T,) int64 rows per tile and owned points per tile."""
    owner, copies = grid.assign(chunk.xyz)
    n = len(chunk)
    tiles = np.concatenate([owner, copies.tile])
    # numpy's stable sort is a radix sort on 16-bit keys (a merge sort on int64): same order, ~10x faster
    order = np.argsort(tiles.astype(np.uint16) if grid.count <= 2**16 else tiles, kind="stable")
    rows = np.concatenate([np.arange(n), copies.point])[order] if len(copies.point) else order
    if "las" in (dtype.names or ()):
        if chunk.packed is None or chunk.packed.itemsize != dtype["las"].itemsize:
            raise ValueError("the store keeps packed LAS records, but a chunk came without them (or with another layout)")
        rec = np.empty(len(rows), dtype)
        # gathered as rows of bytes into a contiguous array, then copied into their field: numpy's
        # row gather is a memcpy per row, twice as fast as gathering opaque records or writing strided
        packed = np.ascontiguousarray(chunk.packed).view(np.uint8).reshape(n, -1)
        rec["las"] = np.take(packed, rows, axis=0).view(dtype["las"]).reshape(-1)
        rec["source"], rec["index"] = source, first + rows
    else:
        # whole records gathered as opaque bytes: numpy copies each one with a memcpy, not field by field
        rec = _pack(chunk, source, first, dtype, names).view(np.dtype((np.void, dtype.itemsize)))[rows].view(dtype)
    rec["halo"] = order >= n
    return rec, np.bincount(tiles, minlength=grid.count), np.bincount(owner, minlength=grid.count)


def write_points(path: Location | str | os.PathLike[str], sources: Iterable[tuple[int, Iterator[PointChunk]]], *,
                 spill: Path | None = None, on_points: Callable[[int], None] = lambda n: None,
                 slab_bytes: int = SLAB_BYTES) -> IntArray:
    """Fill the store at ``path`` from ``sources`` ((file number, chunk iterator) pairs).

    Returns the (T,) int64 owned point count per tile. Marks the store tiled when done.
    ``spill``: the local file of pass 1 (default: ``spill.bin`` in a local store; a store at
    a URL must be given one), removed at the end. ``slab_bytes``: pass 2's write buffer
    (tests make it tiny to cross slab boundaries).
    """
    where = as_location(path)
    if spill is None:
        if where.local is None:
            raise ValueError(f"{where}: a tile store at a URL needs a local spill file (spill=...)")
        spill = where.local / "spill.bin"
    group = zarr.open_group(where.zarr_store(read_only=False), mode="r+")
    attrs = _attrs(group)
    tgrid = tiling_from_dict(attrs["grid"])
    names = [c[0] for c in attrs["columns"]]
    packing = attrs.get("packing")
    dtype = _record_dtype(attrs["columns"], packing)
    try:
        owned = _spill_and_sort(group, sources, spill, tgrid, dtype, names, packing, on_points, slab_bytes)
    finally:
        spill.unlink(missing_ok=True)
    group.attrs["tiled"] = True
    return owned


def _spill_and_sort(group: zarr.Group, sources: Iterable[tuple[int, Iterator[PointChunk]]], spill: Path,
                    tgrid: Tiling, dtype: np.dtype, names: list[str], packing: dict[str, Any] | None,
                    on_points: Callable[[int], None], slab_bytes: int) -> IntArray:
    """Passes 1 and 2 into ``group``; the (T,) int64 owned point count per tile."""
    rows = np.zeros(tgrid.count, np.int64)
    owned = np.zeros(tgrid.count, np.int64)
    runs = _Runs()
    # the spill is written in a background thread (tofile releases the GIL) while the next chunk
    # is sorted: one chunk's records in flight, no more
    with open(spill, "wb") as fh, ThreadPoolExecutor(1, thread_name_prefix="pcstream-spill") as writer:
        written = writer.submit(lambda: None)
        for source, chunks in sources:
            first = 0
            for chunk in prefetched(chunks, decode=packing is None):
                rec, counts, own = _sorted_records(tgrid, chunk, source, first, dtype, names)
                runs.add(counts, int(rows.sum()))
                written.result()
                written = writer.submit(rec.tofile, fh)
                first += len(chunk)
                rows += counts
                owned += own
                on_points(len(chunk))
        written.result()
    _write_sorted(spill, group, rows, runs, dtype.itemsize, slab_bytes)
    return owned


def _write_sorted(spill: Path, group: zarr.Group, rows: IntArray, runs: _Runs, itemsize: int,
                  slab_bytes: int) -> None:
    """Pass 2: the spill's runs in tile order into ``points/records`` a whole slab at a time."""
    total = int(rows.sum())
    # chunks about a tile long (a task reads little else) and at most CHUNK_BYTES: Zarr's write
    # path holds a copy of each chunk it writes
    mean_tile = total / max(int((rows > 0).sum()), 1)
    largest = 2 ** int(np.log2(max(CHUNK_BYTES // itemsize, MIN_ROW_CHUNK)))
    chunk = int(np.clip(2 ** round(np.log2(max(mean_tile, 1))), MIN_ROW_CHUNK, largest))
    # uncompressed: the store is temporary and zstd on interleaved records costs more than the disk;
    # write_empty_chunks skips Zarr's all-fill-value scan of every chunk (5x the write time here)
    records = group.create_array("points/records", shape=(total, itemsize), dtype="u1",
                                 chunks=(chunk, itemsize), compressors=None, config={"write_empty_chunks": True})
    slab_rows = max(slab_bytes // itemsize // chunk * chunk, min(slab_bytes // itemsize, chunk), 1)
    slab = np.empty((min(slab_rows, max(total, 1)), itemsize), np.uint8)
    view = memoryview(slab.reshape(-1))  # type: ignore[arg-type]  # numpy arrays are buffers
    done = fill = 0
    with open(spill, "rb", buffering=0) as fh:
        for start, length in zip(*(a.tolist() for a in runs.in_tile_order())):
            while length:
                take = min(length, len(slab) - fill)
                _read_exactly(fh.fileno(), view[fill * itemsize:(fill + take) * itemsize], start * itemsize)
                start, length, fill = start + take, length - take, fill + take
                if fill == len(slab):
                    records[done:done + fill] = slab
                    done, fill = done + fill, 0
    if fill:
        records[done:done + fill] = slab[:fill]
    offsets = np.concatenate([[0], np.cumsum(rows)])
    group.create_array("index/offsets", data=offsets.astype(np.int64), chunks=(max(len(offsets), 1),))


def _read_exactly(fd: int, buffer: memoryview, offset: int) -> None:
    while len(buffer):
        got = os.preadv(fd, [buffer], offset)
        if got == 0:
            raise EOFError(f"spill file ends before byte {offset}")
        buffer, offset = buffer[got:], offset + got


def _next_decoded(items: Iterator[_Item], decode: bool) -> _Item | None:
    item = next(items, None)
    if decode and isinstance(item, PointChunk) and isinstance(item.attrs, Columns):
        item.attrs.decode()  # the caller reads every attribute: decode them here, ahead
    return item


def prefetched(items: Iterable[_Item], *, decode: bool = True) -> Iterator[_Item]:
    """``items`` (point chunks, or coordinate arrays from ``Reader.coordinates``), each read in a
    background thread while the previous one is processed (the readers' decoding, lazrs
    included, releases the GIL); with ``decode`` a chunk's attributes are decoded there too.
    One item ahead, no more."""
    items = iter(items)
    with ThreadPoolExecutor(1, thread_name_prefix="pcstream-read") as pool:
        ahead = pool.submit(_next_decoded, items, decode)
        while (item := ahead.result()) is not None:
            ahead = pool.submit(_next_decoded, items, decode)
            yield item


# --- per-tile results -------------------------------------------------------------------

def _tile_dir(path: Location, tile: int) -> Location:
    return path / "results" / f"tile-{tile:06d}"


def _marker(path: Location, tile: int, part: int) -> Location:
    return _tile_dir(path, tile) / f"part-{part:03d}.done.json"


def _result_dtype(data: TileData) -> np.dtype:
    fields: list[Any] = [("xyz", "<f8", (3,)), ("source", "<u2"), ("index", "<i8")]
    fields += [(f"c{i:03d}", v.dtype, v.shape[1:]) for i, v in enumerate(data.attrs.values())]
    return np.dtype(fields)


def write_result(path: Location | str | os.PathLike[str], tile: int, part: int, data: TileData,
                 info: dict[str, Any], *, extra: dict[str, np.ndarray] | None = None) -> str:
    """Write a task's result under a fresh attempt key, then its completion marker (last).

    The result is one ``.npy`` file of records (xyz, source, index, attributes); each
    ``extra`` array goes beside it as ``<attempt>.<name>.npy`` (see :func:`read_extra`).
    Returns the attempt key. A concurrent attempt of the same task writes its own key; the
    marker (written atomically) names whichever finished last, both being complete.
    """
    attempt = f"part-{part:03d}-attempt-{uuid.uuid4().hex}.npy"
    directory = _tile_dir(as_location(path), tile)
    directory.makedirs()
    for name, values in (extra or {}).items():
        (directory / f"{attempt[:-4]}.{name}.npy").save_array(values)
    rec = np.empty(len(data.xyz), _result_dtype(data))
    rec["xyz"], rec["source"], rec["index"] = data.xyz, data.source, data.source_index
    for i, values in enumerate(data.attrs.values()):
        rec[f"c{i:03d}"] = values
    (directory / attempt).save_array(rec)
    _marker(as_location(path), tile, part).write_bytes(json.dumps({**info, "attempt": attempt,
                                                                   "points": len(rec)}).encode())
    return attempt


def stored_bytes(path: Location | str | os.PathLike[str]) -> int:
    """Bytes of the files under the tile store ``path``."""
    return as_location(path).size()


def mark_started(path: Location | str | os.PathLike[str], tile: int, part: int, run: str) -> None:
    """Record that run ``run`` started (tile, part): an empty ``part-PPP.started-RUN-ID``
    file per attempt, so that attempts which never finished (a lost worker) are counted."""
    directory = _tile_dir(as_location(path), tile)
    directory.makedirs()
    (directory / f"part-{part:03d}.started-{run}-{uuid.uuid4().hex[:8]}").touch()


def count_started(path: Location | str | os.PathLike[str], run: str) -> int:
    """How many task attempts run ``run`` started (see :func:`mark_started`)."""
    return len(as_location(path).glob(f"results/tile-*/part-*.started-{run}-*"))


def read_marker(path: Location | str | os.PathLike[str], tile: int, part: int) -> dict[str, Any] | None:
    """The completion marker of (tile, part), or None when the task is not done."""
    try:
        info: dict[str, Any] = json.loads(_marker(as_location(path), tile, part).read_bytes())
    except FileNotFoundError:
        return None
    return info


def read_result(store: TileStore, tile: int, part: int) -> TileData:
    """The winning attempt's points of (tile, part) (``halo`` all False)."""
    info = read_marker(store.path, tile, part)
    if info is None:
        raise KeyError(f"tile {tile} part {part} has no completion marker")
    rec = (_tile_dir(store.path, tile) / info["attempt"]).load_array()
    attrs = {name: rec[f"c{i:03d}"] for i, name in enumerate(store.names)}
    return TileData(rec["xyz"], attrs, np.zeros(len(rec), bool), rec["source"], rec["index"])


def read_extra(store: TileStore, tile: int, part: int, name: str) -> np.ndarray:
    """The winning attempt's ``extra`` array ``name`` of (tile, part) (see :func:`write_result`)."""
    info = read_marker(store.path, tile, part)
    if info is None:
        raise KeyError(f"tile {tile} part {part} has no completion marker")
    return (_tile_dir(store.path, tile) / f"{info['attempt'][:-4]}.{name}.npy").load_array()
