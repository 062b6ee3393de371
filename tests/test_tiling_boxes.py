"""Adaptive tile boxes: k-d splits of the count histogram partition the cells, every point has
one owner, halo copies equal a plain loop over the boxes, the row estimate bounds the tiler's
rows, and a clustered cloud gets fewer, fuller tiles than any regular grid that fits."""
from __future__ import annotations

from unittest.mock import patch

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcstream.engine.tilesize import box_candidates, candidates, choose, split_tree
from pcstream.tiling import boxes
from pcstream.tiling.boxes import BoxTiling, tiling_from_dict
from pcstream.tiling.grid import TileGrid, cubic_grid, tile_counts


def box_bounds(tiling: BoxTiling, tile: int) -> list[tuple[float, float]]:
    """Per-axis core interval of ``tile`` in the frame, outer faces unbounded."""
    fine, box = tiling.fine, tiling.boxes[tile]
    out = []
    for a in range(3):
        lo = fine.origin[a] + box[a] * fine.size[a]
        hi = fine.origin[a] + box[3 + a] * fine.size[a]
        out.append((-np.inf if box[a] == 0 else lo, np.inf if box[3 + a] == fine.shape[a] else hi))
    return out


def naive(tiling: BoxTiling, xyz: np.ndarray) -> tuple[list[list[int]], set[tuple[int, int]]]:
    """Owners (every box holding each point's fine cell) and halo pairs, by plain loops over
    the boxes. A point's fine cell is floor((q - origin) / size) per axis, clamped, as the grid
    defines it: on a float frame a point on a face can fall on either side of origin + k * size.
    A zero-width halo holds nothing, even a point on a face it shares with its owner."""
    fine = tiling.fine
    q = fine.frame(xyz)
    owners, halo = [], set()
    for i, p in enumerate(q):
        cell = [min(max(int(np.floor((p[a] - fine.origin[a]) / fine.size[a])), 0), fine.shape[a] - 1) for a in range(3)]
        inside = []
        for t in range(tiling.count):
            box = tiling.boxes[t]
            if all(box[a] <= cell[a] < box[3 + a] for a in range(3)):
                inside.append(t)
            elif any(tiling.halo) and all(lo - tiling.halo[a] <= p[a] < hi + tiling.halo[a]
                                          for a, (lo, hi) in enumerate(box_bounds(tiling, t))):
                halo.add((i, t))
        owners.append(inside)
    return owners, halo


@st.composite
def clouds(draw: st.DrawFn) -> tuple[np.ndarray, TileGrid, tuple[float, float, float], float]:
    """Clustered clouds (points on cell faces, duplicates, a cluster of identical points) with
    a fine grid that is raw-integer or float, its halo and a row target."""
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    n = draw(st.integers(2, 150))
    flat = draw(st.sampled_from([0.0, 0.2, 1.0]))
    centre = rng.uniform(0, 10, 3)
    xyz = np.concatenate([rng.uniform(0, 10, (n, 3)), centre + rng.normal(0, 0.3, (2 * n, 3))])
    xyz *= np.array([1.0, 1.0, flat])
    xyz = np.round(xyz * 2) / 2  # half-unit positions land on cell faces
    xyz = np.concatenate([xyz, xyz[: n // 3], np.repeat(xyz[:1], 6, axis=0)])
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    cells = draw(st.integers(1, 400))
    if draw(st.booleans()):
        fine = cubic_grid(lo, hi, cells=cells, scale=np.array([0.5, 0.25, 0.5]), offset=np.array([1.0, -2.0, 0.0]))
    else:
        fine = cubic_grid(lo, hi, cells=cells)
    halo = float(draw(st.sampled_from([0.0, 0.5, 1.0, 3.0])))
    widths = (halo / (fine.scale or (1.0, 1.0, 1.0))[0],) * 3
    xyz[: n // 5] = hi  # the global max corner
    return xyz, fine, widths, float(draw(st.integers(1, 3 * n)))


@settings(max_examples=60, deadline=None)
@given(clouds())
def test_boxes_own_each_point_once_and_copy_halos_like_a_plain_loop(case: tuple) -> None:
    xyz, fine, widths, target = case
    counts = tile_counts(fine, fine.owner(xyz))
    for c in box_candidates(fine, counts, widths, [target], least=target / 4):
        tiling = c.grid
        assert isinstance(tiling, BoxTiling)
        owners, halo = naive(tiling, xyz)
        own, copies = tiling.assign(xyz)
        with patch.object(boxes, "NEAR_BLOCK", 3):  # near points tested a few at a time: the same pairs
            blocked = tiling.assign(xyz)[1]
        assert [[int(t)] for t in own] == owners
        pairs = list(zip(copies.point.tolist(), copies.tile.tolist()))
        assert set(pairs) == halo and pairs == sorted(pairs)  # each pair once, sorted by point then tile
        assert len(halo) == len(copies.point)
        assert pairs == list(zip(blocked.point.tolist(), blocked.tile.tolist()))
        for p, t in halo:
            assert t in tiling.neighbours(int(own[p]))
        assert c.counts.tolist() == tile_counts(tiling, own).tolist()
        stored = c.counts + np.bincount(copies.tile, minlength=tiling.count)
        assert (stored[c.counts > 0] <= c.rows[c.counts > 0]).all()
        assert tiling_from_dict(tiling.as_dict()) == tiling


@settings(max_examples=40, deadline=None)
@given(clouds())
def test_splits_stop_at_the_target_or_an_unsplittable_box(case: tuple) -> None:
    xyz, fine, widths, target = case
    counts = tile_counts(fine, fine.owner(xyz))
    nodes = split_tree(fine, counts, widths, rows_min=target)
    cells = counts.reshape(fine.shape)
    for node in nodes:
        x0, y0, z0, x1, y1, z1 = node.box
        assert node.points == int(cells[x0:x1, y0:y1, z0:z1].sum())
        if node.halves is None:
            occupied = np.argwhere(cells[x0:x1, y0:y1, z0:z1])
            assert node.rows <= target or len(occupied) == 0 or (occupied == occupied[0]).all()
        else:
            a, b = (nodes[h] for h in node.halves)
            assert a.points + b.points == node.points and a.points > 0 and b.points > 0


def test_a_dense_cluster_gets_small_boxes_and_the_rest_large_ones() -> None:
    rng = np.random.default_rng(3)
    sparse = rng.uniform(0, 100, (20_000, 3)) * np.array([1.0, 1.0, 0.02])
    dense = np.array([10.0, 10.0, 0.0]) + rng.uniform(0, 10, (80_000, 3)) * np.array([1.0, 1.0, 0.02])
    xyz = np.concatenate([sparse, dense])
    fine = cubic_grid(xyz.min(axis=0), xyz.max(axis=0), cells=2**16)
    counts = tile_counts(fine, fine.owner(xyz))
    halo = (0.5, 0.5, 0.5)
    configs = [(1, 2, 12_000.0)]
    grid = choose(candidates(fine, counts, halo), configs)[0]
    boxes = choose(box_candidates(fine, counts, halo, [12_000.0], least=1_000.0), configs)[0]
    both = choose(candidates(fine, counts, halo) + box_candidates(fine, counts, halo, [12_000.0], least=1_000.0),
                  configs)[0]
    assert grid.rows.max() <= 12_000 and boxes.rows.max() <= 12_000
    assert (boxes.counts > 0).sum() < (grid.counts > 0).sum() / 3
    assert boxes.rows.sum() < grid.rows.sum()
    assert isinstance(both.grid, BoxTiling)
    cells = np.asarray([(b[3] - b[0]) * (b[4] - b[1]) * (b[5] - b[2]) for b in boxes.grid.boxes])
    per_cell = boxes.counts / cells  # the dense square holds ~360 points per cell, the rest ~1
    assert per_cell[np.argmax(cells)] < 10 and per_cell[np.argmin(cells)] > 100


@pytest.mark.parametrize("boxes", [((0, 0, 0, 2, 2, 1),), ((0, 0, 0, 2, 4, 1), (1, 0, 0, 4, 4, 1)),
                                   ((0, 0, 0, 0, 4, 1), (0, 0, 0, 4, 4, 1))])
def test_boxes_that_do_not_partition_the_grid_are_refused(boxes: tuple) -> None:
    fine = TileGrid((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (4, 4, 1), (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="boxes"):
        BoxTiling(fine, boxes, (0.0, 0.0, 0.0))
