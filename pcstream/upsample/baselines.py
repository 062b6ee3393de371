"""Model-free upsampling baselines: naive segment interpolation and MLS surface sampling.

Both take ``xyz: (N, 3) float64`` (any units) and return ``(count, 3) float64``: the N
inputs unchanged, then ``count − N`` new points, like :func:`pcstream.upsample.upsample`.
New point j is made from input ``j mod N`` (round-robin, so every input spawns the same
number ±1). Seeded, deterministic. They are the reference rows of
``benchmarks/upsample_quality.py``.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from pcstream._typing import FloatArray, as_points

__all__ = ["LocalFit", "naive_interpolate", "mls_fit", "mls_upsample"]


class LocalFit(NamedTuple):
    """Per-point MLS frames: tangents ``t1, t2`` and ``normal: (N, 3)`` orthonormal;
    ``coeffs: (N, 6)`` of the height h(u, v) = c0 + c1·u + c2·v + c3·u² + c4·u·v + c5·v²
    above the point along its normal; ``radius: (N,)`` the sampling-disk radius."""

    t1: FloatArray
    t2: FloatArray
    normal: FloatArray
    coeffs: FloatArray
    radius: FloatArray


def _check(xyz: object, count: int, k: int, low_k: int) -> FloatArray:
    xyz = as_points("xyz", xyz)
    if len(xyz) <= low_k:
        raise ValueError(f"xyz: expected more than {low_k} points, got {len(xyz)}")
    if not low_k <= k < len(xyz):
        raise ValueError(f"k: expected {low_k} ≤ k < {len(xyz)}, got {k}")
    if count < len(xyz):
        raise ValueError(f"count: expected ≥ the {len(xyz)} input points, got {count}")
    return xyz


def naive_interpolate(xyz: FloatArray, count: int, *, k: int = 6, seed: int = 0) -> FloatArray:
    """xyz: (N, 3) float64 → (count, 3) float64: inputs, then points on segments to neighbours.

    New point j lies at t·p + (1 − t)·q with p = xyz[j mod N], q one of p's ``k`` nearest
    other points drawn uniformly, t ~ U(0, 1). On a curved surface these points sit on
    chords, inside it.
    """
    xyz = _check(xyz, count, k, 1)
    _, idx = cKDTree(xyz).query(xyz, k=k + 1)
    rng = np.random.default_rng(seed)
    src = np.arange(count - len(xyz)) % len(xyz)
    nbr = idx[src, 1 + rng.integers(k, size=len(src))]
    t = rng.random((len(src), 1))
    return np.concatenate([xyz, t * xyz[src] + (1 - t) * xyz[nbr]])


def _design(u: FloatArray, v: FloatArray) -> FloatArray:
    return np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], axis=-1)


def mls_fit(xyz: FloatArray, *, k: int = 16) -> LocalFit:
    """xyz: (N, 3) float64 → :class:`LocalFit`: a weighted quadric over each point's k-NN.

    Gaussian weights exp(−d²/h²) with h = 0.75 s, s the local spacing (mean distance to
    the 6 nearest other points): a wider h (s, or the k-th neighbour's distance) rounds
    sharp edges; on camel, fandisk and chair at 2 048 points it raised the P2F of the new
    points by 5–45 %, resp. ×1.4–2.6. The frame is the weighted PCA of the neighbourhood
    (normal: least-variance axis); the height is fitted by weighted least squares (a 1e-12
    relative ridge keeps flat or degenerate neighbourhoods solvable). Sampling radius: s/2,
    about a Voronoi cell's radius at the input's density.
    """
    xyz = _check(xyz, len(xyz), k, 6)
    dist, idx = cKDTree(xyz).query(xyz, k=k + 1)
    rel = xyz[idx] - xyz[:, None]
    spacing = dist[:, 1:7].mean(1)
    w = np.exp(-(dist / np.maximum(0.75 * spacing, np.finfo(np.float64).tiny)[:, None]) ** 2)
    centred = rel - np.einsum("nk,nkd->nd", w, rel)[:, None] / w.sum(1)[:, None, None]
    _, vecs = np.linalg.eigh(np.einsum("nk,nki,nkj->nij", w, centred, centred))
    t1, t2, normal = vecs[:, :, 2], vecs[:, :, 1], vecs[:, :, 0]
    a = _design(np.einsum("nkd,nd->nk", rel, t1), np.einsum("nkd,nd->nk", rel, t2))
    lhs = np.einsum("nk,nki,nkj->nij", w, a, a)
    lhs += 1e-12 * np.trace(lhs, axis1=1, axis2=2)[:, None, None] * np.eye(6)
    rhs = np.einsum("nk,nki,nk->ni", w, a, np.einsum("nkd,nd->nk", rel, normal))
    coeffs = np.linalg.solve(lhs, rhs[..., None])[..., 0]
    return LocalFit(t1, t2, normal, coeffs, 0.5 * spacing)


def mls_upsample(xyz: FloatArray, count: int, *, k: int = 16, seed: int = 0) -> FloatArray:
    """xyz: (N, 3) float64 → (count, 3) float64: inputs, then samples of local MLS quadrics.

    New point j: (u, v) uniform in the disk of :func:`mls_fit`'s radius around p =
    xyz[j mod N], lifted onto p's quadric: p + u·t1 + v·t2 + h(u, v)·normal (PCL's
    ``SAMPLE_LOCAL_PLANE`` upsampling idea, with random instead of grid samples).
    """
    xyz = _check(xyz, count, k, 6)
    fit = mls_fit(xyz, k=k)
    rng = np.random.default_rng(seed)
    src = np.arange(count - len(xyz)) % len(xyz)
    r = fit.radius[src] * np.sqrt(rng.random(len(src)))
    angle = 2 * np.pi * rng.random(len(src))
    u, v = r * np.cos(angle), r * np.sin(angle)
    h = np.einsum("ni,ni->n", _design(u, v), fit.coeffs[src])
    new = xyz[src] + u[:, None] * fit.t1[src] + v[:, None] * fit.t2[src] + h[:, None] * fit.normal[src]
    return np.concatenate([xyz, new])
