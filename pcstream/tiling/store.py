"""The Zarr v3 tile store: every point in its core tile and in each halo that contains it.

Layout of the store directory (a Zarr v3 group)::

    zarr.json              attrs: grid, columns, sources, fingerprint, tiled flag
    points/records         (M, R) uint8: one R-byte record per row, rows sorted by tile (stable:
                           reading order within a tile). A record holds tile (int64), halo (bool,
                           True for a copy whose owner is another tile), source (uint16 input
                           file number), index (int64 point index in that file), xyz (3 float64)
                           and every attribute as c000, c001 ... (names in attrs["columns"]).
                           One array, so loading a tile is one read; zarr 3.1 cannot store
                           structured dtypes, hence the bytes.
    index/offsets          (T + 1,) int64, tile t's rows are offsets[t]:offsets[t + 1]
    results/tile-000007/part-000-attempt-<uuid>.npy   one file per task attempt (write_result)
    results/tile-000007/part-000.done.json   completion marker naming the winning attempt

The store is built by a bucketed external sort: one streaming pass appends each point's
record (and its halo copies) to the spill file of the bucket holding its tile, then each
bucket is loaded alone, stably sorted by tile and written at its rows. Memory is one read
chunk (with its halo copies) during the pass and one bucket after it. Rows are written by
this one process in order, so no two writers share a Zarr chunk.
"""
from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import zarr

from pcstream._typing import BoolArray, FloatArray, IntArray
from pcstream.io.points import PointChunk
from pcstream.tiling.grid import TileGrid

__all__ = ["TileData", "TileStore", "create_store", "write_points", "write_result", "read_result", "read_marker",
           "CHUNK_BYTES"]

CHUNK_BYTES = 4 * 2**20  # largest Zarr chunk of the records array
MIN_ROW_CHUNK = 4_096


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


def _grid(attrs: dict[str, Any]) -> TileGrid:
    g = attrs["grid"]
    optional = {k: tuple(g[k]) if g[k] is not None else None for k in ("scale", "offset")}
    return TileGrid(tuple(g["origin"]), tuple(g["size"]), tuple(g["shape"]), tuple(g["halo"]), **optional)


def _array(group: zarr.Group, name: str) -> zarr.Array:
    node = group[name]
    assert isinstance(node, zarr.Array), name
    return node


def _attrs(group: zarr.Group) -> dict[str, Any]:
    return dict(group.attrs)


def _columns(dims: dict[str, np.dtype]) -> list[tuple[str, str, list[int]]]:
    return [(name, np.dtype(dt).base.str, list(np.dtype(dt).shape)) for name, dt in dims.items()]


def _record_dtype(columns: list[Any]) -> np.dtype:
    """The row record: tile, halo, source, index, xyz, then ``columns`` ((name, dtype, shape))."""
    fields: list[Any] = [("tile", "<i8"), ("halo", "?"), ("source", "<u2"), ("index", "<i8"), ("xyz", "<f8", (3,))]
    fields += [(f"c{i:03d}", dt, tuple(shape)) for i, (_, dt, shape) in enumerate(columns)]
    return np.dtype(fields)


@dataclass(frozen=True)
class TileStore:
    """An opened, fully tiled store (read side, used by tasks and the stitcher)."""

    path: Path
    grid: TileGrid
    offsets: IntArray
    names: tuple[str, ...]
    attrs: dict[str, Any]

    @staticmethod
    def open(path: str | os.PathLike[str]) -> "TileStore":
        group = zarr.open_group(str(path), mode="r")
        attrs = _attrs(group)
        offsets = np.asarray(_array(group, "index/offsets")[:], dtype=np.int64)
        return TileStore(Path(path), _grid(attrs), offsets, tuple(c[0] for c in attrs["columns"]), attrs)

    def load(self, tile: int) -> TileData:
        """All rows (core and halo) of ``tile``."""
        group = zarr.open_group(str(self.path), mode="r")
        a, b = int(self.offsets[tile]), int(self.offsets[tile + 1])
        dtype = _record_dtype(self.attrs["columns"])
        rec = np.ascontiguousarray(_array(group, "points/records")[a:b]).view(dtype).reshape(-1)
        attrs = {name: rec[f"c{i:03d}"] for i, name in enumerate(self.names)}
        return TileData(rec["xyz"], attrs, rec["halo"], rec["source"], rec["index"])


def create_store(path: Path, *, grid: TileGrid, dims: dict[str, np.dtype], attrs: dict[str, Any]) -> None:
    """Create an empty store at ``path`` (replacing any) recording ``grid``, columns, ``attrs``."""
    if path.exists():
        shutil.rmtree(path)
    group = zarr.open_group(str(path), mode="w")
    group.attrs.update({**attrs, "grid": grid.as_dict(), "columns": _columns(dims), "tiled": False})


def _spill(path: Path, bucket: int) -> Path:
    return path / "spill" / f"bucket-{bucket:05d}.bin"


def _records(grid: TileGrid, chunk: PointChunk, source: int, first: int, dtype: np.dtype,
             names: list[str]) -> np.ndarray:
    """Spill records of ``chunk``: each point once for its owner, once per halo it is in."""
    owner, copies = grid.assign(chunk.xyz)
    n = len(chunk)
    rec = np.empty(n + len(copies.point), dtype)
    core_rows = slice(None)  # the owners' records take the chunk's columns without a gather
    for part, rows, index, tiles, halo in ((rec[:n], core_rows, np.arange(n), owner, False),
                                           (rec[n:], copies.point, copies.point, copies.tile, True)):
        part["tile"], part["halo"], part["source"], part["index"] = tiles, halo, source, first + index
        part["xyz"] = chunk.xyz[rows]
        for i, name in enumerate(names):
            part[f"c{i:03d}"] = chunk.attrs[name][rows]
    return rec


def _spill_by_bucket(path: Path, rec: np.ndarray, buckets: IntArray) -> None:
    """Append each record to its bucket's spill file, in order."""
    present = np.unique(buckets)
    if len(present) == 1:
        with open(_spill(path, int(present[0])), "ab") as fh:
            rec.tofile(fh)
        return
    order = np.argsort(buckets, kind="stable")
    bounds = np.searchsorted(buckets[order], present).tolist() + [len(rec)]
    for b, lo, hi in zip(present.tolist(), bounds[:-1], bounds[1:]):
        with open(_spill(path, b), "ab") as fh:
            rec[order[lo:hi]].tofile(fh)


def write_points(path: Path, sources: Iterable[tuple[int, Iterator[PointChunk]]], *,
                 bucket_of_tile: IntArray, on_points: Callable[[int], None] = lambda n: None) -> IntArray:
    """Fill the store at ``path`` from ``sources`` ((file number, chunk iterator) pairs).

    bucket_of_tile: (T,) int64 non-decreasing bucket number of each tile. Returns the (T,)
    int64 owned point count per tile. Marks the store tiled when done.
    """
    group = zarr.open_group(str(path), mode="r+")
    attrs = _attrs(group)
    tgrid = _grid(attrs)
    names = [c[0] for c in attrs["columns"]]
    dtype = _record_dtype(attrs["columns"])
    (path / "spill").mkdir(exist_ok=True)
    rows = np.zeros(tgrid.count, np.int64)
    owned = np.zeros(tgrid.count, np.int64)
    for source, chunks in sources:
        first = 0
        for chunk in chunks:
            rec = _records(tgrid, chunk, source, first, dtype, names)
            first += len(chunk)
            rows += np.bincount(rec["tile"], minlength=tgrid.count)
            owned += np.bincount(rec["tile"][~rec["halo"]], minlength=tgrid.count)
            _spill_by_bucket(path, rec, bucket_of_tile[rec["tile"]])
            on_points(len(chunk))
    _sort_buckets(path, group, rows, bucket_of_tile, dtype, names)
    group.attrs["tiled"] = True
    shutil.rmtree(path / "spill")
    return owned


def _sort_buckets(path: Path, group: zarr.Group, rows: IntArray, bucket_of_tile: IntArray,
                  dtype: np.dtype, names: list[str]) -> None:
    total = int(rows.sum())
    offsets = np.concatenate([[0], np.cumsum(rows)])
    # chunks about a tile long (a task reads little else) and at most CHUNK_BYTES: Zarr's write
    # path holds several copies of each chunk it writes
    mean_tile = total / max(int((rows > 0).sum()), 1)
    largest = 2 ** int(np.log2(max(CHUNK_BYTES // dtype.itemsize, MIN_ROW_CHUNK)))
    chunk = int(np.clip(2 ** round(np.log2(max(mean_tile, 1))), MIN_ROW_CHUNK, largest))
    # uncompressed: the store is temporary and zstd on interleaved records costs more than the disk;
    # write_empty_chunks skips Zarr's all-fill-value scan of every chunk (5x the write time here)
    records = group.create_array("points/records", shape=(total, dtype.itemsize), dtype="u1",
                                 chunks=(chunk, dtype.itemsize), compressors=None,
                                 config={"write_empty_chunks": True})
    for b in np.unique(bucket_of_tile):
        spill = _spill(path, int(b))
        if not spill.exists():
            continue
        rec = np.fromfile(spill, dtype)
        order = np.argsort(rec["tile"], kind="stable")
        start = int(offsets[np.flatnonzero(bucket_of_tile == b)[0]])
        for i in range(0, len(rec), chunk):  # sorted a Zarr chunk at a time: no sorted copy of the bucket
            part = rec[order[i:i + chunk]]
            records[start + i:start + i + len(part)] = part.view(np.uint8).reshape(len(part), dtype.itemsize)
        spill.unlink()
    group.create_array("index/offsets", data=offsets.astype(np.int64), chunks=(max(len(offsets), 1),))


# --- per-tile results -------------------------------------------------------------------

def _tile_dir(path: Path, tile: int) -> Path:
    return path / "results" / f"tile-{tile:06d}"


def _marker(path: Path, tile: int, part: int) -> Path:
    return _tile_dir(path, tile) / f"part-{part:03d}.done.json"


def _result_dtype(data: TileData) -> np.dtype:
    fields: list[Any] = [("xyz", "<f8", (3,)), ("source", "<u2"), ("index", "<i8")]
    fields += [(f"c{i:03d}", v.dtype, v.shape[1:]) for i, v in enumerate(data.attrs.values())]
    return np.dtype(fields)


def write_result(path: Path, tile: int, part: int, data: TileData, info: dict[str, Any]) -> str:
    """Write a task's result under a fresh attempt key, then its completion marker (last).

    The result is one ``.npy`` file of records (xyz, source, index, attributes). Returns the
    attempt key. A concurrent attempt of the same task writes its own key; the marker (an
    atomic rename) names whichever finished last, both being complete.
    """
    attempt = f"part-{part:03d}-attempt-{uuid.uuid4().hex}.npy"
    directory = _tile_dir(path, tile)
    directory.mkdir(parents=True, exist_ok=True)
    rec = np.empty(len(data.xyz), _result_dtype(data))
    rec["xyz"], rec["source"], rec["index"] = data.xyz, data.source, data.source_index
    for i, values in enumerate(data.attrs.values()):
        rec[f"c{i:03d}"] = values
    with open(directory / attempt, "wb") as fh:
        np.save(fh, rec)
    marker = _marker(path, tile, part)
    tmp = marker.with_name(f".{marker.name}.{attempt}")
    tmp.write_text(json.dumps({**info, "attempt": attempt, "points": len(rec)}))
    os.replace(tmp, marker)
    return attempt


def read_marker(path: Path, tile: int, part: int) -> dict[str, Any] | None:
    """The completion marker of (tile, part), or None when the task is not done."""
    marker = _marker(path, tile, part)
    if not marker.exists():
        return None
    info: dict[str, Any] = json.loads(marker.read_text())
    return info


def read_result(store: TileStore, tile: int, part: int) -> TileData:
    """The winning attempt's points of (tile, part) (``halo`` all False)."""
    info = read_marker(store.path, tile, part)
    if info is None:
        raise KeyError(f"tile {tile} part {part} has no completion marker")
    rec = np.load(_tile_dir(store.path, tile) / info["attempt"])
    attrs = {name: rec[f"c{i:03d}"] for i, name in enumerate(store.names)}
    return TileData(rec["xyz"], attrs, np.zeros(len(rec), bool), rec["source"], rec["index"])
