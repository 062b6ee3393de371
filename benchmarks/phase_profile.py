"""Where a whole ``pcstream`` process spends its time: start-up, each phase of the run, exit.

The clouds: offset copies of ``autzen_trim.laz`` (``--sizes`` points, default 1 000 000),
written once as binary float32 PCD files. Each command runs as a whole process
(``--repeat`` times, medians) with ``--memory`` (default 1 GiB) and ``--report``; the
report's wall seconds per phase (survey, planning, tiling, cluster start, the spacing
pass, each statistic pass, the tiles' final pass, cluster stop, stitching) are listed
beside the process's whole wall time, and what is left is start-up (the interpreter and
the imports), the tile store's removal and exit. ``imports`` is the wall time of a process
that only imports the CLI and the engine.

Commands (``--commands``): ``tpdn`` (``denoise --method tpdn``), ``sor`` (``denoise
--method sor``), ``denoise`` (its default, TPDn then smoothing) and ``run`` (TPDn,
smoothing, PU-Net ×4). JSON to ``benchmarks/results/phase_profile.json``, where a row
(command, size) replaces the same row of an earlier invocation and the others stay, each
with its own date and load.

    python benchmarks/phase_profile.py [--sizes 1000000] [--commands tpdn,sor,run] [--repeat 1] [--force]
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
from _peers import lidar_cloud, write_pcd

ORDER = ("survey", "planning", "tiling", "cluster start", "spacing", "tpdn statistic", "sor statistic",
         "smooth statistic", "tiles", "cluster stop", "stitching", "start-up, clean-up and exit")
COMMANDS = {"tpdn": ["denoise", "--method", "tpdn"], "sor": ["denoise", "--method", "sor"],
            "denoise": ["denoise"], "run": ["run"]}


def profile(command: str, src: Path, memory: str, repeat: int, work: Path) -> dict[str, Any]:
    dst, report_path = work / "out.pcd", work / "report.json"
    runs = []
    for _ in range(repeat):
        dst.unlink(missing_ok=True)
        whole = run_process([sys.executable, "-m", "pcstream", *COMMANDS[command], str(src), "-o", str(dst), "-q",
                             "--memory", memory, "--report", str(report_path)])
        report = json.loads(report_path.read_text())
        phases = dict(report["seconds"])
        phases["start-up, clean-up and exit"] = whole["seconds"] - sum(phases.values())
        runs.append({"wall_s": whole["seconds"], "phases": phases, "output_points": report["output_points"],
                     "job_peak_mib": report["peak_rss_bytes"]["total"] / 2**20, "tasks": report["tiles"]["tasks"],
                     "plan": report["plan"]})
    best = sorted(runs, key=lambda r: r["wall_s"])[len(runs) // 2]  # the median run, whole
    return {"command": command, "wall_s": median(r["wall_s"] for r in runs), "runs_s": [r["wall_s"] for r in runs],
            **{k: best[k] for k in ("phases", "output_points", "job_peak_mib", "tasks", "plan")}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", default="1000000", help="comma-separated point counts")
    parser.add_argument("--commands", default="tpdn,sor,run", help=f"comma-separated, of {', '.join(COMMANDS)}")
    parser.add_argument("--memory", default="1GiB")
    parser.add_argument("--repeat", type=int, default=1)
    parser.add_argument("--force", action="store_true", help="record even on a busy machine")
    args = parser.parse_args()
    commands = comma_choices(args.commands, COMMANDS, "--commands")
    load = require_quiet_machine(args.force)
    imports = median(run_process([sys.executable, "-c", "import pcstream.cli, pcstream.engine"])["seconds"]
                     for _ in range(3))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for points in (int(s) for s in args.sizes.split(",")):
            src = work / f"cloud_{points}.pcd"
            write_pcd(src, lidar_cloud(points))
            for command in commands:
                row = {"points": points, **stamp(),
                       **profile(command, src, args.memory, args.repeat, work)}
                rows.append(row)
                print(f"{command} at {points:,} points: {row['wall_s']:.1f} s", flush=True)
            src.unlink()
    rows = with_earlier_rows("phase_profile", rows, key=lambda r: (r["command"], r["points"]))
    path = save("phase_profile", rows, load, {"repeat": args.repeat, "memory": args.memory, "imports_s": imports,
                                              "source": "autzen_trim.laz, offset copies"})
    named = {k for r in rows for k in r["phases"]}  # the report's JSON sorts its keys: put them in run order
    phase_names = [k for k in ORDER if k in named] + sorted(named - set(ORDER))
    flat = [{"command": r["command"], "points": r["points"], "wall_s": r["wall_s"],
             **{k: r["phases"].get(k, "") for k in phase_names}} for r in rows]
    print(table(flat, ["command", "points", "wall_s", *phase_names]))
    print(f"imports alone: {imports:.2f} s; results: {path}")


if __name__ == "__main__":
    main()
