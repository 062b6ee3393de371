"""pcstream against PCL's own programs, as whole processes on the same LiDAR clouds.

The clouds: offset copies of ``autzen_trim.laz`` (``--sizes`` points, default 100 000 and
1 000 000), written once as binary float32 PCD files, the format both read. Each pair runs
a pcstream command and the PCL program it is compared with, one after the other
(``--repeat`` times, default 3), from a fresh process each time, reading the input and
writing a PCD as a user would; the table gives the medians, the ratio pcstream / PCL, and
the peak RSS of each process tree (wait4's largest process; pcstream's job total, summed
over its processes, from its report). pcstream runs at its defaults (``--memory`` 4 GiB,
the plan's choice of processes and threads); the PCL programs are single-threaded.

Pairs (``--pairs``):

* ``sor``: ``pcstream denoise --method sor`` (k 20, 2 σ) against ``pcl_outlier_removal
  -method statistical -mean_k 20 -std_dev_mul 2.0``;
* ``tpdn``: ``pcstream denoise --method tpdn`` against the same PCL SOR program;
* ``radius``: ``pcstream denoise --method radius`` (5 spacings, 8 neighbours) against
  ``pcl_outlier_removal -method radius`` with the same radius and count;
* ``mls``: ``pcstream denoise --method smooth`` against ``pcl_mls_smoothing`` (2nd order,
  radius as ``smooth_tune.py`` chose it).

JSON to ``benchmarks/results/peers.json``, where a row (pair, size) replaces the same row of
an earlier invocation and the others stay, each with its own date and load.

    python benchmarks/peers.py [--sizes 100000,1000000] [--pairs sor,tpdn,radius,mls] [--repeat 3] [--force]
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path
from statistics import median
from typing import Any

from _common import comma_choices, require_quiet_machine, run_process, save, stamp, table, with_earlier_rows
from _peers import available, lidar_cloud, median_spacing, pcl_factor, write_pcd

PAIRS = ("sor", "tpdn", "radius", "mls")
PCL_LABELS = {"sor": "pcl_outlier_removal -method statistical", "tpdn": "pcl_outlier_removal -method statistical",
              "radius": "pcl_outlier_removal -method radius", "mls": "pcl_mls_smoothing"}
SOR_PCL = ["pcl_outlier_removal", "{src}", "{dst}", "-method", "statistical", "-mean_k", "20", "-std_dev_mul", "2.0"]


def commands(pair: str, spacing: float) -> tuple[list[str], list[str]]:
    """(pcstream's command, PCL's) of ``pair``, with ``{src}``, ``{dst}`` and ``{report}`` to fill."""
    pcstream = [sys.executable, "-m", "pcstream", "denoise", "{src}", "-o", "{dst}", "-q", "--report", "{report}",
                "--method"]
    if pair == "sor":
        return pcstream + ["sor"], SOR_PCL
    if pair == "tpdn":
        return pcstream + ["tpdn"], SOR_PCL
    if pair == "radius":
        return pcstream + ["radius"], ["pcl_outlier_removal", "{src}", "{dst}", "-method", "radius",
                                       "-radius", repr(5.0 * spacing), "-min_pts", "8"]
    radius = pcl_factor() * spacing
    return pcstream + ["smooth"], ["pcl_mls_smoothing", "{src}", "{dst}", "-radius", repr(radius),
                                   "-sqr_gauss_param", repr(radius * radius), "-polynomial_order", "2"]


def timed(command: list[str], src: Path, work: Path) -> dict[str, float]:
    dst, report = work / "out.pcd", work / "report.json"
    dst.unlink(missing_ok=True)
    report.unlink(missing_ok=True)
    filled = [part.format(src=src, dst=dst, report=report) for part in command]
    result = run_process(filled)
    if report.exists():
        result["job_peak_mib"] = json.loads(report.read_text())["peak_rss_bytes"]["total"] / 2**20
    return result


def measure(pair: str, points: int, src: Path, spacing: float, repeat: int, work: Path) -> dict[str, Any]:
    ours_cmd, theirs_cmd = commands(pair, spacing)
    ours, theirs = [], []
    for _ in range(repeat):  # interleaved: both see the same machine
        ours.append(timed(ours_cmd, src, work))
        theirs.append(timed(theirs_cmd, src, work))
    row: dict[str, Any] = {"pair": pair, "points": points, **stamp(),
                           "pcstream": " ".join(["pcstream", ours_cmd[3], *ours_cmd[-2:]]), "pcl": PCL_LABELS[pair],
                           "pcstream_s": median(r["seconds"] for r in ours), "pcl_s": median(r["seconds"] for r in theirs),
                           "pcstream_peak_mib": median(r.get("job_peak_mib", r["peak_mib"]) for r in ours),
                           "pcl_peak_mib": median(r["peak_mib"] for r in theirs),
                           "pcstream_runs_s": [r["seconds"] for r in ours], "pcl_runs_s": [r["seconds"] for r in theirs]}
    row["ratio"] = row["pcstream_s"] / row["pcl_s"]
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", default="100000,1000000", help="comma-separated point counts")
    parser.add_argument("--pairs", default=",".join(PAIRS), help=f"comma-separated, of {', '.join(PAIRS)}")
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--force", action="store_true", help="record even on a busy machine")
    args = parser.parse_args()
    pairs = comma_choices(args.pairs, PAIRS, "--pairs")
    missing = [p for p in ("pcl_outlier_removal", "pcl_mls_smoothing") if not available(p)]
    if missing:
        sys.exit(f"{', '.join(missing)} not installed (apt-get install pcl-tools)")
    load = require_quiet_machine(args.force)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for points in (int(s) for s in args.sizes.split(",")):
            xyz = lidar_cloud(points)
            src = work / f"cloud_{points}.pcd"
            write_pcd(src, xyz)
            spacing = median_spacing(xyz, workers=2)
            del xyz
            for pair in pairs:
                rows.append(measure(pair, points, src, spacing, args.repeat, work))
                print(table(rows[-1:], ["pair", "points", "pcstream_s", "pcl_s", "ratio"]), flush=True)
            src.unlink()
    rows = with_earlier_rows("peers", rows, key=lambda r: (r["pair"], r["points"]))
    rows.sort(key=lambda r: (r["points"], PAIRS.index(r["pair"])))
    path = save("peers", rows, load, {"repeat": args.repeat, "source": "autzen_trim.laz, offset copies"})
    print(table(rows, ["pair", "points", "pcstream", "pcl", "pcstream_s", "pcl_s", "ratio", "pcstream_peak_mib",
                       "pcl_peak_mib"]))
    print(f"results: {path}")


if __name__ == "__main__":
    main()
