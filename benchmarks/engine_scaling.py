"""Engine scaling: time per phase and summed peak memory of `pcstream.engine.run` against input size.

Builds inputs by replicating ../shared/data/las/autzen_trim.laz (110 000 points, LAS 1.2
point format 3) side by side into LAS (or LAZ) files of about 1 M, 4 M and 16 M points, then
runs the identity stage through the whole engine (survey and counting pass, tile store,
per-tile tasks on a LocalCluster, stitch) in a child process per run. Records seconds and
points/s per phase, a plain decode pass of the same file (the reader's own rate, for the
tiling-to-decode ratio), the plan's memory estimate and the summed peak RSS (VmHWM of the
client and every worker). Each input runs ``--repeats`` times (fresh processes; the VM's
speed moves single runs by a third): a row holds the median times, the highest peak, and
the slowest and fastest repeat's tiling rate. Targets: tiling >= 5 M pts/s from LAS and >= 0.6 x the decode rate
from LAZ; total time linear in size (16 M / 1 M <= 17x); summed peak RSS flat and under budget.

    python benchmarks/engine_scaling.py [--copies 9 36 146] [--memory 1GiB] [--format las|laz] [--repeats 3]
                                        [--out NAME] [--force]

Refuses to run while the machine is loaded (1-minute load > 0.5); --force runs anyway for a
smoke test and then records nothing.
"""
from __future__ import annotations

import argparse
import os
import statistics
import tempfile
from pathlib import Path

from _common import require_quiet_machine, run_measured, save, table

from pcstream.testing import replicate

SOURCE = Path(__file__).resolve().parents[2] / "shared" / "data" / "las" / "autzen_trim.laz"

RUN = """
import re, time
from pcstream.engine import run
from pcstream.io import open_reader
if __name__ == "__main__":
    t = time.perf_counter()
    with open_reader({src!r}) as reader:
        decoded = sum(len(chunk) for chunk in reader.chunks(1_000_000))
    decode_s = time.perf_counter() - t
    t = time.perf_counter()
    report = run({src!r}, {dst!r}, stages=("none",), memory={memory!r}, quiet=True)
    est = re.search(r"memory total: estimated ([\\d,]+) MiB", report["plan"]).group(1)
    RESULT = {{"points": report["input_points"], "decoded": decoded, "decode_s": decode_s,
              "seconds": time.perf_counter() - t, "phases": report["seconds"], "tasks": report["tiles"]["tasks"],
              "estimated_mib": int(est.replace(",", "")), "total_peak_mib": report["peak_rss_bytes"]["total"] / 2**20}}
"""


def _median_run(results: list[dict]) -> dict:
    """The repeats of one input as one run: the median of each time (seconds, phases, decode)
    and the highest peak RSS; ``tiling_runs_s`` keeps every repeat's tiling time."""
    def median(values: list[float]) -> float:
        return float(statistics.median(values))
    merged = dict(results[0])
    merged["seconds"] = median([r["seconds"] for r in results])
    merged["decode_s"] = median([r["decode_s"] for r in results])
    merged["phases"] = {k: median([r["phases"][k] for r in results]) for k in results[0]["phases"]}
    merged["total_peak_mib"] = max(r["total_peak_mib"] for r in results)
    merged["tiling_runs_s"] = [r["phases"]["tiling"] for r in results]
    return merged


OUTSIDE_PROCESSING = ("survey", "planning", "tiling", "stitching", "side outputs")


def _row(result: dict, memory: str) -> dict:
    points, phases = result["points"], result["phases"]
    return {"points": points, "tasks": result["tasks"], "repeats": len(result["tiling_runs_s"]),
            "seconds": result["seconds"],
            "Mpts_per_s": points / result["seconds"] / 1e6,
            "decode_Mpts_s": result["decoded"] / result["decode_s"] / 1e6,
            "planning_s": phases["survey"] + phases["planning"], "tiling_s": phases["tiling"],
            "tiling_Mpts_s": points / phases["tiling"] / 1e6,
            "tiling_Mpts_s_slowest": points / max(result["tiling_runs_s"]) / 1e6,
            "tiling_Mpts_s_fastest": points / min(result["tiling_runs_s"]) / 1e6,
            "tiling_to_decode": (points / phases["tiling"]) / (result["decoded"] / result["decode_s"]),
            "processing_s": sum(v for k, v in phases.items() if k not in OUTSIDE_PROCESSING),
            "stitching_s": phases["stitching"],
            "estimated_MiB": result["estimated_mib"], "summed_peak_MiB": result["total_peak_mib"], "budget": memory}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copies", type=int, nargs="+", default=[9, 36, 146], help="copies of autzen_trim per input")
    parser.add_argument("--memory", default="1GiB")
    parser.add_argument("--format", choices=["las", "laz"], default="las")
    parser.add_argument("--repeats", type=int, default=3,
                        help="runs per input, each in a fresh process; the row holds their medians")
    parser.add_argument("--out", help="results name under benchmarks/results/ (default engine_scaling_FORMAT)")
    parser.add_argument("--force", action="store_true", help="run on a loaded machine (a smoke run: nothing recorded)")
    args = parser.parse_args()
    load = require_quiet_machine(args.force)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for copies in args.copies:
            src = Path(tmp) / f"autzen_x{copies}.{args.format}"
            replicate(SOURCE, src, copies)
            code = RUN.format(src=str(src), dst=str(Path(tmp) / f"out.{args.format}"), memory=args.memory)
            rows.append(_row(_median_run([run_measured(code) for _ in range(args.repeats)]), args.memory))
            print(table(rows[-1:], list(rows[-1])), flush=True)
            src.unlink()
    print(table(rows, list(rows[0])))
    if len(rows) > 1:
        print(f"time ratio largest/smallest: {rows[-1]['seconds'] / rows[0]['seconds']:.1f}x for "
              f"{rows[-1]['points'] / rows[0]['points']:.1f}x the points; summed peak RSS "
              f"{min(r['summed_peak_MiB'] for r in rows):.0f}-{max(r['summed_peak_MiB'] for r in rows):.0f} MiB")
    load_end = os.getloadavg()[0]
    if args.force:
        print(f"forced run (load {load:.2f} at start, {load_end:.2f} at end): not recorded")
        return
    print(save(args.out or f"engine_scaling_{args.format}", rows, load,
               {"source": SOURCE.name, "load_average_at_end": load_end}))


if __name__ == "__main__":
    main()
