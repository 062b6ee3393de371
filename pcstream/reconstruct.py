"""Surface reconstruction: a watertight-ish triangle mesh from a point cloud (Poisson, Open3D).

The paper's section 5.2 meshes its upsampled clouds with screened Poisson reconstruction
(Kazhdan & Hoppe 2013). Here: normals from each point's 30 nearest points (PCA), oriented
consistently over the cloud (Open3D's tangent-plane propagation over a 16-NN graph, then
flipped so that most point away from the centroid, which suits closed objects and scans seen
from outside), Poisson at octree ``depth`` (default 9), and the vertices whose Poisson
density (how many input points supported them) is in the lowest ``trim`` fraction removed:
Poisson closes every surface, and far from the samples it invents membranes.

In memory, one cloud: Poisson needs the whole surface at once (the engine's tiles would
leave seams). A few million points at depth 9–10 fit in a few GiB.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from pcstream._typing import FloatArray, as_points
from pcstream.errors import InputError
from pcstream.extras import require
from pcstream.meshio import Mesh

__all__ = ["poisson_mesh", "Reconstruction", "MIN_POINTS", "NORMAL_NEIGHBOURS"]

MIN_POINTS = 100  # fewer: no surface worth an octree
NORMAL_NEIGHBOURS = 30
ORIENT_NEIGHBOURS = 16
FLAT = 1e-6  # a cloud whose thinnest extent is below this fraction of its largest is planar


class Reconstruction(NamedTuple):
    """mesh: the trimmed :class:`Mesh`; density: (V,) float64 Poisson density per kept vertex;
    trimmed: vertices removed by the density trim."""

    mesh: Mesh
    density: FloatArray
    trimmed: int


def _check(xyz: FloatArray, depth: int, trim: float, name: str) -> FloatArray:
    xyz = as_points("xyz", xyz)
    if not isinstance(depth, (int, np.integer)) or not 4 <= depth <= 12:
        raise InputError(f"{name}: --depth: expected a whole number from 4 to 12, got {depth!r}")
    if not 0 <= trim < 1:
        raise InputError(f"{name}: --trim: expected a fraction in [0, 1), got {trim!r}")
    if not np.isfinite(xyz).all():
        raise InputError(f"{name}: {int((~np.isfinite(xyz).all(axis=1)).sum()):,} points have NaN or infinite "
                         "coordinates; pass --drop-invalid to leave them out")
    unique = np.unique(xyz, axis=0)
    if len(unique) < MIN_POINTS:
        raise InputError(f"{name}: {len(unique):,} distinct points, too few to mesh (at least {MIN_POINTS})")
    extents = np.linalg.svd(unique - unique.mean(axis=0), compute_uv=False)
    if extents[-1] <= FLAT * extents[0]:
        raise InputError(f"{name}: the points lie in one plane (or on a line): no closed surface to reconstruct; "
                         "a planar cloud needs a 2-D triangulation, not Poisson")
    return xyz


def poisson_mesh(xyz: FloatArray, *, depth: int = 9, trim: float = 0.02, name: str = "mesh") -> Reconstruction:
    """xyz: (N, 3) float64 → :class:`Reconstruction` (vertices in the same units).

    depth: Poisson's octree depth (4–12; resolution ≈ the bounding cube over 2^depth);
    trim: the fraction of vertices of lowest density removed (0: none). ``name`` labels
    the :class:`InputError` raised for clouds that cannot be meshed: too few distinct points,
    planar or collinear points, NaN/inf coordinates.
    """
    require("open3d", "Poisson reconstruction")
    import open3d as o3d

    xyz = _check(xyz, depth, trim, name)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(NORMAL_NEIGHBOURS))
    cloud.orient_normals_consistent_tangent_plane(ORIENT_NEIGHBOURS)
    normals = np.asarray(cloud.normals)
    outward = np.einsum("nd,nd->n", normals, xyz - xyz.mean(axis=0))
    if (outward < 0).sum() > (outward > 0).sum():
        cloud.normals = o3d.utility.Vector3dVector(-normals)
    with o3d.utility.VerbosityContextManager(o3d.utility.VerbosityLevel.Error):
        legacy, support = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(cloud, depth=int(depth))
    density: FloatArray = np.asarray(support, dtype=np.float64)
    drop = density < float(np.quantile(density, trim)) if trim > 0 and len(density) else np.zeros(len(density), bool)
    legacy.remove_vertices_by_mask(drop.tolist())
    vertices = np.asarray(legacy.vertices, dtype=np.float64)
    faces = np.asarray(legacy.triangles, dtype=np.int64)
    if not len(faces):
        raise InputError(f"{name}: Poisson reconstruction produced no triangles (the points may not sample a surface)")
    return Reconstruction(Mesh(vertices, faces), density[~drop], int(drop.sum()))
