"""Model-free upsampling baselines: naive segment interpolation and MLS surface sampling.

Both take ``xyz: (N, 3) float64`` (any units) and return ``(count, 3) float64``: the N
inputs unchanged, then ``count − N`` new points, like :func:`pcstream.upsampling.upsample`.
New point j is made from input ``j mod N`` (round-robin, so every input spawns the same
number ±1). Seeded, deterministic. They are the reference rows of
``benchmarks/upsample_quality.py``.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from pcstream._typing import FloatArray, as_points
from pcstream.upsampling.surface import height, mls_fit

__all__ = ["naive_interpolate", "mls_upsample"]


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
    h = height(fit, src, u, v)
    new = xyz[src] + u[:, None] * fit.t1[src] + v[:, None] * fit.t2[src] + h[:, None] * fit.normal[src]
    return np.concatenate([xyz, new])
