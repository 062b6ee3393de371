"""Classical baselines with Open3D's exact definitions: statistical and radius outlier removal.

Both follow Open3D 0.20 ``PointCloud::RemoveStatisticalOutliers`` / ``RemoveRadiusOutliers``
(cpp/open3d/geometry/PointCloud.cpp), checked point for point against Open3D in the tests:

* SOR: each point's k-NN search *includes the point itself* (distance 0), so the mean is
  over the point and its k − 1 nearest others; the cloud mean and the **sample** standard
  deviation (Bessel, n − 1) of those means, accumulated sequentially; a point is kept iff
  0 < mean < cloud_mean + std_ratio · std (strict, and a point whose k neighbours all
  coincide with it is dropped).
* radius: a point is kept iff at least ``min_points`` OTHER points have a squared
  distance strictly below radius² (coincident copies count, the point itself does not).
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from pcstream._typing import BoolArray, FloatArray, as_points

__all__ = ["sor", "sor_means", "radius_outlier"]


def sor_means(xyz: FloatArray, *, k: int = 20, workers: int = 1) -> FloatArray:
    """(N,) float64 SOR statistic of ``xyz``: (N, 3) float64: the mean distance from each
    point to its k nearest points, itself included (Open3D's accumulation order)."""
    pts = as_points("xyz", xyz)
    if k < 1:
        raise ValueError(f"k: expected at least 1 neighbour, got {k}")
    n = len(pts)
    if n == 0:
        return np.zeros(0)
    found = min(k, n)
    dist, _ = cKDTree(pts).query(pts, k=found, workers=workers)
    dist = np.asarray(dist, dtype=np.float64).reshape(n, found)
    total = np.zeros(n)
    for column in dist.T:  # k columns, summed in neighbour order like std::accumulate
        total += column
    return total / found


def sor(xyz: FloatArray, *, k: int = 20, std_ratio: float = 2.0, workers: int = 1) -> BoolArray:
    """(N,) bool keep mask of ``xyz``: (N, 3) float64, equal to Open3D's
    ``remove_statistical_outlier(nb_neighbors=k, std_ratio=std_ratio)``."""
    if not std_ratio > 0:
        raise ValueError(f"std_ratio: expected a positive ratio, got {std_ratio}")
    mean = sor_means(xyz, k=k, workers=workers)
    valid = mean > 0
    n_valid = int(valid.sum())
    if n_valid < 2:
        return valid
    cloud_mean = np.cumsum(np.where(valid, mean, 0.0))[-1] / n_valid  # cumsum: sequential, as Open3D
    sq_sum = np.cumsum(np.where(valid, (mean - cloud_mean) * (mean - cloud_mean), 0.0))[-1]
    limit = cloud_mean + std_ratio * np.sqrt(sq_sum / (n_valid - 1))
    return valid & (mean < limit)


def radius_outlier(xyz: FloatArray, *, radius: float, min_points: int, workers: int = 1) -> BoolArray:
    """(N,) bool keep mask of ``xyz``: (N, 3) float64, equal to Open3D's
    ``remove_radius_outlier(nb_points=min_points, radius=radius)``."""
    pts = as_points("xyz", xyz)
    if not radius > 0:
        raise ValueError(f"radius: expected a positive search radius, got {radius}")
    if min_points < 1:
        raise ValueError(f"min_points: expected at least 1, got {min_points}")
    if len(pts) == 0:
        return np.zeros(0, dtype=bool)
    tree = cKDTree(pts)
    # A point is kept when its (min_points + 1)-th nearest point, itself the first, lies
    # within the radius. cKDTree's distances and Open3D's test d² < r² can disagree only for
    # a neighbour within 1e-9 of the radius, so only the points whose that neighbour lies
    # in that band are recounted exactly.
    upper, lower = radius * (1 + 1e-9), radius * (1 - 1e-9)
    dist, _ = tree.query(pts, k=[min_points + 1], distance_upper_bound=upper, workers=workers)
    nearest = dist[:, 0]  # inf where fewer than min_points + 1 points lie within ``upper``
    keep = nearest <= lower
    unsure = np.flatnonzero(~keep & (nearest <= upper))
    if len(unsure):
        lists = tree.query_ball_point(pts[unsure], r=upper)
        owner = np.repeat(unsure, [len(c) for c in lists])
        diff = pts[owner] - pts[np.concatenate([np.asarray(c, dtype=np.int64) for c in lists])]
        sq = diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1] + diff[:, 2] * diff[:, 2]
        keep[unsure] = np.bincount(owner[sq < radius * radius], minlength=len(pts))[unsure] > min_points
    return keep
