"""The tile grid: half-open core boxes, one owner per point, halo memberships.

A :class:`TileGrid` is a regular grid of ``shape = (nx, ny, nz)`` tiles (``nz = 1`` for a
2-D grid in XY). Tile ``t = (ix * ny + iy) * nz + iz`` owns the half-open box
``[origin + i * size, origin + (i + 1) * size)`` on every axis; the first and last tile of
an axis extend to infinity, so points on the global maximum face and points outside the
planned bounds are clamped into edge tiles and every point has exactly one owner.

When the source is LAS-like (``scale``/``offset`` given) every comparison is made on the
raw integers ``round((x - offset) / scale)`` against integer tile edges, so ownership never
depends on floating-point rounding and generated points are judged on the integers the
writer will store.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from pcstream._typing import FloatArray, IntArray, as_points

__all__ = ["TileGrid", "HaloCopies", "grid_for", "cubic_grid", "halo_widths", "tile_counts", "coarse_counts"]


class HaloCopies(NamedTuple):
    """Halo memberships of a batch of points: ``point[i]`` lies in the halo of ``tile[i]``.

    point: (H,) int64 index into the batch; tile: (H,) int64 tile id (never the owner).
    """

    point: IntArray
    tile: IntArray


@dataclass(frozen=True)
class TileGrid:
    """A regular tile grid in the comparison frame (raw integers when ``scale`` is set).

    origin, size: (3,) grid corner and tile edge lengths, in raw units when ``scale`` is
    set (integers) else in coordinate units. shape: tiles per axis. halo: (3,) halo width
    per axis in the same units. scale, offset: (3,) LAS quantisation or None.
    """

    origin: tuple[float, float, float]
    size: tuple[float, float, float]
    shape: tuple[int, int, int]
    halo: tuple[float, float, float]
    scale: tuple[float, float, float] | None = None
    offset: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        if any(n < 1 for n in self.shape):
            raise ValueError(f"shape: expected at least one tile per axis, got {self.shape}")
        if any(not s > 0 for s in self.size):
            raise ValueError(f"size: expected positive tile edges, got {self.size}")
        if any(h < 0 for h in self.halo):
            raise ValueError(f"halo: expected non-negative widths, got {self.halo}")

    @property
    def count(self) -> int:
        return int(np.prod(self.shape))

    def describe(self) -> str:
        return f"{self.dims}-D grid {'x'.join(map(str, self.shape))}"

    def as_dict(self) -> dict[str, list[float] | None]:
        """JSON-able fields (``TileGrid(**{k: tuple(v)...})`` rebuilds the grid)."""
        return {k: list(v) if v is not None else None for k, v in self.__dict__.items()}

    @property
    def dims(self) -> int:
        """2 for a grid in XY (one tile in z), else 3: only these axes decide a tile."""
        return 3 if self.shape[2] > 1 else 2

    def frame(self, xyz: FloatArray) -> np.ndarray:
        """(N, 3) coordinates in the comparison frame: int64 raw integers or float64."""
        xyz = as_points("xyz", xyz)
        if self.scale is None:
            return xyz
        return np.round((xyz - np.asarray(self.offset)) / np.asarray(self.scale)).astype(np.int64)

    # The private helpers work axis-major, (dims, N): numpy's inner loop then runs along the
    # points, not along an axis of length 2 or 3 (ten times slower with a broadcast (3,) operand).
    def _column(self, values: tuple[float, float, float]) -> np.ndarray:
        return np.asarray(values[:self.dims], np.float64)[:, None]

    def _frame(self, xyz: FloatArray) -> np.ndarray:
        """(dims, N) float64 :meth:`frame` of the deciding axes (raw integers held exactly)."""
        xyz = as_points("xyz", xyz)
        q = np.empty((self.dims, len(xyz)))
        for axis, row in enumerate(q):  # one strided column at a time: a transposed view would be iterated point-major
            if self.scale is None or self.offset is None:
                row[:] = xyz[:, axis]
            else:
                np.subtract(xyz[:, axis], self.offset[axis], out=row)
                row /= self.scale[axis]
        return q if self.scale is None else np.round(q, out=q)

    def _cells(self, q: np.ndarray, shift: np.ndarray | None = None) -> np.ndarray:
        """Clamped per-axis tile index of ``q + shift`` ((dims, N) float64 frame, shift (dims, 1)),
        as (dims, N) float64 integers.

        In the raw frame every operand is an integer below 2**52, so the float quotient never
        rounds across an integer and its floor is the exact integer division.
        """
        cells = q - self._column(self.origin) if shift is None else q + shift
        if shift is not None:
            cells -= self._column(self.origin)
        cells /= self._column(self.size)
        np.floor(cells, out=cells)
        return np.clip(cells, 0, self._column(self.shape) - 1, out=cells)

    def _ids(self, cells: np.ndarray) -> IntArray:
        """(N,) int64 tile ids of (2, N) or (3, N) cells, integer or integral float (a missing z is 0)."""
        _, ny, nz = self.shape
        ids = cells[0] * (ny * nz) + cells[1] * nz
        if len(cells) == 3:
            ids += cells[2]
        return ids.astype(np.int64)

    def owner(self, xyz: FloatArray) -> IntArray:
        """(N,) int64 id of the tile whose core owns each point of ``xyz: (N, 3) float64``."""
        return self._ids(self._cells(self._frame(xyz)))

    def halo_copies(self, xyz: FloatArray) -> HaloCopies:
        """Every (point, tile) pair where the point lies in the tile's halo but not its core.

        A point is in tile t's halo when, on every axis, it lies within ``halo`` of t's core
        interval (a box test, a superset of the Euclidean neighbourhood).
        """
        return self.assign(xyz)[1]

    def assign(self, xyz: FloatArray) -> tuple[IntArray, HaloCopies]:
        """:meth:`owner` and :meth:`halo_copies` of ``xyz`` at once (one pass over the frame)."""
        q = self._frame(xyz)
        cells = self._cells(q)
        own = self._ids(cells)
        halo = self._column(self.halo)
        if not halo.any():
            return own, HaloCopies(np.empty(0, np.int64), np.empty(0, np.int64))
        lo, hi = self._cells(q, -halo), self._cells(q, halo)
        near = np.flatnonzero((lo != hi).any(axis=0))  # points whose halo box reaches another tile
        lo, hi, own_near = lo[:, near], hi[:, near], own[near]
        points, tiles = [np.empty(0, np.int64)], [np.empty(0, np.int64)]
        span = (hi - lo).max(axis=1).astype(np.int64) if len(near) else np.zeros(self.dims, np.int64)
        for d in np.ndindex(*(span + 1)):
            cand = lo + np.asarray(d)[:, None]
            ids = self._ids(cand)
            ok = (cand <= hi).all(axis=0) & (ids != own_near)
            points.append(near[ok])
            tiles.append(ids[ok])
        point, tile = np.concatenate(points), np.concatenate(tiles)
        order = np.lexsort((tile, point))
        return own, HaloCopies(point[order], tile[order])

    def coarsen(self, factor: int | tuple[int, int, int]) -> "TileGrid":
        """The grid whose tiles are ``factor`` tiles of this one per axis (same origin).

        An int coarsens the deciding axes alike; a (3,) tuple gives each axis its own factor
        (a z factor of at least ``shape[2]`` makes the grid 2-D).
        """
        factors = _factors(self, factor)
        size = tuple(s * f for s, f in zip(self.size, factors))
        shape = tuple(-(-n // f) for n, f in zip(self.shape, factors))
        return TileGrid(self.origin, _vec(size), _ivec(shape), self.halo, self.scale, self.offset)

    def cell_of(self, tile: int) -> tuple[int, int, int]:
        """(ix, iy, iz) of tile id ``tile``."""
        ix, rest = divmod(int(tile), self.shape[1] * self.shape[2])
        iy, iz = divmod(rest, self.shape[2])
        return ix, iy, iz

    def core_box(self, tile: int) -> tuple[FloatArray, FloatArray]:
        """(3,), (3,) float64 lower and upper corner of ``tile``'s core in coordinate units
        (before clamping: edge tiles also own what lies beyond)."""
        cell = np.asarray(self.cell_of(tile), dtype=np.float64)
        lo = np.asarray(self.origin) + cell * np.asarray(self.size)
        hi = lo + np.asarray(self.size)
        if self.scale is None:
            return lo, hi
        scale, offset = np.asarray(self.scale), np.asarray(self.offset)
        return lo * scale + offset, hi * scale + offset

    def neighbours(self, tile: int) -> list[int]:
        """Ids of the tiles whose halo can overlap ``tile``'s core (excluding ``tile``), ascending.

        A halo wider than a tile reaches several tiles out, at most to the grid's edges (a tiny
        input's tiles can be far narrower than its halo)."""
        cell = self.cell_of(tile)
        ranges = [np.arange(max(c - r, 0), min(c + r, n - 1) + 1) for c, n, r in
                  zip(cell, self.shape, (math.ceil(h / s) if n > 1 else 0 for h, s, n in zip(self.halo, self.size, self.shape)))]
        ids = self._ids(np.stack(np.meshgrid(*ranges, indexing="ij")).reshape(3, -1))
        return ids[ids != tile].tolist()


def grid_for(lo: FloatArray, hi: FloatArray, *, count: int, tile_points: int, halo: float,
             scale: FloatArray | None = None, offset: FloatArray | None = None, refine: int = 1) -> TileGrid:
    """A grid over the box ``lo``-``hi`` ((3,) float64) with about ``tile_points`` per tile
    (at uniform density), each tile then cut into ``refine`` parts per grid axis.

    The grid is 2-D in XY unless the z extent exceeds the 2-D tile edge, then 3-D with
    cubic tiles. Tile edges are whole raw units when ``scale`` is given.
    """
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or not (hi >= lo).all():
        raise ValueError(f"lo, hi: expected (3,) corners with hi >= lo, got {lo} and {hi}")
    if tile_points < 1 or count < 0:
        raise ValueError(f"tile_points: expected >= 1 (and count >= 0), got {tile_points} ({count=})")
    tiles_wanted = max(1.0, count / tile_points)
    extent = hi - lo
    side = _side(extent, [0, 1], tiles_wanted)
    active = [0, 1, 2] if extent[2] > side else [0, 1]
    if len(active) == 3:
        side = _side(extent, active, tiles_wanted)
    shape = [max(1, math.ceil(extent[a] / side - 1e-9)) if a in active else 1 for a in range(3)]
    shape = [n * refine if a in active else 1 for a, n in enumerate(shape)]
    return _grid_over(lo, hi, shape, halo_widths(halo, scale), scale, offset)


def cubic_grid(lo: FloatArray, hi: FloatArray, *, cells: int, scale: FloatArray | None = None,
               offset: FloatArray | None = None) -> TileGrid:
    """A 3-D grid of about ``cells`` cubic cells over the box ``lo``-``hi`` ((3,) float64), no
    halo: the fine histogram the planner coarsens into candidate tile grids (an axis shorter
    than one cell gets one)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or not (hi >= lo).all():
        raise ValueError(f"lo, hi: expected (3,) corners with hi >= lo, got {lo} and {hi}")
    if cells < 1:
        raise ValueError(f"cells: expected >= 1, got {cells}")
    extent = hi - lo
    side = _side(extent, [0, 1, 2], float(cells))
    shape = [max(1, math.ceil(extent[a] / side - 1e-9)) for a in range(3)]
    return _grid_over(lo, hi, shape, (0.0, 0.0, 0.0), scale, offset)


def _grid_over(lo: np.ndarray, hi: np.ndarray, shape: list[int], halo3: tuple[float, float, float],
               scale: FloatArray | None, offset: FloatArray | None) -> TileGrid:
    """``shape`` tiles over ``lo``-``hi``; edges in whole raw units when ``scale`` is given."""
    if scale is None:
        size = np.where(hi > lo, (hi - lo) / np.asarray(shape), 1.0)
        return TileGrid(_vec(lo), _vec(size), _ivec(shape), halo3)
    scale, offset = np.asarray(scale, np.float64), np.asarray(offset, np.float64)
    lo_raw = np.floor((lo - offset) / scale).astype(np.int64)
    hi_raw = np.ceil((hi - offset) / scale).astype(np.int64)
    size_raw = np.maximum(1, -(-(hi_raw - lo_raw + 1) // np.asarray(shape)))
    return TileGrid(_vec(lo_raw), _vec(size_raw), _ivec(shape), halo3, _vec(scale), _vec(offset))


def _vec(values: Any) -> tuple[float, float, float]:
    x, y, z = (float(v) for v in values)
    return x, y, z


def _ivec(values: Any) -> tuple[int, int, int]:
    x, y, z = (int(v) for v in values)
    return x, y, z


def halo_widths(halo: float, scale: FloatArray | None = None) -> tuple[float, float, float]:
    """Per-axis halo width in the grid's frame for a halo radius ``halo`` (coordinate units):
    whole raw units plus one when ``scale`` is given, else ``halo`` with a relative margin,
    so that rounding never leaves a neighbour out of the box test."""
    halo3 = np.full(3, float(halo))
    if scale is None:
        return _vec(halo3 * (1 + 1e-9))
    return _vec(np.ceil(halo3 / np.asarray(scale, np.float64)) + (halo3 > 0))


def _side(extent: FloatArray, axes: list[int], tiles: float) -> float:
    """Edge of cubic tiles over ``axes`` giving about ``tiles`` tiles; an axis shorter than the
    edge gets one tile and the others share the count."""
    axes = [a for a in axes if extent[a] > 0]
    while axes:
        side = float(np.prod(extent[axes]) / tiles) ** (1 / len(axes))
        short = [a for a in axes if extent[a] < side]
        if not short:
            return side
        axes = [a for a in axes if a not in short]
    return float(extent.max()) or 1.0


def tile_counts(grid: TileGrid, owner: IntArray) -> IntArray:
    """(T,) int64 number of owned points per tile from ``owner: (N,) int64`` tile ids."""
    return np.bincount(owner, minlength=grid.count).astype(np.int64)


def coarse_counts(grid: TileGrid, counts: IntArray, factor: int | tuple[int, int, int]) -> IntArray:
    """(T',) int64 owned counts on ``grid.coarsen(factor)`` from ``counts: (T,)`` on ``grid``."""
    coarse = grid.coarsen(factor)
    cells = np.stack(np.unravel_index(np.arange(grid.count), grid.shape), axis=1)
    cells //= np.asarray(_factors(grid, factor))
    return np.bincount(coarse._ids(cells[:, :coarse.dims].T), weights=counts,
                       minlength=coarse.count).astype(np.int64)


def _factors(grid: TileGrid, factor: int | tuple[int, int, int]) -> tuple[int, int, int]:
    if isinstance(factor, tuple):
        if len(factor) != 3 or any(int(f) < 1 for f in factor):
            raise ValueError(f"factor: expected three positive integers, got {factor}")
        return _ivec(factor)
    if int(factor) < 1:
        raise ValueError(f"factor: expected a positive integer, got {factor}")
    return _ivec([factor if a < grid.dims else 1 for a in range(3)])
