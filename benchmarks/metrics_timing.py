"""Run time of each metric (and the samplers) on 8 192-point sets; prints a table, writes JSON.

Usage: ``python benchmarks/metrics_timing.py [--repeats 3] [--emd-full]``. The prediction is
the ground truth's mesh sampled at random with 1 % noise; the mesh is a procedural part
(or camel.off from the shared PU-GAN test set when present). ``--emd-full`` adds EMD on all
8 192 points (minutes, ~0.5 GiB cost matrix).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import open3d as o3d

from pcstream.meshio import Mesh, load_mesh, normalize_mesh
from pcstream.metrics import cd, cd_l1, emd, fps, hd, nnd_cv, p2f, vnnd
from pcstream.parts import procedural_part
from pcstream.synth import add_noise, poisson_disk, random_surface

N = 8192
CAMEL = Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes" / "pugan-test" / "camel.off"
OUT = Path(__file__).resolve().parent / "results" / "metrics_timing.json"


def timed(call: Callable[[], object], repeats: int) -> tuple[float, float]:
    """(best, median) wall seconds over ``repeats`` calls."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        call()
        times.append(time.perf_counter() - start)
    return min(times), float(np.median(times))


def open3d_distance(points: np.ndarray, mesh: Mesh) -> np.ndarray:
    """Open3D's float32 ``compute_distance`` alone: the first pass of ``p2f``, for comparison."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor.from_numpy(mesh.vertices.astype(np.float32)),
                        o3d.core.Tensor.from_numpy(mesh.faces.astype(np.uint32)))
    return np.asarray(scene.compute_distance(o3d.core.Tensor.from_numpy(points.astype(np.float32))).numpy())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--emd-full", action="store_true")
    args = parser.parse_args()
    mesh_name = CAMEL.name if CAMEL.exists() else "procedural stack seed 0"
    mesh = normalize_mesh(load_mesh(CAMEL)).mesh if CAMEL.exists() else procedural_part("stack", 0)
    gt = poisson_disk(mesh, N, seed=0)
    pred = add_noise(random_surface(mesh, N, seed=1), 0.01, seed=2).noisy
    cases: dict[str, Callable[[], object]] = {
        "cd": lambda: cd(pred, gt),
        "cd_l1": lambda: cd_l1(pred, gt),
        "hd": lambda: hd(pred, gt),
        "emd (subsampled to 2048)": lambda: emd(pred, gt),
        "emd (subsampled to 4096)": lambda: emd(pred, gt, max_points=4096),
        "p2f (exact, Open3D-seeded)": lambda: p2f(pred, mesh),
        "p2f Open3D float32 only": lambda: open3d_distance(pred, mesh),
        "vnnd": lambda: vnnd(pred),
        "nnd_cv": lambda: nnd_cv(pred),
        "fps 8192 -> 2048": lambda: fps(pred, 2048),
        "poisson_disk 8192": lambda: poisson_disk(mesh, N, seed=3),
        "random_surface 8192": lambda: random_surface(mesh, N, seed=3),
    }
    if args.emd_full:
        cases["emd (all 8192)"] = lambda: emd(pred, gt, max_points=N)
    rows = []
    for name, call in cases.items():
        best, median = timed(call, 1 if name.startswith("emd (all") else args.repeats)
        rows.append({"metric": name, "best_s": round(best, 4), "median_s": round(median, 4)})
        print(f"{name:<30} best {best:8.4f} s   median {median:8.4f} s", flush=True)
    OUT.parent.mkdir(parents=True, exist_ok=True)
    meta = {"n_points": N, "mesh": mesh_name, "repeats": args.repeats, "cpus": os.cpu_count(),
            "machine": platform.processor() or platform.machine(), "python": platform.python_version()}
    OUT.write_text(json.dumps({"meta": meta, "timings": rows}, indent=2) + "\n")
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()
