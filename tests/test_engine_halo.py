"""Halo completeness and the stage contract: tiled answers equal untiled ones.

Test stages (defined here, registered for the sync scheduler): a radius-count keep rule (its
neighbourhood is exactly the halo ball), a mean-8-NN rule against a global mean (two
passes), and a generator. Each run tiled (many tiles) is compared with the same run untiled
(one tile), point by point.
"""
from __future__ import annotations

import sys
import types
from pathlib import Path

import laspy
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from pcstream.engine import RunOptions, run
from pcstream.engine.stitch import seam_duplicates, spread
from pcstream.errors import ProcessingError
from pcstream.stages import STAGE_MODULES, GlobalStat, Stage, StageContext, StageResult
from pcstream.tiling.grid import TileGrid

RADIUS, MIN_NEIGHBOURS, K = 3.0, 12, 8  # radius in spacings


def _radius_rule(xyz: np.ndarray, attrs: dict, ctx: StageContext) -> StageResult:
    counts = cKDTree(xyz).query_ball_point(xyz, RADIUS * ctx.spacing, return_length=True)
    return StageResult(keep=counts - 1 >= MIN_NEIGHBOURS)


def _mean_knn(xyz: np.ndarray) -> np.ndarray:
    dist, _ = cKDTree(xyz).query(xyz, k=K + 1)
    return dist[:, 1:].mean(axis=1)


def _knn_partial(xyz: np.ndarray, attrs: dict, ctx: StageContext) -> tuple[float, int]:
    return float(_mean_knn(xyz)[ctx.core].sum()), int(ctx.core.sum())


def _knn_rule(xyz: np.ndarray, attrs: dict, ctx: StageContext) -> StageResult:
    total, count = ctx.stat
    return StageResult(keep=_mean_knn(xyz) < 1.5 * total / count)


def _generate(xyz: np.ndarray, attrs: dict, ctx: StageContext) -> StageResult:
    return StageResult(generated=xyz + np.array([0.1, 0.0, 0.0]))


def _fails_on_some_tiles(xyz: np.ndarray, attrs: dict, ctx: StageContext) -> StageResult:
    if ctx.core.sum() % 2:
        raise ValueError("odd tile")
    return StageResult(keep=np.ones(len(xyz) + 1, bool))


STAGES = {
    "t_bad": Stage("t_bad", "fails", _fails_on_some_tiles, lambda s: 0.0, 1.0),
    "t_radius": Stage("t_radius", "radius count", _radius_rule, lambda s: RADIUS * s, 64.0),
    "t_knn": Stage("t_knn", "mean 8-NN vs global mean", _knn_rule, lambda s: 6.0 * s, 64.0,
                   global_stat=GlobalStat(_knn_partial, lambda a, b: (a[0] + b[0], a[1] + b[1]))),
    "t_gen": Stage("t_gen", "a point 0.1 beside each", _generate, lambda s: 0.2, 64.0, generates=True),
    # declares 200 kB per point, so that a plain budget gives small tiles
    "t_gen_heavy": Stage("t_gen_heavy", "t_gen, heavy", _generate, lambda s: 0.2, 2e5, generates=True),
}


@pytest.fixture(autouse=True)
def test_stages(monkeypatch: pytest.MonkeyPatch) -> None:
    module = types.ModuleType("pcstream_test_stages")
    module.__dict__.update(STAGES)
    monkeypatch.setitem(sys.modules, "pcstream_test_stages", module)
    for name in STAGES:
        monkeypatch.setitem(STAGE_MODULES, name, f"pcstream_test_stages:{name}")


def _run(src: Path, out: Path, tiled: bool, **kw: object) -> dict:
    with laspy.open(src) as las:
        n = int(las.header.point_count)
    return run(src, out, scheduler="sync", quiet=True, tile_points=n // 12 if tiled else n, **kw)


def _by_key(path: Path) -> dict[tuple[int, int, int], tuple[int, ...]]:
    las = laspy.read(path)
    rows = zip(las.X, las.Y, las.Z, las.classification, las.withheld, las.synthetic, las.intensity)
    return {tuple(map(int, r[:3])): tuple(map(int, r[3:])) for r in rows}


def test_radius_rule_is_identical_tiled_and_untiled(tmp_path: Path, shared) -> None:
    src = shared("las", "file_with_both_wkt_and_geotiff_vlrs.las")
    tiled = _run(src, tmp_path / "t.las", True, stages=("t_radius",), noise_action="classify")
    whole = _run(src, tmp_path / "w.las", False, stages=("t_radius",), noise_action="classify")
    assert tiled["tiles"]["tasks"] >= 8 and whole["tiles"]["tasks"] == 1
    a, b = _by_key(tmp_path / "t.las"), _by_key(tmp_path / "w.las")
    assert a == b
    assert tiled["stages"]["t_radius"]["removed"] == whole["stages"]["t_radius"]["removed"] > 0


def test_global_statistic_is_merged_over_tiles(tmp_path: Path, shared) -> None:
    src = shared("las", "file_with_both_wkt_and_geotiff_vlrs.las")
    tiled = _run(src, tmp_path / "t.las", True, stages=("t_knn",), noise_action="classify")
    _run(src, tmp_path / "w.las", False, stages=("t_knn",), noise_action="classify")
    a, b = _by_key(tmp_path / "t.las"), _by_key(tmp_path / "w.las")
    las = laspy.read(src)
    xyz = np.stack([las.x, las.y, las.z], axis=1)
    d_k = cKDTree(xyz).query(xyz, k=K + 1)[0][:, -1]
    halo = tiled["halo"]
    fits = [tuple(map(int, k)) for k, d in zip(zip(las.X, las.Y, las.Z), d_k) if d <= halo]
    assert len(fits) > len(las.points) // 2
    assert all(a[k] == b[k] for k in fits)
    assert sum(v[0] == 7 for v in a.values()) > 25  # the rule did classify points


def test_noise_actions_drop_withhold_and_pass_through(tmp_path: Path, shared) -> None:
    src = shared("las", "file_with_both_wkt_and_geotiff_vlrs.las")
    assert RunOptions().noise_action == "drop"  # the default
    classify = _run(src, tmp_path / "c.las", True, stages=("t_radius",), noise_action="classify", high_noise=True)
    removed = _run(src, tmp_path / "r.las", True, stages=("t_radius",))
    withheld = _run(src, tmp_path / "h.las", True, stages=("t_radius",), noise_action="withhold")
    c, r, h = _by_key(tmp_path / "c.las"), _by_key(tmp_path / "r.las"), _by_key(tmp_path / "h.las")
    noise = {k for k, v in c.items() if v[0] == 18}
    src_class = _by_key(src)
    already = {k for k, v in src_class.items() if v[0] == 7}
    assert noise and not noise & already  # class-7 points are not judged again
    assert set(r) == set(c) - noise and removed["output_points"] == classify["output_points"] - len(noise)
    assert {k for k, v in h.items() if v[1]} == noise
    assert all(h[k][0] == src_class[k][0] for k in h)  # withholding keeps the class
    assert withheld["output_points"] == classify["output_points"]  # withheld points stay in the file


def test_classes_restrict_processing(tmp_path: Path, shared) -> None:
    src = shared("las", "file_with_both_wkt_and_geotiff_vlrs.las")
    _run(src, tmp_path / "all.las", True, stages=("t_radius",), noise_action="classify")
    _run(src, tmp_path / "two.las", True, stages=("t_radius",), noise_action="classify", classes=(2,))
    every, ground = _by_key(tmp_path / "all.las"), _by_key(tmp_path / "two.las")
    src_class = _by_key(src)
    changed = {k for k in ground if ground[k][0] != src_class[k][0]}
    assert changed and all(src_class[k][0] == 2 for k in changed)
    assert any(every[k][0] == 7 and src_class[k][0] == 5 for k in every)


def test_generated_points_take_nearest_attributes_and_are_owned_once(tmp_path: Path, shared) -> None:
    src = shared("las", "file_with_both_wkt_and_geotiff_vlrs.las")
    tiled = _run(src, tmp_path / "t.las", True, stages=("t_gen",), dedup_tolerance=0.0)
    _run(src, tmp_path / "w.las", False, stages=("t_gen",), dedup_tolerance=0.0)
    out = laspy.read(tmp_path / "t.las")
    n = len(laspy.read(src).points)
    eligible = sum(v[0] != 7 for v in _by_key(src).values())
    assert len(out.points) == n + eligible == tiled["output_points"]
    assert int(np.asarray(out.synthetic).sum()) == eligible
    a, b = _by_key(tmp_path / "t.las"), _by_key(tmp_path / "w.las")
    assert a == b and len(a) == len(out.points)  # same points and attributes, none twice


def test_adaptive_boxes_give_the_untiled_answer(tmp_path: Path, shared) -> None:
    src = shared("las", "file_with_both_wkt_and_geotiff_vlrs.las")
    tiled = run(src, tmp_path / "t.las", scheduler="sync", quiet=True, memory="1GiB",
                stages=("t_radius", "t_gen_heavy"), noise_action="classify", dedup_tolerance=0.0)
    _run(src, tmp_path / "w.las", False, stages=("t_radius", "t_gen"), noise_action="classify", dedup_tolerance=0.0)
    assert "adaptive" in tiled["plan"] and tiled["tiles"]["tasks"] >= 8
    a, b = _by_key(tmp_path / "t.las"), _by_key(tmp_path / "w.las")
    assert a == b and len(a) == tiled["output_points"]


def test_seam_duplicates_drop_only_generated_points_near_a_written_neighbour() -> None:
    grid = TileGrid((0.0, 0.0, 0.0), (1.0, 1.0, 1.0), (2, 1, 1), (0.2, 0.2, 0.2))
    left = np.array([[0.98, 0.5, 0.5], [0.5, 0.5, 0.5]])
    drop, band = seam_duplicates(grid, 0, left, np.array([True, True]), {}, 0.05)
    assert not drop.any() and np.array_equal(band, left[:1])
    right = np.array([[1.01, 0.5, 0.5], [1.01, 0.2, 0.5], [1.00, 0.5, 0.5]])
    drop, _ = seam_duplicates(grid, 1, right, np.array([True, True, False]), {0: band}, 0.05)
    assert drop.tolist() == [True, False, False]  # the input point at the seam is never dropped


def _quadrants(src: Path, out_dir: Path) -> list[Path]:
    """``src`` cut into four files at its median x and y, each in source order, same header."""
    from pcstream.io import read, write

    cloud, header = read(src)
    mx, my = np.median(cloud.xyz[:, 0]), np.median(cloud.xyz[:, 1])
    paths = []
    for i, sel in enumerate([(cloud.xyz[:, 0] < mx) & (cloud.xyz[:, 1] < my), (cloud.xyz[:, 0] >= mx) & (cloud.xyz[:, 1] < my),
                             (cloud.xyz[:, 0] < mx) & (cloud.xyz[:, 1] >= my), (cloud.xyz[:, 0] >= mx) & (cloud.xyz[:, 1] >= my)]):
        paths.append(out_dir / f"q{i}.las")
        write(paths[-1], cloud.take(sel), header)
    return paths


def test_quadrant_files_give_the_single_file_output(tmp_path: Path, shared) -> None:
    src = shared("las", "autzen_trim.laz")
    parts = _quadrants(src, tmp_path)
    kw = dict(stages=("t_radius",), noise_action="classify", tile_points=110_000 // 12)
    single = run(src, tmp_path / "single.las", scheduler="sync", quiet=True, **kw)
    multi = run(parts, tmp_path / "multi.las", scheduler="sync", quiet=True, **kw)
    assert multi["input_points"] == single["input_points"] == 110_000
    assert multi["stages"]["t_radius"]["removed"] == single["stages"]["t_radius"]["removed"] > 0
    assert _by_key(tmp_path / "multi.las") == _by_key(tmp_path / "single.las")
    assert len(laspy.read(tmp_path / "multi.las").points) == 110_000


def test_split_by_source_writes_each_input_its_own_points(tmp_path: Path, shared) -> None:
    parts = _quadrants(shared("las", "simple.las"), tmp_path)
    report = run(parts, tmp_path / "out", stages=("none",), scheduler="sync", quiet=True, tile_points=100,
                 split_by_source=True)
    assert report["tiles"]["tasks"] >= 8
    for part in parts:
        assert _by_key(tmp_path / "out" / part.name) == _by_key(part)


def test_a_failing_stage_names_itself_and_the_tile_and_writes_no_output(tmp_path: Path, shared) -> None:
    src = shared("las", "simple.las")
    with pytest.raises(ProcessingError, match=r"^t_bad: (failed on tile \d+: ValueError: odd tile|keep has shape)"):
        run(src, tmp_path / "o.las", stages=("t_bad",), scheduler="sync", quiet=True, tile_points=100,
            tile_store=str(tmp_path / "store"))
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # no output, no tile store, no lock, no temporary
    with pytest.raises(ProcessingError):  # --keep-tiles keeps the store of a failed run
        run(src, tmp_path / "o.las", stages=("t_bad",), scheduler="sync", quiet=True, tile_points=100,
            tile_store=str(tmp_path / "store"), keep_tiles=True)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["store"]


@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(0, 10_000), min_size=1, max_size=40), st.floats(0.0, 1.0))
def test_the_surplus_spreads_exactly_and_never_past_what_a_task_holds(kept, fraction):
    kept_arr = np.array(kept, dtype=np.int64)
    extra = int(fraction * kept_arr.sum())
    quota = spread(extra, kept_arr)
    assert quota.sum() == extra and (quota >= 0).all() and (quota <= kept_arr).all()
    assert (np.abs(quota - extra * kept_arr / max(kept_arr.sum(), 1)) < 1).all()  # proportional, rounded
