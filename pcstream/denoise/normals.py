"""k-nearest neighbours and PCA normals: the first step of TPDn.

Letters: N points, K neighbours. "No neighbour" is index ``-1`` with distance ``inf``.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from pcstream._typing import FloatArray, IntArray, as_points

__all__ = ["Neighbours", "Normals", "NORMAL_K", "knn", "estimate_normals", "tangent_basis"]

#: neighbours per PCA normal (the point itself is added, so 17 points per covariance);
#: 16 is PCL's and Open3D's usual order of magnitude and what ``pcl_normal_estimation -k 16`` uses.
NORMAL_K = 16


class Neighbours(NamedTuple):
    """k nearest neighbours of every point, the point itself excluded.

    dist: (N, K) float64 ascending Euclidean distances, ``inf`` where fewer than K exist.
    idx: (N, K) int64 neighbour indices, ``-1`` where fewer than K exist.
    """

    dist: FloatArray
    idx: IntArray


class Normals(NamedTuple):
    """Unoriented PCA normals.

    normals: (N, 3) float64 unit vectors (eigenvector of the smallest eigenvalue).
    curvature: (N,) float64 surface variation λ0 / (λ0 + λ1 + λ2) in [0, 1/3]; 0 where the
        neighbourhood has no spread at all.
    """

    normals: FloatArray
    curvature: FloatArray


def knn(xyz: FloatArray, *, k: int, tree: cKDTree | None = None, workers: int = 1) -> Neighbours:
    """k nearest neighbours of every point of ``xyz``: (N, 3) float64, self excluded.

    Self is removed by index, not by distance, so exact duplicates count as neighbours at
    distance 0. ``tree`` may pass a prebuilt ``cKDTree(xyz)``; ``workers``: query threads.
    """
    xyz = as_points("xyz", xyz)
    if k < 1:
        raise ValueError(f"k: expected a positive neighbour count, got {k}")
    n = len(xyz)
    if n == 0:
        return Neighbours(np.empty((0, k)), np.empty((0, k), dtype=np.int64))
    tree = cKDTree(xyz) if tree is None else tree
    dist, idx = tree.query(xyz, k=k + 1, workers=workers)
    dist = np.asarray(dist, dtype=np.float64).reshape(n, k + 1)
    idx = np.asarray(idx, dtype=np.int64).reshape(n, k + 1)
    is_self = idx == np.arange(n)[:, None]
    # With more than k duplicates self may be missing from the k + 1 answers: drop the last.
    is_self[~is_self.any(axis=1), -1] = True
    order = np.argsort(is_self, axis=1, kind="stable")[:, :k]
    dist = np.take_along_axis(dist, order, axis=1)
    idx = np.take_along_axis(idx, order, axis=1)
    idx[idx >= n] = -1
    return Neighbours(dist, idx)


def estimate_normals(xyz: FloatArray, *, neighbours: Neighbours | None = None) -> Normals:
    """PCA normals of ``xyz``: (N, 3) float64, from each point and its ``NORMAL_K`` neighbours.

    The covariance of the point and its neighbours (padding skipped) is decomposed for all
    points at once with ``np.linalg.eigh`` on an (N, 3, 3) stack.
    """
    xyz = as_points("xyz", xyz)
    nb = knn(xyz, k=NORMAL_K) if neighbours is None else neighbours
    valid = np.concatenate([np.ones((len(xyz), 1), dtype=bool), nb.idx >= 0], axis=1)
    members = np.concatenate([np.arange(len(xyz))[:, None], np.maximum(nb.idx, 0)], axis=1)
    pts = xyz[members] * valid[..., None]
    count = valid.sum(axis=1)[:, None]
    centred = (pts - pts.sum(axis=1, keepdims=True) / count[..., None]) * valid[..., None]
    cov = np.einsum("nki,nkj->nij", centred, centred) / count[..., None]
    eigval, eigvec = np.linalg.eigh(cov)
    total = eigval.sum(axis=1)
    curvature = np.divide(np.maximum(eigval[:, 0], 0.0), total, out=np.zeros(len(xyz)), where=total > 0)
    return Normals(np.ascontiguousarray(eigvec[:, :, 0]), curvature)


def tangent_basis(normals: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Two (N, 3) float64 unit vectors u, v with (u, v, n) orthonormal, for unit ``normals``."""
    helper = np.zeros_like(normals)
    helper[np.arange(len(normals)), np.argmin(np.abs(normals), axis=1)] = 1.0
    u = np.cross(normals, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(normals, u)
