"""Read / write throughput of LAS, LAZ, PLY and Parquet on >= 5 M-point files from real data.

The main input replicates ../shared/data/las/las_with_several_extra_byte_bloc.laz (697 721
points, LAS 1.4 point format 8 with extra bytes: 41-byte records, LAZ's slowest kind) side by
side; a second replicates autzen_trim.laz (110 000 points, LAS 1.2 point format 3, 34 bytes,
the common airborne layout) for LAS and LAZ only. Each read (chunks of 500 k points) and
write (1 M) runs in its own child process, which records its peak RSS. For LAZ, reference
rows time lazrs's parallel encoder and decoder alone (through laspy) on the same records.
``convert from LAS`` is ``pcstream.convert`` from the uncompressed copy, the batch
converter's job: LAS to LAS/LAZ passes the records through as read (no decode, no packing). Peak RSS of the main input is
also measured at a quarter of the size, to show it does not grow with the file.

Three read rows per format, because LAS and binary PLY chunks are lazy: ``xyz`` is decoded
when the chunk is made, every other attribute is a deferred column decoded (all of the
chunk's columns together, in one pass) the first time any is accessed
(:mod:`pcstream.io.points`). ``read`` is open + every chunk as returned, ``xyz`` included,
attributes untouched. ``read+attrs`` also accesses every attribute of every chunk, so each is
decoded into its own array: what a user gets with everything. ``coordinates`` is
``Reader.coordinates``, what a pass needing only x/y/z uses (the engine's planning passes,
``eval``): a LAZ of point format 6-10 then decompresses only its coordinate layers. Each
child opens the file once before the clock starts, so module imports (laspy, pyproj: ~0.2 s)
are not counted; the file is in the page cache. Every row runs ``--repeats`` times (3) and
holds the median rate with the slowest and fastest run's (the VM's speed moves single runs by
up to a third); the quarter-size input, there for its peak RSS, runs once.

    python benchmarks/io_throughput.py [--copies 8] [--repeats 3] [--force]
"""
from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path
from typing import Any

from _common import require_quiet_machine, run_measured, save, table

from pcstream.testing import replicate

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "las"
SOURCE = DATA / "las_with_several_extra_byte_bloc.laz"
COMMON_SOURCE = DATA / "autzen_trim.laz"
COMMON_COPIES = 50  # 5.5 M points

READ = """
import time, pcstream
pcstream.open({path!r}).close()
t = time.perf_counter(); n = 0
with pcstream.open({path!r}) as r:
    if {op!r} == "coordinates":
        n = sum(len(xyz) for xyz in r.coordinates(500_000))
    else:
        for c in r.chunks(500_000):
            n += len(c)
            if {op!r} == "read+attrs":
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

# A conversion from the uncompressed copy, the batch converter's job: for LAS and LAZ targets
# the records pass through as read (Writer.write_records), so only the encoder is left.
CONVERT = """
import time, pcstream
from pcstream.convert import convert
pcstream.open({src!r}).close()
t = time.perf_counter()
result = convert({src!r}, {dst!r}, chunk_size=1_000_000)
RESULT = {{"points": result.points, "seconds": time.perf_counter() - t}}
"""

# The LAZ decoder's own rate, for reference: laspy's lazrs parallel reader alone.
DECODER = """
import time, laspy
laspy.open({path!r}).close()
t = time.perf_counter(); n = 0
with laspy.open({path!r}, laz_backend=laspy.LazBackend.LazrsParallel) as r:
    for points in r.chunk_iterator(500_000):
        n += len(points)
RESULT = {{"points": n, "seconds": time.perf_counter() - t}}
"""


def _repeated(code: str, repeats: int) -> dict[str, Any]:
    """``code`` run ``repeats`` times, each in a fresh child: the median time, the highest peak
    RSS and the slowest and fastest run's seconds."""
    runs = [run_measured(code) for _ in range(repeats)]
    seconds = [r["seconds"] for r in runs]
    return {"points": runs[0]["points"], "seconds": statistics.median(seconds), "slowest_s": max(seconds),
            "fastest_s": min(seconds), "peak_rss_mib": max(r["peak_rss_mib"] for r in runs)}


def measure(workdir: Path, source: Path, copies: int,
            formats: tuple[str, ...] = ("las", "laz", "ply", "parquet"), repeats: int = 1) -> list[dict[str, object]]:
    base = workdir / f"base_{copies}.las"
    replicate(source, base, copies)
    rows: list[dict[str, object]] = []
    for fmt in formats:
        target = workdir / f"out_{copies}.{fmt}"
        results = {"write": _repeated(WRITE.format(src=str(base), dst=str(target)), repeats)}
        if fmt in ("las", "laz"):
            converted = workdir / f"converted.{fmt}"
            results["convert from LAS"] = _repeated(CONVERT.format(src=str(base), dst=str(converted)), repeats)
            converted.unlink()
        if fmt == "laz":
            results["write (lazrs alone)"] = _repeated(ENCODER.format(src=str(base), dst=str(workdir / "enc.laz")),
                                                       repeats)
            (workdir / "enc.laz").unlink()
        for op in ("read", "read+attrs", "coordinates"):
            results[op] = _repeated(READ.format(path=str(target), op=op), repeats)
        if fmt == "laz":
            results["read (lazrs alone)"] = _repeated(DECODER.format(path=str(target)), repeats)
        for op, result in results.items():
            rows.append({"source": source.name, "format": fmt, "op": op, "points": result["points"],
                         "Mpts/s": result["points"] / result["seconds"] / 1e6,
                         "slowest": result["points"] / result["slowest_s"] / 1e6,
                         "fastest": result["points"] / result["fastest_s"] / 1e6,
                         "peak RSS MiB": result["peak_rss_mib"], "copies": copies, "repeats": repeats})
        target.unlink()
    base.unlink()
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--copies", type=int, default=8, help="replicas of the source (8 → 5.58 M points)")
    parser.add_argument("--repeats", type=int, default=3,
                        help="runs of each row, each in a fresh process; the row holds their median rate")
    parser.add_argument("--force", action="store_true", help="record even on a loaded machine")
    args = parser.parse_args()
    load = require_quiet_machine(args.force)
    with tempfile.TemporaryDirectory() as tmp:
        rows = measure(Path(tmp), SOURCE, args.copies, repeats=args.repeats)
        small = measure(Path(tmp), SOURCE, max(1, args.copies // 4))  # peak RSS only: one run each
        common = measure(Path(tmp), COMMON_SOURCE, COMMON_COPIES, ("las", "laz"), repeats=args.repeats)
    reads = [r for r in rows if str(r["op"]).startswith(("read", "coordinates"))]
    for row in reads:
        twin = next(s for s in small if s["format"] == row["format"] and s["op"] == row["op"])
        row["peak RSS MiB at 1/4 size"] = twin["peak RSS MiB"]
    rows += common
    print(table(rows, ["source", "format", "op", "points", "Mpts/s", "slowest", "fastest", "peak RSS MiB",
                       "peak RSS MiB at 1/4 size"]))
    print(save("io_throughput", rows + small, load))


if __name__ == "__main__":
    main()
