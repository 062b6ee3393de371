"""Projection of new points onto the input's local MLS surface (PU-Net's ``refine`` step)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcstream import metrics, synth
from pcstream.upsample import upsample
from pcstream.upsample.surface import mls_fit, project_to_surface

MESHES = Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes" / "pugan-test"


def sphere(n: int, seed: int = 0) -> np.ndarray:
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def test_points_above_a_plane_drop_onto_it_keeping_their_tangential_position():
    rng = np.random.default_rng(1)
    xyz = np.column_stack([rng.random((600, 2)), np.zeros(600)])
    spacing = float(np.median(mls_fit(xyz).radius)) * 2
    new = np.column_stack([0.1 + 0.8 * rng.random((300, 2)), rng.uniform(-0.2, 0.2, 300) * spacing])
    out = project_to_surface(xyz, new)
    assert np.abs(out[:, 2]).max() < 1e-9
    np.testing.assert_allclose(out[:, :2], new[:, :2], atol=1e-12)


def test_the_move_is_clipped_to_half_the_local_spacing():
    rng = np.random.default_rng(2)
    xyz = np.column_stack([rng.random((600, 2)), np.zeros(600)])
    new = np.array([[0.5, 0.5, 3.0], [0.3, 0.6, -2.0]])
    out = project_to_surface(xyz, new)
    fit = mls_fit(xyz)
    nearest = np.argmin(np.linalg.norm(xyz[None, :, :2] - new[:, None, :2], axis=2), axis=1)
    np.testing.assert_allclose(np.abs(out[:, 2] - new[:, 2]), fit.radius[nearest], rtol=1e-9)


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
