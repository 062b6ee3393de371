"""Scaling on paper: a 1-billion-point LAZ job on 8, 64 and 512 workers, projected from costs
measured here.

Measures, on this machine:

- one real job: ``pcstream run`` with the default stages (tpdn, smooth, punet) on
  ../shared/data/las/autzen_trim.laz on a LocalCluster, its tile store kept: task-seconds
  per input point (every pass), points per task, the store's bytes per input point, and
  the output's size;
- the client's tiling and stitching rates at scale: the identity stage on ``--io-copies``
  (default 36, ~4 M points) side-by-side copies of that file, as LAZ (the small job's own
  rates are dominated by fixed costs);
- the scheduler: how many tasks per second a distributed scheduler runs end to end (2 000
  no-op tasks on one worker process: an upper bound on what it sustains).

Then projects the job at ``--points`` (default 1e9) with the same tiles: tasks per pass, the
scheduler's time for them, the store's size and the bytes read and written (at
``--bandwidth`` GB/s of shared storage), the compute time on W workers of ``--cores``
cores each, and the wall time: the client's serial tiling and stitching plus the largest of
compute, scheduler and storage. The first bottleneck is the term that dominates.

    python benchmarks/cluster_model.py [--points 1e9] [--workers 8 64 512] [--cores 2] [--bandwidth 1.0] [--force]

Writes results/cluster_model.json. Refuses to run while the machine is loaded (1-minute load
> 0.5); --force runs anyway and records nothing.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from _common import require_quiet_machine, save, table

from pcstream.stages import get_stage
from pcstream.testing import replicate
from pcstream.tiling.store import stored_bytes

SOURCE = Path(__file__).resolve().parents[2] / "shared" / "data" / "las" / "autzen_trim.laz"
NOOP_TASKS = 2000


def measure_job(source: Path, *options: str) -> dict[str, Any]:
    """One run of ``source`` on a LocalCluster (default stages, or ``options``): its report
    and its tile store's size."""
    with tempfile.TemporaryDirectory() as tmp:
        store, report = Path(tmp) / "store", Path(tmp) / "report.json"
        subprocess.run([sys.executable, "-m", "pcstream", "run", str(source), "-o", str(Path(tmp) / "out.laz"),
                        "--tile-store", str(store), "--keep-tiles", "--report", str(report), "-q", *options],
                       check=True)
        data = json.loads(report.read_text())
        data["store_bytes"] = stored_bytes(store)
    return data


def client_rates(source: Path, copies: int) -> tuple[float, float]:
    """(tiling, stitching) points per second of the client, on ``copies`` copies of ``source``."""
    with tempfile.TemporaryDirectory() as tmp:
        big = Path(tmp) / "big.laz"
        replicate(source, big, copies)
        job = measure_job(big, "--stages", "none", "--memory", "2GiB")
    return job["input_points"] / job["seconds"]["tiling"], job["output_points"] / job["seconds"]["stitching"]


def _noop(x: int) -> int:
    return x


def scheduler_rate() -> float:
    """Tasks per second a LocalCluster's scheduler runs end to end (no-op tasks, one worker)."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            Client(cluster) as client:
        client.gather(client.map(_noop, range(100), key=[f"warm-{i}" for i in range(100)]))
        start = time.perf_counter()
        client.gather(client.map(_noop, range(NOOP_TASKS), key=[f"noop-{i}" for i in range(NOOP_TASKS)]))
        return NOOP_TASKS / (time.perf_counter() - start)


def passes(report: dict[str, Any]) -> int:
    """Passes over the tasks of a default run: the spacing pass, one per global statistic, the final one."""
    stages = [get_stage(name) for name in report["config"]["stages"]]
    return int(any(s.uses_spacing for s in stages)) + sum(s.global_stat is not None for s in stages) + 1


def project(job: dict[str, Any], rate: float, io: tuple[float, float], points: float, workers: int, cores: int,
            bandwidth_gbs: float) -> dict[str, Any]:
    n = job["input_points"]
    scale = points / n
    task_seconds = sum(t["seconds"] for t in job["stages"].values())  # every pass's, summed over tasks
    tasks = job["tiles"]["tasks"] * scale
    every_pass = passes(job) * tasks
    store_gb = job["store_bytes"] * scale / 1e9
    io_gb = store_gb * (1 + passes(job))  # written once, read by every pass
    terms = {
        "compute": task_seconds * scale / (workers * cores),
        "scheduler": every_pass / rate,
        "storage": io_gb / bandwidth_gbs,
    }
    serial = points / io[0] + job["output_points"] * scale / io[1]
    parallel = max(terms.values())
    bottleneck = "client tiling + stitching" if serial > parallel else max(terms, key=lambda k: terms[k])
    return {"workers": workers, "cores_per_worker": cores, "tasks_per_pass": round(tasks), "passes": passes(job),
            "store_GB": round(store_gb, 1), "io_GB": round(io_gb, 1), "compute_h": terms["compute"] / 3600,
            "scheduler_h": terms["scheduler"] / 3600, "storage_h": terms["storage"] / 3600,
            "client_serial_h": serial / 3600, "wall_h": (serial + parallel) / 3600, "first_bottleneck": bottleneck}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=float, default=1e9)
    parser.add_argument("--workers", type=int, nargs="+", default=[8, 64, 512])
    parser.add_argument("--cores", type=int, default=2, help="cores per worker")
    parser.add_argument("--bandwidth", type=float, default=1.0, help="shared storage bandwidth, GB/s")
    parser.add_argument("--io-copies", type=int, default=36, help="copies of the source for the client's rates")
    parser.add_argument("--force", action="store_true")
    args = parser.parse_args()
    if not SOURCE.exists():
        sys.exit(f"missing {SOURCE}")
    load = require_quiet_machine(args.force)
    job = measure_job(SOURCE)
    io = client_rates(SOURCE, args.io_copies)
    rate = scheduler_rate()
    rows = [project(job, rate, io, args.points, w, args.cores, args.bandwidth) for w in args.workers]
    measured = {"source": SOURCE.name, "input_points": job["input_points"], "output_points": job["output_points"],
                "tasks": job["tiles"]["tasks"], "stage_task_seconds": {k: round(v["seconds"], 1) for k, v in job["stages"].items()},
                "wall_seconds": job["seconds"], "store_bytes_per_input_point": job["store_bytes"] / job["input_points"],
                "scheduler_tasks_per_s": rate, "client_tiling_points_per_s": io[0],
                "client_stitching_points_per_s": io[1], "io_copies": args.io_copies}
    print(json.dumps(measured, indent=1))
    columns = ["workers", "tasks_per_pass", "passes", "store_GB", "io_GB", "compute_h", "scheduler_h", "storage_h",
               "client_serial_h", "wall_h", "first_bottleneck"]
    print(table(rows, columns))
    if not args.force:
        print("saved", save("cluster_model", rows, load, {"measured": measured, "points": args.points,
                                                          "bandwidth_GBps": args.bandwidth}))


if __name__ == "__main__":
    main()
