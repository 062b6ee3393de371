"""Batch conversion: many files into one directory, in parallel within a memory budget.

Outputs already present and recorded as done in the manifest (same input size and mtime,
same output size) are skipped unless ``overwrite``. A bad file is recorded and skipped;
the others go on. The manifest (``manifest.json`` in the output directory) lists every
input with its output, point count, status and error.
"""
from __future__ import annotations

import json
import multiprocessing
import os
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass
from glob import glob
from pathlib import Path

from dask.utils import parse_bytes

from pcstream.convert import convert
from pcstream.errors import InputError, PcstreamError
from pcstream.io import FORMATS, DEFAULT_CHUNK_POINTS, WriteOptions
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
    status: str  # "ok", "skipped" or "failed"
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
            found += [p for p in sorted(path.rglob("*")) if p.is_file() and p.suffix.lower() in FORMATS]
        elif path.exists():
            found.append(path)
        else:
            matches = sorted(glob(item, recursive=True))
            if not matches:
                raise InputError(f"{item}: no such file, directory or matching glob")
            found += [Path(m) for m in matches if Path(m).is_file()]
    return sorted(dict.fromkeys(p.resolve() for p in found))


def _output_for(src: Path, out_dir: Path, fmt: str) -> Path:
    return out_dir / f"{src.stem}.{fmt}"


def _convert_one(src: Path, dst: Path, chunk_size: int, options: WriteOptions) -> BatchEntry:
    stat = src.stat()
    try:
        result = convert(src, dst, chunk_size=chunk_size, options=options, quiet=True)
    except (PcstreamError, OSError) as error:
        return BatchEntry(str(src), str(dst), None, "failed", str(error), stat.st_size, stat.st_mtime_ns, None)
    return BatchEntry(str(src), str(dst), result.points, "ok", None, stat.st_size, stat.st_mtime_ns, dst.stat().st_size)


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
    tmp = path.with_name(f".{MANIFEST_NAME}.{os.getpid()}.partial")
    tmp.write_text(json.dumps({"files": [asdict(e) for e in entries]}, indent=1))
    os.replace(tmp, path)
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
    with progress_bar("convert files", len(inputs), quiet=quiet, unit="files") as bar:
        bar.advance(len(inputs) - len(todo))
        # spawn, not fork: a forked child inherits lazrs's thread pool without its threads and hangs
        with ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(_convert_one, src, dst, chunk_size, options): src for src, dst in todo}
            for future, src in futures.items():
                entries[src] = future.result()
                bar.advance(1)
    rows = [entries[src] for src in inputs]
    _write_manifest(out_dir, rows)
    return rows
