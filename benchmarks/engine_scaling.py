"""Engine scaling: time and peak memory of `pcstream.engine.run` against input size.

Builds inputs by replicating ../shared/data/las/autzen_trim.laz (110 000 points, LAS 1.2
point format 3) side by side into LAS files of growing size, then runs the identity stage
through the whole engine (survey, counting pass, tile store, per-tile tasks, stitch) in a
child process per run, on a LocalCluster and on the sync scheduler under each --memory budget.
Records points/s per phase, tiles, the plan's memory estimate and the measured
summed peak RSS (VmHWM of the client and every worker), which should stay flat in size.

    python benchmarks/engine_scaling.py [--copies 4 16 32] [--memory 640MiB 1GiB] [--force]
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from _common import require_quiet_machine, run_measured, save, table

from pcstream.testing import replicate

SOURCE = Path(__file__).resolve().parents[2] / "shared" / "data" / "las" / "autzen_trim.laz"

RUN = """
import re, time
from pcstream.engine import run
if __name__ == "__main__":
    t = time.perf_counter()
    report = run({src!r}, {dst!r}, stages=("none",), memory={memory!r}, scheduler={scheduler!r}, quiet=True)
    est = re.search(r"memory total: estimated ([\\d,]+) MiB", report["plan"]).group(1)
    RESULT = {{"points": report["input_points"], "seconds": time.perf_counter() - t, "phases": report["seconds"],
              "tasks": report["tiles"]["tasks"], "estimated_mib": int(est.replace(",", "")),
              "peaks_mib": {{k: v / 2**20 for k, v in report["peak_rss_bytes"]["processes"].items()}},
              "total_peak_mib": report["peak_rss_bytes"]["total"] / 2**20}}
"""


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copies", type=int, nargs="+", default=[4, 16, 32])
    parser.add_argument("--memory", nargs="+", default=["640MiB", "1GiB"])
    parser.add_argument("--force", action="store_true", help="record even on a loaded machine")
    args = parser.parse_args()
    load = require_quiet_machine(args.force)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for copies in args.copies:
            src = Path(tmp) / f"autzen_x{copies}.las"
            replicate(SOURCE, src, copies)
            for memory, scheduler in [(m, s) for m in args.memory for s in ("local", "sync")]:
                result = run_measured(RUN.format(src=str(src), dst=str(Path(tmp) / "out.las"),
                                                 memory=memory, scheduler=scheduler))
                phases = result["phases"]
                rows.append({"points": result["points"], "scheduler": scheduler, "tasks": result["tasks"],
                             "seconds": result["seconds"], "Mpts_per_s": result["points"] / result["seconds"] / 1e6,
                             "tiling_s": phases["tiling"], "processing_s": phases["processing"],
                             "stitching_s": phases["stitching"], "estimated_MiB": result["estimated_mib"],
                             "summed_peak_MiB": result["total_peak_mib"], "client_peak_MiB": result["peak_rss_mib"],
                             "budget": memory})
                print(table(rows[-1:], list(rows[-1])), flush=True)
    print(table(rows, list(rows[0])))
    print(save("engine_scaling", rows, load, {"source": SOURCE.name}))


if __name__ == "__main__":
    main()
