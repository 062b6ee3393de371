"""The evaluation protocol as code: sample, corrupt and label, seeded throughout.

Protocol (PU-GAN / Grad-PU / score-denoise): normalise the mesh to the unit sphere
(bounding-box centre, farthest vertex at radius 1); ground truth = ``n_gt`` Poisson-disk
points; input = ``n_input`` points from the same surface (Poisson-disk or uniform random);
Gaussian noise with ``sigma`` a fraction of the input's bounding-box diagonal or absolute
(unit-sphere units); then a ``fraction`` of the points replaced by uniform outliers in the
bounding box grown by 10 %. All points are ``(N, 3) float64`` in the normalised frame.
"""
from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from pcstream._typing import BoolArray, FloatArray, PathLikeStr, as_points
from pcstream.errors import ProcessingError
from pcstream.extras import load
from pcstream.meshio import MESH_SUFFIXES, Mesh, as_mesh, load_mesh, normalize_mesh, save_mesh
from pcstream.metrics import p2f_distances
from pcstream.parts import PART_KINDS, procedural_part, procedural_parts

__all__ = ["NoiseResult", "OutlierResult", "SynthCase", "Level", "BENCHMARK_LEVELS", "normalize_mesh",
           "poisson_disk", "random_surface", "sample_input", "add_noise", "add_outliers", "far_outliers", "make_case",
           "write_benchmark_set", "load_mesh", "PART_KINDS", "procedural_part", "procedural_parts"]


class NoiseResult(NamedTuple):
    """``noisy: (N, 3) float64``; ``sigma_abs``: the per-axis standard deviation used, in point units."""

    noisy: FloatArray
    sigma_abs: float


class OutlierResult(NamedTuple):
    """``points: (N, 3) float64`` with outliers in place; ``(N,) bool`` labels.

    ``is_far_outlier`` (``None`` without a surface distance) marks the injected outliers
    farther than ``4 * sigma_abs`` from the surface: the only ones a denoiser can tell
    from noisy surface points.
    """

    points: FloatArray
    is_outlier: BoolArray
    is_far_outlier: BoolArray | None


class SynthCase(NamedTuple):
    """One benchmark case, all in the unit-sphere frame of ``mesh``."""

    gt_points: FloatArray
    input_points: FloatArray
    is_outlier: BoolArray
    is_far_outlier: BoolArray
    sigma_abs: float
    mesh: Mesh


class Level(NamedTuple):
    """A corruption level of the benchmark: ``sigma`` in ``sigma_mode`` units, outlier fraction."""

    name: str
    sigma: float
    sigma_mode: str = "diagonal"
    outlier_fraction: float = 0.0


BENCHMARK_LEVELS = (
    Level("clean", 0.0),
    Level("noise-1pct", 0.01),
    Level("noise-2pct", 0.02),
    Level("noise-abs-0.05", 0.05, "absolute"),
    Level("noise-1pct-outliers-5pct", 0.01, "diagonal", 0.05),
)


def _legacy(mesh: Mesh) -> Any:
    """``mesh`` as an Open3D legacy TriangleMesh."""
    mesh, o3d = as_mesh("mesh", mesh), load("open3d", "synthetic scans of meshes")
    return o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(mesh.vertices),
                                     o3d.utility.Vector3iVector(mesh.faces.astype(np.int32)))


def _check_count(name: str, n: int) -> None:
    if not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"{name}: expected a positive integer, got {n!r}")


def poisson_disk(mesh: Mesh, n: int, *, seed: int) -> FloatArray:
    """``(n, 3) float64`` Poisson-disk samples of ``mesh``'s surface (Open3D, seeded; deterministic).

    Open3D draws 5n uniform samples and eliminates down to n (Yuksel 2015).
    """
    _check_count("n", n)
    legacy = _legacy(mesh)
    o3d = load("open3d", "synthetic scans of meshes")
    o3d.utility.random.seed(int(np.random.SeedSequence(seed).generate_state(1)[0] >> 1))  # Open3D takes int32
    points = np.asarray(legacy.sample_points_poisson_disk(int(n), init_factor=5).points, dtype=np.float64)
    if len(points) != n:
        raise ProcessingError(f"poisson_disk: Open3D returned {len(points)} of the {n} points asked for")
    return points


def random_surface(mesh: Mesh, n: int, *, seed: int) -> FloatArray:
    """``(n, 3) float64`` uniform random samples of ``mesh``'s surface (area-weighted faces, barycentric)."""
    _check_count("n", n)
    mesh = as_mesh("mesh", mesh)
    a, b, c = (mesh.vertices[mesh.faces[:, i]] for i in range(3))
    area = np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if not area.sum() > 0:
        raise ValueError("mesh: total surface area is zero")
    rng = np.random.default_rng(seed)
    face = np.minimum(np.searchsorted(np.cumsum(area) / area.sum(), rng.random(n), side="right"), len(area) - 1)
    r1, r2 = np.sqrt(rng.random((n, 1))), rng.random((n, 1))
    return (1 - r1) * a[face] + r1 * (1 - r2) * b[face] + r1 * r2 * c[face]


def sample_input(mesh: Mesh, n: int = 2048, *, method: str = "poisson", seed: int) -> FloatArray:
    """``(n, 3) float64`` clean input samples of ``mesh`` by ``method`` ``"poisson"`` or ``"random"``."""
    if method == "poisson":
        return poisson_disk(mesh, n, seed=seed)
    if method == "random":
        return random_surface(mesh, n, seed=seed)
    raise ValueError(f"method: expected 'poisson' or 'random', got {method!r}")


def add_noise(points: FloatArray, sigma: float, *, mode: str = "diagonal", seed: int) -> NoiseResult:
    """Isotropic Gaussian noise with per-axis std ``sigma_abs`` on ``points: (N, 3) float64``.

    ``mode="diagonal"``: ``sigma_abs = sigma * |bbox max - bbox min|`` of ``points``;
    ``mode="absolute"``: ``sigma_abs = sigma`` (e.g. 0.05 in unit-sphere units).
    """
    points = as_points("points", points, allow_empty=False)
    if not sigma >= 0:
        raise ValueError(f"sigma: expected a non-negative number, got {sigma!r}")
    if mode not in ("diagonal", "absolute"):
        raise ValueError(f"mode: expected 'diagonal' or 'absolute', got {mode!r}")
    diagonal = float(np.linalg.norm(points.max(axis=0) - points.min(axis=0)))
    sigma_abs = float(sigma) * (diagonal if mode == "diagonal" else 1.0)
    noise = np.random.default_rng(seed).normal(0.0, 1.0, points.shape) * sigma_abs
    return NoiseResult(points + noise, sigma_abs)


def add_outliers(points: FloatArray, fraction: float, *, seed: int,
                 surface_distance: Mesh | Callable[[FloatArray], FloatArray] | None = None,
                 sigma_abs: float = 0.0) -> OutlierResult:
    """Replace ``round(fraction * N)`` of ``points: (N, 3)`` by uniform points in the bbox grown 10 %.

    The box keeps its centre and is 1.1 times as long on each axis. ``surface_distance``
    (a :class:`Mesh`, or a function ``(K, 3) -> (K,)`` distances) labels the outliers farther
    than ``4 * sigma_abs`` from the surface as far outliers.
    """
    points = as_points("points", points, allow_empty=False)
    if not 0 <= fraction <= 1:
        raise ValueError(f"fraction: expected a number in [0, 1], got {fraction!r}")
    if not sigma_abs >= 0:
        raise ValueError(f"sigma_abs: expected a non-negative number, got {sigma_abs!r}")
    rng = np.random.default_rng(seed)
    count = int(round(fraction * len(points)))
    chosen = rng.choice(len(points), count, replace=False)
    low, high = points.min(axis=0), points.max(axis=0)
    centre, half = (low + high) / 2, (high - low) / 2 * 1.1
    out = points.copy()
    out[chosen] = rng.uniform(centre - half, centre + half, (count, 3))
    is_outlier = np.zeros(len(points), dtype=bool)
    is_outlier[chosen] = True
    if surface_distance is None:
        return OutlierResult(out, is_outlier, None)
    return OutlierResult(out, is_outlier, far_outliers(out, is_outlier, surface_distance, sigma_abs=sigma_abs))


def far_outliers(points: FloatArray, is_outlier: BoolArray,
                 surface_distance: Mesh | Callable[[FloatArray], FloatArray], *, sigma_abs: float) -> BoolArray:
    """``(N,) bool``: the ``is_outlier`` points of ``points: (N, 3)`` farther than ``4 * sigma_abs`` from the surface."""
    distance = (surface_distance if callable(surface_distance)
                else lambda p: p2f_distances(p, surface_distance))  # type: ignore[arg-type]
    is_far = np.zeros(len(points), dtype=bool)
    is_far[is_outlier] = np.asarray(distance(points[is_outlier]), dtype=np.float64) > 4 * sigma_abs
    return is_far


def make_case(mesh: Mesh, *, n_input: int = 2048, sigma: float = 0.0, sigma_mode: str = "diagonal",
              outlier_fraction: float = 0.0, input_method: str = "poisson", seed: int = 0,
              n_gt: int = 8192) -> SynthCase:
    """The whole protocol in one call; the same ``seed`` gives the same case bit for bit.

    ``mesh`` is normalised to the unit sphere first; the ground truth does not depend on
    the corruption options, only on ``mesh``, ``n_gt`` and ``seed``.
    """
    unit = normalize_mesh(mesh).mesh
    gt_seed, input_seed, noise_seed, outlier_seed = (int(s.generate_state(1)[0])
                                                     for s in np.random.SeedSequence(seed).spawn(4))
    gt = poisson_disk(unit, n_gt, seed=gt_seed)
    clean = sample_input(unit, n_input, method=input_method, seed=input_seed)
    noisy, sigma_abs = add_noise(clean, sigma, mode=sigma_mode, seed=noise_seed)
    points, is_outlier, _ = add_outliers(noisy, outlier_fraction, seed=outlier_seed)
    is_far = far_outliers(points, is_outlier, unit, sigma_abs=sigma_abs)
    return SynthCase(gt, points, is_outlier, is_far, sigma_abs, unit)


def write_benchmark_set(out_dir: PathLikeStr, meshes_dir: PathLikeStr, *, seeds: Sequence[int] = (0,),
                        levels: Sequence[Level] = BENCHMARK_LEVELS, n_input: int = 2048,
                        input_method: str = "poisson", n_gt: int = 8192) -> list[Path]:
    """Write a case per mesh x level x seed under ``out_dir``; returns the case folders.

    Layout: ``<mesh>/mesh.ply`` (unit-sphere mesh), ``<mesh>/<level>/seed<k>/`` with
    ``input.npy``, ``gt.npy`` (``(N, 3) float64``), ``is_outlier.npy``,
    ``is_far_outlier.npy`` (``(N,) bool``) and ``case.json`` (all parameters, ``sigma_abs``).
    """
    sources = sorted(p for p in Path(meshes_dir).iterdir() if p.suffix.lower() in MESH_SUFFIXES)
    if not sources:
        raise ValueError(f"meshes_dir: no {'/'.join(MESH_SUFFIXES)} files in {meshes_dir}")
    written = []
    for source in sources:
        mesh = load_mesh(source)
        folder = Path(out_dir) / source.stem
        folder.mkdir(parents=True, exist_ok=True)
        save_mesh(folder / "mesh.ply", normalize_mesh(mesh).mesh)
        for level in levels:
            for seed in seeds:
                case = make_case(mesh, n_input=n_input, sigma=level.sigma, sigma_mode=level.sigma_mode,
                                 outlier_fraction=level.outlier_fraction, input_method=input_method,
                                 seed=seed, n_gt=n_gt)
                written.append(_write_case(folder / level.name / f"seed{seed}", case, source, level, seed, input_method))
    return written


def _write_case(folder: Path, case: SynthCase, source: Path, level: Level, seed: int, input_method: str) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for name, array in (("input", case.input_points), ("gt", case.gt_points), ("is_outlier", case.is_outlier),
                        ("is_far_outlier", case.is_far_outlier)):
        np.save(folder / f"{name}.npy", array)
    meta = {"mesh": str(source), **level._asdict(), "seed": seed, "input_method": input_method,
            "n_input": len(case.input_points), "n_gt": len(case.gt_points), "sigma_abs": case.sigma_abs}
    (folder / "case.json").write_text(json.dumps(meta, indent=2) + "\n")
    return folder
