"""Tile-size model: candidate grids coarsened from one fine count histogram, with the rows
(core + halo copies) each tile will hold, and the choice among them.

A candidate's rows are counted on the fine histogram: tile t's rows are the points of the
fine cells its halo box touches (rounded out to whole cells), an upper bound of what the
tiler will store. The choice minimises the estimated makespan of the tasks,
``max(total rows / concurrency, largest task) + TASK_OVERHEAD_ROWS * waves``: bigger tiles
where the halo dominates, smaller ones where there is work to share, always subject to the
largest tile fitting one task's memory.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from pcstream._typing import IntArray
from pcstream.tiling.grid import TileGrid

__all__ = ["Candidate", "candidate", "candidates", "prefix_sums", "makespan", "choose", "TASK_OVERHEAD_ROWS"]

TASK_OVERHEAD_ROWS = 5_000  # a task's fixed cost (scheduling, loading, model set-up) in rows of work
MAKESPAN_SLACK = 0.05  # accept this much more estimated run time for a smaller largest tile
LADDER_STEP = 1.25  # successive XY coarsening factors differ by about this ratio


class Candidate(NamedTuple):
    """A tile grid (halo set), its (T,) int64 owned points and (T,) int64 estimated rows."""

    grid: TileGrid
    counts: IntArray
    rows: IntArray


def _box_sums(prefix: np.ndarray, lo: list[np.ndarray], hi: list[np.ndarray]) -> np.ndarray:
    """Sums over the boxes ``lo[a][i] <= cell < hi[a][i]`` of the counts behind ``prefix``
    ((nx+1, ny+1, nz+1) inclusive prefix sums), as an (Nx, Ny, Nz) array over the box grid."""
    total = np.zeros((len(lo[0]), len(lo[1]), len(lo[2])), np.int64)
    for corner in np.ndindex(2, 2, 2):
        index = [(hi[a] if c else lo[a]) for a, c in enumerate(corner)]
        sign = (-1) ** (3 - sum(corner))
        total += sign * prefix[np.ix_(*index)]
    return total


def candidate(fine: TileGrid, prefix: np.ndarray, factors: tuple[int, int, int],
              halo: tuple[float, float, float]) -> Candidate:
    """The grid ``fine.coarsen(factors)`` with per-axis ``halo`` widths (grid frame), its
    owned counts and rows, from ``prefix``: the prefix sums of ``fine``'s owned counts."""
    grid = fine.coarsen(factors)
    grid = TileGrid(grid.origin, grid.size, grid.shape, halo, grid.scale, grid.offset)
    lo, hi, wide_lo, wide_hi = [], [], [], []
    for axis in range(3):
        n, f = fine.shape[axis], factors[axis]
        start = np.arange(grid.shape[axis]) * f
        stop = np.minimum(start + f, n)
        reach = math.ceil(halo[axis] / fine.size[axis]) if axis < grid.dims else n
        lo.append(start)
        hi.append(stop)
        wide_lo.append(np.maximum(start - reach, 0))
        wide_hi.append(np.minimum(stop + reach, n))
    counts = _box_sums(prefix, lo, hi).reshape(-1)
    rows = np.where(counts > 0, _box_sums(prefix, wide_lo, wide_hi).reshape(-1), 0)
    return Candidate(grid, counts, rows)


def prefix_sums(fine: TileGrid, counts: IntArray) -> np.ndarray:
    """(nx+1, ny+1, nz+1) int64 inclusive prefix sums of ``counts: (T,)`` on ``fine``."""
    prefix = np.zeros(tuple(n + 1 for n in fine.shape), np.int64)
    prefix[1:, 1:, 1:] = np.asarray(counts, np.int64).reshape(fine.shape).cumsum(0).cumsum(1).cumsum(2)
    return prefix


def _ladder(n: int) -> list[int]:
    """Coarsening factors 1 .. n, about LADDER_STEP apart."""
    out, f = [1], 1.0
    while out[-1] < n:
        f *= LADDER_STEP
        out.append(min(n, max(out[-1] + 1, round(f))))
    return out


def candidates(fine: TileGrid, counts: IntArray, halo: tuple[float, float, float]) -> list[Candidate]:
    """Every grid on the ladder of XY factors, 2-D (one tile in z) and, where ``fine`` has
    several cells in z, 3-D (the same factor in z: cubic tiles from cubic cells)."""
    prefix = prefix_sums(fine, counts)
    nx, ny, nz = fine.shape
    out = []
    for f in _ladder(max(nx, ny)):
        out.append(candidate(fine, prefix, (f, f, nz), halo))
        if nz > 1 and f < nz:
            out.append(candidate(fine, prefix, (f, f, f), halo))
    return out


def makespan(c: Candidate, concurrency: int) -> float:
    """Estimated run time of ``c``'s tasks on ``concurrency`` slots, in rows of work."""
    tasks = int((c.counts > 0).sum())
    waves = math.ceil(tasks / concurrency)
    return max(float(c.rows.sum()) / concurrency, float(c.rows.max(initial=0))) + TASK_OVERHEAD_ROWS * waves


def choose(options: list[Candidate], configs: list[tuple[int, int, float]]) -> tuple[Candidate, int, int, float]:
    """The (candidate, workers, threads, rows_max) to run: among the pairs whose largest tile
    fits ``rows_max``, the one with the smallest largest tile whose makespan is within
    MAKESPAN_SLACK of the least; ``configs``: (workers, threads, rows_max) candidates.

    The slack keeps tiles from growing with the input: past a few hundred thousand rows a
    bigger tile saves less than the slack, so the largest task (and each process's peak
    memory) stays the same whatever the input size.

    When no pair fits, the candidate whose largest tile is smallest, with the config that
    allows the most rows per task (the tasks then split that tile by index).
    """
    fitting = [(makespan(c, w * t), int(c.rows.max(initial=0)), -w * t, w, t, rows_max, number)
               for number, c in enumerate(options) for w, t, rows_max in configs if c.rows.max(initial=0) <= rows_max]
    if fitting:
        least = min(f[0] for f in fitting)
        near = [f for f in fitting if f[0] <= least * (1 + MAKESPAN_SLACK)]
        _, _, _, w, t, rows_max, number = min(near, key=lambda f: (f[1], f[2], f[0], f[3]))
        return options[number], w, t, rows_max
    fallback = min(options, key=lambda c: int(c.rows.max(initial=0)))
    w, t, rows_max = max(configs, key=lambda config: config[2])
    return fallback, w, t, rows_max
