"""PU-Net training data: 1024-point ground-truth patches in the PU-GAN protocol.

Sources are dense clouds: Poisson-disk samplings of meshes (the misc meshes and
pcstream's procedural parts, never the PU-GAN test meshes) and real LAS scans read with
laspy (self-supervised: the dense patch is the target, a random quarter of it the input).
Each ground-truth patch is the GT_SIZE nearest neighbours of a random seed, normalised to
the unit sphere (centroid, furthest point). Patches are precomputed once into an ``.npz``
cache; inputs and augmentation are drawn per step by :func:`sample_batch`.
"""
from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import laspy
import numpy as np
import torch
from scipy.spatial import cKDTree

from pcstream._typing import FloatArray, as_points
from pcstream.files import replacing

__all__ = ["PatchSet", "cut_patches", "las_clouds", "mesh_clouds", "part_clouds", "build_patches",
           "load_or_build", "sample_batch", "GT_SIZE", "INPUT_SIZE"]

GT_SIZE = 1024
INPUT_SIZE = 256


class PatchSet(NamedTuple):
    """gt: (P, GT_SIZE, 3) float32 unit-sphere patches; source: (P,) int32 index into names."""

    gt: np.ndarray
    source: np.ndarray
    names: list[str]


def normalize_patch(points: FloatArray) -> FloatArray:
    """points: (K, 3) float64 → (K, 3) centred on the centroid, furthest point at radius 1."""
    centred = points - points.mean(0)
    return centred / max(float(np.linalg.norm(centred, axis=1).max()), 1e-12)


def cut_patches(points: FloatArray, count: int, *, size: int = GT_SIZE, seed: int = 0) -> np.ndarray:
    """points: (N, 3) float64 dense cloud → (count, size, 3) float32 normalised kNN patches.

    Seeds are distinct points drawn uniformly at random (``seed`` fixes the draw).
    """
    points = as_points("points", points)
    if len(points) < size:
        raise ValueError(f"points: need at least size={size} points, got {len(points)}")
    rng = np.random.default_rng(seed)
    seeds = rng.choice(len(points), size=min(count, len(points)), replace=False)
    _, idx = cKDTree(points).query(points[seeds], k=size)
    return np.stack([normalize_patch(points[i]) for i in idx]).astype(np.float32)


def las_clouds(paths: list[str], *, holdout: float) -> Iterator[tuple[str, FloatArray, FloatArray]]:
    """Each LAS file → (name, train points, validation points), both (N, 3) float64 metres.

    The validation points are the slab of the largest x (a ``holdout`` fraction), so the
    validation patches cover ground no training patch saw.
    """
    for path in paths:
        las = laspy.read(path)
        xyz = np.column_stack([las.x, las.y, las.z]).astype(np.float64)
        xyz = np.unique(xyz, axis=0)
        cut = np.quantile(xyz[:, 0], 1.0 - holdout)
        yield Path(path).name, xyz[xyz[:, 0] < cut], xyz[xyz[:, 0] >= cut]


def mesh_clouds(paths: list[str], densities: list[int], *, seed: int) -> Iterator[tuple[str, FloatArray]]:
    """Each mesh file × density → (name, (density, 3) Poisson-disk samples in the unit sphere)."""
    from pcstream.synth import load_mesh, normalize_mesh, poisson_disk

    for path in paths:
        mesh = normalize_mesh(load_mesh(path)).mesh
        for n in densities:
            yield f"{Path(path).name}@{n}", poisson_disk(mesh, n, seed=seed)


def part_clouds(count: int, densities: list[int], *, seed: int) -> Iterator[tuple[str, FloatArray]]:
    """``count`` procedural parts (unit-sphere meshes), density cycling → (name, Poisson-disk samples)."""
    from pcstream.synth import poisson_disk, procedural_parts

    for i, mesh in enumerate(procedural_parts(count, seed=seed)):
        n = densities[i % len(densities)]
        yield f"part{seed}-{i}@{n}", poisson_disk(mesh, n, seed=seed + i)


def _collect(clouds: Iterator[tuple[str, FloatArray]], count: int, seed: int, out: list[tuple[str, np.ndarray]]) -> None:
    for i, (name, points) in enumerate(clouds):
        out.append((name, cut_patches(points, count, seed=seed + i)))


def build_patches(data: Mapping[str, Any]) -> tuple[PatchSet, PatchSet]:
    """The ``[data]`` table of the training config → (train, validation) patch sets.

    Keys: meshes, mesh_densities, mesh_patches; parts, val_parts, part_densities,
    part_patches; las, las_patches, las_holdout; seed.
    """
    seed = int(data["seed"])
    train: list[tuple[str, np.ndarray]] = []
    val: list[tuple[str, np.ndarray]] = []
    if data["meshes"]:
        _collect(mesh_clouds(list(data["meshes"]), list(data["mesh_densities"]), seed=seed),
                 int(data["mesh_patches"]), seed, train)
    densities = list(data["part_densities"])
    if int(data["parts"]):
        _collect(part_clouds(int(data["parts"]), densities, seed=seed), int(data["part_patches"]), seed, train)
        _collect(part_clouds(int(data["val_parts"]), densities, seed=seed + 10_000), int(data["part_patches"]),
                 seed, val)
    for i, (name, fit, held) in enumerate(las_clouds(list(data["las"]), holdout=float(data["las_holdout"]))):
        n = int(data["las_patches"])
        train.append((name, cut_patches(fit, n, seed=seed + i)))
        val.append((name, cut_patches(held, max(1, round(n * float(data["las_holdout"]))), seed=seed + i)))
    return _stack(train), _stack(val)


def _stack(groups: list[tuple[str, np.ndarray]]) -> PatchSet:
    gt = np.concatenate([g for _, g in groups])
    source = np.concatenate([np.full(len(g), i, dtype=np.int32) for i, (_, g) in enumerate(groups)])
    return PatchSet(gt, source, [name for name, _ in groups])


def load_or_build(data: Mapping[str, Any], cache_dir: Path) -> tuple[PatchSet, PatchSet]:
    """:func:`build_patches`, cached in ``cache_dir/patches-<hash of data>.npz``."""
    key = hashlib.sha256(json.dumps(dict(data), sort_keys=True).encode()).hexdigest()[:16]
    path = cache_dir / f"patches-{key}.npz"
    if path.exists():
        z = np.load(path, allow_pickle=False)
        names = json.loads(str(z["names"]))
        return (PatchSet(z["train_gt"], z["train_source"], names["train"]),
                PatchSet(z["val_gt"], z["val_source"], names["val"]))
    train, val = build_patches(data)
    cache_dir.mkdir(parents=True, exist_ok=True)
    with replacing(path) as fh:
        np.savez(fh, train_gt=train.gt, train_source=train.source, val_gt=val.gt, val_source=val.source,
                 names=json.dumps({"train": train.names, "val": val.names}))
    return train, val


def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 3, 3) rotation matrices uniform on SO(3) (QR of Gaussian matrices, sign-fixed)."""
    q, r = np.linalg.qr(rng.standard_normal((n, 3, 3)))
    q = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    q[np.linalg.det(q) < 0, :, 0] *= -1
    return q


def sample_batch(gt: np.ndarray, rng: np.random.Generator, *, batch: int, input_size: int = INPUT_SIZE,
                 augment: bool = True, scale: tuple[float, float] = (0.8, 1.2), jitter: float = 0.005,
                 jitter_clip: float = 0.015) -> tuple[torch.Tensor, torch.Tensor]:
    """gt: (P, G, 3) float32 patches → (input (B, input_size, 3), target (B, G, 3)) float32.

    The input is a uniformly random subset of the target. Augmentation (input and target
    together): a random rotation and a scale U(scale); then Gaussian jitter of σ ``jitter``
    clipped at ``jitter_clip`` on the input only.
    """
    target = gt[rng.integers(0, len(gt), size=batch)].astype(np.float64)
    keep = np.argsort(rng.random((batch, target.shape[1])), axis=1)[:, :input_size]
    if augment:
        target = target @ random_rotations(batch, rng) * rng.uniform(*scale, size=(batch, 1, 1))
    inputs = np.take_along_axis(target, keep[..., None], axis=1)
    if augment:
        inputs = inputs + np.clip(rng.normal(0.0, jitter, inputs.shape), -jitter_clip, jitter_clip)
    return torch.from_numpy(inputs.astype(np.float32)), torch.from_numpy(target.astype(np.float32))
