"""TPDn's geometric features: normal variation on the triangulation, and patch size.

Letters: N points, T triangles, E adjacent triangle pairs, K neighbours.

Per triangle t:

* ``dihedral``: the mean, over the triangles sharing an edge with t, of the angle between
  the two face normals, folded to [0°, 90°] because GP3-style normals are unoriented (the
  mean, not the max, so one noisy neighbour does not flag a clean triangle); 90° for a
  triangle with no neighbour across any edge;
* ``area`` (coordinate units²).

Per point:

* ``angle``: the median ``dihedral`` of its incident triangles (a median, so one large
  triangle hung from an outlier does not move its surface neighbours); a point in no
  triangle is a strong noise candidate and gets 90°;
* ``size``: the normalised patch size on a log scale, log2((r / s)²) with r the point's
  umbrella radius, the mean distance to its ``UMBRELLA`` nearest neighbours (the six
  around a point of a regular triangulation), and s the reference spacing of the whole
  dataset, never of the point's own neighbourhood: a point off the surface among other
  outliers has a large r, but so do its neighbours. On a surface's boundary (a roof's
  edge, a scan's border) the neighbours cover only part of the circle, so r spans a half
  disc and is √2 too long: the size adds ω · log2(clip(c, 1/2, 1)), c the point's angular
  coverage (the sum of its triangles' corner angles over 2π) and ω its in-surface
  weight (see ``in_surface``): a point on its neighbours' tangent planes with a half-open
  fan is a boundary point, while a point off the surface (ω = 0) keeps its raw size;
* ``contrast``: ``angle`` minus the median ``angle`` of the point's K nearest neighbours:
  how far its normal variation stands out from its surroundings' (near 0 inside uniformly
  rough structure such as vegetation, large for a point hung off a smooth surface);
* ``elevation``: sin of the median angle at which the point is seen above its neighbours'
  tangent planes: ~0 on a smooth surface and also ON a sharp crease (the point lies in both
  planes), large for a point off the surface. Its in-surface weight
  ω = clip(1 − elevation / sin 45°, 0, 1) (GP3's surface angle) protects edges (see
  ``tpdn``) and boundaries (above).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from pcstream._typing import FloatArray, IntArray
from pcstream.denoising.blocks import map_blocks
from pcstream.denoising.normals import Neighbours, NormalTerms, normal_terms, offsets
from pcstream.denoising.triangulate import corner_cosines

__all__ = ["UMBRELLA", "TriangleFeatures", "PointFeatures", "triangle_features", "point_features",
           "per_point_median", "coverage", "in_surface"]

UMBRELLA = 6
_SIN_SURFACE = np.sin(np.radians(45.0))


class TriangleFeatures(NamedTuple):
    """normals: (T, 3) unit face normals; area: (T,); dihedral: (T,) degrees in [0, 90]."""

    normals: FloatArray
    area: FloatArray
    dihedral: FloatArray


class PointFeatures(NamedTuple):
    """angle: (N,) degrees in [0, 90]; size: (N,) log2 (umbrella radius / spacing)²;
    elevation: (N,) in [0, 1]; triangles: (N,) int64 incident triangle count (0: isolated);
    contrast: (N,) degrees in [-90, 90], angle minus the median angle of its K neighbours."""

    angle: FloatArray
    size: FloatArray
    elevation: FloatArray
    triangles: IntArray
    contrast: FloatArray


def triangle_features(xyz: FloatArray, triangles: IntArray, adjacency: IntArray) -> TriangleFeatures:
    """Features of (T, 3) ``triangles`` over ``xyz``: (N, 3) float64, with (E, 2)
    ``adjacency`` (pairs of triangle rows sharing an edge)."""
    p = xyz[triangles]
    cross = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    norm = np.linalg.norm(cross, axis=1)
    normals = cross / np.where(norm > 0, norm, 1.0)[:, None]
    cos = np.abs(np.einsum("ej,ej->e", normals[adjacency[:, 0]], normals[adjacency[:, 1]]))
    angle = np.degrees(np.arccos(np.clip(cos, 0.0, 1.0)))
    total = np.bincount(adjacency.ravel(), weights=np.repeat(angle, 2), minlength=len(triangles))
    count = np.bincount(adjacency.ravel(), minlength=len(triangles))
    dihedral = np.where(count > 0, total / np.maximum(count, 1), 90.0)
    return TriangleFeatures(normals, 0.5 * norm, dihedral)


def per_point_median(n_points: int, triangles: IntArray, values: FloatArray, *, empty: float) -> FloatArray:
    """(N,) median of per-triangle ``values`` ((T,)) over each point's incident triangles
    ((T, 3) ``triangles``); ``empty`` where a point has none."""
    owner = triangles.ravel()
    _, rank = np.unique(values, return_inverse=True)  # equal values, equal rank
    rank = rank.reshape(-1)
    # one integer sort by (owner, value rank) instead of a two-key lexsort
    order = np.argsort(owner * (int(rank.max(initial=0)) + 1) + np.repeat(rank, 3))
    vals = np.repeat(values, 3)[order]
    count = np.bincount(owner, minlength=n_points)
    start = np.cumsum(count) - count
    has = count > 0
    out = np.full(n_points, empty, dtype=np.float64)
    out[has] = 0.5 * (vals[(start + (count - 1) // 2)[has]] + vals[(start + count // 2)[has]])
    return out


def coverage(n_points: int, triangles: IntArray, cosines: FloatArray) -> FloatArray:
    """(N,) float64 angular coverage of each point: the sum of the interior angles at it of
    its incident (T, 3) ``triangles`` (corner cosines (T, 3) ``cosines``), over 2π; 1 inside
    a closed fan, about 1/2 on a straight boundary, 0 for a point in no triangle."""
    angles = np.arccos(np.clip(cosines, -1.0, 1.0)).ravel()
    return np.bincount(triangles.ravel(), weights=angles, minlength=n_points) / (2.0 * np.pi)


def in_surface(elevation: FloatArray) -> FloatArray:
    """(N,) float64 weight ω = clip(1 − elevation / sin 45°, 0, 1): 1 for a point on its
    neighbours' tangent planes, 0 for one seen above them at GP3's 45° surface angle or more."""
    return np.clip(1.0 - elevation / _SIN_SURFACE, 0.0, 1.0)


def point_features(xyz: FloatArray, normals: FloatArray, neighbours: Neighbours, triangles: IntArray,
                   features: TriangleFeatures, *, spacing: float | FloatArray, terms: NormalTerms | None = None,
                   cosines: FloatArray | None = None, threads: int = 1) -> PointFeatures:
    """Per-point features of ``xyz``: (N, 3) float64 with unit ``normals`` (N, 3), its kNN
    (at least ``UMBRELLA`` columns), the triangulation's (T, 3) ``triangles`` and the
    dataset's reference ``spacing`` s (coordinate units; size = log2((r / s)²); a scalar, or
    (N,) each point's expected spacing, e.g. for a sensor frame). ``terms``
    may pass ``normal_terms(offsets(xyz, neighbours), normals, neighbours)`` and ``cosines``
    the triangles' ``corner_cosines`` when already at hand; ``threads`` for the row passes."""
    n = len(xyz)
    valid = neighbours.idx >= 0
    first = valid[:, :UMBRELLA]
    count = first.sum(axis=1)
    total = np.where(first, neighbours.dist[:, :UMBRELLA], 0.0).sum(axis=1)
    radius = np.where(count > 0, total / np.maximum(count, 1), np.inf)
    with np.errstate(divide="ignore"):
        size = 2.0 * np.log2(radius / spacing)
    along = (normal_terms(offsets(xyz, neighbours, threads=threads), normals, neighbours, threads=threads)
             if terms is None else terms).along
    elevation = np.concatenate(map_blocks(lambda rows: _elevation(along[rows], neighbours.dist[rows], valid[rows]),
                                          n, threads=threads)) if n else np.empty(0)
    cosines = corner_cosines(xyz, triangles, threads=threads) if cosines is None else cosines
    size += in_surface(elevation) * np.log2(np.clip(coverage(n, triangles, cosines), 0.5, 1.0))
    angle = per_point_median(n, triangles, features.dihedral, empty=90.0)
    surround = np.concatenate(map_blocks(
        lambda rows: _row_median(angle[np.maximum(neighbours.idx[rows], 0)], valid[rows]), n,
        threads=threads)) if n else np.empty(0)
    return PointFeatures(angle, size, elevation, np.bincount(triangles.ravel(), minlength=n), angle - surround)


def _elevation(along: FloatArray, length: FloatArray, valid: np.ndarray) -> FloatArray:
    """(B,) median over each row's neighbours of height above their tangent plane over
    distance, from (B, K) ``along``, neighbour distances ``length`` and ``valid``."""
    used = valid & (length > 0)
    return _row_median(np.divide(along, length, out=np.zeros_like(along), where=used), used)


def _row_median(values: FloatArray, valid: np.ndarray) -> FloatArray:
    """(N,) median of each row's valid entries of (N, K) ``values``; 0 for an empty row."""
    if len(values) == 0:
        return np.empty(0)
    count = valid.sum(axis=1)
    ordered = np.sort(np.where(valid, values, np.inf), axis=1)
    lo = np.take_along_axis(ordered, np.maximum((count - 1) // 2, 0)[:, None], axis=1)[:, 0]
    hi = np.take_along_axis(ordered, np.minimum(count // 2, values.shape[1] - 1)[:, None], axis=1)[:, 0]
    return np.where(count > 0, 0.5 * (lo + hi), 0.0)
