"""Batch conversion: many files into one directory, in parallel within a memory budget.

Outputs already present and recorded as done in the manifest (same input size and mtime,
same output size) are skipped unless ``overwrite``. A bad file is recorded and skipped;
the others go on. The manifest (``manifest.json`` in the output directory) lists every
input with its output, point count, status and error.
"""
from __future__ import annotations

import contextlib
import gc
import json
import multiprocessing
import os
import signal
from collections.abc import Iterable
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from glob import glob
from pathlib import Path
from typing import Any

from dask.utils import parse_bytes

from pcstream.convert import convert
from pcstream._children import stop_resource_tracker
from pcstream.errors import InputError, Interrupted, PcstreamError, describe_os_error
from pcstream.files import Lock, replacing
from pcstream.io import FORMATS, DEFAULT_CHUNK_POINTS, WriteOptions, open_reader
from pcstream.progress import progress_bar

__all__ = ["BatchEntry", "expand_inputs", "batch_convert", "MANIFEST_NAME"]

MANIFEST_NAME = "manifest.json"
_PROCESS_MIB = 160  # interpreter + laspy/lazrs/pyarrow, measured per worker process
_BYTES_PER_POINT = 120  # one chunk in flight: float64 xyz + attributes, read and write copies


@dataclass
class BatchEntry:
    """One row of the manifest."""

    input: str
    output: str
    count: int | None
    status: str  # "ok", "skipped", "failed" or "interrupted"
    error: str | None
    input_size: int
    input_mtime_ns: int
    output_size: int | None


def expand_inputs(items: Iterable[str]) -> list[Path]:
    """Files, globs and directories (their point-cloud files, recursively) → sorted unique paths."""
    found: list[Path] = []
    for item in items:
        path = Path(item)
        if path.is_dir():
            inside = [p for p in sorted(path.rglob("*")) if p.is_file() and p.suffix.lower() in FORMATS]
            if not inside:
                raise InputError(f"{item}: the directory holds no point-cloud files (known extensions: "
                                 f"{', '.join(sorted(FORMATS))})")
            found += inside
        elif path.exists():
            found.append(path)
        else:
            matches = sorted(glob(item, recursive=True))
            if not matches:
                raise InputError(f"{item}: no such file, directory or matching glob")
            found += [Path(m) for m in matches if Path(m).is_file()]
    if not found:
        raise InputError(f"{', '.join(items)}: no point-cloud files there")
    unique: dict[str, Path] = {}
    for path in found:  # one entry per file, in the user's spelling (a link keeps its own name)
        unique.setdefault(os.path.realpath(path), path.absolute())
    return [unique[key] for key in sorted(unique)]


def _output_for(src: Path, out_dir: Path, fmt: str) -> Path:
    return out_dir / f"{src.stem}.{fmt}"


# in a conversion process: whether a conversion runs, and whether the batch was stopped (SIGUSR1)
_state = {"converting": False, "stopped": False}
INTERRUPTED = "interrupted before it finished"


def _convert_one(src: Path, dst: Path, chunk_size: int, options: WriteOptions) -> BatchEntry:
    if _state["stopped"]:  # queued before the batch was stopped: not started
        return _entry(src, dst, "interrupted", INTERRUPTED)
    _state["converting"] = True
    before = _identity(dst)
    try:
        result = convert(src, dst, chunk_size=chunk_size, options=options, quiet=True)
    except Interrupted:
        if _identity(dst) not in (None, before):  # stopped after its output was in place: it is done
            return _entry(src, dst, "ok", None, _count(dst))
        return _entry(src, dst, "interrupted", INTERRUPTED)
    except PcstreamError as error:
        return _entry(src, dst, "failed", str(error))
    except OSError as error:
        return _entry(src, dst, "failed", f"{src}: {describe_os_error(error, dst.parent)}")
    finally:
        _state["converting"] = False
    return _entry(src, dst, "ok", None, result.points)


def _identity(path: Path) -> tuple[int, int] | None:
    """(inode, mtime) of ``path``, or None when there is none: tells a new file from an old one."""
    try:
        stat = path.stat()
    except FileNotFoundError:
        return None
    return stat.st_ino, stat.st_mtime_ns


def _count(path: Path) -> int:
    with open_reader(path) as reader:
        return reader.count


def _load_manifest(out_dir: Path) -> dict[str, BatchEntry]:
    path = out_dir / MANIFEST_NAME
    if not path.exists():
        return {}
    try:
        rows = json.loads(path.read_text())["files"]
        return {row["input"]: BatchEntry(**row) for row in rows}
    except (ValueError, KeyError, TypeError):
        return {}  # an unreadable manifest only means nothing is known to be done


def _is_done(src: Path, dst: Path, previous: BatchEntry | None) -> bool:
    if previous is None or previous.status not in ("ok", "skipped") or not dst.exists():
        return False
    stat = src.stat()
    return (previous.input_size, previous.input_mtime_ns, previous.output_size) == (
        stat.st_size, stat.st_mtime_ns, dst.stat().st_size)


def _write_manifest(out_dir: Path, entries: list[BatchEntry]) -> Path:
    path = out_dir / MANIFEST_NAME
    with replacing(path, "w") as fh:
        fh.write(json.dumps({"files": [asdict(e) for e in entries]}, indent=1))
    return path


def plan_workers(memory: str | int, chunk_size: int, n_files: int) -> int:
    """Worker processes that fit ``memory`` (bytes or e.g. ``"2GiB"``), at most one per core."""
    budget = parse_bytes(memory) if isinstance(memory, str) else int(memory)
    per_worker = _PROCESS_MIB * 2**20 + chunk_size * _BYTES_PER_POINT
    if budget < per_worker:
        raise InputError(f"--memory {memory} is too small for one conversion worker "
                         f"(needs {per_worker / 2**20:.0f} MiB at --chunk-size {chunk_size})")
    return max(1, min(os.cpu_count() or 1, n_files, budget // per_worker))


def batch_convert(inputs: list[Path], out_dir: Path, *, fmt: str, memory: str | int = "2GiB",
                  chunk_size: int = DEFAULT_CHUNK_POINTS, overwrite: bool = False,
                  options: WriteOptions = WriteOptions(), quiet: bool = True) -> list[BatchEntry]:
    """Convert every input into ``out_dir`` as ``.fmt``; returns the manifest rows (input order)."""
    if f".{fmt}" not in FORMATS:
        raise InputError(f"--format {fmt!r} is not a known format; known: {', '.join(s[1:] for s in FORMATS)}")
    if not out_dir.is_dir():
        raise InputError(f"{out_dir}: the output directory does not exist")
    targets = [_output_for(src, out_dir, fmt) for src in inputs]
    clashes = {t for t in targets if targets.count(t) > 1}
    if clashes:
        raise InputError(f"several inputs would write the same output: {', '.join(sorted(map(str, clashes)))}")
    previous = {} if overwrite else _load_manifest(out_dir)
    entries: dict[Path, BatchEntry] = {}
    todo = []
    for src, dst in zip(inputs, targets):
        if _is_done(src, dst, previous.get(str(src))):
            entries[src] = BatchEntry(**{**asdict(previous[str(src)]), "status": "skipped"})
        else:
            todo.append((src, dst))
    workers = plan_workers(memory, chunk_size, max(1, len(todo)))
    with Lock(out_dir / MANIFEST_NAME, "batch output directory"):
        try:
            _convert_all(todo, entries, workers, chunk_size, options, quiet, skipped=len(inputs) - len(todo))
        except KeyboardInterrupt as interrupt:
            for src, dst in todo:
                entries.setdefault(src, _entry(src, dst, "interrupted", INTERRUPTED))
            manifest = _write_manifest(out_dir, [entries[src] for src in inputs])
            done = sum(e.status == "ok" for e in entries.values())
            raise Interrupted(getattr(interrupt, "signum", signal.SIGINT),
                              f"{done} of {len(todo)} conversions had finished and are kept (manifest: {manifest}); "
                              "rerun the same command to convert the rest") from None
        rows = [entries[src] for src in inputs]
        _write_manifest(out_dir, rows)
    return rows


def _entry(src: Path, dst: Path, status: str, error: str | None, count: int | None = None) -> BatchEntry:
    stat = src.stat()
    size = dst.stat().st_size if status == "ok" else None
    return BatchEntry(str(src), str(dst), count, status, error, stat.st_size, stat.st_mtime_ns, size)


def _convert_all(todo: list[tuple[Path, Path]], entries: dict[Path, BatchEntry], workers: int, chunk_size: int,
                 options: WriteOptions, quiet: bool, *, skipped: int) -> None:
    """Convert ``todo`` ((input, output) pairs) in ``workers`` processes, recording each in ``entries``
    as it finishes. On an interrupt the conversions under way stop (their writers remove their
    temporaries), none starts, and what had finished is recorded before the interrupt goes on."""
    with progress_bar("convert files", skipped + len(todo), quiet=quiet, unit="files") as bar:
        bar.advance(skipped)
        # spawn, not fork: a forked child inherits lazrs's thread pool without its threads and hangs
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_worker_signals)
        futures: dict[Future[BatchEntry], Path] = {}
        try:
            futures = {pool.submit(_convert_one, src, dst, chunk_size, options): src for src, dst in todo}
            for future in as_completed(futures):
                entries[futures[future]] = future.result()
                bar.advance(1)
        except BaseException:
            for future in futures:
                future.cancel()  # those not yet handed to a process
            for process in list(getattr(pool, "_processes", {}).values()):  # the stdlib offers no public handle
                with contextlib.suppress(ProcessLookupError):
                    os.kill(process.pid, signal.SIGUSR1)  # stop the conversion under way and any queued after it
            raise
        finally:
            pool.shutdown(wait=True)
            for future, src in futures.items():
                if src not in entries and future.done() and not future.cancelled() and future.exception() is None:
                    entries[src] = future.result()
    del pool, futures
    gc.collect()  # the pool's semaphores go now, while the resource tracker still runs (not on an interrupt:
    stop_resource_tracker()  # what the traceback holds goes at exit, and the tracker with it)


def _worker_signals() -> None:
    """In a conversion process: Ctrl-C is the parent's to handle; SIGUSR1 (the parent stopping
    the batch) unwinds the conversion under way, whose writer then removes its temporary file."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGUSR1, _stop_conversion)


def _stop_conversion(signum: int, frame: Any) -> None:
    """Stop the batch in this process: the conversion under way raises (never the pool's own
    machinery, in a process waiting for work), and none queued starts."""
    _state["stopped"] = True
    if _state["converting"]:
        raise Interrupted(signum)
