"""Read / write throughput of LAS, LAZ, PLY and Parquet on a >= 5 M-point file from real data.

Builds the input by replicating ../shared/data/las/las_with_several_extra_byte_bloc.laz
(697 721 points, LAS 1.4 point format 8 with extra bytes) side by side, then times each
read (chunks of 500 k points) and write (1 M) in its own child process and records its peak RSS.
For LAZ, a reference row times lazrs's parallel encoder alone on the same records.
Peak RSS is also measured at a quarter of the size, to show it does not grow with the file.

Two read rows per format, because LAS and binary PLY chunks are lazy: ``xyz`` is decoded
when the chunk is made, every other attribute is a deferred column decoded (all of the
chunk's columns together, in one pass) the first time any is accessed
(:mod:`pcstream.io.points`). ``read`` is open + every chunk as returned, ``xyz`` included,
attributes untouched: what a pass needing only coordinates costs (the read targets refer to
it). ``read+attrs`` also accesses every attribute of every chunk, so each is decoded into its
own array: what a user gets with everything. Each child opens the file once before the clock
starts, so module imports (laspy, pyproj: ~0.2 s) are not counted; the file is in the page cache.

    python benchmarks/io_throughput.py [--copies 8] [--force]
"""
from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from _common import require_quiet_machine, run_measured, save, table

from pcstream.testing import replicate

SOURCE = Path(__file__).resolve().parents[2] / "shared" / "data" / "las" / "las_with_several_extra_byte_bloc.laz"

READ = """
import time, pcstream
pcstream.open({path!r}).close()
t = time.perf_counter(); n = 0
with pcstream.open({path!r}) as r:
    for c in r.chunks(500_000):
        n += len(c)
        if {attrs!r}:
            for values in c.attrs.values():
                pass
RESULT = {{"points": n, "seconds": time.perf_counter() - t}}
"""

# One 1 M-point chunk, its attributes decoded, is held and written repeatedly, so the timing
# is the writer's alone.
WRITE = """
import time, pcstream
from pcstream.io import open_writer
with pcstream.open({src!r}) as r:
    header, total = r.header, r.count
    chunk = next(r.chunks(1_000_000))
for values in chunk.attrs.values():
    pass
t = time.perf_counter()
with open_writer({dst!r}, header) as w:
    for start in range(0, total, len(chunk)):
        w.write(chunk.take(slice(0, min(len(chunk), total - start))))
RESULT = {{"points": w.count, "seconds": time.perf_counter() - t}}
"""

# The LAZ encoder's own rate, for reference: the same 1 M raw records, already packed,
# handed straight to laspy's lazrs parallel writer (no pcstream code on the path).
ENCODER = """
import time, laspy
with laspy.open({src!r}) as r:
    header, total = r.header, r.header.point_count
    points = r.read_points(1_000_000)
t = time.perf_counter()
with laspy.open({dst!r}, mode="w", header=header, do_compress=True, laz_backend=laspy.LazBackend.LazrsParallel) as w:
    for start in range(0, total, len(points)):
        w.write_points(points[:min(len(points), total - start)])
RESULT = {{"points": total, "seconds": time.perf_counter() - t}}
"""


def measure(workdir: Path, copies: int) -> list[dict[str, object]]:
    base = workdir / f"base_{copies}.las"
    replicate(SOURCE, base, copies)
    rows: list[dict[str, object]] = []
    for fmt in ("las", "laz", "ply", "parquet"):
        target = workdir / f"out_{copies}.{fmt}"
        results = {"write": run_measured(WRITE.format(src=str(base), dst=str(target)))}
        if fmt == "laz":
            results["write (lazrs alone)"] = run_measured(ENCODER.format(src=str(base), dst=str(workdir / "enc.laz")))
            (workdir / "enc.laz").unlink()
        for op, attrs in (("read", False), ("read+attrs", True)):
            results[op] = run_measured(READ.format(path=str(target), attrs=attrs))
        for op, result in results.items():
            rows.append({"format": fmt, "op": op, "points": result["points"],
                         "Mpts/s": result["points"] / result["seconds"] / 1e6,
                         "peak RSS MiB": result["peak_rss_mib"], "copies": copies})
        target.unlink()
    base.unlink()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copies", type=int, default=8, help="replicas of the source (8 → 5.58 M points)")
    parser.add_argument("--force", action="store_true", help="record even on a loaded machine")
    args = parser.parse_args()
    load = require_quiet_machine(args.force)
    with tempfile.TemporaryDirectory() as tmp:
        rows = measure(Path(tmp), args.copies)
        small = measure(Path(tmp), max(1, args.copies // 4))
    reads = [r for r in rows if not r["op"].startswith("write")]
    for row in reads:
        twin = next(s for s in small if s["format"] == row["format"] and s["op"] == row["op"])
        row["peak RSS MiB at 1/4 size"] = twin["peak RSS MiB"]
    print(table(rows, ["format", "op", "points", "Mpts/s", "peak RSS MiB", "peak RSS MiB at 1/4 size"]))
    print(save("io_throughput", rows + small, load))


if __name__ == "__main__":
    main()
