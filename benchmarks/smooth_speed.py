"""Smoothing throughput against PCL's ``pcl_mls_smoothing`` on the same 1 M-point LiDAR cloud.

The cloud: offset copies of ``autzen_trim.laz`` side by side (``--points``, default
1 000 000). pcstream's ``smooth`` in-process on 1 and 2 threads (the noise level measured
first, as the engine's partial pass does, and counted), and PCL's program as a whole
process (2nd order, radius f × the median spacing, f as ``smooth_tune.py`` chose it;
reading and writing its binary PCD files included, as a user runs it; single-threaded).
Medians of ``--repeat`` runs in one session, so both see the same machine. JSON to
``benchmarks/results/smooth_speed.json``.

    python benchmarks/smooth_speed.py [--points 1000000] [--repeat 3] [--force]
"""
from __future__ import annotations

import argparse
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import require_quiet_machine, save, table
from _peers import available, lidar_cloud, median_spacing, pcl_factor, write_pcd
from pcstream.denoising.smooth import smooth


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--force", action="store_true", help="record even on a busy machine")
    args = parser.parse_args()
    load = require_quiet_machine(args.force)
    xyz = lidar_cloud(args.points)
    spacing = median_spacing(xyz, workers=2)
    rows = []
    for threads in (1, 2):
        times = []
        for _ in range(args.repeat):
            start = time.perf_counter()
            smooth(xyz, threads=threads)
            times.append(time.perf_counter() - start)
        rows.append({"method": f"pcstream smooth, {threads} thread(s)", "seconds": float(np.median(times)),
                     "points_per_s": args.points / float(np.median(times))})
    if available():
        with tempfile.TemporaryDirectory() as tmp:
            src, dst = Path(tmp) / "in.pcd", Path(tmp) / "out.pcd"
            write_pcd(src, xyz)
            radius = pcl_factor() * spacing
            times = []
            for _ in range(args.repeat):
                start = time.perf_counter()
                subprocess.run(["pcl_mls_smoothing", str(src), str(dst), "-radius", repr(radius),
                                "-sqr_gauss_param", repr(radius * radius), "-polynomial_order", "2"],
                               check=True, capture_output=True)
                times.append(time.perf_counter() - start)
        rows.append({"method": "pcl_mls_smoothing (whole process)", "seconds": float(np.median(times)),
                     "points_per_s": args.points / float(np.median(times))})
    path = save("smooth_speed", rows, load, {"points": args.points, "repeat": args.repeat, "spacing": spacing})
    print(table(rows, ["method", "seconds", "points_per_s"]))
    print(f"results: {path}")


if __name__ == "__main__":
    main()
