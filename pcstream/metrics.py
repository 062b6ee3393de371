"""Quality metrics for point clouds, computed as the upsampling/denoising literature does.

Every function takes ``(N, 3) float64`` arrays (P = prediction, G = ground truth) and works
in the units of its inputs; no normalisation happens here (:mod:`pcstream.synth` puts the
benchmark in the unit sphere first). ``d(p, G)`` is the Euclidean distance from ``p`` to
its nearest neighbour in ``G``.

- ``cd``: mean_p d(p, G)^2 + mean_g d(g, P)^2 (squared Chamfer, PU-GAN / pytorch3d form).
- ``cd_l1``: mean_p d(p, G) + mean_g d(g, P).
- ``hd``: max(max_p d(p, G), max_g d(g, P)) (symmetric Hausdorff, unsquared).
- ``emd``: mean Euclidean cost of the optimal bijection between equal-size (sub)sets.
- ``p2f``: unsigned distance of each predicted point to the nearest mesh triangle.
- ``vnnd`` / ``nnd_cv``: variance / coefficient of variation of 1-NN distances within P.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from scipy.spatial.distance import cdist

from pcstream._facedist import mesh_distances
from pcstream._typing import BoolArray, FloatArray, IntArray, as_points
from pcstream.meshio import Mesh, as_mesh

__all__ = ["EmdResult", "P2FResult", "cd", "cd_l1", "hd", "emd", "p2f", "p2f_mean", "p2f_p95",
           "p2f_distances", "nn_distances", "vnnd", "nnd_cv", "outlier_recall", "inlier_retention", "fps"]


class EmdResult(NamedTuple):
    """``value``: mean matched distance; ``subsampled``: whether both sets were cut to ``n`` points."""

    value: float
    subsampled: bool
    n: int


class P2FResult(NamedTuple):
    """``distances: (N,) float64`` point-to-face distances, their ``mean`` and 95th percentile ``p95``."""

    mean: float
    p95: float
    distances: FloatArray


def nn_distances(query: FloatArray, reference: FloatArray) -> FloatArray:
    """``(N,) float64``: distance from each ``query`` point to its nearest ``reference`` point."""
    query = as_points("query", query, allow_empty=False)
    reference = as_points("reference", reference, allow_empty=False)
    distances, _ = cKDTree(reference).query(query, k=1, workers=-1)
    return np.asarray(distances, dtype=np.float64)


def _both_ways(pred: FloatArray, gt: FloatArray) -> tuple[FloatArray, FloatArray]:
    pred = as_points("pred", pred, allow_empty=False)
    gt = as_points("gt", gt, allow_empty=False)
    return nn_distances(pred, gt), nn_distances(gt, pred)


def cd(pred: FloatArray, gt: FloatArray) -> float:
    """Squared Chamfer distance of ``pred: (N, 3)`` and ``gt: (M, 3)``, in squared input units."""
    forward, backward = _both_ways(pred, gt)
    return float(np.mean(forward**2) + np.mean(backward**2))


def cd_l1(pred: FloatArray, gt: FloatArray) -> float:
    """Unsquared Chamfer distance of ``pred: (N, 3)`` and ``gt: (M, 3)``, in input units."""
    forward, backward = _both_ways(pred, gt)
    return float(np.mean(forward) + np.mean(backward))


def hd(pred: FloatArray, gt: FloatArray) -> float:
    """Symmetric Hausdorff distance of ``pred: (N, 3)`` and ``gt: (M, 3)``, in input units."""
    forward, backward = _both_ways(pred, gt)
    return float(max(forward.max(), backward.max()))


def emd(pred: FloatArray, gt: FloatArray, *, max_points: int = 2048, seed: int = 0) -> EmdResult:
    """Earth mover's distance: mean Euclidean cost of the optimal bijection (exact, Hungarian).

    ``pred: (N, 3)``, ``gt: (M, 3)``. If ``N != M`` or either exceeds ``max_points``, both
    are subsampled without replacement (``seed``) to ``min(N, M, max_points)`` points.
    Cost grows as n^3: about 1 s at 2048 points on one core.
    """
    pred = as_points("pred", pred, allow_empty=False)
    gt = as_points("gt", gt, allow_empty=False)
    if max_points < 1:
        raise ValueError(f"max_points: expected a positive integer, got {max_points}")
    n = min(len(pred), len(gt), max_points)
    subsampled = not len(pred) == len(gt) == n
    if subsampled:
        rng = np.random.default_rng(seed)
        pred = pred[np.sort(rng.choice(len(pred), n, replace=False))]
        gt = gt[np.sort(rng.choice(len(gt), n, replace=False))]
    cost = cdist(pred, gt)
    rows, cols = linear_sum_assignment(cost)
    return EmdResult(float(cost[rows, cols].mean()), subsampled, n)


def p2f_distances(pred: FloatArray, mesh: Mesh) -> FloatArray:
    """``(N,) float64``: unsigned distance from each ``pred`` point to the nearest face of ``mesh``.

    Exact in float64: Open3D's float32 raycasting scene proposes the nearest triangle, then
    every triangle that could be nearer is measured exactly (see :mod:`pcstream._facedist`).
    Points and mesh are first shifted by one float64 origin (the mesh's bounding-box
    centre), so far-from-origin data (UTM metres) keeps its precision.
    """
    pred = as_points("pred", pred)
    mesh = as_mesh("mesh", mesh)
    origin = (mesh.vertices.min(axis=0) + mesh.vertices.max(axis=0)) / 2
    return mesh_distances(pred - origin, mesh.vertices - origin, mesh.faces)


def p2f(pred: FloatArray, mesh: Mesh) -> P2FResult:
    """Point-to-face distances of ``pred: (N, 3)`` to ``mesh``, with their mean and 95th percentile."""
    distances = p2f_distances(as_points("pred", pred, allow_empty=False), mesh)
    return P2FResult(float(distances.mean()), float(np.percentile(distances, 95)), distances)


def p2f_mean(pred: FloatArray, mesh: Mesh) -> float:
    """Mean point-to-face distance of ``pred: (N, 3)`` to ``mesh``, in mesh units."""
    return p2f(pred, mesh).mean


def p2f_p95(pred: FloatArray, mesh: Mesh) -> float:
    """95th percentile of the point-to-face distances of ``pred: (N, 3)`` to ``mesh``."""
    return p2f(pred, mesh).p95


def _self_nn(points: FloatArray) -> FloatArray:
    points = as_points("points", points)
    if len(points) < 2:
        raise ValueError(f"points: expected at least 2 points, got {len(points)}")
    distances, _ = cKDTree(points).query(points, k=2, workers=-1)
    return np.asarray(distances[:, 1], dtype=np.float64)


def vnnd(points: FloatArray) -> float:
    """Variance of each point's distance to its nearest other point, ``points: (N, 3)``, N >= 2."""
    return float(np.var(_self_nn(points)))


def nnd_cv(points: FloatArray) -> float:
    """Std / mean of the 1-NN distances of ``points: (N, 3)``: density-free spacing regularity.

    ``nan`` when the mean is 0 (every point has an exact duplicate).
    """
    distances = _self_nn(points)
    mean = distances.mean()
    return float(distances.std() / mean) if mean > 0 else float("nan")


def _labels(removed: BoolArray, is_outlier: BoolArray) -> tuple[BoolArray, BoolArray]:
    removed_arr, outlier_arr = np.asarray(removed), np.asarray(is_outlier)
    for name, arr in (("removed", removed_arr), ("is_outlier", outlier_arr)):
        if arr.ndim != 1 or arr.dtype != np.bool_:
            raise ValueError(f"{name}: expected an (N,) bool array, got {arr.dtype} {arr.shape}")
    if removed_arr.shape != outlier_arr.shape:
        raise ValueError(f"removed: {removed_arr.shape} does not match is_outlier {outlier_arr.shape}")
    return removed_arr, outlier_arr


def outlier_recall(removed: BoolArray, is_outlier: BoolArray) -> float:
    """Fraction of true outliers that were removed; ``nan`` when there is no outlier."""
    removed, is_outlier = _labels(removed, is_outlier)
    return float(removed[is_outlier].mean()) if is_outlier.any() else float("nan")


def inlier_retention(removed: BoolArray, is_outlier: BoolArray) -> float:
    """Fraction of inliers that were kept; ``nan`` when every point is an outlier."""
    removed, is_outlier = _labels(removed, is_outlier)
    return float((~removed[~is_outlier]).mean()) if (~is_outlier).any() else float("nan")


def fps(points: FloatArray, m: int, *, seed: int = 0) -> IntArray:
    """Farthest point sampling: ``(m,) int64`` indices into ``points: (N, 3)``, ``m <= N``.

    Starts from a point drawn with ``seed``; each next index is the point farthest from
    those chosen (ties: lowest index). O(N * m) time, O(N) memory.
    """
    points = as_points("points", points)
    if not 0 <= m <= len(points):
        raise ValueError(f"m: expected 0 <= m <= {len(points)}, got {m}")
    chosen = np.empty(m, dtype=np.int64)
    if m == 0:
        return chosen
    chosen[0] = np.random.default_rng(seed).integers(len(points))
    nearest = np.full(len(points), np.inf)
    for i in range(1, m):
        step = points - points[chosen[i - 1]]
        np.minimum(nearest, np.einsum("ij,ij->i", step, step), out=nearest)
        chosen[i] = np.argmax(nearest)
    return chosen
