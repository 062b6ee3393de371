"""The smoothing stage: noise moved off, radii kept, creases kept, clean input left alone,
classes kept apart, and tiles that agree with the untiled answer."""
from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from pcstream import metrics, synth
from pcstream.denoising.smooth import (ITERATIONS, K, NOISE_CAP, merge_histograms, noise_histogram, noise_level, noise_scales, reach,
                                     smooth)
from pcstream.denoising.stage import SMOOTH
from pcstream.engine import run
from pcstream.parts import procedural_parts
from pcstream.stages import StageContext, get_stage


def _sphere(n: int, seed: int) -> np.ndarray:
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1)[:, None]


def _noisy(points: np.ndarray, sigma: float, seed: int) -> np.ndarray:
    return points + np.random.default_rng(seed).normal(scale=sigma, size=points.shape)


@pytest.mark.parametrize("sigma", [0.01, 0.02])
def test_a_noisy_sphere_keeps_its_radius(sigma: float) -> None:
    noisy = _noisy(_sphere(20_000, 0), sigma, 1)
    radius = np.linalg.norm(smooth(noisy).xyz, axis=1)
    assert abs(radius.mean() - 1.0) < 0.05 * sigma  # no shrinkage: Laplacian smoothing loses ~σ here
    assert np.abs(radius - 1.0).mean() < 0.5 * np.abs(np.linalg.norm(noisy, axis=1) - 1.0).mean()


def test_a_noisy_cylinder_keeps_its_radius() -> None:
    rng = np.random.default_rng(2)
    theta, z = rng.uniform(0, 2 * np.pi, 20_000), rng.uniform(-2, 2, 20_000)
    noisy = _noisy(np.stack([np.cos(theta), np.sin(theta), z], axis=1), 0.01, 3)
    out = smooth(noisy).xyz
    inner = np.abs(out[:, 2]) < 1.5  # away from the open ends
    radius = np.hypot(out[inner, 0], out[inner, 1])
    assert abs(radius.mean() - 1.0) < 5e-4
    assert np.abs(radius - 1.0).mean() < 0.5 * np.abs(np.hypot(noisy[inner, 0], noisy[inner, 1]) - 1.0).mean()


def _crease(n: int, seed: int) -> np.ndarray:
    """Points on two unit squares meeting at a right angle along the x axis: the floor
    (z = 0, y ≥ 0) and the wall (y = 0, z ≥ 0)."""
    rng = np.random.default_rng(seed)
    x, t = rng.uniform(0, 1, n), rng.uniform(-1, 1, n)
    return np.where((t < 0)[:, None], np.stack([x, -t, 0 * t], 1), np.stack([x, 0 * t, t], 1))


def _crease_distance(p: np.ndarray) -> np.ndarray:
    to_floor = np.hypot(p[:, 2], np.maximum(-p[:, 1], 0))
    to_wall = np.hypot(p[:, 1], np.maximum(-p[:, 2], 0))
    return np.minimum(to_floor, to_wall)


def test_a_crease_stays_sharp() -> None:
    clean = _crease(20_000, 4)
    noisy = _noisy(clean, 0.005, 5)
    out = smooth(noisy).xyz
    near = np.hypot(clean[:, 1], clean[:, 2]) < 0.03  # within ~3 spacings of the edge
    before, after = _crease_distance(noisy), _crease_distance(out)
    assert after.mean() < 0.5 * before.mean()
    assert after[near].mean() < 0.7 * before[near].mean()  # plain MLS rounds the edge: worse than the input there


def test_clean_input_is_left_alone() -> None:
    for mesh in procedural_parts(4, seed=11):
        case = synth.make_case(mesh, input_method="random", seed=3)
        out = smooth(case.input_points).xyz
        spacing = float(np.median(cKDTree(case.input_points).query(case.input_points, k=2)[0][:, 1]))
        cd_before, cd_after = metrics.cd(case.input_points, case.gt_points), metrics.cd(out, case.gt_points)
        assert cd_after <= 1.02 * cd_before
        assert metrics.p2f_mean(out, case.mesh) < 0.05 * spacing


def test_noise_moves_onto_procedural_parts() -> None:
    for mesh in procedural_parts(2, seed=12):
        case = synth.make_case(mesh, input_method="random", sigma=0.01, seed=4)
        out = smooth(case.input_points).xyz
        assert metrics.p2f_mean(out, case.mesh) < 0.6 * metrics.p2f_mean(case.input_points, case.mesh)


def test_labels_keep_classes_on_their_own_surfaces() -> None:
    """Two noisy sheets half a spacing apart, one class each: each is smoothed onto its own
    plane at its own noise level; as one class they would be pulled together."""
    rng = np.random.default_rng(6)
    n = 12_000
    xy = rng.uniform(0, 1, (n, 2))
    spacing = 1 / np.sqrt(n / 2)
    labels = (np.arange(n) % 2).astype(np.uint8)
    level = np.where(labels == 0, 0.0, 0.5 * spacing)
    sigma = np.where(labels == 0, 0.02, 0.08) * spacing
    pts = np.column_stack([xy, level + rng.normal(size=n) * sigma])
    apart = smooth(pts, labels=labels).xyz
    for label in (0, 1):
        mine = labels == label
        before, after = np.abs(pts[mine, 2] - level[mine]).mean(), np.abs(apart[mine, 2] - level[mine]).mean()
        assert after < 0.5 * before
    scales = noise_scales(pts, labels=labels)
    hist = noise_histogram(scales, labels)
    assert noise_level(hist, 1) > 2 * noise_level(hist, 0) > 0  # each class's own level
    mixed = smooth(pts).xyz
    assert np.abs(mixed[:, 2] - level).mean() > 0.1 * spacing


def test_same_bits_on_any_thread_count_and_small_clouds_pass() -> None:
    noisy = _noisy(_sphere(5_000, 7), 0.01, 8)
    assert np.array_equal(smooth(noisy, threads=1).xyz, smooth(noisy, threads=2).xyz)
    few = noisy[:K]
    assert np.array_equal(smooth(few).xyz, few)
    with pytest.raises(ValueError, match="finite"):
        smooth(np.vstack([noisy, [[np.nan, 0, 0]]]))
    with pytest.raises(ValueError, match="labels"):
        smooth(noisy, labels=np.zeros(3, int))
    with pytest.raises(ValueError, match="integers"):
        smooth(noisy, labels=np.zeros(len(noisy)))


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(1e-12, 1e6), st.floats(1e-12, 1e6)), min_size=1, max_size=200),
       st.integers(0, 200))
def test_noise_histograms_merge_exactly(scales: list[tuple[float, float]], cut: int) -> None:
    values = np.array(scales)
    whole = noise_histogram(values)
    parts = merge_histograms(noise_histogram(values[:cut]), noise_histogram(values[cut:]))
    assert whole.counts.keys() == parts.counts.keys() == {0}
    assert np.array_equal(whole.counts[0], parts.counts[0])
    assert noise_level(whole) >= 0


def test_the_noise_level_is_the_noise_not_the_curvature() -> None:
    """Pure noise on a plane: the level is σ; a clean curved surface: next to 0, and no point
    moves farther than the cap allows."""
    rng = np.random.default_rng(13)
    plane = np.column_stack([rng.uniform(0, 1, (20_000, 2)), np.zeros(20_000)])
    sigma = 0.002
    plane[:, 2] = rng.normal(0, sigma, len(plane))
    level = noise_level(noise_histogram(noise_scales(plane)))
    assert 0.6 * sigma < level < 1.4 * sigma
    for mesh in procedural_parts(2, seed=14):
        clean = synth.make_case(mesh, input_method="random", seed=5).input_points
        level = noise_level(noise_histogram(noise_scales(clean)))
        spacing = float(np.median(cKDTree(clean).query(clean, k=2)[0][:, 1]))
        assert level < 1e-3 * spacing
        assert smooth(clean).moved.max() <= ITERATIONS * NOISE_CAP * level * (1 + 1e-6)


def test_tiled_stage_matches_untiled_smooth() -> None:
    rng = np.random.default_rng(9)
    x, y = rng.uniform(0, 10, 20_000), rng.uniform(0, 4, 20_000)
    xyz = _noisy(np.column_stack([x, y, np.sin(x)]), 0.02, 10)
    spacing = float(np.median(cKDTree(xyz).query(xyz, k=2)[0][:, 1]))
    halo = SMOOTH.halo(spacing)
    assert halo == reach(spacing) and get_stage("smooth") is SMOOTH
    contexts = []
    for core in (x < 5.0, x >= 5.0):
        near = core | (np.abs(x - 5.0) < halo)
        contexts.append((near, StageContext(core=core[near], spacing=spacing)))
    stat = merge_histograms(*(SMOOTH.global_stat.partial(xyz[near], {}, ctx) for near, ctx in contexts))
    tiled = np.empty_like(xyz)
    for near, ctx in contexts:
        moved = SMOOTH.run(xyz[near], {}, StageContext(core=ctx.core, spacing=spacing, stat=stat)).moved
        tiled[np.flatnonzero(near)[ctx.core]] = moved[ctx.core]
    whole = smooth(xyz).xyz
    close = np.abs(tiled - whole).max(axis=1) <= 1e-9 * np.abs(whole).max()
    assert close.mean() >= 0.999


def _npy_points(path: Path) -> np.ndarray:
    data = np.load(path)
    return np.stack([data["x"], data["y"], data["z"]], axis=1).astype(np.float64)


def test_engine_runs_smooth_tiled_as_untiled_on_real_las(tmp_path: Path, shared) -> None:
    src = shared("las", "file_with_both_wkt_and_geotiff_vlrs.las")
    with laspy.open(src) as las:
        n = int(las.header.point_count)
    outputs = {}
    for name, tile_points in (("tiled", n // 8), ("whole", n)):
        report = run(src, tmp_path / f"{name}.npy", stages=("smooth",), scheduler="sync", quiet=True,
                     tile_points=tile_points)
        assert report["output_points"] == n  # smoothing moves points, it never removes one
        outputs[name] = _npy_points(tmp_path / f"{name}.npy")
    assert report["tiles"]["tasks"] == 1
    tiled, whole = outputs["tiled"], outputs["whole"]
    gap, _ = cKDTree(whole).query(tiled)
    assert (gap <= 1e-9 * np.abs(whole).max()).mean() >= 0.999
    las = laspy.read(src)
    original = np.stack([las.x, las.y, las.z], axis=1)
    moved, _ = cKDTree(original).query(whole)
    assert (moved > 0).mean() > 0.5  # the stage did move points


@settings(max_examples=30, deadline=None)
@given(st.integers(1, 200), st.integers(1, 4), st.sampled_from(["duplicates", "line", "plane", "cluster"]),
       st.integers(0, 2**31 - 1))
def test_degenerate_clouds_come_back_finite(n: int, copies: int, shape: str, seed: int) -> None:
    """Repeated points, lines, exact planes and tight clusters: no warning (the suite turns
    them into errors), finite coordinates, no point moved farther than its cloud spans."""
    rng = np.random.default_rng(seed)
    base = {"duplicates": np.zeros((n, 3)) + rng.normal(size=3),
            "line": np.outer(rng.uniform(size=n), rng.normal(size=3)),
            "plane": np.column_stack([rng.uniform(size=(n, 2)), np.zeros(n)]),
            "cluster": rng.normal(scale=1e-300, size=(n, 3))}[shape]
    xyz = np.repeat(base, copies, axis=0)
    labels = rng.integers(0, 3, len(xyz))
    for out in (smooth(xyz), smooth(xyz, labels=labels)):
        assert np.isfinite(out.xyz).all()
        assert (out.moved <= np.ptp(xyz, axis=0).max() + 1e-300).all()
