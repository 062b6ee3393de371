"""Streamed conversion of one file to another format: reader → writer, chunk by chunk."""
from __future__ import annotations

import os
from pathlib import Path
from typing import NamedTuple

from pcstream.errors import InputError
from pcstream.files import Lock, same_file
from pcstream.io import DEFAULT_CHUNK_POINTS, WriteOptions, format_of, open_reader, open_writer
from pcstream.progress import progress_bar

__all__ = ["ConvertResult", "convert"]


class ConvertResult(NamedTuple):
    """points: points written; dropped: invalid points dropped (``drop_invalid``)."""

    source: Path
    output: Path
    points: int
    dropped: int


def convert(src: str | os.PathLike[str], dst: str | os.PathLike[str], *,
            chunk_size: int = DEFAULT_CHUNK_POINTS, options: WriteOptions = WriteOptions(),
            quiet: bool = True) -> ConvertResult:
    """Convert ``src`` to ``dst`` (formats by extension), streamed ``chunk_size`` points at a time.

    The output appears atomically: on any error or interruption nothing is left at ``dst``;
    while it is written, ``dst`` is locked (:class:`pcstream.files.Lock`) against other runs.
    """
    src, dst = Path(src), Path(dst)
    if chunk_size < 1:
        raise InputError(f"--chunk-size must be at least 1, got {chunk_size}")
    format_of(dst)
    if same_file(src, dst):
        raise InputError(f"{dst}: the output path is the input file; choose another output")
    with open_reader(src) as reader, Lock(dst):
        with open_writer(dst, reader.header, options) as writer, \
                progress_bar(f"convert {src.name}", reader.count, quiet=quiet) as bar:
            # LAS to LAS of the same layout: the records go through as read, never decoded
            # (their coordinates are still decoded, so the reader checks them against the bounds)
            verbatim = writer.takes_records(reader.header)
            for chunk in reader.chunks(chunk_size, packed=verbatim):
                if verbatim and chunk.packed is not None:
                    writer.write_records(chunk.packed)
                else:
                    writer.write(chunk)
                bar.advance(len(chunk))
    return ConvertResult(src, dst, writer.count, writer.dropped_invalid)
