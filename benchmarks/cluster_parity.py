"""The same job on every scheduler: bytes and wall time of this machine's own plan, sync, a
LocalCluster and a real ``dask scheduler`` with plain and tuned ``dask worker`` processes.

The input: ``--copies`` (default 20, about 2.2 M points) side-by-side copies of
``autzen_trim.laz`` as one LAZ file. Each command (``--commands``: ``denoise``, TPDn then
smoothing, and ``run``, which adds PU-Net ×4) runs as a whole ``pcstream`` process with
``--memory`` (default 4 GiB) on:

- ``local``: the default local plan (tasks on threads of the process, or a LocalCluster,
  as the planner chooses);
- ``sync``: ``--scheduler sync``, every task in the process, one at a time;
- ``localcluster``: ``--workers 2 --threads 1``, a LocalCluster of two one-thread worker
  processes;
- ``cluster``: ``--scheduler tcp://…`` on a ``dask scheduler`` and two one-thread
  ``dask worker`` processes (distributed's defaults), each with half the budget as its
  ``--memory-limit``, started on 127.0.0.1 by this script;
- ``tuned``: the same with the workers started by ``pcstream worker`` (the LocalCluster's
  worker settings).

The schedulers take turns, command by command, so that the machine's drift falls on each
alike. A row holds each scheduler's wall seconds, the report's phases, the output's
sha256, and whether every scheduler wrote the same bytes; ``*_over_localcluster`` are
the ratios of the clusters' wall times to the LocalCluster's. JSON to
``benchmarks/results/cluster_parity.json``, where a command's row replaces the same row of
an earlier invocation and the others stay.

    python benchmarks/cluster_parity.py [--copies 20] [--commands denoise,run] [--memory 4GiB] [--force]
                                        [--schedulers local,sync,localcluster,cluster,tuned]
"""
from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path
from typing import Any

from _common import comma_choices, require_quiet_machine, run_process, save, stamp, table, with_earlier_rows

from pcstream.engine.options import RunOptions
from pcstream.testing import dask_cluster, replicate

SOURCE = Path(__file__).resolve().parents[2] / "shared" / "data" / "las" / "autzen_trim.laz"
COMMANDS = ("denoise", "run")
SCHEDULERS = ("local", "sync", "localcluster", "cluster", "tuned")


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
    parser.add_argument("--schedulers", default=",".join(SCHEDULERS), help=f"comma-separated, of {', '.join(SCHEDULERS)}")
    parser.add_argument("--memory", default="4GiB")
    parser.add_argument("--force", action="store_true", help="record even on a busy machine")
    args = parser.parse_args()
    commands = comma_choices(args.commands, COMMANDS, "--commands")
    schedulers = comma_choices(args.schedulers, SCHEDULERS, "--schedulers")
    load = require_quiet_machine(args.force)
    half = f"{RunOptions(memory=args.memory).memory_bytes // 2 // 2**20}MiB"
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        src = work / "input.laz"
        points = replicate(SOURCE, src, args.copies)
        plain, tuned = work / "plain", work / "tuned"
        plain.mkdir()
        tuned.mkdir()
        with (dask_cluster(plain, "--memory-limit", half) as (address, _),
              dask_cluster(tuned, "--memory-limit", half, tuned=True) as (tuned_address, _)):
            flags = {"local": [], "sync": ["--scheduler", "sync"], "localcluster": ["--workers", "2", "--threads", "1"],
                     "cluster": ["--scheduler", address], "tuned": ["--scheduler", tuned_address]}
            for command in commands:
                row: dict[str, Any] = {"command": command, "points": points, **stamp()}
                for name in schedulers:
                    row[name] = measure(command, flags[name], src, args.memory, work)
                    print(f"{command} on {name}: {row[name]['wall_s']:.1f} s", flush=True)
                row["same_bytes"] = len({row[name]["sha256"] for name in schedulers}) == 1
                for name in ("cluster", "tuned"):
                    if name in row and "localcluster" in row:
                        row[f"{name}_over_localcluster"] = row[name]["wall_s"] / row["localcluster"]["wall_s"]
                rows.append(row)
    rows = with_earlier_rows("cluster_parity", rows, key=lambda r: r["command"])
    path = save("cluster_parity", rows, load, {"memory": args.memory, "worker_memory_limit": half,
                                               "source": f"autzen_trim.laz, {args.copies} side-by-side copies (LAZ)"})
    flat = [{"command": r["command"], "points": r["points"],
             **{f"{name}_s": r[name]["wall_s"] for name in SCHEDULERS if name in r},
             **{f"{name} / localcluster": r[f"{name}_over_localcluster"] for name in ("cluster", "tuned")
                if f"{name}_over_localcluster" in r},
             "same bytes": r["same_bytes"], "sha256": next(r[n]["sha256"][:12] for n in SCHEDULERS if n in r)}
            for r in rows]
    print(table(flat, list(dict.fromkeys(k for f in flat for k in f))))
    print(f"results: {path}")


if __name__ == "__main__":
    main()
