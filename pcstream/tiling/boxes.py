"""Adaptive tiles: boxes of whole cells of a fine grid, small where the points are dense.

A :class:`BoxTiling` partitions the cells of a fine :class:`TileGrid` (the planner's count
histogram) into boxes, one tile each; the planner cuts them by k-d splits of the counts
(:func:`pcstream.engine.tilesize.split_tree`), so a survey with a dense strip gets small
tiles there and large ones elsewhere instead of the dense strip's tile size everywhere.

Ownership is the fine grid's cell of a point looked up in a cell → tile table: the same
exact (raw-integer when ``scale`` is set), half-open, edge-clamped rule as the regular grid.
A point lies in tile t's halo when, on every axis of the fine grid, it lies within ``halo``
of t's core interval (outer faces reach to infinity), as for the regular grid.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Any

import numpy as np

from pcstream._typing import FloatArray, IntArray
from pcstream.tiling.grid import HaloCopies, TileGrid, _ivec, _vec

__all__ = ["BoxTiling", "Tiling", "tiling_from_dict"]

Box = tuple[int, int, int, int, int, int]  # half-open cell ranges: x0, y0, z0, x1, y1, z1
NEAR_BLOCK = 1 << 15  # near points whose halo candidates are tested at once


@dataclass(frozen=True)
class BoxTiling:
    """Tiles as boxes of cells of ``fine`` (a grid without halo), in tile-id order.

    boxes: ((x0, y0, z0, x1, y1, z1), ...) half-open cell-index ranges that partition the
    cells. halo: (3,) halo widths in the fine grid's frame (raw units when it has a scale).
    """

    fine: TileGrid
    boxes: tuple[Box, ...]
    halo: tuple[float, float, float]

    def __post_init__(self) -> None:
        if any(h < 0 for h in self.halo):
            raise ValueError(f"halo: expected non-negative widths, got {self.halo}")
        shape = np.asarray(self.fine.shape)
        for box in self.boxes:
            lo, hi = np.asarray(box[:3]), np.asarray(box[3:])
            if len(box) != 6 or (lo < 0).any() or (hi > shape).any() or (hi <= lo).any():
                raise ValueError(f"boxes: {box} is not a non-empty cell range of a {self.fine.shape} grid")
        covered = np.zeros(self.fine.shape, np.int64)
        for x0, y0, z0, x1, y1, z1 in self.boxes:
            covered[x0:x1, y0:y1, z0:z1] += 1
        if (covered != 1).any():
            raise ValueError(f"boxes: {int((covered == 0).sum())} cells uncovered and "
                             f"{int((covered > 1).sum())} covered twice; the boxes must partition the grid")

    @property
    def count(self) -> int:
        return len(self.boxes)

    @property
    def dims(self) -> int:
        return self.fine.dims

    def describe(self) -> str:
        return f"{self.dims}-D adaptive, {self.count} boxes of a {'x'.join(map(str, self.fine.shape))} cell grid"

    def as_dict(self) -> dict[str, Any]:
        """JSON-able fields; :func:`tiling_from_dict` rebuilds the tiling."""
        return {"kind": "boxes", "fine": self.fine.as_dict(), "boxes": [list(b) for b in self.boxes],
                "halo": list(self.halo)}

    @functools.cached_property
    def _table(self) -> np.ndarray:
        """(cells,) int64 tile id of every fine cell, in the fine grid's id order."""
        table = np.empty(self.fine.shape, np.int64)
        for tile, (x0, y0, z0, x1, y1, z1) in enumerate(self.boxes):
            table[x0:x1, y0:y1, z0:z1] = tile
        return table.reshape(-1)

    @functools.cached_property
    def _bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(dims, T), (dims, T) float64 core intervals in the frame; outer faces at ∓inf."""
        boxes = np.asarray(self.boxes, np.float64).reshape(-1, 6)
        d = self.dims
        origin, size = self.fine._column(self.fine.origin), self.fine._column(self.fine.size)
        lo, hi = origin + boxes[:, :d].T * size, origin + boxes[:, 3:3 + d].T * size
        shape = np.asarray(self.fine.shape[:d], np.float64)[:, None]
        lo[boxes[:, :d].T == 0] = -np.inf
        hi[boxes[:, 3:3 + d].T == shape] = np.inf
        return lo, hi

    @functools.cached_property
    def _neighbours(self) -> tuple[IntArray, IntArray]:
        """The other tiles whose halo can overlap each tile's core, as CSR: (T + 1,) int64 row
        starts and the concatenated int64 tile ids."""
        lo, hi = self._bounds
        halo = self.fine._column(self.halo)
        rows = []
        for tile in range(self.count):  # tile's core meets the other cores grown by the halo
            touch = ((lo - halo < hi[:, tile:tile + 1]) & (lo[:, tile:tile + 1] < hi + halo)).all(axis=0)
            touch[tile] = False
            rows.append(np.flatnonzero(touch))
        starts = np.concatenate([[0], np.cumsum([len(r) for r in rows])]).astype(np.int64)
        return starts, np.concatenate([np.empty(0, np.int64), *rows])

    def owner(self, xyz: FloatArray) -> IntArray:
        """(N,) int64 id of the tile whose core owns each point of ``xyz: (N, 3) float64``."""
        return self._table[self.fine.owner(xyz)]

    def halo_copies(self, xyz: FloatArray) -> HaloCopies:
        """Every (point, tile) pair where the point lies in the tile's halo but not its core."""
        return self.assign(xyz)[1]

    def assign(self, xyz: FloatArray) -> tuple[IntArray, HaloCopies]:
        """:meth:`owner` and :meth:`halo_copies` of ``xyz`` at once, as (point, tile) sorted pairs."""
        q = self.fine._frame(xyz)
        own = self._table[self.fine._ids(self.fine._cells(q))]
        halo = self.fine._column(self.halo)
        if not halo.any() or self.count == 1:
            return own, HaloCopies(np.empty(0, np.int64), np.empty(0, np.int64))
        lo, hi = self._bounds
        # one axis at a time, and the candidates (near points × their owner's neighbours, up to
        # 8× the points in 2-D) a block of near points at a time: the chunk's temporaries stay
        # (N,)-sized whatever its shape
        near_mask = np.zeros(len(own), bool)
        for axis in range(len(q)):
            near_mask |= (q[axis] - halo[axis, 0] < lo[axis, own]) | (q[axis] + halo[axis, 0] >= hi[axis, own])
        near = np.flatnonzero(near_mask)
        starts, flat = self._neighbours  # each near point against each neighbour of its owner
        points, tiles = [np.empty(0, np.int64)], [np.empty(0, np.int64)]
        for a in range(0, len(near), NEAR_BLOCK):
            block = near[a:a + NEAR_BLOCK]
            per_point = np.diff(starts)[own[block]]
            point = np.repeat(block, per_point)
            rank = np.arange(len(point)) - np.repeat(np.cumsum(per_point) - per_point, per_point)
            tile = flat[np.repeat(starts[own[block]], per_point) + rank]
            ok = np.ones(len(point), bool)
            for axis in range(len(q)):
                qp = q[axis, point]
                ok &= (qp + halo[axis, 0] >= lo[axis, tile]) & (qp - halo[axis, 0] < hi[axis, tile])
            points.append(point[ok])
            tiles.append(tile[ok])
        # sorted by (point, tile) as built: points ascend, and each point's neighbours ascend
        return own, HaloCopies(np.concatenate(points), np.concatenate(tiles))

    def core_box(self, tile: int) -> tuple[FloatArray, FloatArray]:
        """(3,), (3,) float64 lower and upper corner of ``tile``'s core in coordinate units
        (before clamping: edge tiles also own what lies beyond)."""
        box = np.asarray(self.boxes[tile], np.float64)
        lo = np.asarray(self.fine.origin) + box[:3] * np.asarray(self.fine.size)
        hi = np.asarray(self.fine.origin) + box[3:] * np.asarray(self.fine.size)
        if self.fine.scale is None or self.fine.offset is None:
            return lo, hi
        scale, offset = np.asarray(self.fine.scale), np.asarray(self.fine.offset)
        return lo * scale + offset, hi * scale + offset

    def neighbours(self, tile: int) -> list[int]:
        """Ids of the tiles whose halo can overlap ``tile``'s core (excluding ``tile``)."""
        starts, flat = self._neighbours
        return flat[starts[tile]:starts[tile + 1]].tolist()


Tiling = TileGrid | BoxTiling


def tiling_from_dict(fields: dict[str, Any]) -> Tiling:
    """The tiling whose :meth:`as_dict` is ``fields`` (a regular grid or adaptive boxes)."""
    if fields.get("kind") == "boxes":
        boxes = tuple(_box(b) for b in fields["boxes"])
        return BoxTiling(_grid_from_dict(fields["fine"]), boxes, _vec(fields["halo"]))
    return _grid_from_dict(fields)


def _grid_from_dict(g: dict[str, Any]) -> TileGrid:
    optional = {k: _vec(g[k]) for k in ("scale", "offset") if g.get(k) is not None}
    return TileGrid(_vec(g["origin"]), _vec(g["size"]), _ivec(g["shape"]), _vec(g["halo"]), **optional)


def _box(values: Any) -> Box:
    x0, y0, z0, x1, y1, z1 = (int(v) for v in values)
    return x0, y0, z0, x1, y1, z1

