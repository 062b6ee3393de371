"""k-nearest neighbours, a cache-friendly point order and PCA normals: the first step of TPDn.

Letters: N points, K neighbours. "No neighbour" is index ``-1`` with distance ``inf``.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from pcstream._typing import FloatArray, IntArray, as_points
from pcstream.denoising.blocks import map_blocks

__all__ = ["Neighbours", "Normals", "NormalTerms", "NORMAL_K", "knn", "spatial_order", "offsets", "estimate_normals",
           "normals_from_offsets", "normal_terms", "tangent_basis", "build_tree"]

#: neighbours per PCA normal (the point itself is added, so 17 points per covariance);
#: 16 is PCL's and Open3D's usual order of magnitude and what ``pcl_normal_estimation -k 16`` uses.
NORMAL_K = 16
_BLOCK = 65_536  # rows per parallel block of the normals
_QUERY_BLOCK = 65_536  # query points per parallel block of knn
#: a closed-form eigenvector is used when the cross product it comes from is at least this
#: fraction of λ_max²: its error is then below ~1e-11; other rows go to LAPACK.
_WELL_CONDITIONED = 1e-3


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


class NormalTerms(NamedTuple):
    """Each point's normal against its K neighbours' normals ``n_j``.

    facing: (N, K) float64 |n_i · n_j| (GP3's surface-angle test); along: (N, K) float64
    |offset_ij · n_j|, the height of point i above neighbour j's tangent plane (coordinate
    units). Both 0 for padding.
    """

    facing: FloatArray
    along: FloatArray


def knn(xyz: FloatArray, *, k: int, tree: cKDTree | None = None, workers: int = 1) -> Neighbours:
    """k nearest neighbours of every point of ``xyz``: (N, 3) float64, self excluded.

    Self is removed by index, not by distance, so exact duplicates count as neighbours at
    distance 0. ``tree`` may pass a prebuilt ``cKDTree(xyz)``; ``workers``: query threads.
    Querying points in :func:`spatial_order` is about twice as fast on large clouds.
    """
    xyz = as_points("xyz", xyz)
    if k < 1:
        raise ValueError(f"k: expected a positive neighbour count, got {k}")
    n = len(xyz)
    if n == 0:
        return Neighbours(np.empty((0, k)), np.empty((0, k), dtype=np.int64))
    tree = build_tree(xyz) if tree is None else tree
    dist, idx = np.empty((n, k)), np.empty((n, k), dtype=np.int64)

    def block(rows: slice) -> None:
        d, i = tree.query(xyz[rows], k=k + 1)
        own = np.arange(rows.start, rows.stop)
        if (i[:, 0] == own).all():  # no exact duplicates: self comes first
            d, i = d[:, 1:], i[:, 1:]
        else:
            is_self = i == own[:, None]
            # With more than k duplicates self may be missing from the k + 1 answers: drop the last.
            is_self[~is_self.any(axis=1), -1] = True
            order = np.argsort(is_self, axis=1, kind="stable")[:, :k]
            d, i = np.take_along_axis(d, order, axis=1), np.take_along_axis(i, order, axis=1)
        dist[rows] = d
        idx[rows] = np.where(i < n, i, -1)

    # Blocks of queries on a thread pool rather than the tree's own workers: the results are
    # written into place block by block instead of sliced and copied after one big query.
    map_blocks(block, n, threads=workers, block=_QUERY_BLOCK)
    return Neighbours(dist, idx)


def build_tree(xyz: FloatArray) -> cKDTree:
    """A ``cKDTree`` over ``xyz`` (N, 3) float64, built by sliding midpoints without
    shrinking nodes to their points: about half scipy's default build time, the same exact
    queries."""
    return cKDTree(xyz, balanced_tree=False, compact_nodes=False)


def _spread_bits(v: np.ndarray) -> np.ndarray:
    """Interleave two zero bits after each of the low 21 bits of uint64 ``v``."""
    for shift, mask in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                        (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):
        v = (v | (v << np.uint64(shift))) & np.uint64(mask)
    return v


def spatial_order(xyz: FloatArray) -> IntArray:
    """(N,) int64 permutation of ``xyz`` ((N, 3) float64) along a Z-order (Morton) curve of
    2^21 cells per axis, rows with equal coordinates adjacent (ties in a cell: by x, y, z,
    then index).

    Neighbours are then close in memory, which halves k-d tree queries and gathers on
    large clouds; TPDn's decisions do not depend on point order.
    """
    pts = as_points("xyz", xyz)
    if len(pts) == 0:
        return np.empty(0, dtype=np.int64)
    low = pts.min(axis=0)
    extent = float((pts.max(axis=0) - low).max())
    scale = (2**21 - 1) / extent if extent > 0 else 0.0
    cells = np.minimum((pts - low) * scale, 2**21 - 1).astype(np.uint64)
    code = _spread_bits(cells[:, 0]) | (_spread_bits(cells[:, 1]) << np.uint64(1)) | (
        _spread_bits(cells[:, 2]) << np.uint64(2))
    order = np.argsort(code)  # the unstable sort is 4x faster; ties are ordered below
    sorted_code = code[order]
    tie = np.flatnonzero(sorted_code[1:] == sorted_code[:-1])
    if len(tie):  # whole runs of equal cells, re-sorted by coordinates, then index (they stay in place)
        members = np.unique(np.concatenate([tie, tie + 1]))
        sub = order[members]
        order[members] = sub[np.lexsort((sub, pts[sub, 2], pts[sub, 1], pts[sub, 0], sorted_code[members]))]
    return order


def offsets(xyz: FloatArray, neighbours: Neighbours, *, threads: int = 1) -> FloatArray:
    """(N, K, 3) float64 vectors from each point of ``xyz`` to its neighbours (0 for padding),
    in row blocks on ``threads`` threads."""
    idx = neighbours.idx
    rel = np.empty((*idx.shape, 3))

    def block(rows: slice) -> None:
        np.subtract(xyz[np.maximum(idx[rows], 0)], xyz[rows, None, :], out=rel[rows])
        rel[rows][idx[rows] < 0] = 0.0

    map_blocks(block, len(idx), threads=threads)
    return rel


def normal_terms(rel: FloatArray, normals: FloatArray, neighbours: Neighbours, *, threads: int = 1) -> NormalTerms:
    """:class:`NormalTerms` from (N, K, 3) ``offsets`` to the neighbours, unit (N, 3)
    ``normals`` and the kNN (one gather of the neighbours' normals serves both), in row
    blocks on ``threads`` threads."""
    idx = neighbours.idx
    facing, along = np.empty(idx.shape), np.empty(idx.shape)

    def block(rows: slice) -> None:
        near = normals[np.maximum(idx[rows], 0)]
        near[idx[rows] < 0] = 0.0
        np.abs(np.einsum("nkj,nj->nk", near, normals[rows]), out=facing[rows])
        np.abs(np.einsum("nkj,nkj->nk", rel[rows], near), out=along[rows])

    map_blocks(block, len(idx), threads=threads)
    return NormalTerms(facing, along)


def estimate_normals(xyz: FloatArray, *, neighbours: Neighbours | None = None) -> Normals:
    """PCA normals of ``xyz``: (N, 3) float64, from each point and its ``NORMAL_K`` neighbours
    (``neighbours`` may pass ``knn(xyz, k=NORMAL_K)``; padding is skipped)."""
    xyz = as_points("xyz", xyz)
    nb = knn(xyz, k=NORMAL_K) if neighbours is None else neighbours
    return normals_from_offsets(offsets(xyz, nb), nb.idx >= 0)


def normals_from_offsets(rel: FloatArray, valid: np.ndarray, *, threads: int = 1) -> Normals:
    """PCA normals from (N, K, 3) offsets to each point's neighbours ((N, K) ``valid``; the
    point itself, offset 0, is always a member). Offsets keep the covariance local, so it
    loses no precision far from the origin. ``threads``: blocks of ``_BLOCK`` rows run in
    parallel (numpy releases the GIL in its loops; every row's bits are the same).

    The smallest eigenpair comes in closed form (trigonometric eigenvalues, the eigenvector
    as the best cross product of two rows of C − λ0·I); ill-conditioned rows (near-equal
    eigenvalues, no spread) go to ``np.linalg.eigh``.
    """
    if len(rel) <= _BLOCK:
        return _normals_block(rel, valid)
    parts = map_blocks(lambda rows: _normals_block(rel[rows], valid[rows]), len(rel), threads=threads, block=_BLOCK)
    return Normals(*(np.concatenate(field) for field in zip(*parts)))


def _normals_block(rel: FloatArray, valid: np.ndarray) -> Normals:
    """:func:`normals_from_offsets` of one block of rows."""
    n = len(rel)
    count = (1 + valid.sum(axis=1)).astype(np.float64)
    axes = [np.ascontiguousarray(rel[:, :, i]) for i in range(3)]
    mean = [a.sum(axis=1) / count for a in axes]
    # the six distinct covariance entries a00, a11, a22, a01, a02, a12, each a row dot product
    cov = tuple(np.einsum("nk,nk->n", axes[i], axes[j]) / count - mean[i] * mean[j]
                for i, j in ((0, 0), (1, 1), (2, 2), (0, 1), (0, 2), (1, 2)))
    lam, normals, ok = _smallest_eigenpair(cov)
    if not ok.all():
        bad = np.flatnonzero(~ok)
        a00, a11, a22, a01, a02, a12 = (c[bad] for c in cov)
        full = np.stack([a00, a01, a02, a01, a11, a12, a02, a12, a22], axis=1).reshape(-1, 3, 3)
        eigval, eigvec = np.linalg.eigh(full)
        lam[bad], normals[bad] = eigval[:, 0], eigvec[:, :, 0]
    total = cov[0] + cov[1] + cov[2]
    curvature = np.divide(np.maximum(lam, 0.0), total, out=np.zeros(n), where=total > 0)
    return Normals(np.ascontiguousarray(normals), curvature)


def _smallest_eigenpair(cov: tuple[FloatArray, ...]) -> tuple[FloatArray, FloatArray, np.ndarray]:
    """(N,) smallest eigenvalue, (N, 3) its unit eigenvector and (N,) bool "trustworthy" of
    N symmetric 3×3 matrices given by their six (N,) entries a00, a11, a22, a01, a02, a12.
    The eigenvalue returned is the Rayleigh quotient of the eigenvector (exact to rounding
    even where the trigonometric one is not)."""
    a00, a11, a22, a01, a02, a12 = cov
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * (a01 * a01 + a02 * a02 + a12 * a12)) / 6.0)
    det = b00 * (b11 * b22 - a12 * a12) - a01 * (a01 * b22 - a12 * a02) + a02 * (a01 * a12 - b11 * a02)
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.clip(det / (2.0 * p * p * p), -1.0, 1.0)
    phi = np.arccos(np.where(p > 0, r, 0.0)) / 3.0
    lam = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    m00, m11, m22 = a00 - lam, a11 - lam, a22 - lam
    crosses = np.stack([  # the three cross products of rows of C - lam I
        a01 * a12 - a02 * m11, a02 * a01 - m00 * a12, m00 * m11 - a01 * a01,
        a01 * m22 - a02 * a12, a02 * a02 - m00 * m22, m00 * a12 - a01 * a02,
        m11 * m22 - a12 * a12, a12 * a02 - a01 * m22, a01 * a12 - m11 * a02]).reshape(3, 3, -1)
    norm2 = (crosses * crosses).sum(axis=1)
    best = np.argmax(norm2, axis=0)
    cols = np.arange(len(a00))
    vec = crosses[best, :, cols]
    length = np.sqrt(norm2[best, cols])
    lam_max = q + 2.0 * p * np.cos(phi)
    ok = (p > 0) & (length >= _WELL_CONDITIONED * lam_max * lam_max)
    vec /= np.where(ok, length, 1.0)[:, None]
    x, y, z = vec[:, 0], vec[:, 1], vec[:, 2]
    rayleigh = a00 * x * x + a11 * y * y + a22 * z * z + 2.0 * (a01 * x * y + a02 * x * z + a12 * y * z)
    return rayleigh, vec, ok


def tangent_basis(normals: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Two (N, 3) float64 unit vectors u, v with (u, v, n) orthonormal, for unit ``normals``."""
    helper = np.zeros_like(normals)
    helper[np.arange(len(normals)), np.argmin(np.abs(normals), axis=1)] = 1.0
    u = np.cross(normals, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u, np.cross(normals, u)
