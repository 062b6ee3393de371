"""Run the engine on a Dask cluster: here a LocalCluster started by this script; on a real
cluster pass the address of its scheduler instead (workers started with ``pcstream worker
tcp://HOST:PORT``, seeing the output folder or given ``tile_store="s3://..."``; see
docs/cluster.md).

    python examples/run_on_cluster.py ../shared/data/las/autzen_trim.laz out.laz [--workers 2]
"""
from __future__ import annotations

import argparse

from distributed import LocalCluster

from pcstream.engine import run, summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("src", help="input LAS/LAZ")
    parser.add_argument("dst", help="output LAS/LAZ")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    with LocalCluster(n_workers=args.workers, threads_per_worker=1, dashboard_address=None) as cluster:
        report = run(args.src, args.dst, stages=("sor",), scheduler=cluster.scheduler_address, quiet=True)
    print(summary(report))


if __name__ == "__main__":
    main()
