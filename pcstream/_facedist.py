"""Exact float64 point-to-triangle-mesh distances, seeded by Open3D's raycasting scene.

Open3D 0.20's ``RaycastingScene.compute_distance`` is float32 and mis-measures long thin
triangles: a point lying on a 1.59 x 0.006 triangle is reported 2.1e-3 from it, the size of
the P2F values the literature reports. So Open3D only proposes a nearest triangle; the
exact float64 distance to it bounds the answer, and every triangle that could be closer
(its bounding sphere reaches within the bound) is measured exactly.
"""
from __future__ import annotations

from itertools import chain

import numpy as np
from scipy.spatial import cKDTree

from pcstream._typing import BoolArray, FloatArray, IntArray
from pcstream.extras import load

__all__ = ["point_triangle_distances", "mesh_distances"]

_CHUNK = 4096  # points per candidate query, bounds the pair arrays


def _dot(u: FloatArray, v: FloatArray) -> FloatArray:
    return np.einsum("ij,ij->i", u, v)


def _segment_distances(p: FloatArray, u: FloatArray, v: FloatArray) -> FloatArray:
    edge = v - u
    length2 = _dot(edge, edge)
    t = np.divide(_dot(p - u, edge), length2, out=np.zeros(len(p)), where=length2 > 0)
    return np.linalg.norm(p - u - np.clip(t, 0, 1)[:, None] * edge, axis=1)


def _normals(a: FloatArray, b: FloatArray, c: FloatArray) -> tuple[FloatArray, FloatArray, BoolArray]:
    """Unnormalised normals ``(K, 3)``, their squared norms, and which triangles have a usable plane.

    A triangle thinner than 1e-10 of its longest edge has no trustworthy plane (its computed
    normal is rounding noise); such triangles are measured by their edges alone.
    """
    normal = np.cross(b - a, c - a)
    norm2 = _dot(normal, normal)
    longest2 = np.max([_dot(b - a, b - a), _dot(c - b, c - b), _dot(a - c, a - c)], axis=0)
    return normal, norm2, norm2 > (1e-10 * longest2) ** 2


def point_triangle_distances(p: FloatArray, a: FloatArray, b: FloatArray, c: FloatArray) -> FloatArray:
    """``(K,) float64``: distance from each ``p[k]`` to triangle ``(a[k], b[k], c[k])``, all ``(K, 3)``.

    The plane distance where the foot of the perpendicular falls inside the triangle, else
    the distance to the nearest edge; (near-)degenerate triangles are measured by their edges.
    """
    normal, norm2, flat = _normals(a, b, c)
    height = _dot(p - a, normal)
    scale = np.divide(height, norm2, out=np.zeros(len(p)), where=flat)
    foot = p - scale[:, None] * normal
    inside = flat.copy()
    for u, v in ((a, b), (b, c), (c, a)):
        inside &= _dot(np.cross(v - u, foot - u), normal) >= 0
    plane = np.divide(np.abs(height), np.sqrt(norm2), out=np.zeros(len(p)), where=inside)
    edges = np.minimum(np.minimum(_segment_distances(p, a, b), _segment_distances(p, b, c)), _segment_distances(p, c, a))
    return np.where(inside, plane, edges)


def _open3d_nearest(points: FloatArray, vertices: FloatArray, faces: IntArray) -> IntArray:
    """``(N,) int64``: the triangle Open3D's float32 scene finds nearest to each point."""
    o3d = load("open3d", "point-to-face distances")
    v32 = np.ascontiguousarray(vertices, dtype=np.float32)
    f32 = np.ascontiguousarray(faces, dtype=np.uint32)
    q32 = np.ascontiguousarray(points, dtype=np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor.from_numpy(v32), o3d.core.Tensor.from_numpy(f32))
    found = scene.compute_closest_points(o3d.core.Tensor.from_numpy(q32))
    return np.asarray(found["primitive_ids"].numpy(), dtype=np.int64)


def _pairs(tree: cKDTree, group: IntArray, rows: IntArray, points: FloatArray,
           radius: FloatArray) -> tuple[IntArray, IntArray]:
    """(row, triangle) pairs whose triangle centre (``tree`` over ``group``) lies within ``radius``."""
    near = tree.query_ball_point(points, radius)
    counts = np.fromiter(map(len, near), dtype=np.int64, count=len(rows))
    faces = np.fromiter(chain.from_iterable(near), dtype=np.int64, count=int(counts.sum()))
    return np.repeat(rows, counts), group[faces]


def mesh_distances(points: FloatArray, vertices: FloatArray, faces: IntArray) -> FloatArray:
    """``(N,) float64`` exact unsigned distance from ``points: (N, 3)`` to the mesh ``(vertices, faces)``.

    Coordinates should be near the origin (the caller shifts them): Open3D rounds to float32.
    """
    if len(points) == 0:
        return np.empty(0)
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    proposed = _open3d_nearest(points, vertices, faces)
    best = point_triangle_distances(points, a[proposed], b[proposed], c[proposed])
    centre = (a + b + c) / 3
    reach = np.max([np.linalg.norm(x - centre, axis=1) for x in (a, b, c)], axis=0)
    normal, norm2, flat = _normals(a, b, c)
    unit = np.divide(normal, np.sqrt(norm2)[:, None], out=np.zeros_like(normal), where=flat[:, None])
    # triangles grouped by size (powers of two), so small ones are not searched with a big one's reach
    top = max(float(reach.max()), np.finfo(np.float64).tiny)
    level = np.floor(np.log2(np.maximum(reach, top * 2.0**-20) / top))
    for group in (np.flatnonzero(level == lv) for lv in np.unique(level)):
        tree, group_reach = cKDTree(centre[group]), reach[group].max()
        for start in range(0, len(points), _CHUNK):
            rows = np.arange(start, min(start + _CHUNK, len(points)))
            point_ix, face_ix = _pairs(tree, group, rows, points[rows], best[rows] * (1 + 1e-9) + group_reach)
            # cheap lower bounds first: the bounding sphere, then the plane
            offset = points[point_ix] - centre[face_ix]
            keep = np.linalg.norm(offset, axis=1) - reach[face_ix] < best[point_ix]
            keep[keep] = np.abs(_dot(offset[keep], unit[face_ix[keep]])) < best[point_ix[keep]]
            point_ix, face_ix = point_ix[keep], face_ix[keep]
            d = point_triangle_distances(points[point_ix], a[face_ix], b[face_ix], c[face_ix])
            np.minimum.at(best, point_ix, d)
    return best
