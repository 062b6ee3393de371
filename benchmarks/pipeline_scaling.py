"""Pipeline scaling: `pcstream run` with the default stages (tpdn, smooth, punet) against input size and budget.

Builds inputs of 0.25 M, 1 M and 4 M points from ../shared/data/las/lone-star.laz (518 862
points) and las_with_several_extra_byte_bloc.laz (697 721): a file larger than the source is
replicated side by side (pcstream.testing.replicate), then every input is cropped to exactly
the wanted count (the points nearest the centre in XY, Chebyshev distance). Each run goes
through the whole engine (survey and counting pass, tile store, TPDn's global-statistic
pass, per-tile tasks on a LocalCluster, stitch) in a child process, at --memory 1GiB and
1.6GiB (the paper's figure). Records wall time per phase, per-stage task seconds (summed
over tasks), output count, the plan's estimate and the summed peak RSS (VmHWM of the client
and every worker). Targets: time(4 M) / time(1 M) <= 4.4; summed peak RSS under the budget
and flat in the size; a 1 M-point input gives its ~4 M-point output within 5 minutes.

    python benchmarks/pipeline_scaling.py [--sizes 0.25 1 4] [--files lone-star las_with_several_extra_byte_bloc]
        [--memory 1GiB 1.6GiB] [--bracket] [--force]

With ``--bracket`` every size below the largest runs again after the largest, and the ratio
takes the mean of its two runs: the VM's speed drifts by up to a third within the hour (a
1 M run took 95 s, and 123 s 50 minutes later, with the same plan and code), which a ratio of
two runs minutes apart takes in whole.

The full matrix (3 sizes x 2 files x 2 budgets) takes about 1.5 h on 2 cores. A run that
fails is recorded as a row with its error (the job's last message) and the matrix goes on;
the results file is rewritten after every row, so an interrupted matrix keeps what it
measured (--out names it, default pipeline_scaling). Refuses to run while the machine is
loaded (1-minute load > 0.5); --force runs anyway and records nothing.
"""
from __future__ import annotations

import argparse
import math
import os
import subprocess
import tempfile
from pathlib import Path

import laspy
from _common import require_quiet_machine, run_measured, save, table

from pcstream.testing import crop, replicate

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "las"
FILES = {"lone-star": "lone-star.laz", "las_with_several_extra_byte_bloc": "las_with_several_extra_byte_bloc.laz"}

RUN = """
import re, time
from pcstream.engine import run
if __name__ == "__main__":
    t = time.perf_counter()
    report = run({src!r}, {dst!r}, memory={memory!r}, quiet=True)
    est = re.search(r"memory total: estimated ([\\d,]+) MiB", report["plan"]).group(1)
    RESULT = {{"points": report["input_points"], "output": report["output_points"],
              "seconds": time.perf_counter() - t, "phases": report["seconds"], "tasks": report["tiles"]["tasks"],
              "stages": {{k: v["seconds"] for k, v in report["stages"].items()}},
              "removed": report["stages"].get("tpdn", {{}}).get("removed", 0),
              "estimated_mib": int(est.replace(",", "")), "total_peak_mib": report["peak_rss_bytes"]["total"] / 2**20,
              "peaks_mib": [(k.split(" ")[0], round(v / 2**20))
                            for k, v in report["peak_rss_bytes"]["processes"].items()],
              "client_by_phase_mib": {{k: round(v / 2**20) for k, v in report["peak_rss_bytes"]["client_by_phase"].items()}}}}
"""


def build_input(src: Path, points: int, dst: Path) -> Path:
    """``points`` points of ``src`` (replicated when it has fewer) nearest its XY centre, as LAS ``dst``."""
    count = laspy.open(src).header.point_count
    if points > count:
        big = dst.with_name(dst.stem + "_replicated.las")
        replicate(src, big, math.ceil(points / count))
        crop(big, dst, points=points)
        big.unlink()
    else:
        crop(src, dst, points=points)
    return dst


def _row(name: str, result: dict, memory: str) -> dict:
    phases, stages = result["phases"], result["stages"]
    return {"file": name, "points": result["points"], "budget": memory, "tasks": result["tasks"],
            "seconds": result["seconds"], **{f"{k}_s": v for k, v in phases.items()},
            **{f"{k}_task_s": v for k, v in stages.items()}, "removed": result["removed"],
            "output": result["output"], "estimated_MiB": result["estimated_mib"],
            "summed_peak_MiB": result["total_peak_mib"],
            "peaks_MiB": " + ".join(f"{k} {v}" for k, v in result["peaks_mib"]),
            "client_after_MiB": " / ".join(f"{k} {v}" for k, v in result["client_by_phase_mib"].items())}


def _failed(name: str, points: int, memory: str, exc: subprocess.CalledProcessError) -> dict:
    lines = [line for line in (exc.stderr or "").strip().splitlines() if line.strip()]
    return {"file": name, "points": points, "budget": memory, "error": lines[-1] if lines else f"exit {exc.returncode}"}


def _verdicts(rows: list[dict]) -> list[str]:
    """The targets per (file, budget): a size run more than once (``--bracket``) counts with the
    mean of its runs for the ratio and its slowest run for the 5-minute target."""
    lines = [f"{r['file']} {r['points']:,} @ {r['budget']}: FAILED: {r['error']}" for r in rows if "error" in r]
    rows = [r for r in rows if "error" not in r]
    for (name, memory) in sorted({(r["file"], r["budget"]) for r in rows}):
        mine = [r for r in rows if r["file"] == name and r["budget"] == memory]
        runs = {size: [r for r in mine if round(r["points"] / 1e6, 2) == size] for size in {round(r["points"] / 1e6, 2) for r in mine}}
        mean = {size: sum(r["seconds"] for r in group) / len(group) for size, group in runs.items()}
        if 1.0 in runs and 4.0 in runs:
            lines.append(f"{name} @ {memory}: time(4 M)/time(1 M) = {mean[4.0] / mean[1.0]:.2f} (target <= 4.4; 1 M: "
                         + " / ".join(f"{r['seconds']:.0f}" for r in runs[1.0]) + " s)")
        if 1.0 in runs:
            slowest = max(runs[1.0], key=lambda r: r["seconds"])
            lines.append(f"{name} @ {memory}: 1 M -> {slowest['output']:,} points in {slowest['seconds']:.0f} s"
                         " (target <= 300 s)")
        peaks = [r["summed_peak_MiB"] for r in mine]
        lines.append(f"{name} @ {memory}: summed peak RSS {min(peaks):.0f}-{max(peaks):.0f} MiB (budget {memory})")
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=float, nargs="+", default=[0.25, 1.0, 4.0], help="input sizes, M points")
    parser.add_argument("--files", nargs="+", choices=list(FILES), default=list(FILES))
    parser.add_argument("--memory", nargs="+", default=["1GiB", "1.6GiB"])
    parser.add_argument("--out", default="pipeline_scaling", help="results name under benchmarks/results/")
    parser.add_argument("--bracket", action="store_true",
                        help="run every size below the largest again after it; the ratio uses the mean")
    parser.add_argument("--force", action="store_true", help="run on a loaded machine (a smoke run: nothing recorded)")
    args = parser.parse_args()
    load = require_quiet_machine(args.force)
    rows: list[dict] = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.files:
            inputs = {size: build_input(DATA / FILES[name], round(size * 1e6), Path(tmp) / f"{name}_{size}M.las")
                      for size in args.sizes}
            # with --bracket the sizes below the largest run again after it: the VM's speed drifts
            # by up to a third within the hour, and the mean of a run before and one after cancels
            # a steady drift out of the ratio
            again = sorted(args.sizes)[:-1] if args.bracket else []
            for size in list(args.sizes) + again:
                for memory in args.memory:
                    try:
                        result = run_measured(RUN.format(src=str(inputs[size]), dst=str(Path(tmp) / "out.las"),
                                                         memory=memory))
                        rows.append(_row(name, result, memory))
                    except subprocess.CalledProcessError as exc:
                        rows.append(_failed(name, round(size * 1e6), memory, exc))
                    print(table(rows[-1:], list(rows[-1])), flush=True)
                    if not args.force:
                        save(args.out, rows, load, {"sources": list(FILES.values()), "complete": False})
            for path in inputs.values():
                path.unlink()
    columns = list(dict.fromkeys(k for row in rows for k in row))
    print(table(rows, columns))
    print("\n".join(_verdicts(rows)))
    load_end = os.getloadavg()[0]
    if args.force:
        print(f"forced run (load {load:.2f} at start, {load_end:.2f} at end): not recorded")
        return
    print(save(args.out, rows, load, {"sources": list(FILES.values()), "complete": True, "load_average_at_end": load_end}))


if __name__ == "__main__":
    main()
