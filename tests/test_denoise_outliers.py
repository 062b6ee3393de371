"""SOR and radius outlier removal: equal to Open3D on real data, plain-loop twins, stages."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcstream.denoising.outliers import radius_outlier, sor, sor_means
from pcstream.denoising.stage import RADIUS, SOR
from pcstream.stages import StageContext

o3d = pytest.importorskip("open3d")
DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


def open3d_sor(xyz, k, ratio):
    _, ind = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz)).remove_statistical_outlier(k, ratio)
    keep = np.zeros(len(xyz), dtype=bool)
    keep[np.asarray(ind, dtype=np.int64)] = True
    return keep


def open3d_radius(xyz, n, r):
    _, ind = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz)).remove_radius_outlier(n, r)
    keep = np.zeros(len(xyz), dtype=bool)
    keep[np.asarray(ind, dtype=np.int64)] = True
    return keep


@pytest.fixture(scope="module")
def autzen():
    path = DATA / "las" / "autzen_trim.laz"
    if not path.exists():
        pytest.skip(f"shared test data missing: {path}")
    laspy = pytest.importorskip("laspy")
    las = laspy.read(path)
    return np.column_stack([las.x, las.y, las.z]).astype(np.float64)[::2]  # 55 000 real points


@pytest.mark.parametrize("k,ratio", [(20, 2.0), (50, 1.0), (8, 0.5)])
def test_sor_equals_open3d_on_real_lidar(autzen, k, ratio):
    ours = sor(autzen, k=k, std_ratio=ratio)
    assert np.array_equal(ours, open3d_sor(autzen, k, ratio))
    assert 0 < (~ours).sum() < 0.2 * len(autzen)


def test_sor_equals_open3d_on_scan(shared):
    lines = shared("scans", "bun0.pcd").read_text().splitlines()
    xyz = np.loadtxt(lines[11:], dtype=np.float64)[:, :3]
    assert np.array_equal(sor(xyz, k=20, std_ratio=1.0), open3d_sor(xyz, 20, 1.0))


def test_sor_duplicates_and_small_clouds_match_open3d():
    rng = np.random.default_rng(0)
    xyz = np.vstack([rng.random((200, 3)), np.zeros((25, 3)), [[5.0, 5.0, 5.0]]])
    for k in (1, 3, 20, 300):
        assert np.array_equal(sor(xyz, k=k, std_ratio=2.0), open3d_sor(xyz, k, 2.0))


@pytest.mark.parametrize("n,r", [(16, 10.0), (5, 3.0), (1, 0.5)])
def test_radius_equals_open3d_on_real_lidar(autzen, n, r):
    assert np.array_equal(radius_outlier(autzen, radius=r, min_points=n), open3d_radius(autzen, n, r))


def test_radius_is_strict_and_excludes_self_like_open3d():
    xyz = np.array([[0, 0, 0], [0.5, 0, 0], [1.0, 0, 0], [3, 0, 0], [3, 0, 0]], dtype=np.float64)
    for n in (1, 2, 3):
        for r in (0.5, 0.6, 1.0, 1.01):
            assert np.array_equal(radius_outlier(xyz, radius=r, min_points=n), open3d_radius(xyz, n, r)), (n, r)


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 300), st.integers(0, 2**31), st.integers(1, 12), st.sampled_from([1, 2, 3, 4, 5, 8, 9]),
       st.sampled_from([1.0, 0.1, 1e3]))
def test_radius_equals_open3d_on_lattices_with_neighbours_at_the_radius(n: int, seed: int, least: int, cells: int,
                                                                         step: float) -> None:
    """Lattice points (with duplicates) at a radius of a lattice distance, √cells steps: many
    neighbours lie at the radius, where the k-d tree's distances and Open3D's strict d² < r²
    must agree."""
    rng = np.random.default_rng(seed)
    xyz = rng.integers(0, 6, (n, 3)).astype(np.float64) * step
    r = step * float(np.sqrt(cells))
    assert np.array_equal(radius_outlier(xyz, radius=r, min_points=least), open3d_radius(xyz, least, r))


def test_sor_means_match_a_loop():
    xyz = np.random.default_rng(1).random((150, 3))
    fast = sor_means(xyz, k=6)
    for i in range(len(xyz)):
        d = np.sort(np.linalg.norm(xyz - xyz[i], axis=1))[:6]  # itself (0) and 5 others
        assert fast[i] == pytest.approx(d.mean(), rel=1e-12)


def test_sor_keeps_a_grid_and_drops_a_far_point():
    g = np.stack(np.meshgrid(np.arange(20.0), np.arange(20.0), [0.0]), axis=-1).reshape(-1, 3)
    xyz = np.vstack([g, [[10.0, 10.0, 30.0]]])
    keep = sor(xyz, k=8, std_ratio=2.0)
    assert not keep[-1] and keep[:-1].mean() > 0.95


@pytest.mark.parametrize("call", [lambda x: sor(x, k=0), lambda x: sor(x, std_ratio=0.0),
                                  lambda x: radius_outlier(x, radius=0.0, min_points=2),
                                  lambda x: radius_outlier(x, radius=1.0, min_points=0),
                                  lambda x: sor(x[:, :2])])
def test_bad_arguments_raise(call):
    with pytest.raises(ValueError):
        call(np.random.default_rng(2).random((10, 3)))


def test_sor_stage_tiles_match_the_untiled_filter():
    rng = np.random.default_rng(3)
    xyz = np.vstack([np.column_stack([rng.random((3000, 2)) * 10, 0.02 * rng.normal(size=3000)]),
                     rng.random((60, 3)) * [10, 10, 4]])
    spacing, opts = 0.1, {"k": 20, "std_ratio": 2.0}
    halo = SOR.halo(spacing)
    tiles = [xyz[:, 0] < 5, xyz[:, 0] >= 5]
    parts, keeps = [], np.zeros(len(xyz), dtype=bool)
    for core in tiles:
        near = core | (np.abs(xyz[:, 0] - 5) < halo)
        ctx = StageContext(core=core[near], spacing=spacing, options=opts)
        parts.append((near, ctx, SOR.global_stat.partial(xyz[near], {}, ctx)))
    stat = SOR.global_stat.merge(parts[0][2].stat, parts[1][2].stat)
    carried = np.zeros(len(xyz), dtype=bool)
    for (near, ctx, partial), core in zip(parts, tiles):
        res = SOR.run(xyz[near], {}, StageContext(core=ctx.core, spacing=spacing, stat=stat, options=opts))
        keeps[np.flatnonzero(near)[ctx.core]] = res.keep[ctx.core]
        # the partial pass's mean distances, carried, give the final pass the same decisions
        reused = SOR.run(xyz[near], {}, StageContext(core=ctx.core, spacing=spacing, stat=stat, options=opts,
                                                      carry=partial.carry))
        carried[np.flatnonzero(near)[ctx.core]] = reused.keep[ctx.core]
    assert np.array_equal(keeps, sor(xyz, k=20, std_ratio=2.0))
    assert np.array_equal(carried, keeps)


def test_radius_stage_uses_spacing_units():
    xyz = np.random.default_rng(4).random((500, 3))
    ctx = StageContext(core=np.ones(500, dtype=bool), spacing=0.05, options={"radius": 2.0, "min_points": 3})
    assert np.array_equal(RADIUS.run(xyz, {}, ctx).keep, radius_outlier(xyz, radius=0.1, min_points=3))
