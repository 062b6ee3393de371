"""The reader / writer interface every format module implements.

A reader opens and validates its file in ``__init__`` (raising :class:`FormatError` that
names the file), exposes :attr:`header`, and yields :class:`PointChunk` s of at most ``n``
points from :meth:`chunks` without ever holding the whole file.

A writer writes into a hidden temporary file beside its target; :meth:`close` renames it
into place, :meth:`abort` (or any exception inside ``with``) removes it, so a failed or
interrupted write leaves neither target nor temporary file.
"""
from __future__ import annotations

import os
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType

from pcstream.errors import FormatError, InputError
from pcstream.io.points import DEFAULT_CHUNK_POINTS, CloudHeader, PointChunk

__all__ = ["Reader", "Writer", "WriteOptions"]


@dataclass(frozen=True)
class WriteOptions:
    """Options shared by writers.

    ``float32``: store x/y/z as float32 (refused when that loses source precision, unless
    ``offset_auto``). ``offset_auto``: subtract a recorded origin (the data's minimum
    corner) before storing floats. ``drop_invalid``: drop NaN/inf points instead of refusing
    them in formats that cannot hold them. ``las_version``: e.g. ``"1.4"`` to upgrade.
    """

    float32: bool = False
    offset_auto: bool = False
    drop_invalid: bool = False
    las_version: str | None = None


class Reader(ABC):
    """Chunked reader of one file. Use as a context manager or call :meth:`close`."""

    header: CloudHeader

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise InputError(f"{self.path}: no such file")
        if self.path.is_dir():
            raise InputError(f"{self.path}: is a directory, not a point-cloud file")
        if self.path.stat().st_size == 0:
            raise FormatError(f"{self.path}: the file is empty")

    @property
    def count(self) -> int:
        return self.header.count

    @abstractmethod
    def chunks(self, n: int = DEFAULT_CHUNK_POINTS) -> Iterator[PointChunk]:
        """Yield chunks of ``n`` points (the last may be shorter), in file order."""

    def close(self) -> None:
        """Release the file; the default holds nothing open."""

    def __enter__(self) -> "Reader":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def fail(self, problem: str) -> FormatError:
        """A :class:`FormatError` naming this reader's file."""
        return FormatError(f"{self.path}: {problem}")


class Writer(ABC):
    """Chunked writer of one file, atomic: nothing appears at ``path`` unless closed cleanly."""

    def __init__(self, path: str | os.PathLike[str], like: CloudHeader, options: WriteOptions = WriteOptions()) -> None:
        self.path = Path(path)
        self.like = like
        self.options = options
        if not self.path.parent.is_dir():
            raise InputError(f"{self.path}: the output directory {self.path.parent} does not exist")
        self.tmp_path = self.path.with_name(f".{self.path.name}.{os.getpid()}.partial")
        self.count = 0
        self.dropped_invalid = 0  # points a writer dropped under ``drop_invalid``
        self._done = False

    @abstractmethod
    def write(self, chunk: PointChunk) -> None:
        """Append ``chunk``'s points (attributes named as in ``like.dims``)."""

    @abstractmethod
    def _finish(self) -> None:
        """Flush and close the temporary file (header fields, counts)."""

    def _discard(self) -> None:
        """Close any open handle without finishing; the default holds none."""

    def close(self) -> None:
        """Finish the temporary file and rename it onto the target."""
        if self._done:
            return
        try:
            self._finish()
            os.replace(self.tmp_path, self.path)
        except BaseException:
            self.abort()
            raise
        self._done = True

    def abort(self) -> None:
        """Drop everything written so far."""
        if self._done:
            return
        self._done = True
        try:
            self._discard()
        finally:
            self.tmp_path.unlink(missing_ok=True)

    def __enter__(self) -> "Writer":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
