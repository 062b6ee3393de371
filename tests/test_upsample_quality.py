"""The model-free upsampling baselines (naive segments, MLS quadrics) against plain-loop twins."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcstream.upsampling.baselines import mls_upsample, naive_interpolate
from pcstream.upsampling.surface import mls_fit


def sphere(n: int, seed: int = 0) -> np.ndarray:
    p = np.random.default_rng(seed).normal(size=(n, 3))
    return p / np.linalg.norm(p, axis=1, keepdims=True)


def knn_naive(xyz: np.ndarray, i: int, k: int) -> tuple[np.ndarray, np.ndarray]:
    d = np.linalg.norm(xyz - xyz[i], axis=1)
    order = np.argsort(d, kind="stable")[:k + 1]
    return d[order], order


def naive_interpolate_loop(xyz: np.ndarray, count: int, k: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n_new = count - len(xyz)
    pick, t = rng.integers(k, size=n_new), rng.random((n_new, 1))
    out = [p for p in xyz]
    for j in range(n_new):
        i = j % len(xyz)
        q = xyz[knn_naive(xyz, i, k)[1][1 + pick[j]]]
        out.append(t[j, 0] * xyz[i] + (1 - t[j, 0]) * q)
    return np.array(out)


def mls_fit_loop(xyz: np.ndarray, k: int) -> list[tuple[np.ndarray, ...]]:
    """Per point: (t1, t2, normal, coeffs, radius) by weighted PCA and the ridged normal equations."""
    fits = []
    for i in range(len(xyz)):
        d, idx = knn_naive(xyz, i, k)
        s = d[1:7].mean()
        w = np.exp(-(d / (0.75 * s)) ** 2)
        rel = xyz[idx] - xyz[i]
        c = (w[:, None] * rel).sum(0) / w.sum()
        cov = sum(wj * np.outer(r - c, r - c) for wj, r in zip(w, rel))
        vecs = np.linalg.eigh(cov)[1]
        t1, t2, n = vecs[:, 2], vecs[:, 1], vecs[:, 0]
        u, v, h = rel @ t1, rel @ t2, rel @ n
        a = np.column_stack([np.ones_like(u), u, v, u * u, u * v, v * v])
        lhs = a.T @ (w[:, None] * a)
        coeffs = np.linalg.solve(lhs + 1e-12 * np.trace(lhs) * np.eye(6), a.T @ (w * h))
        fits.append((t1, t2, n, coeffs, 0.5 * s))
    return fits


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(2, 40), extra=st.integers(0, 90), k=st.integers(1, 6))
def test_naive_interpolate_matches_its_loop_twin(seed, n, extra, k):
    xyz = np.random.default_rng(seed).uniform(-1, 1, (n, 3))
    k = min(k, n - 1)
    out = naive_interpolate(xyz, n + extra, k=k, seed=seed)
    np.testing.assert_allclose(out, naive_interpolate_loop(xyz, n + extra, k, seed), rtol=0, atol=1e-12)
    assert np.array_equal(out[:n], xyz)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_mls_fit_matches_its_loop_twin(seed):
    rng = np.random.default_rng(seed)
    uv = rng.uniform(-1, 1, (150, 2))
    xyz = np.column_stack([uv, 0.3 * uv[:, 0] ** 2 - 0.2 * uv[:, 0] * uv[:, 1] + 0.01 * rng.normal(size=150)])
    fit = mls_fit(xyz, k=12)
    for i, (t1, t2, n, coeffs, radius) in enumerate(mls_fit_loop(xyz, 12)):
        # eigenvectors are defined up to sign: flip the twin's frame (and its coefficients) to match
        s1, s2, sn = (np.sign(a @ b) for a, b in ((t1, fit.t1[i]), (t2, fit.t2[i]), (n, fit.normal[i])))
        flipped = sn * coeffs * np.array([1, s1, s2, 1, s1 * s2, 1])
        np.testing.assert_allclose([s1 * t1, s2 * t2, sn * n], [fit.t1[i], fit.t2[i], fit.normal[i]], atol=1e-8)
        np.testing.assert_allclose(flipped, fit.coeffs[i], rtol=1e-6, atol=1e-8)
        assert radius == pytest.approx(fit.radius[i], rel=1e-12)


def test_mls_samples_lie_on_their_quadric_within_the_disk():
    xyz = sphere(800, 3)
    out = mls_upsample(xyz, 3000, seed=4)
    fit = mls_fit(xyz)
    src = np.arange(2200) % 800
    rel = out[800:] - xyz[src]
    u, v, h = (np.einsum("nd,nd->n", rel, f[src]) for f in (fit.t1, fit.t2, fit.normal))
    assert np.all(u**2 + v**2 <= fit.radius[src] ** 2 * (1 + 1e-9))
    quad = np.einsum("ni,ni->n", np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], 1), fit.coeffs[src])
    np.testing.assert_allclose(h, quad, atol=1e-12)


def test_mls_stays_on_a_sphere_where_chords_cut_inside():
    xyz = sphere(2048, 5)
    mls_err = np.abs(np.linalg.norm(mls_upsample(xyz, 8192)[2048:], axis=1) - 1)
    naive_r = np.linalg.norm(naive_interpolate(xyz, 8192)[2048:], axis=1)
    assert mls_err.max() < 2e-4
    assert np.all(naive_r <= 1 + 1e-12) and (1 - naive_r).mean() > 10 * mls_err.mean()


def test_a_plane_stays_a_plane_and_counts_are_exact():
    xyz = np.column_stack([np.random.default_rng(6).random((500, 2)), np.zeros(500)])
    for fn in (mls_upsample, naive_interpolate):
        out = fn(xyz, 1733)
        assert out.shape == (1733, 3) and np.abs(out[:, 2]).max() < 1e-12
        assert np.array_equal(out[:500], xyz)


@pytest.mark.parametrize("fn", [naive_interpolate, mls_upsample])
@pytest.mark.parametrize("args,kwargs,name", [((np.zeros((5, 2)), 10), {}, "xyz"), ((sphere(1), 10), {}, "xyz"),
                                              ((sphere(100), 50), {}, "count"), ((sphere(100), 200), {"k": 100}, "k"),
                                              ((sphere(100), 200), {"k": 0}, "k")])
def test_bad_arguments_name_themselves(fn, args, kwargs, name):
    with pytest.raises(ValueError, match=name):
        fn(*args, **kwargs)
