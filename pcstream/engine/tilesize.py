"""Tile-size model: candidate tilings from one fine count histogram, with the rows (core +
halo copies) each tile will hold, and the choice among them.

Two kinds of candidate: regular grids coarsened from the fine grid, and adaptive boxes cut
by k-d splits of the counts (:func:`split_tree`): each box whose rows exceed the target is
cut where its larger half gets the fewest rows, halo included, so a dense strip gets small
tiles without shrinking the tiles everywhere else.

A candidate's rows are counted on the fine histogram: tile t's rows are the points of the
fine cells its halo box touches (rounded out to whole cells), an upper bound of what the
tiler will store. The choice minimises the estimated makespan of the tasks,
``max(total rows / tasks at once, largest task) / (1 + THREAD_EFFICIENCY * (compute threads
per task - 1)) + TASK_OVERHEAD_ROWS * waves``: bigger tiles where the halo dominates, smaller ones where
there is work to share, always subject to the largest tile fitting one task's memory.
"""
from __future__ import annotations

import math
from typing import Any, NamedTuple

import numpy as np

from pcstream._typing import IntArray
from pcstream.tiling.boxes import BoxTiling, Tiling
from pcstream.tiling.grid import TileGrid

__all__ = ["Candidate", "candidate", "candidates", "box_candidates", "split_tree", "SplitNode", "prefix_sums",
           "makespan", "choose", "task_slots", "compute_threads", "TASK_OVERHEAD_ROWS"]

TASK_OVERHEAD_ROWS = 5_000  # a task's fixed cost (scheduling, loading, model set-up) in rows of work
THREAD_EFFICIENCY = 0.4  # what a task's second (third, ...) compute thread adds, in threads
MAKESPAN_SLACK = 0.05  # accept this much more estimated run time for a smaller largest tile
LADDER_STEP = 1.25  # successive XY coarsening factors (and box row targets) differ by about this ratio


class Candidate(NamedTuple):
    """A tiling (halo set), its (T,) int64 owned points and (T,) int64 estimated rows."""

    grid: Tiling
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


class SplitNode(NamedTuple):
    """A box of fine cells ((x0, y0, z0, x1, y1, z1), half-open), its owned points, its
    rows (the points of the cells its halo box touches) and its two halves' node numbers."""

    box: tuple[int, int, int, int, int, int]
    points: int
    rows: int
    halves: tuple[int, int] | None


def _corner_sum(prefix: np.ndarray, lo: np.ndarray, hi: np.ndarray, axis: int, cuts: np.ndarray) -> np.ndarray:
    """Points of the boxes ``lo <= cell < hi`` with the upper bound on ``axis`` replaced by each
    of ``cuts`` ((K,) cell indices), from the prefix sums: (K,) int64."""
    b, c = [a for a in range(3) if a != axis]
    at = np.empty(len(cuts) + 1, np.int64)
    at[:-1], at[-1] = cuts, lo[axis]  # each cut, then the box's own lower bound
    index: list[Any] = [None] * 3
    # the four corners of each cut's plane, in one gather: (K + 1, 4)
    index[axis] = at[:, None]
    index[b] = np.array([[hi[b], lo[b], hi[b], lo[b]]])
    index[c] = np.array([[hi[c], hi[c], lo[c], lo[c]]])
    corners = prefix[tuple(index)]
    below = corners[:, 0] - corners[:, 1] - corners[:, 2] + corners[:, 3]
    return below[:-1] - below[-1]


def _box_points(prefix: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> int:
    """Points of the box ``lo <= cell < hi`` from the prefix sums."""
    (x0, y0, z0), (x1, y1, z1) = lo.tolist(), hi.tolist()
    return int(prefix[x1, y1, z1] - prefix[x0, y1, z1] - prefix[x1, y0, z1] - prefix[x1, y1, z0]
               + prefix[x0, y0, z1] + prefix[x0, y1, z0] + prefix[x1, y0, z0] - prefix[x0, y0, z0])


def split_tree(fine: TileGrid, counts: IntArray, halo: tuple[float, float, float], *,
               rows_min: float) -> list[SplitNode]:
    """The k-d splits of ``fine``'s cells down to boxes of at most ``rows_min`` rows: node 0
    the whole grid, each node's halves numbered after it.

    A box is split when its rows exceed ``rows_min`` and its points span two cells on some
    axis: at the cell edge, on any axis, that leaves the larger half the fewest rows (halo
    included; ties: the fewest rows in both), both halves owning points. ``counts``: (T,)
    owned points per fine cell; ``halo``: (3,) widths in the fine grid's frame.
    """
    prefix = prefix_sums(fine, counts)
    shape = np.asarray(fine.shape)
    reach = np.asarray([math.ceil(h / s) for h, s in zip(halo, fine.size)])
    nodes: list[SplitNode] = []

    def add(lo: np.ndarray, hi: np.ndarray) -> int:
        count = _box_points(prefix, lo, hi)
        rows = _box_points(prefix, np.maximum(lo - reach, 0), np.minimum(hi + reach, shape)) if count else 0
        (x0, y0, z0), (x1, y1, z1) = lo.tolist(), hi.tolist()
        nodes.append(SplitNode((x0, y0, z0, x1, y1, z1), count, rows, None))
        return len(nodes) - 1

    def split(number: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        node = nodes[number]
        if node.rows <= rows_min:
            return None
        lo, hi = np.asarray(node.box[:3]), np.asarray(node.box[3:])
        wide_lo, wide_hi = np.maximum(lo - reach, 0), np.minimum(hi + reach, shape)
        best: tuple[int, int, int, int] | None = None
        for axis in range(3):
            cuts = np.arange(lo[axis] + 1, hi[axis])
            owned = _corner_sum(prefix, lo, hi, axis, cuts)  # points under each cut
            cuts = cuts[(owned > 0) & (owned < node.points)]
            if not len(cuts):
                continue
            r = reach[axis]
            lower = _corner_sum(prefix, wide_lo, wide_hi, axis, np.minimum(cuts + r, shape[axis]))
            upper = node.rows - _corner_sum(prefix, wide_lo, wide_hi, axis, np.maximum(cuts - r, 0))
            largest, total = np.maximum(lower, upper), lower + upper
            i = int(np.lexsort((total, largest))[0])
            if best is None or (int(largest[i]), int(total[i])) < best[:2]:
                best = (int(largest[i]), int(total[i]), axis, int(cuts[i]))
        if best is None:
            return None
        _, _, axis, at = best
        lower_hi, upper_lo = hi.copy(), lo.copy()
        lower_hi[axis] = upper_lo[axis] = at
        return lo, lower_hi, upper_lo, hi

    pending = [add(np.zeros(3, np.int64), shape)]
    while pending:
        number = pending.pop()
        halves = split(number)
        if halves is None:
            continue
        lower, upper = add(halves[0], halves[1]), add(halves[2], halves[3])
        nodes[number] = nodes[number]._replace(halves=(lower, upper))
        pending.extend([upper, lower])
    return nodes


def box_candidates(fine: TileGrid, counts: IntArray, halo: tuple[float, float, float], targets: list[float], *,
                   least: float) -> list[Candidate]:
    """Adaptive boxes for row targets from the largest of ``targets`` down to the smaller of
    ``least`` and the smallest target (LADDER_STEP apart, each target on the ladder): the cuts
    of one :func:`split_tree` where every box has at most that many rows (or cannot be split),
    tile ids in depth-first order, lower half first (neighbouring boxes get near ids)."""
    if not targets:
        return []
    limits = sorted({*targets, *(max(targets) / LADDER_STEP**k for k in range(
        math.ceil(math.log(max(targets) / max(min(least, *targets), 1.0), LADDER_STEP)) + 1))}, reverse=True)
    nodes = split_tree(fine, counts, halo, rows_min=limits[-1])
    out, seen = [], set()
    for limit in limits:
        leaves, pending = [], [0]
        while pending:
            node = nodes[pending.pop()]
            if node.halves is None or node.rows <= limit:
                leaves.append(node)
            else:
                pending.extend(reversed(node.halves))
        boxes = tuple(leaf.box for leaf in leaves)
        if boxes in seen:
            continue
        seen.add(boxes)
        out.append(Candidate(BoxTiling(fine, boxes, halo), np.asarray([leaf.points for leaf in leaves], np.int64),
                             np.asarray([leaf.rows for leaf in leaves], np.int64)))
    return out


def task_slots(workers: int, threads: int) -> int:
    """Tasks a config of ``workers`` processes × ``threads`` threads each runs at once (0
    processes: the tasks run in the planning process, ``threads`` at a time)."""
    return max(workers, 1) * threads


def compute_threads(workers: int, threads: int, cores: int) -> int:
    """Compute threads each task of that config gets on ``cores`` cores (at least one)."""
    return max(1, cores // task_slots(workers, threads))


def makespan(c: Candidate, slots: int, task_threads: int = 1) -> float:
    """Estimated run time of ``c``'s tasks on ``slots`` concurrent tasks of ``task_threads``
    compute threads each, in rows of work.

    Each compute thread past a task's first adds THREAD_EFFICIENCY of a thread. Measured with
    the default stages at 1.6 GiB: lone-star 1 M points, 34 tasks of 2 threads took 420 PU-Net
    task-seconds where 119 smaller tasks of 1 thread took 958 (the second thread worth 1.3
    threads, bigger tiles included); the extra-byte file at 250 k, 4 tasks of 2 threads one at
    a time ran in 106 s, 8 tasks of 1 thread two at a time in 106.5 s (worth about 1; 0.16 while
    distributed's profiler still ran in the workers). On one VM within one hour, lone-star
    at 1.6 GiB: PU-Net took 180 task-seconds per million core points in 1-thread tasks (1 M,
    19 tasks two at a time) and 125 in 2-thread tasks (4 M, 32 tasks one at a time): the
    second thread worth 0.44, so 0.5 → 0.4; at 0.5 the 4 M plan ran one 2-thread task at a
    time and took 4.99× the 1 M run. The fixed cost of a task (scheduling,
    loading, model set-up) does not shrink with threads.
    """
    tasks = int((c.counts > 0).sum())
    waves = math.ceil(tasks / slots)
    work = max(float(c.rows.sum()) / slots, float(c.rows.max(initial=0)))
    return work / (1 + THREAD_EFFICIENCY * (task_threads - 1)) + TASK_OVERHEAD_ROWS * waves


def choose(options: list[Candidate], configs: list[tuple[int, int, float]],
           cores: int = 1) -> tuple[Candidate, int, int, float]:
    """The (candidate, workers, threads, rows_max) to run: among the pairs whose largest tile
    fits ``rows_max``, the one with the smallest largest tile whose makespan is within
    MAKESPAN_SLACK of the least; ``configs``: (workers, threads, rows_max) candidates, each
    task running on ``cores // (workers * threads)`` compute threads (at least one); 0
    workers: the tasks run in the planning process, ``threads`` at a time.

    The slack keeps tiles from growing with the input: past a few hundred thousand rows a
    bigger tile saves less than the slack, so the largest task (and each process's peak
    memory) stays the same whatever the input size.

    When no pair fits, the candidate whose largest tile is smallest, with the config that
    allows the most rows per task (the tasks then split that tile by index).
    """
    fitting = [(makespan(c, task_slots(w, t), compute_threads(w, t, cores)), int(c.rows.max(initial=0)),
                -task_slots(w, t), w, t, rows_max, number) for number, c in enumerate(options) for w, t, rows_max in configs
               if c.rows.max(initial=0) <= rows_max]
    if fitting:
        least = min(f[0] for f in fitting)
        near = [f for f in fitting if f[0] <= least * (1 + MAKESPAN_SLACK)]
        _, _, _, w, t, rows_max, number = min(near, key=lambda f: (f[1], f[2], f[0], f[3]))
        return options[number], w, t, rows_max
    fallback = min(options, key=lambda c: int(c.rows.max(initial=0)))
    w, t, rows_max = max(configs, key=lambda config: config[2])
    return fallback, w, t, rows_max
