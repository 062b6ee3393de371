"""TPDn end to end: degenerate input, invariance, the mergeable statistic and tiles, the
stage, the explanation files, and a quality check on the synthetic protocol."""
from __future__ import annotations

import json
import logging

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pcstream.denoising import radius_outlier, sor
from pcstream.denoising.explain import write_explanation
from pcstream.denoising.normals import estimate_normals, knn
from pcstream.denoising.stage import TPDN
from pcstream.denoising.threshold import merge_histograms
from pcstream.denoising import tpdn as tpdn_module
from pcstream.denoising.tpdn import (MIN_POINTS, Evidence, analyse, denoise, noise_probability, reference_spacing,
                                  soft_centre, tpdn_partial)
from pcstream.denoising.triangulate import triangulate
from pcstream.stages import Partial, StageContext, get_stage


def sheet(n: int, seed: int, *, outliers: int = 0, size: float = 1.0) -> np.ndarray:
    """A wavy sheet with 0.2 % noise and uniform outliers in its box, (n + outliers, 3)."""
    rng = np.random.default_rng(seed)
    uv = rng.random((n, 2)) * size
    surface = np.column_stack([uv, 0.1 * size * np.sin(6 * uv[:, 0] / size) + 0.002 * size * rng.normal(size=n)])
    box = rng.random((outliers, 3)) * [size, size, 0.6 * size] - [0, 0, 0.3 * size]
    return np.vstack([surface, box])


@pytest.fixture(scope="module")
def noisy_sheet() -> np.ndarray:
    return sheet(3000, 0, outliers=150)


def test_removes_outliers_keeps_the_surface_and_an_exact_subset(noisy_sheet):
    res = denoise(noisy_sheet)
    truth = np.r_[np.zeros(3000, bool), np.ones(150, bool)]
    assert res.keep.dtype == np.bool_ and res.keep.shape == (3150,)
    assert res.keep[~truth].mean() > 0.97
    assert (~res.keep[truth]).mean() > 0.85
    assert ((res.scores >= 0) & (res.scores <= 1)).all()
    assert np.array_equal(res.keep, res.scores < 0.5)
    kept = noisy_sheet[res.keep]
    assert kept.dtype == np.float64 and np.shares_memory(kept, noisy_sheet) is False
    assert res.thresholds.size is not None and res.thresholds.angle is not None


@pytest.mark.parametrize("n", [0, 1, 5, MIN_POINTS - 1])
def test_fewer_points_than_a_neighbourhood_keep_all(n, caplog):
    with caplog.at_level(logging.WARNING, logger="pcstream.denoising.tpdn"):
        res = denoise(np.random.default_rng(0).random((n, 3)))
    assert res.keep.all() and res.keep.shape == (n,) and res.thresholds is None
    assert (n == 0) or "every point kept" in caplog.text


def test_identical_points_keep_all(caplog):
    with caplog.at_level(logging.WARNING):
        res = denoise(np.full((100, 3), 3.25))
    assert res.keep.all() and "1 distinct" in caplog.text


def test_collinear_points_are_judged_by_patch_size_only():
    t = np.random.default_rng(1).random(300)
    res = denoise(np.column_stack([t, 2 * t, -t]))
    assert res.thresholds.angle is None  # no triangle on a line
    assert res.keep.mean() > 0.9


def test_perfect_plane_keeps_nearly_all():
    rng = np.random.default_rng(2)
    res = denoise(np.column_stack([rng.random((2000, 2)), np.zeros(2000)]))
    assert res.keep.mean() > 0.98


def test_duplicates_share_their_representatives_decision(noisy_sheet):
    doubled = np.vstack([noisy_sheet, noisy_sheet[::3]])
    res = denoise(doubled)
    base = denoise(noisy_sheet)
    assert np.array_equal(res.keep[len(noisy_sheet):], res.keep[:len(noisy_sheet)][::3])
    assert np.array_equal(res.keep[:len(noisy_sheet)], base.keep)


def test_all_noise_gives_a_defined_small_removal():
    res = denoise(np.random.default_rng(3).random((2000, 3)))
    assert 0.8 < res.keep.mean() < 1.0


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_nan_rows_raise_naming_the_count(noisy_sheet, bad):
    xyz = noisy_sheet.copy()
    xyz[[3, 10, 11]] = bad
    with pytest.raises(ValueError, match="xyz: 3 of 3150 rows"):
        denoise(xyz)


@pytest.mark.parametrize("call", [denoise, tpdn_partial, analyse, reference_spacing,
                                  lambda x: estimate_normals(x), lambda x: knn(x, k=3),
                                  lambda x: triangulate(x, x), lambda x: sor(x),
                                  lambda x: radius_outlier(x, radius=1.0, min_points=2)])
@pytest.mark.parametrize("bad", [np.zeros((5, 2)), np.zeros((2, 3, 3)), "abc"])
def test_every_public_function_rejects_bad_points(call, bad):
    with pytest.raises(ValueError):
        call(bad)


def random_rotation(seed: int) -> np.ndarray:
    q = np.random.default_rng(seed).normal(size=4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(["translate", "shrink", "grow", "rotate"]), seed=st.integers(0, 1000))
def test_decisions_are_invariant(noisy_sheet, kind, seed):
    if kind == "translate":
        moved = noisy_sheet + [5e5, 5e6, 0.0]
    elif kind == "shrink":
        moved = noisy_sheet * 1e-3
    elif kind == "grow":
        moved = noisy_sheet * 1e3
    else:
        moved = noisy_sheet @ random_rotation(seed).T
    agree = (denoise(moved).keep == denoise(noisy_sheet).keep).mean()
    assert agree >= 0.999


def test_partial_statistics_merge_like_the_whole(noisy_sheet):
    core = noisy_sheet[:, 0] < 0.5
    a, b = tpdn_partial(noisy_sheet, core), tpdn_partial(noisy_sheet, ~core)
    whole = tpdn_partial(noisy_sheet)
    assert all(np.array_equal(x, y) for x, y in zip(merge_histograms(a, b), whole))


def test_carried_evidence_gives_the_same_decisions_without_the_analysis(noisy_sheet, monkeypatch):
    core = noisy_sheet[:, 0] < 0.5
    stat = merge_histograms(tpdn_partial(noisy_sheet, core), tpdn_partial(noisy_sheet, ~core))
    ctx = StageContext(core=core, spacing=reference_spacing(noisy_sheet))
    partial = TPDN.global_stat.partial(noisy_sheet, {}, ctx)
    assert isinstance(partial, Partial) and set(partial.carry) == set(Evidence._fields)
    assert TPDN.global_stat.carry_bytes == 8 * len(partial.carry)
    assert all(np.array_equal(x, y) for x, y in zip(partial.stat, tpdn_partial(noisy_sheet, core, spacing=ctx.spacing)))
    fresh = TPDN.run(noisy_sheet, {}, StageContext(core=core, spacing=ctx.spacing, stat=stat))

    def no_analysis(*args, **kwargs):
        raise AssertionError("analysed again despite the carry")

    monkeypatch.setattr("pcstream.denoising.tpdn.analyse", no_analysis)
    carried = TPDN.run(noisy_sheet, {}, StageContext(core=core, spacing=ctx.spacing, stat=stat, carry=partial.carry))
    assert np.array_equal(carried.keep, fresh.keep) and np.array_equal(carried.scores, fresh.scores)
    assert (~fresh.keep).sum() > 50


def test_evidence_is_refused_where_it_cannot_stand_for_the_analysis(noisy_sheet):
    evidence = Evidence.of(analyse(noisy_sheet))
    stat = tpdn_partial(noisy_sheet)
    with pytest.raises(ValueError, match="only with stat"):
        denoise(noisy_sheet, evidence=evidence)
    with pytest.raises(ValueError, match="only with stat"):
        denoise(noisy_sheet, stat=stat, thin=True, evidence=evidence)
    with pytest.raises(ValueError, match="rows for"):
        denoise(noisy_sheet[:-1], stat=stat, evidence=evidence)


def test_tiled_stage_matches_untiled_denoise():
    xyz = sheet(12_000, 4, outliers=400, size=10.0)
    spacing = reference_spacing(xyz)
    halo = TPDN.halo(spacing)
    tiles = [xyz[:, 0] < 5.0, xyz[:, 0] >= 5.0]
    contexts = []
    for core in tiles:
        near = core | (np.abs(xyz[:, 0] - 5.0) < halo)
        contexts.append((near, StageContext(core=core[near], spacing=spacing)))
    partials = [TPDN.global_stat.partial(xyz[near], {}, ctx) for near, ctx in contexts]
    stat = merge_histograms(*(p.stat for p in partials))
    keep = np.zeros(len(xyz), dtype=bool)
    for (near, ctx), partial in zip(contexts, partials):  # the engine's two passes, carry included
        res = TPDN.run(xyz[near], {}, StageContext(core=ctx.core, spacing=spacing, stat=stat, carry=partial.carry))
        keep[np.flatnonzero(near)[ctx.core]] = res.keep[ctx.core]
    untiled = denoise(xyz, spacing=spacing)
    # Surface points match exactly; a sparse outlier's 16 neighbours can lie beyond the
    # 25-spacing halo, so its features (not usually its decision) may differ.
    surface = np.abs(xyz[:, 2] - np.sin(6 * xyz[:, 0] / 10.0)) < 0.1
    assert np.array_equal(keep[surface], untiled.keep[surface])
    assert (keep == untiled.keep).mean() >= 0.999
    assert get_stage("tpdn") is TPDN


def test_thin_is_opt_in_and_only_removes(noisy_sheet):
    plain, thin = denoise(noisy_sheet), denoise(noisy_sheet, thin=True)
    assert (thin.keep <= plain.keep).all() and thin.keep.sum() < 0.95 * plain.keep.sum()


def test_explanation_files(noisy_sheet, tmp_path):
    res = denoise(noisy_sheet)
    json_path, png_path = write_explanation(res.thresholds, tmp_path / "explain" / "sheet")
    data = json.loads(json_path.read_text())
    assert set(data) == {"angle", "size"}
    assert data["size"]["threshold"] == pytest.approx(res.thresholds.size.threshold)
    assert set(data["size"]["aic"]) == {"4", "5", "6"}
    for name, fit in zip(("angle", "size"), res.thresholds):
        assert data[name]["soft_centre"] == pytest.approx(fit.threshold + fit.spread)
        assert data[name]["inflection"] == (None if fit.fallback else pytest.approx(fit.threshold))
        assert data[name]["samples"] == fit.counts.sum() and len(data[name]["coefficients"]) == fit.degree + 1
    assert png_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    dotted = write_explanation(res.thresholds, tmp_path / "frame_142255.814212")
    assert [p.name for p in dotted] == ["frame_142255.814212.json", "frame_142255.814212.png"]


def test_quality_on_the_synthetic_protocol(shared):
    synth = pytest.importorskip("pcstream.synth")
    metrics = pytest.importorskip("pcstream.metrics")
    mesh = synth.load_mesh(shared("meshes", "pugan-test", "camel.off"))
    case = synth.make_case(mesh, n_input=5000, sigma=0.01, outlier_fraction=0.05, seed=0)
    res = denoise(case.input_points)
    removed = ~res.keep
    assert metrics.outlier_recall(removed, case.is_far_outlier) >= 0.9
    assert metrics.inlier_retention(removed, case.is_outlier) >= 0.95
    sor_keep = sor(case.input_points, k=20, std_ratio=2.0)
    assert metrics.p2f_mean(case.input_points[res.keep], case.mesh) < metrics.p2f_mean(
        case.input_points[sor_keep], case.mesh)


def test_feature_aggregates_match_loops(noisy_sheet):
    from pcstream.denoising.features import per_point_median, point_features, triangle_features

    xyz = noisy_sheet[:400]
    nb = knn(xyz, k=16)
    normals = estimate_normals(xyz, neighbours=nb).normals
    tri = triangulate(xyz, normals, neighbours=nb, spacing=nb.dist[:, :6].mean(axis=1), min_votes=1)
    tf = triangle_features(xyz, tri.triangles, tri.adjacency)
    for t in range(0, len(tri.triangles), 11):
        others = [b if a == t else a for a, b in tri.adjacency.tolist() if t in (a, b)]
        angles = [np.degrees(np.arccos(min(1.0, abs(tf.normals[t] @ tf.normals[o])))) for o in others]
        assert tf.dihedral[t] == pytest.approx(np.mean(angles) if angles else 90.0, abs=1e-9)
    med = per_point_median(len(xyz), tri.triangles, tf.dihedral, empty=90.0)
    pf = point_features(xyz, normals, nb, tri.triangles, tf, spacing=0.01)
    for i in range(0, len(xyz), 9):
        incident = [tf.dihedral[t] for t in range(len(tri.triangles)) if i in tri.triangles[t]]
        assert med[i] == pytest.approx(np.median(incident) if incident else 90.0)
        rel = xyz[i] - xyz[nb.idx[i]]
        sines = np.abs(np.einsum("kj,kj->k", rel, normals[nb.idx[i]])) / np.linalg.norm(rel, axis=1)
        assert pf.elevation[i] == pytest.approx(np.median(sines))
        corners = 0.0
        for t in tri.triangles:
            if i in t:
                a, b = (xyz[j] - xyz[i] for j in t if j != i)
                corners += np.arccos(a @ b / np.linalg.norm(a) / np.linalg.norm(b))
        omega = min(max(1 - np.median(sines) / np.sin(np.radians(45)), 0.0), 1.0)
        boundary = omega * np.log2(min(max(corners / (2 * np.pi), 0.5), 1.0))
        assert pf.size[i] == pytest.approx(2 * np.log2(nb.dist[i, :6].mean() / 0.01) + boundary)
    assert np.array_equal(pf.angle, med)


def test_degree_option_reaches_both_fits(noisy_sheet):
    auto = denoise(noisy_sheet)
    for degree in (4, 5, 6):
        res = denoise(noisy_sheet, degree=degree)
        assert res.thresholds.size.degree == degree and res.thresholds.angle.degree == degree
        if degree == auto.thresholds.size.degree == auto.thresholds.angle.degree:
            assert np.array_equal(res.keep, auto.keep)
    with pytest.raises(ValueError, match="degree"):
        denoise(noisy_sheet, degree=3)


def test_decisions_do_not_depend_on_point_order(noisy_sheet):
    perm = np.random.default_rng(8).permutation(len(noisy_sheet))
    assert np.array_equal(denoise(noisy_sheet[perm]).keep, denoise(noisy_sheet).keep[perm])


def test_stage_passes_the_degree_option(noisy_sheet):
    ctx = StageContext(core=np.ones(len(noisy_sheet), dtype=bool), spacing=reference_spacing(noisy_sheet),
                       options={"degree": 4})
    expected, auto = denoise(noisy_sheet, spacing=ctx.spacing, degree=4), denoise(noisy_sheet, spacing=ctx.spacing)
    assert not np.array_equal(expected.scores, auto.scores)  # AIC picks 6 here, so 4 is a real change
    assert np.array_equal(TPDN.run(noisy_sheet, {}, ctx).scores, expected.scores)


def test_coverage_is_one_inside_a_half_on_an_edge_a_quarter_at_a_corner():
    from pcstream.denoising.features import coverage
    from pcstream.denoising.triangulate import corner_cosines

    g = np.stack(np.meshgrid(np.arange(3.0), np.arange(3.0), indexing="ij"), axis=-1).reshape(-1, 2)
    xyz = np.column_stack([g, np.zeros(9)])  # point 3 * x + y; each unit square split by its diagonal
    quads = [(3 * x + y, 3 * (x + 1) + y, 3 * (x + 1) + y + 1, 3 * x + y + 1) for x in range(2) for y in range(2)]
    triangles = np.array([t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))])
    cov = coverage(9, triangles, corner_cosines(xyz, triangles))
    np.testing.assert_allclose(cov[[4, 1, 3, 5, 7, 0, 2, 6, 8]], [1, .5, .5, .5, .5, .25, .25, .25, .25], atol=1e-12)
    assert coverage(3, np.empty((0, 3), dtype=np.int64), np.empty((0, 3))).tolist() == [0, 0, 0]


def test_boundary_points_of_a_flat_sheet_are_not_judged_sparse():
    xyz = sheet(4000, 3)
    a = analyse(xyz)
    border = (np.minimum(xyz[:, :2], 1 - xyz[:, :2]).min(axis=1) < 0.01)
    inner = np.median(a.features.size[~border])
    assert abs(np.median(a.features.size[border]) - inner) < 0.3  # uncorrected: about +0.5 here (a half disc)
    assert denoise(xyz).keep[border].mean() > 0.97


def test_threads_must_be_positive_and_do_not_change_decisions(noisy_sheet):
    with pytest.raises(ValueError, match="threads"):
        denoise(noisy_sheet, threads=0)
    assert np.array_equal(denoise(noisy_sheet, threads=2).scores, denoise(noisy_sheet).scores)


def test_the_soft_threshold_is_centred_one_spread_past_the_inflection(noisy_sheet, monkeypatch):
    result = denoise(noisy_sheet)
    fit = result.thresholds.size
    assert soft_centre(fit) == fit.threshold + fit.spread
    p = noise_probability(np.array([fit.threshold, soft_centre(fit), soft_centre(fit) + fit.spread]), fit)
    assert p[1] == 0.5 and p[0] < 0.12 and p[2] > 0.88
    # the paper's centre, the inflection itself (the benchmarks' ablation), removes more
    monkeypatch.setattr(tpdn_module, "SOFT_CENTRE_SPREADS", 0.0)
    assert soft_centre(fit) == fit.threshold
    paper = denoise(noisy_sheet)
    assert paper.keep.sum() < result.keep.sum() and (paper.keep <= result.keep).all()
