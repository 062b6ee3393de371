"""PU-Net inference speed: input points/s, GMAC per input point, GFLOPS and where time goes.

Cloud: ``--points`` (100 000) uniform random samples of the camel mesh in the unit sphere
(only the point count and the seed density, ≈ 3N/256 patches of 256 points, set the work).
Timed: ``pcstream.upsampling.generate(xyz, 4.0, threads=--threads)`` end to end (seeds,
patches, inference, merge, thinning), each run in a fresh process after a warm-up call that
loads the model; reported as the median and the best over ``--repeats``, with the peak RSS.
``--compare-with DIR`` times another pcstream package tree (e.g. the last commit's:
``git archive HEAD pcstream | tar -x -C /tmp/before``) interleaved with this one (a, b, a,
b, …), so that a changing background load hits both alike; ``--even`` times this one with
``even=True`` the same way.

GMAC: multiply-accumulates of one forward, counted by ``torch.utils.flop_counter`` (every
GEMM, including the inner product inside ``cdist``) on the actual patches, per input point.
GFLOPS: 2 × MAC / the median end-to-end seconds, and per CPU second in the forward.
Profile (``--profile``, one more run, in this process): *self* CPU time
(``time.thread_time``, summed over the inference workers; a thread waiting for the workers
costs none, and the k-d tree queries' own threads are not counted) of each phase — seeds,
patches, merge, pick, the surface refinement, and inside the forward the neighbour searches
(FPS, ball query, 3-NN interpolation with its gathers), the centre gathers, the linear
layers (GEMMs), ReLU, the set-abstraction arithmetic around them (first-layer GEMMs on
points and centres, the balls' member rows, the segment max) and the rest of the forward.
The functions are wrapped with timers from the benchmark for that run and restored (a
few µs per call; the package carries no instrumentation). torch.profiler is not used: its
per-op overhead inflated FPS's ~1 500 small ops per forward to a third of the time.

Refuses to record on a loaded machine (1-minute load > 0.5) unless ``--force``; the result
records the load at start and end.

    python benchmarks/upsample_speed.py                            # 100 k points, 2 threads
    python benchmarks/upsample_speed.py --force --profile --repeats 1 --points 20000
    python benchmarks/upsample_speed.py --compare-with /tmp/before --repeats 3
"""
from __future__ import annotations

import argparse
import os
import tempfile
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from _common import require_quiet_machine, run_measured, save, table
from torch.utils.flop_counter import FlopCounterMode

from pcstream import synth
from pcstream.upsampling import infer, model
from pcstream.upsampling.infer import load_model
from pcstream.upsampling.patches import SEEDS_PER_POINT, make_patches, voxel_seeds

ROOT = Path(__file__).resolve().parents[1]
MESH = Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes" / "pugan-test" / "camel.off"


def cloud(n: int) -> np.ndarray:
    return synth.random_surface(synth.normalize_mesh(synth.load_mesh(MESH)).mesh, n, seed=0)


def forward_macs(xyz: np.ndarray) -> tuple[float, int]:
    """MACs of the model over all patches of ``xyz`` (one patch counted, × patch count), patch count."""
    seeds = voxel_seeds(xyz, int(np.ceil(SEEDS_PER_POINT * len(xyz))))
    patch = torch.from_numpy(make_patches(xyz, seeds[:1], k=256).points)
    counter = FlopCounterMode(display=False)
    with torch.inference_mode(), counter:
        load_model(str(infer.default_weights()))(patch)
    return counter.get_total_flops() / 2 * len(seeds), len(seeds)


class SelfTimer:
    """Self time per label of nested wrapped calls (a call's time minus its wrapped callees'),
    summed over threads."""

    def __init__(self, clock: Callable[[], float]) -> None:
        self.clock, self.totals = clock, defaultdict(float)  # type: ignore[var-annotated]
        self.local, self.lock = threading.local(), threading.Lock()

    def wrap(self, fn: Callable[..., Any], label: str) -> Callable[..., Any]:
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            stack = self.local.__dict__.setdefault("stack", [])
            stack.append(0.0)
            start = self.clock()
            try:
                return fn(*args, **kwargs)
            finally:
                elapsed = self.clock() - start
                children = stack.pop()
                with self.lock:
                    self.totals[label] += elapsed - children
                if stack:
                    stack[-1] += elapsed
        return wrapper


def targets() -> list[tuple[Any, str, str]]:
    """(owner, attribute, label) of everything the profile times."""
    return ([(infer, name, name) for name in ("voxel_seeds", "make_patches", "merge", "pick", "project_to_surface")]
            + [(model, name, name) for name in ("farthest_point_sample", "ball_members", "three_nn_interpolate",
                                                "gather_points")]
            + [(torch.nn.Linear, "forward", "linear GEMM"), (torch.nn.ReLU, "forward", "ReLU"),
               (model.SetAbstraction, "forward", "SA self (first-layer GEMMs, member rows, segment max)"),
               (model.PUNet, "forward", "PUNet self (concat, residual add)"),
               (infer, "generate", "generate self (batching, tensor copies)")])


def profiled_run(xyz: np.ndarray, threads: int, memory_mb: float) -> dict[str, float]:
    """CPU self seconds per phase of one ``generate`` (functions wrapped in place, then restored)."""
    timer = SelfTimer(time.thread_time)
    saved = [(owner, name, getattr(owner, name)) for owner, name, _ in targets()]
    try:
        for (owner, name, label), (_, _, fn) in zip(targets(), saved):
            setattr(owner, name, timer.wrap(fn, label))
        infer.generate(xyz, 4.0, threads=threads, memory_mb=memory_mb)
    finally:
        for owner, name, fn in saved:
            setattr(owner, name, fn)
    return dict(timer.totals)


CHILD = """
import sys, time
if {tree!r}:
    sys.path.insert(0, {tree!r})
import numpy as np, torch
import pcstream
from pcstream.upsampling.infer import generate
torch.set_num_threads({threads})
xyz = np.load({cloud!r})
generate(xyz[:5000], 4.0, threads={threads})  # load the model, warm the allocator
start = time.perf_counter()
generate(xyz, 4.0, threads={threads}{options})
RESULT = {{"seconds": time.perf_counter() - start, "package": pcstream.__file__}}
"""


def timed_runs(cloud_file: Path, variants: dict[str, tuple[str, str]], threads: int,
               repeats: int) -> dict[str, list[dict[str, Any]]]:
    """Each variant's runs ((package tree, extra ``generate`` arguments) by name), each in a
    fresh process, interleaved (a, b, a, b, …)."""
    runs: dict[str, list[dict[str, Any]]] = {name: [] for name in variants}
    for _ in range(repeats):
        for name, (tree, options) in variants.items():
            runs[name].append(run_measured(CHILD.format(tree=tree, threads=threads, cloud=str(cloud_file),
                                                        options=options)))
    return runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=100_000)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--compare-with", default="", help="a directory holding another pcstream package "
                        "(e.g. from git archive), timed interleaved with this one")
    parser.add_argument("--even", action="store_true", help="also time this package with even=True, interleaved")
    parser.add_argument("--profile", action="store_true", help="one more run with per-phase timers")
    parser.add_argument("--force", action="store_true", help="record even on a loaded machine")
    parser.add_argument("--label", default="", help="a note stored with the result")
    args = parser.parse_args()
    load = require_quiet_machine(args.force)
    torch.set_num_threads(args.threads)
    xyz = cloud(args.points)
    macs, patches = forward_macs(xyz)
    variants = ({"this": ("", "")} | ({"this, even=True": ("", ", even=True")} if args.even else {})
                | ({"compare-with": (args.compare_with, "")} if args.compare_with else {}))
    with tempfile.TemporaryDirectory() as tmp:
        np.save(Path(tmp) / "cloud.npy", xyz)
        runs = timed_runs(Path(tmp) / "cloud.npy", variants, args.threads, args.repeats)
    rows = []
    for name, results in runs.items():
        seconds = [r["seconds"] for r in results]
        rows.append({"package": name, "tree": variants[name][0] or str(ROOT), "seconds": seconds,
                     "median_s": float(np.median(seconds)), "input_points_per_s": args.points / float(np.median(seconds)),
                     "best_points_per_s": args.points / min(seconds),
                     "peak_rss_mib": max(r["peak_rss_mib"] for r in results)})
    print(table(rows, ["package", "median_s", "input_points_per_s", "best_points_per_s", "peak_rss_mib"]))
    batch = infer.batch_size(256, workers=args.threads, memory_mb=512.0, device="cpu")
    extra: dict[str, Any] = {"points": args.points, "threads": args.threads, "patches": patches, "batch": batch,
                             "gmac_per_input_point": macs / 1e9 / args.points, "forced": load > 0.5,
                             "label": args.label}
    print(f"{patches} patches, {extra['gmac_per_input_point']:.4f} GMAC per input point "
          f"({macs / patches / 1e9:.3f} GMAC per 256-point patch); batch {batch} patches per forward")
    wall = min(row["median_s"] for row in rows if row["package"] == "this")
    extra["gflops_end_to_end"] = 2 * macs / wall / 1e9
    if args.profile:
        shares = profiled_run(xyz, args.threads, 512.0)
        total = sum(shares.values())
        model_s = sum(v for k, v in shares.items() if k not in ("voxel_seeds", "make_patches", "merge", "pick",
                                                                  "generate self (batching, tensor copies)"))
        extra |= {"profile_cpu_s": shares, "model_forward_cpu_s": model_s,
                  "gflops_per_cpu_s_in_forward": 2 * macs / model_s / 1e9}
        for key, value in sorted(shares.items(), key=lambda kv: -kv[1]):
            print(f"{key:48} {value:8.2f} s  {100 * value / total:5.1f} %")
        print(f"model forward {model_s:.2f} of {total:.2f} CPU seconds: "
              f"{extra['gflops_per_cpu_s_in_forward']:.1f} GFLOPS per CPU second in the forward")
    print(f"{extra['gflops_end_to_end']:.1f} GFLOPS end to end (model MACs × 2 / median wall seconds)")
    extra["load_average_at_end"] = os.getloadavg()[0]
    print(f"load average: {load:.2f} at start, {extra['load_average_at_end']:.2f} at end")
    print(f"written {save('upsample_speed', rows, load, extra)}")


if __name__ == "__main__":
    main()
