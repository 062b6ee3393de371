"""Tile-size model: halo rows counted on the fine histogram bound the tiler's rows, the box
sums equal a plain loop, and the planner's choice fits the memory with the halo counted."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from pcstream.engine import RunOptions
from pcstream.engine.plan import make_plan, survey
from pcstream.engine.tilesize import THREAD_EFFICIENCY, Candidate, candidate, candidates, choose, makespan, prefix_sums
from pcstream.stages import get_stage
from pcstream.tiling.grid import TileGrid, cubic_grid, tile_counts

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "data" / "part_scan.laz"


def rows_naive(fine: TileGrid, counts: np.ndarray, factors: tuple[int, int, int],
               halo: tuple[float, float, float]) -> list[int]:
    """Per coarse tile: points of the fine cells its halo box touches (plain loops)."""
    coarse = fine.coarsen(factors)
    cells = counts.reshape(fine.shape)
    out = []
    for tile in range(coarse.count):
        c = coarse.cell_of(tile)
        ranges = []
        for a in range(3):
            start, stop = c[a] * factors[a], min((c[a] + 1) * factors[a], fine.shape[a])
            reach = int(np.ceil(halo[a] / fine.size[a])) if a < coarse.dims else fine.shape[a]
            ranges.append(range(max(start - reach, 0), min(stop + reach, fine.shape[a])))
        owned = sum(int(cells[i, j, k]) for i in range(c[0] * factors[0], min((c[0] + 1) * factors[0], fine.shape[0]))
                    for j in range(c[1] * factors[1], min((c[1] + 1) * factors[1], fine.shape[1]))
                    for k in range(c[2] * factors[2], min((c[2] + 1) * factors[2], fine.shape[2])))
        out.append(0 if owned == 0 else sum(int(cells[i, j, k]) for i in ranges[0] for j in ranges[1]
                                            for k in ranges[2]))
    return out


@st.composite
def clouds(draw: st.DrawFn) -> tuple[np.ndarray, TileGrid, tuple[int, int, int], float]:
    n = draw(st.integers(1, 300))
    rng = np.random.default_rng(draw(st.integers(0, 2**31)))
    xyz = rng.uniform(0, 10, (n, 3)) * np.array([1.0, 1.0, draw(st.sampled_from([0.0, 0.1, 1.0]))])
    fine = cubic_grid(xyz.min(axis=0), xyz.max(axis=0), cells=draw(st.integers(1, 300)))
    fz = draw(st.sampled_from([1, 2, fine.shape[2]]))
    factors = (draw(st.integers(1, 4)), draw(st.integers(1, 4)), fz)
    return xyz, fine, factors, draw(st.floats(0.0, 3.0))


@settings(max_examples=80, deadline=None)
@given(clouds())
def test_rows_equal_the_naive_count_and_bound_the_tilers_rows(case: tuple) -> None:
    xyz, fine, factors, radius = case
    counts = tile_counts(fine, fine.owner(xyz))
    halo = (radius * (1 + 1e-9),) * 3
    c = candidate(fine, prefix_sums(fine, counts), factors, halo)
    assert c.rows.tolist() == rows_naive(fine, counts, factors, halo)
    owner, copies = c.grid.assign(xyz)
    assert c.counts.tolist() == tile_counts(c.grid, owner).tolist()
    stored = tile_counts(c.grid, owner) + np.bincount(copies.tile, minlength=c.grid.count)
    assert (stored[c.counts > 0] <= c.rows[c.counts > 0]).all()


def test_choice_prefers_bigger_tiles_where_the_halo_dominates() -> None:
    rng = np.random.default_rng(0)
    xyz = rng.uniform(0, 1, (20_000, 3)) * np.array([1.0, 1.0, 0.01])
    fine = cubic_grid(xyz.min(axis=0), xyz.max(axis=0), cells=4_096)
    counts = tile_counts(fine, fine.owner(xyz))
    small_halo = choose(candidates(fine, counts, (0.001,) * 3), [(2, 1, 1e9)])[0]
    big_halo = choose(candidates(fine, counts, (0.3,) * 3), [(2, 1, 1e9)])[0]
    assert (big_halo.counts > 0).sum() < (small_halo.counts > 0).sum()
    one = Candidate(fine.coarsen((64, 64, 64)), np.array([20_000]), np.array([20_000]))
    assert makespan(one, 2) == 20_000 + 5_000
    assert makespan(one, 1, 2) == 20_000 / (1 + THREAD_EFFICIENCY) + 5_000  # a second compute thread counts
    assert 0 < THREAD_EFFICIENCY < 1  # less than a task of its own, and not the fixed cost


def test_a_pair_that_fits_is_chosen_over_one_that_does_not() -> None:
    rng = np.random.default_rng(1)
    xyz = rng.uniform(0, 1, (5_000, 3))
    fine = cubic_grid(np.zeros(3), np.ones(3), cells=512)
    counts = tile_counts(fine, fine.owner(xyz))
    chosen, w, t, rows_max = choose(candidates(fine, counts, (0.05,) * 3), [(2, 1, 1_500.0), (1, 1, 3_000.0)])
    assert chosen.rows.max() <= rows_max


def test_the_bundled_example_plan_counts_halo_rows_and_fits_its_memory() -> None:
    # 2 GiB: with TPDn's and PU-Net's per-thread batches counted, 1 GiB leaves the default stages
    # little per task (many small tiles, the halo dominating; the plan's advice says so)
    options = RunOptions(memory="2GiB", stages=("tpdn", "punet"))
    plan = make_plan(survey([str(EXAMPLE)]), [get_stage(s) for s in options.stages], options, cores=2)
    assert plan.est_worker <= plan.memory_limit and plan.est_total <= plan.budget
    assert plan.halo_fraction < 1.0  # was +1007 % with 145 tasks
    assert 1 <= len(plan.tasks) <= 16
    assert int(plan.counts.sum()) == 102_500


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 2**31), st.integers(0, 2))
def test_corner_sums_equal_the_counts_summed_over_each_cut_box(seed: int, axis: int) -> None:
    from pcstream.engine.tilesize import _corner_sum

    rng = np.random.default_rng(seed)
    shape = rng.integers(1, 7, 3)
    grid = cubic_grid(np.zeros(3), shape.astype(np.float64), cells=int(np.prod(shape)))
    counts = rng.integers(0, 5, grid.count)
    cube = counts.reshape(grid.shape)  # the prefix sums' cell order
    prefix = prefix_sums(grid, counts)
    cells = np.asarray(grid.shape)
    lo = np.array([rng.integers(0, n) for n in cells])
    hi = np.array([rng.integers(a + 1, n + 1) for a, n in zip(lo, cells)])
    cuts = np.arange(lo[axis] + 1, hi[axis])
    want = []
    for cut in cuts:
        top = hi.copy()
        top[axis] = cut
        want.append(int(cube[lo[0]:top[0], lo[1]:top[1], lo[2]:top[2]].sum()))
    assert _corner_sum(prefix, lo, hi, axis, cuts).tolist() == want
