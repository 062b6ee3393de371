"""Spreading and projection of new points over the input's local MLS surface (PU-Net's
``spread`` and ``refine`` steps)."""
from __future__ import annotations

import tracemalloc
import warnings
from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull, cKDTree

from pcstream import metrics, synth
from pcstream.upsampling import upsample
from pcstream.upsampling import surface
from pcstream.upsampling.surface import BLOCK_BYTES, GAP, REACH, _into_hull, mls_fit, project_to_surface, spread

MESHES = Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes" / "pugan-test"


def sphere(n: int, seed: int = 0) -> np.ndarray:
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def plane(n: int, seed: int) -> np.ndarray:
    return np.column_stack([np.random.default_rng(seed).random((n, 2)), np.zeros(n)])


def test_points_near_a_plane_drop_onto_it_keeping_their_tangential_position():
    xyz = plane(600, 1)
    radius = mls_fit(xyz).radius
    rng = np.random.default_rng(3)
    inner = np.flatnonzero((np.minimum(xyz[:, :2], 1 - xyz[:, :2]) > 0.1).all(axis=1))  # the rim: see the support test
    src = inner[rng.integers(len(inner), size=300)]
    offset = rng.uniform(-0.2, 0.2, (300, 3)) * radius[src, None]
    new = xyz[src] + offset
    out = project_to_surface(xyz, new)
    assert np.abs(out[:, 2]).max() < 1e-9
    np.testing.assert_allclose(out[:, :2], new[:, :2], atol=1e-12)


def test_far_strays_are_pulled_into_their_nearest_points_cell():
    xyz = plane(600, 2)
    fit = mls_fit(xyz)
    p = xyz[[10, 20]]
    new = np.array([p[0] + [0.0, 0.0, 3.0], [1.5, 0.5, 0.2]])
    out = project_to_surface(xyz, new)
    np.testing.assert_allclose(out[0], p[0], atol=1e-12)  # pulled to r above p, then moved r down
    nearest = np.argmin(np.linalg.norm(xyz - new[1], axis=1))
    assert np.linalg.norm(out[1] - xyz[nearest]) <= fit.radius[nearest] * (1 + 1e-9)
    assert abs(out[1, 2]) < 1e-9


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.2, 0.8), st.floats(0.0, 3.0), st.booleans())
def test_no_projected_point_ends_beyond_reach_of_its_nearest_input(seed, reach, spread, settle):
    rng = np.random.default_rng(seed)
    xyz = np.vstack([plane(300, seed), plane(300, seed + 1) + [0.0, 0.0, 0.02]])  # a thin wall: two faces
    fit = mls_fit(xyz)
    new = xyz[rng.integers(600, size=400)] + rng.normal(scale=spread * fit.radius.mean(), size=(400, 3))
    nearest = np.argmin(np.linalg.norm(new[:, None] - xyz[None], axis=2), axis=1)
    out = project_to_surface(xyz, new, reach=reach, settle=settle)
    assert (np.linalg.norm(out - xyz[nearest], axis=1) <= reach * 2 * fit.radius[nearest] * (1 + 1e-9)).all()


def test_a_point_the_quadric_cannot_bring_back_is_pulled_within_reach():
    xyz = plane(600, 4)
    fit = mls_fit(xyz)
    p, r = xyz[10], fit.radius[10]
    new = np.array([p + [0.0, 0.0, 10.0 * r]])  # pulled to r above p, the move down clipped at r: lands on p
    np.testing.assert_allclose(project_to_surface(xyz, new, reach=0.3)[0], p, atol=1e-12)
    tilted = p + [0.6 * r, 0.0, 0.9 * r]  # the plane is 0.9 r below: dropped, then pulled in along it
    i = np.argmin(np.linalg.norm(xyz - tilted, axis=1))
    q, rq = xyz[i], fit.radius[i]
    out = project_to_surface(xyz, tilted[None], reach=0.25)[0]
    assert np.linalg.norm(out - q) <= 0.5 * rq * (1 + 1e-9) and abs(out[2]) < 1e-9
    assert np.linalg.norm(project_to_surface(xyz, tilted[None])[0] - q) <= REACH * 2 * rq * (1 + 1e-9)


def test_points_about_an_isolated_input_stay_within_gap_expected_spacings_of_it():
    xyz = np.vstack([plane(600, 5), [[0.5, 0.5, 3.0]]])  # a lone return far above the plane
    lone = len(xyz) - 1
    assert mls_fit(xyz).radius[lone] > 1.0  # its local spacing: its neighbours are ~3 away
    new = xyz[lone] + np.random.default_rng(6).normal(scale=0.5, size=(200, 3))
    new = new[np.argmin(np.linalg.norm(new[:, None] - xyz[None], axis=2), axis=1) == lone]
    reference = np.median(np.sort(np.linalg.norm(xyz[:, None] - xyz[None], axis=2), axis=1)[:, 1])
    out = project_to_surface(xyz, new)
    assert len(new) > 50
    assert np.linalg.norm(out - xyz[lone], axis=1).max() <= REACH * GAP * reference * (1 + 1e-9)
    # an expected spacing per input point (a sensor's: angular spacing times range) sets the bound there
    wide = np.full(len(xyz), reference)
    wide[lone] = 0.1
    out = project_to_surface(xyz, new, spacing=wide)
    assert np.linalg.norm(out - xyz[lone], axis=1).max() <= REACH * GAP * 0.1 * (1 + 1e-9)
    # spread and settled (the default of upsample): within the bound of whichever input is nearest
    out = project_to_surface(xyz, new, spread=True)
    assert cKDTree(xyz).query(out)[0].max() <= REACH * GAP * reference * (1 + 1e-9)


def test_support_brings_back_what_left_the_rim_and_keeps_what_stays_within():
    side = np.arange(21) * 0.05
    xyz = np.column_stack([np.repeat(side, 21), np.tile(side, 21), np.zeros(441)])  # a square grid, rim at x = 0
    p = np.array([0.0, 0.5, 0.0])
    new = p + np.array([[-0.015, 0.0, 0.0],    # straight out past the rim
                        [-0.012, 0.009, 0.0],  # out and along
                        [0.0, 0.015, 0.0],     # along the rim
                        [0.012, -0.009, 0.0]])  # inwards
    for hull in (16, 32, 48):
        out = project_to_surface(xyz, new, support=hull)
        np.testing.assert_allclose(out[0], p, atol=1e-12)
        np.testing.assert_allclose(out[1], [0.0, 0.509, 0.0], atol=1e-12)  # onto the rim's nearest point, not back onto p
        np.testing.assert_allclose(out[2:], new[2:], atol=1e-12)
    np.testing.assert_allclose(project_to_surface(xyz, new, support=0), new, atol=1e-12)
    with pytest.raises(ValueError, match="support"):
        project_to_surface(xyz, new, support=-1)


def test_a_wider_support_hull_spans_a_hole_that_a_narrow_one_does_not():
    rings = []
    for radius in 0.4 + 0.05 * np.arange(12):  # a flat annulus sampled every 0.05: a hole of radius 0.4
        angle = np.arange(round(2 * np.pi * radius / 0.05)) * 2 * np.pi / round(2 * np.pi * radius / 0.05)
        rings.append(np.column_stack([radius * np.cos(angle), radius * np.sin(angle), np.zeros(len(angle))]))
    xyz = np.concatenate(rings)
    p = np.array([0.4, 0.0, 0.0])  # on the hole's rim
    into = p + [-0.02, 0.0, 0.0]  # toward the hole's centre, where the surface goes on
    narrow = project_to_surface(xyz, into[None], support=16)[0]
    wide = project_to_surface(xyz, into[None], support=32)[0]
    assert 0.0 < p[0] - narrow[0] < 0.015  # the chord between its 16 nearest rim points stops it
    np.testing.assert_allclose(wide, into, atol=1e-12)  # the 32 nearest reach farther round the rim: kept


def _nearest_in_hull(points: np.ndarray, q: np.ndarray) -> np.ndarray:
    """The nearest point to ``q`` of the convex hull of the origin and (K, 2) ``points``,
    from scipy's hull: ``q`` itself inside, else the nearest point of its edges."""
    hull = ConvexHull(np.vstack([[0.0, 0.0], points]))
    if (hull.equations[:, :2] @ q + hull.equations[:, 2] <= 1e-12).all():
        return q
    best = None
    for a, b in hull.points[hull.simplices]:
        t = np.clip((q - a) @ (b - a) / ((b - a) @ (b - a)), 0.0, 1.0)
        c = a + t * (b - a)
        if best is None or np.linalg.norm(c - q) < np.linalg.norm(best - q):
            best = c
    return best


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31), st.integers(6, 40), st.floats(0.0, 2.0), st.booleans())
def test_offsets_outside_the_support_hull_move_to_its_nearest_point(seed, k, reach, one_sided):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(k, 2))
    if one_sided:  # the anchor on the rim: every neighbour in one half-plane
        points[:, 0] = np.abs(points[:, 0]) + 1e-3
    angles = rng.uniform(0, 2 * np.pi, 32)
    lengths = reach * rng.random(32) + 1e-3
    u, v = lengths * np.cos(angles), lengths * np.sin(angles)
    inside_u, inside_v = _into_hull(np.tile(points[:, 0], (32, 1)), np.tile(points[:, 1], (32, 1)), u, v)
    for q, got in zip(np.column_stack([u, v]), np.column_stack([inside_u, inside_v])):
        np.testing.assert_allclose(got, _nearest_in_hull(points, q), rtol=0, atol=1e-9)  # the hull's own round-off


def test_duplicated_inputs_give_finite_points_without_a_warning():
    rng = np.random.default_rng(7)
    xyz = np.repeat(plane(40, 7), 10, axis=0)  # each point ten times: its local spacing is 0
    new = xyz[rng.integers(len(xyz), size=300)] + rng.normal(scale=0.01, size=(300, 3))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = project_to_surface(xyz, new)
    assert np.isfinite(out).all() and np.abs(out[:, 2]).max() < 1e-9


def thin_curve(n: int, seed: int) -> np.ndarray:
    """A helix with 1e-4 of scatter: its tangent-plane hulls are slivers, so nearly every
    offset leaves its hull and takes the exact search."""
    rng = np.random.default_rng(seed)
    t = np.sort(rng.random(n)) * 20
    return np.column_stack([np.cos(t), np.sin(t), 0.05 * t]) + rng.normal(scale=1e-4, size=(n, 3))


def test_the_exact_hull_search_gives_the_same_points_in_any_row_chunks(monkeypatch):
    xyz = thin_curve(3000, 5)
    rng = np.random.default_rng(6)
    new = xyz[rng.integers(len(xyz), size=2000)] + rng.normal(scale=2e-3, size=(2000, 3))
    whole = project_to_surface(xyz, new)
    monkeypatch.setattr(surface, "_EXACT_ROWS", 7)
    np.testing.assert_array_equal(project_to_surface(xyz, new), whole)


@pytest.mark.parametrize("settle", [False, True])
def test_a_projection_block_stays_within_block_bytes_when_every_offset_leaves_its_hull(settle):
    xyz = thin_curve(20_000, 0)
    rng = np.random.default_rng(0)
    new = xyz[rng.integers(len(xyz), size=surface._BLOCK)] + rng.normal(scale=2e-3, size=(surface._BLOCK, 3))
    tracemalloc.start()
    try:
        project_to_surface(xyz, new, settle=settle)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak <= BLOCK_BYTES  # the engine budgets a projecting thread by it


@settings(max_examples=10, deadline=None)
@given(st.integers(0, 10_000), st.floats(0.05, 0.4))
def test_scatter_about_a_sphere_shrinks(seed, scale):
    xyz = sphere(2000, seed)
    rng = np.random.default_rng(seed + 1)
    base = sphere(1000, seed + 2)
    new = base * (1 + rng.uniform(-scale, scale, (1000, 1)) * 0.03)
    before = np.abs(np.linalg.norm(new, axis=1) - 1)
    after = np.abs(np.linalg.norm(project_to_surface(xyz, new), axis=1) - 1)
    assert after.mean() < 0.2 * before.mean()


def test_too_few_points_or_none_new_come_back_unchanged():
    new = np.array([[0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(project_to_surface(sphere(10), new), new)
    assert project_to_surface(sphere(100), np.empty((0, 3))).shape == (0, 3)


@pytest.mark.skipif(not MESHES.is_dir(), reason="../shared/data/meshes/pugan-test not present")
def test_refined_punet_points_lie_closer_to_the_mesh():
    mesh = synth.normalize_mesh(synth.load_mesh(MESHES / "camel.off")).mesh
    xyz = synth.sample_input(mesh, 2048, method="poisson", seed=1)
    raw = upsample(xyz, target_count=8192, threads=2, refine=False)
    refined = upsample(xyz, target_count=8192, threads=2)
    np.testing.assert_array_equal(refined[:2048], xyz)
    assert refined.shape == raw.shape == (8192, 3)
    assert metrics.p2f(refined[2048:], mesh).mean < 0.5 * metrics.p2f(raw[2048:], mesh).mean
    gt = synth.poisson_disk(mesh, 8192, seed=0)
    assert metrics.cd(refined, gt) < metrics.cd(raw, gt)



def bunched_about(xyz: np.ndarray, per_point: int, seed: int) -> np.ndarray:
    """``per_point`` new points within a tenth of the spacing of each point of ``xyz``: the
    model's bunching about its inputs, exaggerated."""
    spacing = np.median(cKDTree(xyz).query(xyz, k=2)[0][:, 1])
    rng = np.random.default_rng(seed)
    return np.repeat(xyz, per_point, axis=0) + rng.normal(scale=0.1 * spacing, size=(per_point * len(xyz), 3))


def nnd_cv_of(xyz: np.ndarray, new: np.ndarray) -> float:
    return metrics.nnd_cv(np.concatenate([xyz, new]))


def even_sphere(n: int, seed: int) -> np.ndarray:
    """n points of a Fibonacci lattice on the unit sphere (NND-CV ≈ 0.1), randomly rotated."""
    z = 1 - (2 * np.arange(n) + 1) / n
    angle = np.pi * (3 - np.sqrt(5)) * np.arange(n)
    points = np.column_stack([np.sqrt(1 - z * z) * np.cos(angle), np.sqrt(1 - z * z) * np.sin(angle), z])
    rotation, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return points @ rotation


@settings(max_examples=8, deadline=None)
@given(st.integers(0, 10_000))
def test_spread_evens_out_points_bunched_on_a_sphere_and_keeps_them_on_it(seed):
    xyz = even_sphere(1500, seed)
    new = bunched_about(xyz, 3, seed + 1)
    spread_out = spread(xyz, new)
    assert spread_out.shape == new.shape
    assert nnd_cv_of(xyz, spread_out) < 0.5 * nnd_cv_of(xyz, project_to_surface(xyz, new))
    assert np.abs(np.linalg.norm(spread_out, axis=1) - 1).max() < 1e-3  # on the quadrics of a unit sphere
    spacing = np.median(cKDTree(xyz).query(xyz, k=2)[0][:, 1])
    assert cKDTree(xyz).query(spread_out)[0].max() < spacing  # into the gaps, not off into space


def test_spread_leaves_an_even_lattice_as_it_is():
    # inputs on a triangular lattice of spacing a, new points at its edges' midpoints: the
    # triangular lattice of spacing a/2, ×4 the inputs; each point's 6 neighbours push alike
    a = 0.05
    i, j = (g.ravel() for g in np.meshgrid(np.arange(-30, 31), np.arange(-30, 31)))
    fine = np.column_stack([(i + 0.5 * j) * a / 2, j * np.sqrt(3) / 2 * a / 2, np.zeros(len(i))])
    coarse = (i % 2 == 0) & (j % 2 == 0)
    xyz, new = fine[coarse], fine[~coarse]
    inner = np.linalg.norm(new[:, :2], axis=1) < 0.3  # the rim is pushed inwards, and that travels
    moved = np.linalg.norm(spread(xyz, new) - new, axis=1)
    assert moved[inner].max() < 1e-9 * a


def test_spread_is_deterministic_and_leaves_the_inputs_alone():
    xyz = even_sphere(800, 3)
    before = xyz.copy()
    new = bunched_about(xyz, 2, 4)
    a = spread(xyz, new, workers=2)
    assert a.tobytes() == spread(xyz, new, workers=1).tobytes()
    np.testing.assert_array_equal(xyz, before)


def test_spread_of_twins_and_duplicated_inputs_stays_finite_without_a_warning():
    xyz = np.repeat(plane(60, 8), 5, axis=0)
    new = np.repeat(xyz[::5], 4, axis=0)  # each new point four times, on an input repeated five times
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = spread(xyz, new)
    assert np.isfinite(out).all() and np.abs(out[:, 2]).max() < 1e-9


def test_spread_with_no_steps_too_few_inputs_or_no_new_points_changes_nothing():
    xyz, new = sphere(500, 1), bunched_about(sphere(500, 1), 1, 2)
    np.testing.assert_array_equal(spread(xyz, new, steps=0), new)
    np.testing.assert_array_equal(spread(sphere(10), new[:3]), new[:3])
    assert spread(xyz, np.empty((0, 3))).shape == (0, 3)


@lru_cache(maxsize=2)
def fandisk_case(method: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """fandisk's 2 048 ``method`` inputs, its 8 192 ground-truth points and the default ×4
    upsampling (shared by the tests that compare other modes against it)."""
    mesh = synth.normalize_mesh(synth.load_mesh(MESHES / "fandisk.off")).mesh
    xyz = synth.sample_input(mesh, 2048, method=method, seed=1)
    return xyz, synth.poisson_disk(mesh, 8192, seed=0), upsample(xyz, target_count=8192, threads=2)


@pytest.mark.skipif(not MESHES.is_dir(), reason="../shared/data/meshes/pugan-test not present")
@pytest.mark.parametrize("method", ["poisson", "random"])
def test_spread_punet_points_are_more_even_and_nearer_the_ground_truth(method):
    xyz, gt, even = fandisk_case(method)
    bunched = upsample(xyz, target_count=8192, threads=2, spread=False)
    np.testing.assert_array_equal(even[:2048], xyz)
    assert metrics.nnd_cv(even) < 0.8 * metrics.nnd_cv(bunched)
    assert metrics.cd(even, gt) < metrics.cd(bunched, gt) and metrics.hd(even, gt) < metrics.hd(bunched, gt)


def test_settling_keeps_points_on_a_plane_and_on_a_sphere():
    xyz = plane(600, 9)
    new = xyz[:200] + np.column_stack([np.random.default_rng(9).uniform(-0.01, 0.01, (200, 2)), np.zeros(200)])
    assert np.abs(project_to_surface(xyz, new, settle=True)[:, 2]).max() < 1e-9
    ball = even_sphere(2000, 10)
    near_ball = bunched_about(ball, 1, 11)
    settled = project_to_surface(ball, near_ball, settle=True)
    assert np.abs(np.linalg.norm(settled, axis=1) - 1).max() < 1e-4


@pytest.mark.skipif(not MESHES.is_dir(), reason="../shared/data/meshes/pugan-test not present")
def test_settled_spread_points_lie_closer_to_the_mesh():
    mesh = synth.normalize_mesh(synth.load_mesh(MESHES / "chair.off")).mesh  # thin parts: the far side must not pull
    xyz = synth.sample_input(mesh, 2048, method="poisson", seed=1)
    raw = upsample(xyz, target_count=8192, threads=2, refine=False)[2048:]
    spread_only = project_to_surface(xyz, raw, spread=True, settle=False)
    settled = project_to_surface(xyz, raw, spread=True)
    assert metrics.p2f(settled, mesh).mean < 0.9 * metrics.p2f(spread_only, mesh).mean
    gt = synth.poisson_disk(mesh, 8192, seed=0)
    assert metrics.cd(np.concatenate([xyz, settled]), gt) <= metrics.cd(np.concatenate([xyz, spread_only]), gt)


def test_thinning_keeps_exactly_the_count_a_subset_in_order_the_same_on_any_thread_count():
    xyz = plane(800, 20)
    new = plane(3000, 21)
    out = surface.thin_evenly(xyz, new, 2000)
    assert out.shape == (2000, 3)
    rows = cKDTree(new).query(out)[1]
    np.testing.assert_array_equal(new[rows], out)
    assert (np.diff(rows) > 0).all()
    np.testing.assert_array_equal(surface.thin_evenly(xyz, new, 2000, workers=2), out)
    np.testing.assert_array_equal(surface.thin_evenly(xyz, new, 3000), new)
    assert surface.thin_evenly(xyz, new, 0).shape == (0, 3)


@settings(max_examples=6, deadline=None)
@given(st.integers(0, 10_000))
def test_thinning_random_points_spaces_them_more_evenly_than_a_random_subset(seed):
    xyz = plane(500, seed)
    new = plane(2400, seed + 1)
    thinned = np.concatenate([xyz, surface.thin_evenly(xyz, new, 1500)])
    subset = np.concatenate([xyz, new[np.random.default_rng(seed).choice(2400, 1500, replace=False)]])
    assert metrics.nnd_cv(thinned) < 0.75 * metrics.nnd_cv(subset)


def test_thinning_does_not_count_the_far_face_of_a_thin_wall_as_crowding():
    # a sheet whose left half has a second face 0.006 above it (0.6 target spacings): the
    # bottom sheet keeps as many points on the left as on the right (counting the far face,
    # the left loses 5 % more than the right)
    face = plane(900, 30)
    xyz = np.concatenate([face, face[face[:, 0] < 0.5] + [0.0, 0.0, 0.006]])
    spacing = float(np.median(cKDTree(face).query(face, k=2)[0][:, 1]))
    top = plane(2000, 31)
    new = np.concatenate([plane(2000, 32), top[top[:, 0] < 0.5] + [0.0, 0.0, 0.006]])
    out = surface.thin_evenly(xyz, new, round(0.75 * len(new)), spacing=spacing)
    bottom = out[out[:, 2] < 0.003]
    assert (bottom[:, 0] < 0.5).sum() >= (bottom[:, 0] >= 0.5).sum()


def test_thinning_removes_twins_first_without_a_warning():
    xyz = plane(400, 40)
    new = plane(600, 41)
    new = np.concatenate([new, new[:100]])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = surface.thin_evenly(xyz, new, 600)
    assert np.isfinite(out).all() and len(np.unique(out, axis=0)) == 600
    with pytest.raises(ValueError, match="keep"):
        surface.thin_evenly(xyz, new, 701)


@pytest.mark.skipif(not MESHES.is_dir(), reason="../shared/data/meshes/pugan-test not present")
@pytest.mark.parametrize("method", ["poisson", "random"])
def test_even_punet_points_are_more_even_keep_the_inputs_and_the_reach(method):
    xyz, gt, spread_out = fandisk_case(method)
    even = upsample(xyz, target_count=8192, threads=2, even=True)
    assert even.shape == (8192, 3)
    np.testing.assert_array_equal(even[:2048], xyz)
    assert metrics.nnd_cv(even) < 0.85 * metrics.nnd_cv(spread_out)
    assert metrics.cd(even, gt) < metrics.cd(spread_out, gt)
    spacing = float(np.median(cKDTree(xyz).query(xyz, k=2)[0][:, 1]))
    assert cKDTree(xyz).query(even[2048:])[0].max() <= REACH * GAP * spacing * (1 + 1e-9)


def test_too_few_inputs_to_fit_keep_the_first_candidates():
    xyz, new = plane(16, 50), plane(40, 51)
    np.testing.assert_array_equal(surface.thin_evenly(xyz, new, 10), new[:10])
    np.testing.assert_array_equal(surface.even_out(xyz, new, 10), new[:10])


@pytest.mark.parametrize("ratio", [2.5, 4.0, 10.0])
def test_even_upsampling_gives_the_exact_count_at_any_ratio_and_keeps_the_inputs(ratio):
    xyz = even_sphere(600, 60)
    out = upsample(xyz, ratio, threads=1, even=True)
    assert out.shape == (round(ratio * 600), 3)
    np.testing.assert_array_equal(out[:600], xyz)
    assert np.abs(np.linalg.norm(out, axis=1) - 1).max() < 0.01
    np.testing.assert_array_equal(upsample(xyz, ratio, threads=2, even=True), out)


def test_fill_sparse_tops_up_only_where_the_candidates_are_too_few():
    xyz = plane(800, 70)
    rng = np.random.default_rng(71)
    candidates = np.repeat(xyz, 4, axis=0) + rng.normal(scale=1e-4, size=(3200, 3))
    candidates = candidates[candidates[:, 0] > 0.3]  # a hole: no candidates left of x = 0.3
    filled = surface.fill_sparse(xyz, candidates, 4.0, seed=1)
    np.testing.assert_array_equal(filled[:len(candidates)], candidates)
    extra = filled[len(candidates):]
    assert len(extra) > 0.8 * 4 * (xyz[:, 0] < 0.25).sum()
    assert (extra[:, 0] < 0.4).all()  # nothing where the candidates suffice
    reach = cKDTree(xyz).query(xyz, k=9)[0][:, -1].max()  # at most half way to one of the 8 nearest
    assert cKDTree(xyz).query(extra)[0].max() <= 0.5 * reach
    np.testing.assert_array_equal(surface.fill_sparse(xyz, candidates, 4.0, seed=1), filled)


def test_fill_sparse_leaves_inputs_outside_the_served_cells_alone():
    xyz = plane(800, 72)
    served = xyz[:, 0] > 0.5
    rng = np.random.default_rng(73)
    candidates = np.repeat(xyz[served], 4, axis=0) + rng.normal(scale=1e-4, size=(4 * int(served.sum()), 3))
    filled = surface.fill_sparse(xyz, candidates, 4.0, served=served)
    assert len(filled) - len(candidates) < 0.02 * len(candidates)
    assert surface.fill_sparse(xyz, np.empty((0, 3)), 4.0).shape == (0, 3)
