"""TPDn speed against Open3D ``remove_statistical_outlier(20, 2.0)`` on the same cloud.

Cloud: ``n`` random samples of the camel mesh with σ = 1 % noise and 5 % outliers (the
quality protocol's target level). The two methods run interleaved (SOR, TPDn, SOR, TPDn,
..., SOR) so that a changing background load hits both alike; the ratio reported is
SOR's median time over TPDn's median (TPDn points/s as a fraction of SOR's). The k-d
tree's share is the build plus the one 16-NN query TPDn makes (in TPDn's point order),
timed alone, over TPDn's median. The threshold fit (both features' polynomials of degree
4-6, AIC, inflection) is timed on this cloud's own merged histograms, median of 21 runs, and
reported in seconds and as a share of TPDn's median (the paper: < 0.05 s, < 5 %). Both use
``--threads`` (Open3D: its OpenMP default).
Refuses to record on a loaded machine (1-minute load > 0.5) unless ``--force``; the
result records the load at start and end.

    python benchmarks/denoise_speed.py [--points 1000000] [--repeats 2] [--force]
"""
from __future__ import annotations

import argparse
import logging
import os
import time
from pathlib import Path

import numpy as np
from _common import require_quiet_machine, save

from pcstream import synth
from pcstream.denoising.normals import knn, spatial_order
from pcstream.denoising.threshold import fit_thresholds
from pcstream.denoising.tpdn import analyse, analysis_histograms, denoise

MESH = Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes" / "pugan-test" / "camel.off"


def cloud(n: int) -> np.ndarray:
    case = synth.make_case(synth.load_mesh(MESH), n_input=n, sigma=0.01, outlier_fraction=0.05,
                           input_method="random", seed=0, n_gt=64)
    return case.input_points


def time_sor(xyz: np.ndarray) -> float:
    import open3d as o3d

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    start = time.perf_counter()
    pcd.remove_statistical_outlier(20, 2.0)
    return time.perf_counter() - start


def time_tpdn(xyz: np.ndarray, threads: int) -> tuple[float, float]:
    """Seconds and fraction of points kept."""
    start = time.perf_counter()
    keep = denoise(xyz, threads=threads).keep
    return time.perf_counter() - start, float(keep.mean())


def time_tree(xyz: np.ndarray, threads: int) -> float:
    """The k-d tree build and 16-NN query as TPDn runs them (on its Z-ordered points)."""
    centred = xyz - xyz.mean(axis=0)
    ordered = centred[spatial_order(centred)]
    start = time.perf_counter()
    knn(ordered, k=16, workers=threads)
    return time.perf_counter() - start


def time_fit(xyz: np.ndarray, threads: int, runs: int = 21) -> tuple[float, list[bool]]:
    """Median seconds of ``fit_thresholds`` on the cloud's histograms, and which of the
    (angle, size) fits fell back to mode + 2 MAD (no inflection point)."""
    stat = analysis_histograms(analyse(xyz, threads=threads))
    seconds = []
    threshold_log = logging.getLogger("pcstream.denoising.threshold")
    level = threshold_log.level
    threshold_log.setLevel(logging.ERROR)  # a fallback warns on every run
    try:
        for _ in range(runs):
            start = time.perf_counter()
            fits = fit_thresholds(stat)
            seconds.append(time.perf_counter() - start)
    finally:
        threshold_log.setLevel(level)
    return float(np.median(seconds)), [fit is not None and fit.fallback for fit in fits]


def measure(n: int, repeats: int, threads: int) -> dict[str, float | int | list[float]]:
    xyz = cloud(n)
    sor_s, tpdn_s = [time_sor(xyz)], []
    kept = 0.0
    for _ in range(repeats):
        seconds, kept = time_tpdn(xyz, threads)
        tpdn_s.append(seconds)
        sor_s.append(time_sor(xyz))
    tree_s = time_tree(xyz, threads)
    fit_s, fallbacks = time_fit(xyz, threads)
    sor_med, tpdn_med = float(np.median(sor_s)), float(np.median(tpdn_s))
    return {"points": n, "threads": threads, "sor_s": sor_s, "tpdn_s": tpdn_s, "open3d_sor_points_per_s": n / sor_med,
            "tpdn_points_per_s": n / tpdn_med, "tpdn_over_sor_rate": sor_med / tpdn_med, "kdtree_s": tree_s,
            "kdtree_share": tree_s / tpdn_med, "fit_s": fit_s, "fit_share": fit_s / tpdn_med,
            "fit_fallback_angle_size": fallbacks, "tpdn_kept": kept}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--repeats", type=int, default=2, help="TPDn runs (SOR runs one more, around them)")
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--force", action="store_true", help="record even on a loaded machine")
    parser.add_argument("--label", default="", help="a note stored with the result (e.g. 'before')")
    args = parser.parse_args()
    load = require_quiet_machine(args.force)
    row = measure(args.points, args.repeats, args.threads)
    row["load_average_at_end"] = os.getloadavg()[0]
    for key, value in row.items():
        print(f"{key:24} {value}")
    path = save("denoise_speed", [row], load, {"forced": load > 0.5, "label": args.label})
    print(f"written {path}")


if __name__ == "__main__":
    main()
