"""Cut a cloud of any size into PU-Net patches and merge the patch outputs back.

Seeds: one per occupied voxel of a grid sized so that about ``seed_count`` voxels are
occupied (O(N log N), unlike FPS over a whole tile). Patches: the K nearest neighbours of
each seed, normalised to the unit sphere. Merge: a patch keeps only the outputs inside
its seed's Voronoi cell (nearest seed == its seed), so every region is produced by exactly
one patch; :func:`pick` then thins or tops up to the wanted count. :func:`region_cells`
picks the cells worth running when only part of the cloud (a tile's core) is wanted.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from pcstream._typing import FloatArray, IntArray

__all__ = ["Patches", "Merged", "Cells", "voxel_seeds", "voxel_seeds_at", "region_cells", "make_patches", "merge",
           "pick", "SEEDS_PER_POINT"]

SEEDS_PER_POINT = 3.0 / 256.0  # PU-GAN's patch_num_ratio = 3 for 256-point patches


class Patches(NamedTuple):
    """points: (S, K, 3) float32 unit-sphere patches; centre, scale: (S, 3), (S,) float64
    (original = points·scale + centre); seeds: (S,) int64 indices of the seed points."""

    points: np.ndarray
    centre: FloatArray
    scale: FloatArray
    seeds: IntArray


class Merged(NamedTuple):
    """own: (M, 3) float64 outputs inside their patch's Voronoi cell; spare: (M', 3) the rest."""

    own: FloatArray
    spare: FloatArray


class Cells(NamedTuple):
    """kept: (S',) int64 sorted positions in ``seeds`` of the cells that serve a region;
    served: (N,) bool, the points whose nearest seed is a kept one."""

    kept: IntArray
    served: np.ndarray


def _voxel_groups(xyz: FloatArray, size: float) -> tuple[IntArray, int]:
    """(N,) voxel labels in lexicographic order of the voxel keys, and the voxel count.

    The labels of ``np.unique(keys, axis=0, return_inverse=True)``, from one lexsort of
    the three key columns: 7× faster than unique's row sort at 100 k points.
    """
    keys = np.floor((xyz - xyz.min(0)) / size).astype(np.int64)
    order = np.lexsort(keys.T[::-1])
    ordered = keys[order]
    starts = np.ones(len(keys), dtype=bool)
    starts[1:] = (ordered[1:] != ordered[:-1]).any(1)
    inverse = np.empty(len(keys), dtype=np.int64)
    inverse[order] = np.cumsum(starts) - 1
    return inverse, int(starts.sum())


def voxel_seeds(xyz: FloatArray, seed_count: int, *, iterations: int = 6) -> IntArray:
    """xyz: (N, 3) float64 → (S,) int64 sorted seed indices, S ≈ ``seed_count``.

    The voxel size is refined ``iterations`` times assuming the occupied-voxel count scales
    as size⁻² (a surface), keeping the best size seen; each pass is one ``np.unique``,
    O(N log N). Then :func:`voxel_seeds_at` that size.
    """
    extent = float(np.ptp(xyz, axis=0).max())
    if seed_count <= 1 or extent == 0.0:
        return np.zeros(1, dtype=np.int64)
    size = extent / np.sqrt(seed_count)
    best: tuple[int, float] = (0, size)
    for _ in range(iterations):
        _, n = _voxel_groups(xyz, size)
        if abs(n - seed_count) < abs(best[0] - seed_count):
            best = (n, size)
        if n == seed_count:
            break
        size *= (n / seed_count) ** 0.5
    return voxel_seeds_at(xyz, best[1])


def voxel_seeds_at(xyz: FloatArray, size: float) -> IntArray:
    """xyz: (N, 3) float64 → sorted indices of one seed per occupied voxel of edge ``size``.

    The grid starts at the cloud's minimum corner; a voxel's seed is its point nearest the
    voxel's centroid (ties: lowest index).
    """
    group, n = _voxel_groups(xyz, size)
    count = np.bincount(group, None, n)[:, None]
    centroid = np.stack([np.bincount(group, xyz[:, d], n) for d in range(3)], 1) / count
    dist = np.linalg.norm(xyz - centroid[group], axis=1)
    order = np.lexsort((np.arange(len(xyz)), dist, group))
    first = np.ones(len(order), dtype=bool)
    first[1:] = group[order][1:] != group[order][:-1]
    return np.sort(order[first])


def region_cells(xyz: FloatArray, seeds: IntArray, region: np.ndarray, *, workers: int = 1) -> Cells:
    """xyz: (N, 3) float64, seeds: (S,) int64 indices, region: (N,) bool → the cells to run.

    Kept: the nearest and the second-nearest seed of every region point. The nearest seed's
    cell holds the point; the second-nearest's cell is the one across the nearest boundary,
    whose outputs can land next to the point where the region ends inside a cell of no
    region point. ``workers``: threads of the query.
    """
    seed_tree = cKDTree(xyz[seeds])
    k = min(2, len(seeds))
    _, near = seed_tree.query(xyz[region], k=k, workers=workers)
    kept = np.unique(np.asarray(near, dtype=np.int64))
    _, owner = seed_tree.query(xyz, workers=workers)
    return Cells(kept, np.isin(owner, kept))


def make_patches(xyz: FloatArray, seeds: IntArray, *, k: int, tree: cKDTree | None = None,
                 workers: int = 1) -> Patches:
    """xyz: (N, 3) float64, seeds: (S,) → the K-NN patch of each seed, unit-sphere normalised.

    Arithmetic is float64 up to the per-patch shift and scale; the patches are float32.
    ``workers``: threads of the k-NN query.
    """
    tree = cKDTree(xyz) if tree is None else tree
    _, idx = tree.query(xyz[seeds], k=k, workers=workers)
    pts = xyz[idx.reshape(len(seeds), k)]
    centre = pts.mean(1)
    pts = pts - centre[:, None]
    scale = np.maximum(np.linalg.norm(pts, axis=2).max(1), np.finfo(np.float64).tiny)
    return Patches((pts / scale[:, None, None]).astype(np.float32), centre, scale, seeds)


def merge(outputs: np.ndarray, patches: Patches, seed_xyz: FloatArray, *, cells: IntArray | None = None,
          workers: int = 1) -> Merged:
    """outputs: (S, M, 3) unit-sphere model outputs → de-normalised, split by cell ownership.

    seed_xyz: (C, 3) float64 coordinates of all the seeds that split space into cells;
    cells: (S,) int64 each patch's cell (its row in ``seed_xyz``), default ``arange(S)``
    (C = S, patches in the seeds' order). ``workers``: threads of the nearest-seed query.
    """
    cells = np.arange(len(outputs)) if cells is None else cells
    world = outputs.astype(np.float64) * patches.scale[:, None, None] + patches.centre[:, None]
    flat = world.reshape(-1, 3)
    _, owner = cKDTree(seed_xyz).query(flat, workers=workers)
    mine = owner == np.repeat(cells, outputs.shape[1])
    return Merged(flat[mine], flat[~mine])


def pick(merged: Merged, count: int, *, seed: int) -> FloatArray:
    """Exactly ``count`` points: a random subset of ``own``, topped up from ``spare``.

    Random (seeded) thinning keeps the local density of ``own``; ``spare`` outputs are
    only used when the cells hold fewer than ``count`` points.
    """
    rng = np.random.default_rng(seed)
    own, spare = merged
    if count <= len(own):
        return own[np.sort(rng.choice(len(own), size=count, replace=False))]
    extra = count - len(own)
    if extra > len(spare):
        raise ValueError(f"count: at most {len(own) + len(spare)} outputs available, asked for {count}")
    return np.concatenate([own, spare[np.sort(rng.choice(len(spare), size=extra, replace=False))]])
