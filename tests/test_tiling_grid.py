"""Tile grid: half-open ownership (each point in exactly one core), halo memberships."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcstream.tiling.grid import TileGrid, coarse_counts, grid_for, tile_counts


def _axis_bounds(grid: TileGrid, tile: int) -> list[tuple[float, float]]:
    """Per-axis core interval of ``tile`` in the comparison frame, edge tiles unbounded."""
    cell = grid.cell_of(tile)
    out = []
    for a in range(3):
        lo = grid.origin[a] + cell[a] * grid.size[a]
        hi = lo + grid.size[a]
        out.append((-np.inf if cell[a] == 0 else lo, np.inf if cell[a] == grid.shape[a] - 1 else hi))
    return out


def owner_naive(grid: TileGrid, xyz: np.ndarray) -> list[list[int]]:
    """Every tile whose half-open core contains each point, by a plain loop over tiles."""
    q = grid.frame(xyz)
    return [[t for t in range(grid.count)
             if all(lo <= p[a] < hi for a, (lo, hi) in enumerate(_axis_bounds(grid, t)))] for p in q]


def halo_naive(grid: TileGrid, xyz: np.ndarray) -> set[tuple[int, int]]:
    q = grid.frame(xyz)
    out = set()
    for i, p in enumerate(q):
        for t in range(grid.count):
            box = _axis_bounds(grid, t)
            inside = all(lo <= p[a] < hi for a, (lo, hi) in enumerate(box))
            near = all(lo - grid.halo[a] <= p[a] < hi + grid.halo[a] for a, (lo, hi) in enumerate(box))
            if near and not inside:
                out.add((i, t))
    return out


@st.composite
def clouds(draw: st.DrawFn) -> tuple[np.ndarray, TileGrid]:
    """Random grids and points on tile faces, the max corner, duplicates and outside."""
    raw = draw(st.booleans())
    shape = tuple(draw(st.integers(1, 4)) for _ in range(2)) + (draw(st.sampled_from([1, 2])),)
    size = tuple(float(draw(st.integers(1, 5))) for _ in range(3))
    halo = tuple(float(draw(st.integers(0, 6))) for _ in range(3))
    origin = (float(draw(st.integers(-5, 5))),) * 3
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    n = draw(st.integers(1, 60))
    ext = np.asarray(shape) * np.asarray(size)
    # integer positions hit tile faces often; a few are outside the grid
    pts = np.asarray(origin) + rng.integers(-2, (ext + 3).astype(int), size=(n, 3)).astype(float)
    pts[: n // 4] = np.asarray(origin) + ext  # the global max corner
    pts = np.concatenate([pts, pts[: n // 3], np.repeat(pts[:1], 5, axis=0)])  # duplicates and a cluster
    if raw:
        scale, offset = (0.5, 0.25, 1.0), (1.0, -2.0, 0.0)
        grid = TileGrid(origin, size, shape, halo, scale, offset)  # type: ignore[arg-type]
        pts = pts * np.asarray(scale) + np.asarray(offset)
    else:
        grid = TileGrid(origin, size, shape, halo)  # type: ignore[arg-type]
    return pts, grid


@settings(max_examples=150, deadline=None)
@given(clouds())
def test_each_point_owned_once_and_matches_naive(case: tuple[np.ndarray, TileGrid]) -> None:
    xyz, grid = case
    owners = owner_naive(grid, xyz)
    assert all(len(o) == 1 for o in owners)
    assert grid.owner(xyz).tolist() == [o[0] for o in owners]
    assert tile_counts(grid, grid.owner(xyz)).sum() == len(xyz)


@settings(max_examples=100, deadline=None)
@given(clouds())
def test_halo_copies_match_naive(case: tuple[np.ndarray, TileGrid]) -> None:
    xyz, grid = case
    copies = grid.halo_copies(xyz)
    assert set(zip(copies.point.tolist(), copies.tile.tolist())) == halo_naive(grid, xyz)
    assert len(set(zip(copies.point.tolist(), copies.tile.tolist()))) == len(copies.point)


@settings(max_examples=60, deadline=None)
@given(clouds(), st.sampled_from([2, 3]))
def test_coarse_counts_equal_counting_on_the_coarse_grid(case: tuple[np.ndarray, TileGrid], factor: int) -> None:
    xyz, grid = case
    coarse = grid.coarsen(factor)
    direct = tile_counts(coarse, coarse.owner(xyz))
    assert coarse_counts(grid, tile_counts(grid, grid.owner(xyz)), factor).tolist() == direct.tolist()


def test_grid_for_is_2d_for_flat_and_3d_for_tall_extents() -> None:
    flat = grid_for(np.zeros(3), np.array([100.0, 100.0, 5.0]), count=10_000, tile_points=1_000, halo=1.0)
    tall = grid_for(np.zeros(3), np.array([10.0, 10.0, 100.0]), count=10_000, tile_points=1_000, halo=1.0)
    assert flat.shape[2] == 1 and flat.shape[0] * flat.shape[1] >= 10
    assert tall.shape[2] > 1


def test_grid_for_raw_edges_are_integers_and_cover_the_bounds() -> None:
    lo, hi = np.array([10.0, 20.0, 0.0]), np.array([11.0, 23.0, 0.5])
    grid = grid_for(lo, hi, count=5_000, tile_points=500, halo=0.1, scale=np.full(3, 0.001), offset=np.zeros(3))
    assert all(float(v).is_integer() for v in grid.origin + grid.size)
    assert grid.halo[0] >= 100
    corners = np.array([lo, hi])
    assert grid.owner(corners).tolist() == [0, grid.count - 1]


def test_raw_ownership_uses_the_stored_integers() -> None:
    # x = 0.30000000000000004 quantises to raw 3 at scale 0.1: owned by the tile starting at raw 3
    grid = TileGrid((0.0, 0.0, 0.0), (3.0, 10.0, 10.0), (2, 1, 1), (0.0, 0.0, 0.0), (0.1, 0.1, 0.1), (0.0, 0.0, 0.0))
    assert grid.owner(np.array([[0.1 + 0.2, 0, 0], [0.29, 0, 0]])).tolist() == [1, 1]
    assert grid.owner(np.array([[0.24, 0, 0]])).tolist() == [0]


def test_neighbours_are_the_tiles_within_reach() -> None:
    grid = TileGrid((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (3, 3, 1), (0.5, 0.5, 0.5))
    assert sorted(grid.neighbours(4)) == [0, 1, 2, 3, 5, 6, 7, 8]
    assert sorted(grid.neighbours(0)) == [1, 3, 4]


@pytest.mark.parametrize("kwargs", [dict(shape=(0, 1, 1)), dict(size=(0.0, 1.0, 1.0)), dict(halo=(-1.0, 0.0, 0.0))])
def test_bad_grids_are_refused(kwargs: dict) -> None:
    base = dict(origin=(0.0, 0.0, 0.0), size=(1.0, 1.0, 1.0), shape=(1, 1, 1), halo=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match=next(iter(kwargs))):
        TileGrid(**{**base, **kwargs})  # type: ignore[arg-type]
