"""Helpers for tests and benchmarks: large inputs built from real files, raw LAS records,
a real Dask cluster on loopback."""
from __future__ import annotations

import math
import os
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from pcstream.io import DEFAULT_CHUNK_POINTS, open_reader, open_writer
from pcstream.io.las_meta import parse_records

__all__ = ["replicate", "crop", "las_records", "default_sigint", "free_port", "dask_cluster"]

Records = list[tuple[str, int, bytes]]


def replicate(src: str | os.PathLike[str], dst: str | os.PathLike[str], copies: int, *,
              chunk_size: int = DEFAULT_CHUNK_POINTS) -> int:
    """Write ``copies`` side-by-side copies of ``src`` into ``dst`` (a square grid in XY).

    Each copy is shifted by a whole multiple of the source's XY extent (rounded up to the
    LAS scale, so raw integers stay integers); attributes are copied unchanged. Streamed:
    memory stays at one chunk. Returns the number of points written.
    """
    if copies < 1:
        raise ValueError(f"copies: expected at least 1, got {copies}")
    with open_reader(src) as reader:
        header = reader.header
        if header.bounds is None:
            raise ValueError(f"{src}: replicate needs a source with header bounds (LAS/LAZ)")
        step = np.ceil((header.bounds[1][:2] - header.bounds[0][:2]) * 1.01 + 1.0)
        side = math.ceil(math.sqrt(copies))
        with open_writer(dst, header) as writer:
            for k in range(copies):
                shift = np.array([k % side * step[0], k // side * step[1], 0.0])
                for chunk in reader.chunks(chunk_size):
                    chunk.xyz += shift
                    writer.write(chunk)
    return writer.count


def crop(src: str | os.PathLike[str], dst: str | os.PathLike[str], *, size: tuple[float, float] | None = None,
         points: int | None = None) -> int:
    """Write the points of LAS/LAZ ``src`` nearest its XY centre to ``dst`` (LAS), unchanged.

    ``size``: (x, y) extent of a box centred on the median XY; or ``points``: that many
    points, nearest the centre of the bounds in Chebyshev distance. Returns the count written.
    """
    import laspy

    if (size is None) == (points is None):
        raise ValueError("size, points: expected exactly one of them")
    las = laspy.read(src)
    xy = np.c_[las.x, las.y]
    if size is not None:
        offset = np.abs(xy - np.median(xy, axis=0))
        keep = np.flatnonzero((offset[:, 0] < size[0] / 2) & (offset[:, 1] < size[1] / 2))
    else:
        centre = (xy.min(axis=0) + xy.max(axis=0)) / 2
        keep = np.sort(np.argsort(np.abs(xy - centre).max(axis=1), kind="stable")[:points])
    out = laspy.LasData(las.header)
    out.points = las.points[keep]
    out.write(dst)
    return len(keep)


def las_records(path: str | os.PathLike[str]) -> tuple[Records, Records]:
    """(user id, record id, payload) of every VLR and EVLR of a LAS file, found from the
    header bytes themselves (offsets 94 and 235 of the LAS 1.0–1.4 header), not by laspy."""
    data = Path(path).read_bytes()
    header_size, _, vlr_count = struct.unpack_from("<HII", data, 94)
    vlrs = parse_records(data[header_size:], vlr_count, extended=False)
    evlrs = []
    if data[25] >= 4:
        start, count = struct.unpack_from("<QI", data, 235)
        evlrs = parse_records(data[start:], count, extended=True)
    return ([(v.user_id, v.record_id, v.record_data) for v in vlrs],
            [(v.user_id, v.record_id, v.record_data) for v in evlrs])


def default_sigint() -> None:
    """``preexec_fn`` for a child that a test interrupts with SIGINT: a shell runs background
    jobs (``cmd &``) with SIGINT ignored, children inherit that, and Python then installs no
    KeyboardInterrupt handler; this restores the default before the child starts."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@contextmanager
def dask_cluster(directory: Path, *worker_flags: str, workers: int = 2, cwd: Path | None = None,
                 tuned: bool = False) -> Iterator[tuple[str, list[subprocess.Popen[bytes]]]]:
    """A ``dask scheduler`` and ``workers`` one-thread ``dask worker`` processes on 127.0.0.1
    (``tuned``: started by ``pcstream worker``; ``worker_flags`` added to each; ``cwd``: the
    workers' working directory; their logs in ``directory/dask.log``): (address, [scheduler,
    worker, ...]); all stopped on exit, those a caller killed already included."""
    dask = Path(sys.executable).with_name("dask")
    worker = [sys.executable, "-m", "pcstream", "worker", "-q"] if tuned else [str(dask), "worker"]
    address = f"tcp://127.0.0.1:{free_port()}"
    with open(directory / "dask.log", "w") as logs:
        procs = [subprocess.Popen([str(dask), "scheduler", "--host", "127.0.0.1", "--port", address.rsplit(":", 1)[1],
                                   "--no-dashboard"], stdout=logs, stderr=logs)]
        try:
            time.sleep(1.5)
            procs += [subprocess.Popen([*worker, address, "--nthreads", "1", "--no-dashboard",
                                        "--local-directory", str(directory / f"w{i}"), *worker_flags],
                                       stdout=logs, stderr=logs, cwd=cwd)
                      for i in range(workers)]
            from distributed import Client

            with Client(address, timeout="20s", set_as_default=False) as client:
                client.wait_for_workers(workers, timeout=30)
            yield address, procs
        finally:
            for proc in reversed(procs):
                proc.terminate()
            for proc in procs:
                proc.wait(timeout=30)
