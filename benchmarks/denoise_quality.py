"""Denoising quality and speed: TPDn against SOR and radius outlier removal.

Protocol (``pcstream.synth.make_case``, unit-sphere frame): the 21 PU-GAN test meshes in
``../shared/data/meshes/pugan-test``, 2 048 and 10 000 input points, levels σ = 0.5 %,
1 %, 2 % of the diagonal, σ = 1 % + 5 % outliers, σ = 0.05 (absolute) + 5 % outliers,
seeds 0-2. Methods: the noisy input, SOR with Open3D's tutorial (20, 2.0) and PCL's
tutorial (50, 1.0) settings, radius outlier removal (radius 5 × the median
nearest-neighbour distance, 8 points: the stage default), TPDn. Per level and size, means
over meshes and seeds: fraction removed, outlier recall (all injected outliers, and the
far ones: > 4 σ from the surface, the only ones any denoiser can tell from noisy surface
points), inlier retention, CD, P2F mean and p95. JSON to
``benchmarks/results/denoise_quality.json`` and a printed table.

    python benchmarks/denoise_quality.py --quick          # 1 seed, 5 meshes
    python benchmarks/denoise_quality.py --all-meshes --seeds 1 --levels 'sigma1%+out5%' \
        --out benchmarks/results/denoise_quality_target.json
    python benchmarks/denoise_quality.py --speed 1000000  # points/s vs Open3D SOR(20, 2.0)
"""
from __future__ import annotations

import argparse
import json
import os
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from pcstream import metrics, synth
from pcstream.denoise.normals import knn
from pcstream.denoise.outliers import radius_outlier, sor
from pcstream.denoise.tpdn import denoise, reference_spacing

ROOT = Path(__file__).resolve().parents[1]
MESHES = ROOT.parent / "shared" / "data" / "meshes" / "pugan-test"
RESULTS = ROOT / "benchmarks" / "results" / "denoise_quality.json"
LEVELS = {"sigma0.5%": (0.005, "diagonal", 0.0), "sigma1%": (0.01, "diagonal", 0.0),
          "sigma2%": (0.02, "diagonal", 0.0), "sigma1%+out5%": (0.01, "diagonal", 0.05),
          "sigma0.05abs+out5%": (0.05, "absolute", 0.05)}
QUICK_MESHES = ("camel", "chair", "fandisk", "duck", "star")


def methods(xyz: np.ndarray) -> dict[str, np.ndarray]:
    """Keep masks of every method on one input."""
    spacing = reference_spacing(xyz)
    return {"input": np.ones(len(xyz), dtype=bool),
            "sor20/2.0": sor(xyz, k=20, std_ratio=2.0),
            "sor50/1.0": sor(xyz, k=50, std_ratio=1.0),
            "radius5s/8": radius_outlier(xyz, radius=5 * spacing, min_points=8),
            "tpdn": denoise(xyz).keep}


def score(case: synth.SynthCase, keep: np.ndarray) -> dict[str, float]:
    removed = ~keep
    kept = case.input_points[keep]
    p2f = metrics.p2f(kept, case.mesh)
    return {"removed": float(removed.mean()),
            "recall": metrics.outlier_recall(removed, case.is_outlier),
            "recall_far": metrics.outlier_recall(removed, case.is_far_outlier),
            "retention": metrics.inlier_retention(removed, case.is_outlier),
            "cd": metrics.cd(kept, case.gt_points), "p2f_mean": p2f.mean, "p2f_p95": p2f.p95}


def quality(mesh_names: list[str], sizes: list[int], seeds: list[int], levels: list[str]) -> dict[str, Any]:
    rows: dict[tuple[str, int, str], list[dict[str, float]]] = defaultdict(list)
    for name in mesh_names:
        mesh = synth.load_mesh(MESHES / f"{name}.off")
        for size in sizes:
            for level in levels:
                sigma, mode, outliers = LEVELS[level]
                for seed in seeds:
                    case = synth.make_case(mesh, n_input=size, sigma=sigma, sigma_mode=mode,
                                           outlier_fraction=outliers, seed=seed, n_gt=8192)
                    for method, keep in methods(case.input_points).items():
                        rows[(level, size, method)].append(score(case, keep))
    summary: dict[str, Any] = {}
    for (level, size, method), values in rows.items():
        summary.setdefault(f"{level} n={size}", {})[method] = {
            key: float(np.nanmean([v[key] for v in values])) if not all(np.isnan([v[key] for v in values]))
            else None for key in values[0]}
    return {"meshes": mesh_names, "sizes": sizes, "seeds": seeds, "levels": levels, "results": summary}


def print_table(summary: dict[str, Any]) -> None:
    keys = ("removed", "recall", "recall_far", "retention", "cd", "p2f_mean", "p2f_p95")
    print(f"{'level':28} {'method':11} " + " ".join(f"{k:>10}" for k in keys))
    for level, by_method in summary.items():
        for method, vals in by_method.items():
            cells = " ".join(f"{'-':>10}" if vals[k] is None else f"{vals[k]:10.5f}" for k in keys)
            print(f"{level:28} {method:11} {cells}")


def speed(n: int) -> dict[str, float]:
    """TPDn and Open3D SOR(20, 2.0) rates on n points of a noisy mesh sample, and the k-d
    tree's share of TPDn's time (a tree build and the 16-NN query TPDn makes, timed alone).
    Both use every core (Open3D's OpenMP default; TPDn's k-d tree queries)."""
    import open3d as o3d

    mesh = synth.load_mesh(MESHES / "camel.off")
    case = synth.make_case(mesh, n_input=n, sigma=0.01, outlier_fraction=0.05, input_method="random", seed=0,
                           n_gt=64)
    xyz = case.input_points
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    start = time.perf_counter()
    cloud.remove_statistical_outlier(20, 2.0)
    sor_s = time.perf_counter() - start
    threads = os.cpu_count() or 1
    start = time.perf_counter()
    denoise(xyz, threads=threads)
    tpdn_s = time.perf_counter() - start
    start = time.perf_counter()
    knn(xyz - xyz.mean(axis=0), k=16, workers=threads)
    tree_s = time.perf_counter() - start
    return {"points": n, "threads": threads, "open3d_sor_s": sor_s, "open3d_sor_points_per_s": n / sor_s, "tpdn_s": tpdn_s,
            "tpdn_points_per_s": n / tpdn_s, "tpdn_over_sor_rate": sor_s / tpdn_s, "kdtree_share": tree_s / tpdn_s}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="1 seed and 5 meshes")
    parser.add_argument("--sizes", type=int, nargs="+", default=[2048, 10_000])
    parser.add_argument("--levels", nargs="+", choices=list(LEVELS), default=list(LEVELS))
    parser.add_argument("--seeds", type=int, help="number of seeds (default 3, or 1 with --quick)")
    parser.add_argument("--all-meshes", action="store_true", help="all 21 meshes even with --quick")
    parser.add_argument("--out", type=Path, default=RESULTS, help="JSON result path")
    parser.add_argument("--speed", type=int, metavar="N", help="only the speed test on N points")
    args = parser.parse_args()
    if args.speed:
        result = speed(args.speed)
        print(json.dumps(result, indent=1))
        out = args.out.with_name("denoise_speed.json")
    else:
        quick_names = args.quick and not args.all_meshes
        names = list(QUICK_MESHES) if quick_names else sorted(p.stem for p in MESHES.glob("*.off"))
        seeds = list(range(args.seeds if args.seeds else (1 if args.quick else 3)))
        result = quality(names, args.sizes, seeds, args.levels) | {"quick": args.quick}
        print_table(result["results"])
        out = args.out
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
