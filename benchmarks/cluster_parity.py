"""The same job on three schedulers: bytes and wall time of this machine's own plan, a
LocalCluster and a real ``dask scheduler`` with ``dask worker`` processes.

The input: ``--copies`` (default 20, about 2.2 M points) side-by-side copies of
``autzen_trim.laz`` as one LAZ file. Each command (``--commands``: ``denoise``, TPDn then
smoothing, and ``run``, which adds PU-Net ×4) runs as a whole ``pcstream`` process with
``--memory`` (default 4 GiB) on:

- ``local``: the default local plan (tasks on threads of the process, or a LocalCluster,
  as the planner chooses);
- ``localcluster``: ``--workers 2 --threads 1``, a LocalCluster of two one-thread worker
  processes;
- ``cluster``: ``--scheduler tcp://…`` on a ``dask scheduler`` and two one-thread
  ``dask worker`` processes, each with half the budget as its ``--memory-limit``, started
  on 127.0.0.1 by this script.

The schedulers take turns, command by command, so that the machine's drift falls on each
alike. A row holds each scheduler's wall seconds, the report's phases, the output's
sha256, and whether every scheduler wrote the same bytes; ``cluster_over_localcluster``
is the ratio of their wall times. JSON to ``benchmarks/results/cluster_parity.json``.

    python benchmarks/cluster_parity.py [--copies 20] [--commands denoise,run] [--memory 4GiB] [--force]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

from _common import comma_choices, require_quiet_machine, run_process, save, stamp, table

from pcstream.engine.options import RunOptions
from pcstream.testing import dask_cluster, replicate

SOURCE = Path(__file__).resolve().parents[2] / "shared" / "data" / "las" / "autzen_trim.laz"
COMMANDS = ("denoise", "run")
SCHEDULERS = ("local", "localcluster", "cluster")


def measure(command: str, scheduler: list[str], src: Path, memory: str, work: Path) -> dict[str, Any]:
    dst, report_path = work / "out.laz", work / "report.json"
    dst.unlink(missing_ok=True)
    whole = run_process([sys.executable, "-m", "pcstream", command, str(src), "-o", str(dst), "-q",
                         "--memory", memory, "--report", str(report_path), *scheduler])
    report = json.loads(report_path.read_text())
    return {"wall_s": whole["seconds"], "phases": report["seconds"], "output_points": report["output_points"],
            "tasks": report["tiles"]["tasks"], "job_peak_mib": report["peak_rss_bytes"]["total"] / 2**20,
            "sha256": hashlib.sha256(dst.read_bytes()).hexdigest()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--copies", type=int, default=20, help="copies of autzen_trim.laz in the input")
    parser.add_argument("--commands", default="denoise,run", help=f"comma-separated, of {', '.join(COMMANDS)}")
    parser.add_argument("--memory", default="4GiB")
    parser.add_argument("--force", action="store_true", help="record even on a busy machine")
    args = parser.parse_args()
    commands = comma_choices(args.commands, COMMANDS, "--commands")
    load = require_quiet_machine(args.force)
    half = f"{RunOptions(memory=args.memory).memory_bytes // 2 // 2**20}MiB"
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        src = work / "input.laz"
        points = replicate(SOURCE, src, args.copies)
        with dask_cluster(work, "--memory-limit", half) as (address, _):
            flags = {"local": [], "localcluster": ["--workers", "2", "--threads", "1"],
                     "cluster": ["--scheduler", address]}
            for command in commands:
                row: dict[str, Any] = {"command": command, "points": points, **stamp()}
                for name in SCHEDULERS:
                    row[name] = measure(command, flags[name], src, args.memory, work)
                    print(f"{command} on {name}: {row[name]['wall_s']:.1f} s", flush=True)
                row["same_bytes"] = len({row[name]["sha256"] for name in SCHEDULERS}) == 1
                row["cluster_over_localcluster"] = row["cluster"]["wall_s"] / row["localcluster"]["wall_s"]
                rows.append(row)
    path = save("cluster_parity", rows, load, {"memory": args.memory, "worker_memory_limit": half,
                                               "source": f"autzen_trim.laz, {args.copies} side-by-side copies (LAZ)"})
    flat = [{"command": r["command"], "points": r["points"],
             **{f"{name}_s": r[name]["wall_s"] for name in SCHEDULERS},
             "cluster / localcluster": r["cluster_over_localcluster"], "same bytes": r["same_bytes"],
             "sha256": r["local"]["sha256"][:12]} for r in rows]
    print(table(flat, list(flat[0])))
    print(f"results: {path}")


if __name__ == "__main__":
    main()
