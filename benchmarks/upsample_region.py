"""PU-Net work on a tile's core only: ``generate(..., region=core)`` against all rows.

Part 1, ``generate``: lone-star.laz cropped to ``--points`` (20 000) points, the central
``--core`` (25 %) of them by Chebyshev XY distance as the region (a tile's core, the rest
its halo); ``generate(xyz, 4.0, threads=2)`` timed with and without ``region``, interleaved
(a, b, a, b, …) in one process after a warm-up, median of ``--repeats``; also the points
made inside the core box by each.
Part 2, the pipeline: ``pcstream run`` (tpdn,punet, sync scheduler) on a ``--run-points``
(50 000) crop with ``--tile-points`` (10 000), this tree against ``--compare-with DIR``
(e.g. ``git archive HEAD pcstream | tar -x -C /tmp/before``), interleaved; wall time and
output point count.

Refuses to record on a loaded machine unless ``--force`` (the result records the load).

    python benchmarks/upsample_region.py --compare-with /tmp/before
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import require_quiet_machine, save  # noqa: E402

SRC = Path(__file__).resolve().parents[2] / "shared" / "data" / "las" / "lone-star.laz"
RUN = ("import sys, time; from pcstream.cli import main; t = time.perf_counter(); rc = main(sys.argv[1:]); "
       "print('WALL', time.perf_counter() - t); sys.exit(rc)")


def cropped(points: int, where: Path) -> tuple[Path, np.ndarray]:
    import laspy

    from pcstream.testing import crop

    path = where / f"lone-star-{points}.las"
    crop(SRC, path, points=points)
    las = laspy.read(path)
    return path, np.column_stack([las.x, las.y, las.z]) - [las.header.mins]


def bench_generate(xyz: np.ndarray, core: float, repeats: int) -> dict[str, float]:
    from pcstream.upsampling import generate

    centre = (xyz[:, :2].min(0) + xyz[:, :2].max(0)) / 2
    cheb = np.abs(xyz[:, :2] - centre).max(1)
    half = float(np.quantile(cheb, core))
    region = cheb <= half
    generate(xyz[:5000], 4.0, threads=2)
    times: dict[str, list[float]] = {"all": [], "region": []}
    made = {}
    for _ in range(repeats):
        for name, reg in (("all", None), ("region", region)):
            start = time.perf_counter()
            new = generate(xyz, 4.0, region=reg, threads=2)
            times[name].append(time.perf_counter() - start)
            made[name] = int((np.abs(new[:, :2] - centre).max(1) <= half).sum())
    return {"points": len(xyz), "core_points": int(region.sum()), "seconds_all": float(np.median(times["all"])),
            "seconds_region": float(np.median(times["region"])), "core_made_all": made["all"],
            "core_made_region": made["region"]}


def bench_run(path: Path, tree: str | None, tile_points: int, out: Path) -> tuple[float, int]:
    import laspy

    env = dict(os.environ, PYTHONPATH=tree) if tree else dict(os.environ)
    args = ["run", str(path), "-o", str(out), "--stages", "tpdn,punet", "--tile-points", str(tile_points),
            "--scheduler", "sync", "--threads", "2", "--restart", "-q"]
    proc = subprocess.run([sys.executable, "-c", RUN, *args], env=env, capture_output=True, text=True,
                          check=True, cwd=tempfile.gettempdir())
    wall = float(proc.stdout.split("WALL")[-1].split()[0])
    return wall, laspy.read(out).header.point_count


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=20_000)
    parser.add_argument("--core", type=float, default=0.25)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--run-points", type=int, default=50_000)
    parser.add_argument("--tile-points", type=int, default=10_000)
    parser.add_argument("--compare-with", help="another pcstream tree for the pipeline part (skipped without)")
    parser.add_argument("--force", action="store_true", help="record even on a loaded machine")
    args = parser.parse_args()
    load = require_quiet_machine(args.force)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        _, xyz = cropped(args.points, Path(tmp))
        rows.append({"part": "generate", **bench_generate(xyz, args.core, args.repeats)})
        print(rows[-1])
        if args.compare_with:
            path, _ = cropped(args.run_points, Path(tmp))
            for rep in range(args.repeats):
                for name, tree in (("before", args.compare_with), ("after", None)):
                    wall, count = bench_run(path, tree, args.tile_points, Path(tmp) / f"{name}.las")
                    rows.append({"part": "run", "tree": name, "repeat": rep, "seconds": wall, "output_points": count})
                    print(rows[-1])
    end = os.getloadavg()[0]
    print(f"load average: {load:.2f} at start, {end:.2f} at end")
    print(f"written {save('upsample_region', rows, load, {'load_average_at_end': end, 'forced': load > 0.5})}")


if __name__ == "__main__":
    main()
