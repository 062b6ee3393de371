"""The stitcher: tile results streamed in tile order into one writer (or one per input).

Input points are never removed here: each was kept by exactly one task. Generated points
are judged once more at the seams: a generated point within ``tolerance`` of its core
box's face and within ``tolerance`` of a generated point already written by a neighbour
tile is the same surface point produced twice, and is dropped. Only the seam bands of
tiles that still have unwritten neighbours are held, never the whole cloud.

An exact output count (``pcstream upsample --target-count``): the tiles generate a little
more than asked, a first pass counts what the seams leave of each task, and the second
drops the surplus at random, spread over the tasks in proportion to what each holds, so
the density stays even. The seam bands are those of the first pass in both.
"""
from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from pcstream.engine.plan import TaskSpec
from pcstream.io.base import WriteOptions, Writer
from pcstream.io.formats import open_writer
from pcstream.io.points import CloudHeader, PointChunk
from pcstream.tiling.boxes import Tiling
from pcstream.tiling.store import TileData, TileStore, read_result

log = logging.getLogger("pcstream")

__all__ = ["StitchCounts", "stitch", "seam_duplicates", "spread"]


class StitchCounts(NamedTuple):
    """Points written per output file, generated points dropped as seam duplicates, and
    generated points dropped to meet an exact count (the surplus)."""

    written: dict[str, int]
    deduplicated: int
    surplus: int = 0


def seam_duplicates(grid: Tiling, tile: int, xyz: np.ndarray, generated: np.ndarray,
                    bands: dict[int, np.ndarray], tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """Which of this tile's points are seam duplicates, and this tile's seam band.

    xyz: (N, 3) float64 global; generated: (N,) bool. bands: tile → (B, 3) generated points
    near that tile's faces, for the tiles already written. Returns (N,) bool drop mask and
    the (B', 3) band of the points kept.
    """
    drop = np.zeros(len(xyz), bool)
    if tolerance <= 0 or not generated.any():
        return drop, np.empty((0, 3))
    lo, hi = grid.core_box(tile)
    near = generated & ((xyz - lo < tolerance) | (hi - xyz < tolerance)).any(axis=1)
    rows = np.flatnonzero(near)
    previous = [bands[t] for t in grid.neighbours(tile) if t in bands and len(bands[t])]
    if previous and len(rows):
        dist, _ = cKDTree(np.concatenate(previous)).query(xyz[rows], k=1)
        drop[rows[dist <= tolerance]] = True
    return drop, xyz[near & ~drop]


def _writers(dst: Path, headers: Sequence[CloudHeader], sources: Sequence[str], split: bool,
             options: WriteOptions) -> list[Writer]:
    if not split:
        return [open_writer(dst, headers[0], options)]
    dst.mkdir(parents=True, exist_ok=True)
    return [open_writer(dst / Path(src).name, header, options) for src, header in zip(sources, headers)]


def stitch(store: TileStore, tasks: Sequence[TaskSpec], dst: Path, headers: Sequence[CloudHeader], *,
           sources: Sequence[str], split_by_source: bool, options: WriteOptions, tolerance: float,
           generated_total: int | None = None, on_task: Callable[[int], None] = lambda n: None) -> StitchCounts:
    """Write every task's result, in task order, to ``dst`` (atomic: all files or none);
    with ``generated_total``, exactly that many generated points (fewer, with a warning, when
    the tasks left fewer)."""
    surplus = None if generated_total is None else _surplus(store, tasks, tolerance, generated_total)
    writers = _writers(dst, headers, sources, split_by_source, options)
    deduplicated = thinned = 0
    try:
        for number, (spec, data, drop) in enumerate(_deduplicated(store, tasks, tolerance)):
            deduplicated += int(drop.sum())
            if surplus is not None and surplus[number]:
                rows = np.flatnonzero((data.source_index < 0) & ~drop)
                drop = drop.copy()
                drop[np.random.default_rng([spec.tile, spec.part]).choice(rows, size=surplus[number], replace=False)] = True
                thinned += int(surplus[number])
            _write(writers, data.take(~drop), split_by_source)
            on_task(len(data.xyz))
        for writer in writers:
            writer.close()
    except BaseException:
        for writer in writers:
            writer.abort()
        raise
    return StitchCounts({str(w.path): w.count for w in writers}, deduplicated, thinned)


def _deduplicated(store: TileStore, tasks: Sequence[TaskSpec],
                  tolerance: float) -> Iterator[tuple[TaskSpec, TileData, np.ndarray]]:
    """Each task's result, in task order, with its (N,) bool seam-duplicate drop mask."""
    bands: dict[int, np.ndarray] = {}
    last_reader: dict[int, int] = {}  # tile → the last tile id that may read its band
    for spec in tasks:
        data = read_result(store, spec.tile, spec.part)
        drop, band = seam_duplicates(store.grid, spec.tile, data.xyz, data.source_index < 0, bands, tolerance)
        bands[spec.tile] = np.concatenate([bands.get(spec.tile, np.empty((0, 3))), band])
        last_reader.setdefault(spec.tile, max(store.grid.neighbours(spec.tile), default=spec.tile))
        for t in [t for t in bands if last_reader[t] < spec.tile]:  # no later task reads it
            del bands[t]
        yield spec, data, drop


def _surplus(store: TileStore, tasks: Sequence[TaskSpec], tolerance: float, total: int) -> np.ndarray:
    """(T,) generated points each task drops so that ``total`` remain: the surplus spread in
    proportion to what each task keeps past the seams (largest remainders first)."""
    kept = np.array([int(((data.source_index < 0) & ~drop).sum()) for _, data, drop in
                     _deduplicated(store, tasks, tolerance)], dtype=np.int64)
    extra = int(kept.sum()) - total
    if extra <= 0:
        if extra < 0:
            log.warning("the tiles generated %s points, %s fewer than asked: all written", f"{int(kept.sum()):,}",
                        f"{-extra:,}")
        return np.zeros(len(kept), dtype=np.int64)
    return spread(extra, kept)


def spread(extra: int, kept: np.ndarray) -> np.ndarray:
    """(T,) int64 shares of ``extra`` ≤ kept.sum() in proportion to (T,) ``kept``, summing to
    ``extra`` exactly, none above its ``kept`` (largest remainders get the rounding)."""
    share = extra * kept / max(int(kept.sum()), 1)
    quota = np.floor(share).astype(np.int64)
    quota[np.argsort(quota - share, kind="stable")[:extra - int(quota.sum())]] += 1
    return quota


def _write(writers: list[Writer], data: TileData, split: bool) -> None:
    if not split:
        writers[0].write(PointChunk(data.xyz, data.attrs))
        return
    for source, writer in enumerate(writers):
        sel = data.source == source
        if sel.any():
            writer.write(PointChunk(data.xyz[sel], {k: v[sel] for k, v in data.attrs.items()}))
