"""The reader / writer interface every format module implements.

A reader opens and validates its file in ``__init__`` (raising :class:`FormatError` that
names the file), exposes :attr:`header`, and yields :class:`PointChunk` s of at most ``n``
points from :meth:`Reader.chunks` (which checks ``n`` and calls the format's ``_chunks``)
without ever holding the whole file.

A writer writes into a hidden temporary file beside its target, created exclusively under an
unpredictable name (:func:`pcstream.files.create_temporary`); :meth:`close` renames it into
place, :meth:`abort` (or any exception inside ``with``) removes it, so a failed or
interrupted write leaves neither target nor temporary file. An ``OSError`` while writing
(a full disk) becomes a :class:`ProcessingError` naming the target. :meth:`Writer.write` checks each
chunk against ``like.dims`` (:func:`checked_attributes`) before the format's ``_write`` sees it.
"""
from __future__ import annotations

import os
from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import BinaryIO, cast

import numpy as np

from pcstream._typing import FloatArray
from pcstream.errors import FormatError, InputError, PcstreamError, ProcessingError, describe_os_error
from pcstream.files import create_temporary
from pcstream.io.points import DEFAULT_CHUNK_POINTS, CloudHeader, PointChunk

__all__ = ["Reader", "FiniteReader", "Writer", "WriteOptions", "checked_attributes"]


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
        if not self.path.is_file():  # a FIFO would block the open for ever, a device never ends
            raise InputError(f"{self.path}: is not a regular file (a pipe, socket or device)")
        try:
            with open(self.path, "rb"):
                pass
        except PermissionError:
            raise InputError(f"{self.path}: cannot read the file (permission denied)") from None
        except OSError as exc:
            raise InputError(f"{self.path}: cannot open the file: {exc.strerror or exc}") from None
        if self.path.stat().st_size == 0:
            raise FormatError(f"{self.path}: the file is empty")

    @property
    def count(self) -> int:
        return self.header.count

    def chunks(self, n: int = DEFAULT_CHUNK_POINTS, *, packed: bool = False) -> Iterator[PointChunk]:
        """Chunks of ``n`` points (the last may be shorter), in file order; ``ValueError``
        naming ``n`` unless it is a positive integer. With ``packed``, each chunk also carries
        the source's own point records as :attr:`PointChunk.packed` where the format has them
        (LAS), held as long as the chunk lives."""
        return self._packed_chunks(_points(n)) if packed else self._chunks(_points(n))

    def coordinates(self, n: int = DEFAULT_CHUNK_POINTS) -> Iterator[FloatArray]:
        """The ``(m, 3) float64`` coordinates of the chunks of ``n`` points, in file order,
        without their attributes: what a pass over the coordinates alone needs. Formats that
        can skip the attributes do (a LAZ of point format 6–10 decompresses only its
        coordinate layers)."""
        return self._coordinates(_points(n))

    def _coordinates(self, n: int) -> Iterator[FloatArray]:
        return (chunk.xyz for chunk in self._chunks(n))

    @abstractmethod
    def _chunks(self, n: int) -> Iterator[PointChunk]:
        """Yield chunks of ``n ≥ 1`` points (the last may be shorter), in file order."""

    def _packed_chunks(self, n: int) -> Iterator[PointChunk]:
        """:meth:`_chunks` with :attr:`PointChunk.packed` set; formats without records of their own: the plain chunks."""
        return self._chunks(n)

    def close(self) -> None:
        """Release the file; the default holds nothing open."""

    def __enter__(self) -> "Reader":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def fail(self, problem: str) -> FormatError:
        """A :class:`FormatError` naming this reader's file."""
        return FormatError(f"{self.path}: {problem}")


class FiniteReader(Reader):
    """``inner`` without its points whose x, y or z is NaN or infinite (an organised depth
    frame's empty pixels), in file order. The header's count is what is left, ``dropped``
    what goes: one pass over the coordinates in ``__init__`` counts them, unless ``kept``
    (an earlier FiniteReader's count of the same file) is given. Closing it closes ``inner``."""

    def __init__(self, inner: Reader, *, kept: int | None = None) -> None:
        self.path, self.inner = inner.path, inner
        if kept is None:
            kept = sum(int(np.isfinite(xyz).all(axis=1).sum()) for xyz in inner.coordinates())
        self.dropped = inner.header.count - kept
        self.header = inner.header.with_count(kept)

    def _chunks(self, n: int) -> Iterator[PointChunk]:
        if not self.dropped:
            return self.inner.chunks(n)
        return PointChunk.rechunk((_finite(c) for c in self.inner.chunks(n)), n)

    def _packed_chunks(self, n: int) -> Iterator[PointChunk]:
        # only formats with records of their own (LAS, integer coordinates: never dropped) pack
        return self.inner.chunks(n, packed=True) if not self.dropped else self._chunks(n)

    def _coordinates(self, n: int) -> Iterator[FloatArray]:
        # with points to leave out, the whole chunks' coordinates: regrouped to n like them
        return self.inner.coordinates(n) if not self.dropped else super()._coordinates(n)

    def close(self) -> None:
        self.inner.close()


def _finite(chunk: PointChunk) -> PointChunk:
    finite = np.isfinite(chunk.xyz).all(axis=1)
    return chunk if finite.all() else chunk.take(np.flatnonzero(finite))


def _points(n: object) -> int:
    if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
        raise ValueError(f"n: expected a positive number of points, got {n!r}")
    return int(n)


class Writer(ABC):
    """Chunked writer of one file, atomic: nothing appears at ``path`` unless closed cleanly."""

    #: what a failed write raises: ``OSError``, and a codec's own error that wraps one
    _io_errors: tuple[type[BaseException], ...] = (OSError,)

    def __init__(self, path: str | os.PathLike[str], like: CloudHeader, options: WriteOptions = WriteOptions()) -> None:
        self.path = Path(path)
        self.like = like
        self.options = options
        if not self.path.parent.is_dir():
            raise InputError(f"{self.path}: the output directory {self.path.parent} does not exist")
        if self.path.is_dir():
            raise InputError(f"{self.path}: is a directory; name an output file")
        self.tmp_path: Path | None = None  # created by :meth:`_open_temporary`
        self.count = 0
        self.dropped_invalid = 0  # points a writer dropped under ``drop_invalid``
        self._done = False

    def _open_temporary(self, mode: str = "wb") -> BinaryIO:
        """The file object of this writer's new temporary file (formats call it once)."""
        fd, self.tmp_path = create_temporary(self.path)
        return cast(BinaryIO, os.fdopen(fd, mode))  # binary for every mode the formats pass

    def write(self, chunk: PointChunk) -> None:
        """Append ``chunk``'s points; its attributes must be exactly ``like.dims``, castable to
        their declared dtypes (:func:`checked_attributes`), else :class:`InputError` naming the file."""
        try:
            attrs = checked_attributes(chunk, self.like.dims)
        except ValueError as exc:
            raise InputError(f"{self.path}: {exc}") from None
        with self._naming_failures():
            self._write(PointChunk(chunk.xyz, attrs))

    @contextmanager
    def _naming_failures(self) -> Iterator[None]:
        """An ``OSError`` (or a codec's wrapped I/O error) as a :class:`ProcessingError` naming the target."""
        try:
            yield
        except PcstreamError:
            raise
        except self._io_errors as exc:
            raise ProcessingError(f"{self.path}: cannot write: {describe_os_error(exc, self.path.parent)}") from None

    @abstractmethod
    def _write(self, chunk: PointChunk) -> None:
        """Append ``chunk``, whose attributes are ``like.dims`` in their declared dtypes."""

    def takes_records(self, source: CloudHeader) -> bool:
        """Whether :meth:`write_records` can append the point records of the reader of
        ``source`` as they are (LAS to LAS of the same record layout and quantisation)."""
        return False

    def write_records(self, records: np.ndarray) -> None:
        """Append ``records: (N,)``, a :attr:`PointChunk.packed` from a reader whose header
        :meth:`takes_records` accepted, without decoding them."""
        raise TypeError(f"{type(self).__name__} does not take point records")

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
            with self._naming_failures():
                self._finish()
                if self.tmp_path is None:
                    self._open_temporary().close()  # a format that wrote nothing: an empty file
                assert self.tmp_path is not None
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
            if self.tmp_path is not None:
                self.tmp_path.unlink(missing_ok=True)

    def __enter__(self) -> "Writer":
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


def _castable(source: np.dtype, target: np.dtype) -> bool:
    integral = "biu"
    return np.can_cast(source, target, casting="same_kind") or (source.kind in integral and target.kind in "iu")


def checked_attributes(chunk: PointChunk, dims: Mapping[str, np.dtype]) -> dict[str, np.ndarray]:
    """``chunk.attrs`` cast to ``dims`` (name → dtype, a sub-array dtype for ``(N, k)``), in its order.

    ``ValueError`` naming missing or extra attributes, one whose per-point shape differs, one
    whose dtype kind cannot be stored as declared (float into int), or integers out of range.
    """
    missing = sorted(set(dims) - set(chunk.attrs))
    extra = sorted(set(chunk.attrs) - set(dims))
    if missing or extra:
        raise ValueError(f"chunk attributes do not match the header: missing {missing}, extra {extra}")
    out = {}
    for name, dt in dims.items():
        target = np.dtype(dt)
        values = np.asarray(chunk.attrs[name])
        if values.shape[1:] != target.shape:
            raise ValueError(f"attribute {name!r}: expected per-point shape {target.shape}, got {values.shape[1:]}")
        if values.dtype == target.base:
            out[name] = values
            continue
        if not _castable(values.dtype, target.base):
            raise ValueError(f"attribute {name!r}: cannot store {values.dtype} as {target.base}")
        cast = values.astype(target.base)
        if target.base.kind in "iu" and not np.array_equal(cast, values):
            raise ValueError(f"attribute {name!r}: values out of the {target.base} range")
        out[name] = cast
    return out
