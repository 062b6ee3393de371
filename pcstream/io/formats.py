"""Dispatch by file extension: the only place that knows which module reads what."""
from __future__ import annotations

import importlib
import os
import urllib.parse
import urllib.request
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from pcstream._typing import FloatArray
from pcstream.errors import InputError
from pcstream.io.base import FiniteReader, Reader, WriteOptions, Writer
from pcstream.io.points import CloudHeader, PointChunk

__all__ = ["FORMATS", "format_of", "local_path", "open_reader", "open_writer", "read", "read_coordinates", "write"]

# extension → (format name, module under pcstream.io that defines Reader / Writer classes)
FORMATS: dict[str, tuple[str, str]] = {
    ".las": ("las", "las"),
    ".laz": ("laz", "las"),
    ".ply": ("ply", "ply"),
    ".pcd": ("pcd", "pcd"),
    ".xyz": ("xyz", "text"),
    ".txt": ("txt", "text"),
    ".csv": ("csv", "text"),
    ".npy": ("npy", "npy"),
    ".parquet": ("parquet", "parquet"),
}


def local_path(path: str | os.PathLike[str]) -> str | os.PathLike[str]:
    """``path`` itself, or the local path of a ``file://`` URL; :class:`InputError` for any
    other URL (pcstream reads and writes local files)."""
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"path: expected a file path or a file:// URL, got {type(path).__name__} (for LAS/LAZ "
                        "bytes in memory, laspy.read(...) gives a LasData that pcstream's functions take)")
    if isinstance(path, str) and "://" in path:
        url = urllib.parse.urlparse(path)
        if url.scheme != "file" or url.netloc not in ("", "localhost"):
            raise InputError(f"{path}: only local paths and file:// URLs are read and written here")
        return urllib.request.url2pathname(url.path)
    return path


def format_of(path: str | os.PathLike[str]) -> str:
    """The format name for ``path``'s extension, or :class:`InputError`."""
    suffix = Path(path).suffix.lower()
    if suffix not in FORMATS:
        known = ", ".join(sorted(FORMATS))
        raise InputError(f"{path}: unknown extension {suffix or '(none)'!r}; known: {known}")
    return FORMATS[suffix][0]


def _module(path: str | os.PathLike[str]):  # type: ignore[no-untyped-def]
    format_of(path)
    return importlib.import_module(f"pcstream.io.{FORMATS[Path(path).suffix.lower()][1]}")


def open_reader(path: str | os.PathLike[str], *, drop_nan: bool = False, **options: object) -> Reader:
    """A chunked reader for ``path``, chosen by extension; validates the file's header.

    ``drop_nan``: leave out the points whose x, y or z is NaN or infinite (a
    :class:`FiniteReader`: one pass at open time counts them). ``options`` go to the
    format's reader.
    """
    path = local_path(path)
    reader: Reader = _module(path).Reader(path, **options)
    return FiniteReader(reader) if drop_nan else reader


def open_writer(path: str | os.PathLike[str], like: CloudHeader, options: WriteOptions = WriteOptions()) -> Writer:
    """An atomic chunked writer for ``path``, chosen by extension, shaped like ``like``."""
    path = local_path(path)
    writer: Writer = _module(path).Writer(path, like, options)
    return writer


def write(path: str | os.PathLike[str], chunks: Iterable[PointChunk] | PointChunk, like: CloudHeader,
          options: WriteOptions = WriteOptions()) -> int:
    """Write ``chunks`` to ``path`` atomically; returns the number of points written."""
    if isinstance(chunks, PointChunk):
        chunks = [chunks]
    with open_writer(path, like, options) as writer:
        for chunk in chunks:
            writer.write(chunk)
    return writer.count


def read(path: str | os.PathLike[str], *, drop_nan: bool = False) -> tuple[PointChunk, CloudHeader]:
    """Read a whole (small) file: all its points in one chunk, and its header (``drop_nan``
    as in :func:`open_reader`)."""
    with open_reader(path, drop_nan=drop_nan) as reader:
        return PointChunk.concat(reader.chunks(), reader.header.dims), reader.header


def read_coordinates(path: str | os.PathLike[str], *, drop_nan: bool = False) -> FloatArray:
    """A whole (small) file's coordinates, ``(N, 3) float64``, its attributes not read (see
    :meth:`Reader.coordinates`; ``drop_nan`` as in :func:`open_reader`)."""
    with open_reader(path, drop_nan=drop_nan) as reader:
        return np.concatenate([np.empty((0, 3)), *reader.coordinates()])
