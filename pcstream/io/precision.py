"""How the float formats (PLY, PCD, text, NPY, Parquet) store coordinates and attributes.

Coordinates: x/y/z go out as float64 unless ``WriteOptions(float32=True)``, which is refused
(``InputError``) when float32 spacing at the stored magnitude, ``np.spacing(np.float32(m))``
per axis, exceeds the source precision: ``like.scale`` when known, else the spacing of the
source's own coordinate type at the source's stored magnitude. ``offset_auto`` subtracts a
recorded origin (the minimum corner of ``like.bounds``, else of the first chunk holding a
finite point) which the reader adds back; the origin is written as :data:`ORIGIN_WIDTH`
fixed-width text so a writer can patch it in when it finishes.

Attributes: :meth:`pcstream.io.base.Writer.write` hands a writer only chunks that carry
exactly ``like.dims``, each in its declared dtype (:func:`pcstream.io.base.checked_attributes`,
re-exported here). Formats with flat scalar columns (PLY, text) store an ``(N, k)``
attribute as columns ``name_0 … name_{k-1}`` and declare the real layout in one
``pcstream_dims`` header line (:func:`describe_dims`), which also restores dtypes they lack
(bool, 64-bit integers, float16). Header text that may hold spaces or newlines (a WKT) is
carried as one base64 token (:func:`encode_text`).
"""
from __future__ import annotations

import base64
import re
from typing import BinaryIO
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from pcstream._typing import FloatArray
from pcstream.errors import InputError
from pcstream.io.base import WriteOptions, Writer
from pcstream.io.points import CloudHeader

__all__ = ["ORIGIN_WIDTH", "PatchingWriter", "xyz_records", "XyzEncoder", "attribute_layout", "decode_text", "describe_dims",
           "encode_text", "finite_range", "flat_columns", "float32_problem", "format_origin", "group_columns",
           "parse_dims", "parse_origin"]

ORIGIN_WIDTH = 3 * 25  # three float reprs (at most 24 characters each) and separators


def finite_range(xyz: FloatArray) -> tuple[FloatArray, FloatArray] | None:
    """Per-axis ``(lo, hi)``, each ``(3,) float64``, over rows of ``xyz: (N, 3)`` that are all
    finite; ``None`` when there is no such row."""
    finite = xyz[np.isfinite(xyz).all(axis=1)]
    if len(finite) == 0:
        return None
    return finite.min(axis=0), finite.max(axis=0)


def _magnitude(lo: FloatArray, hi: FloatArray, origin: FloatArray | None) -> FloatArray:
    shift = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    return np.maximum(np.abs(lo - shift), np.abs(hi - shift))


def float32_problem(lo: FloatArray, hi: FloatArray, origin: FloatArray | None, like: CloudHeader) -> str | None:
    """Why float32 storage would lose precision, or ``None`` when it would not.

    ``lo``, ``hi``: ``(3,) float64`` per-axis range of the absolute coordinates to store;
    ``origin``: ``(3,) float64`` subtracted before storing, or ``None``; ``like``: the source
    header, whose ``scale`` (else ``xyz_dtype`` spacing at the source's own stored magnitude,
    relative to ``like.meta["pcstream_origin"]`` when the source was shifted) is its precision.
    """
    stored = np.spacing(_magnitude(lo, hi, origin).astype(np.float32)).astype(np.float64)
    if like.scale is not None:
        precision = np.asarray(like.scale, dtype=np.float64)
        source = "the source scale"
    elif np.issubdtype(like.xyz_dtype, np.floating):
        source_magnitude = _magnitude(lo, hi, like.meta.get("pcstream_origin"))
        precision = np.spacing(source_magnitude.astype(like.xyz_dtype)).astype(np.float64)
        source = f"the source's {np.dtype(like.xyz_dtype).name} spacing"
    else:
        precision = np.ones(3)
        source = f"the source's {np.dtype(like.xyz_dtype).name} unit"
    lossy = stored > precision
    if not lossy.any():
        return None
    axis = int(np.argmax(lossy))
    hint = "" if origin is not None else "; use offset_auto to store coordinates relative to an origin"
    return (f"float32 spacing {stored[axis]:.3g} at {'xyz'[axis]} magnitude {_magnitude(lo, hi, origin)[axis]:.6g} "
            f"exceeds {source} {precision[axis]:.3g}{hint}")


def format_origin(origin: FloatArray | None) -> str:
    """``origin: (3,) float64`` as exact decimal text, padded to :data:`ORIGIN_WIDTH`."""
    values = np.zeros(3) if origin is None else origin
    return " ".join(repr(float(v)) for v in values).ljust(ORIGIN_WIDTH)


def parse_origin(text: str) -> FloatArray:
    """The ``(3,) float64`` origin :func:`format_origin` wrote; ``ValueError`` when malformed."""
    values = np.array([float(v) for v in text.split()], dtype=np.float64)
    if values.shape != (3,) or not np.isfinite(values).all():
        raise ValueError(f"pcstream_origin: expected three finite numbers, got {text.strip()!r}")
    return values


@dataclass
class XyzEncoder:
    """Turns chunk coordinates into stored ones for one writer (``where`` names its file).

    ``origin`` is ``None`` unless ``offset_auto``; it is fixed by ``like.bounds`` or by the first
    chunk with a finite point, and must then be patched into the file's header.
    """

    like: CloudHeader
    where: str
    dtype: np.dtype
    offset_auto: bool
    origin: FloatArray | None = None

    @classmethod
    def create(cls, like: CloudHeader, options: WriteOptions, where: str) -> "XyzEncoder":
        """Validate the float options against ``like`` (refusing early when bounds are known)."""
        dtype = np.dtype(np.float32 if options.float32 else np.float64)
        origin = None
        if options.offset_auto and like.bounds is not None:
            origin = np.asarray(like.bounds[0], dtype=np.float64)
        encoder = cls(like, where, dtype, options.offset_auto, origin)
        if like.bounds is not None:
            encoder._check(np.asarray(like.bounds[0], np.float64), np.asarray(like.bounds[1], np.float64))
        return encoder

    def _check(self, lo: FloatArray, hi: FloatArray) -> None:
        if self.dtype == np.float32:
            problem = float32_problem(lo, hi, self.origin, self.like)
            if problem is not None:
                raise InputError(f"{self.where}: {problem}")

    def encode(self, xyz: FloatArray) -> np.ndarray:
        """``xyz: (N, 3) float64`` absolute → ``(N, 3)`` of :attr:`dtype`, shifted by the origin."""
        span = finite_range(xyz)
        if span is not None:
            if self.offset_auto and self.origin is None:
                self.origin = span[0]
            self._check(*span)
        shifted = xyz if self.origin is None else xyz - self.origin
        return shifted.astype(self.dtype)


def flat_columns(dims: Mapping[str, np.dtype]) -> list[tuple[str, np.dtype]]:
    """One ``(column name, dtype)`` per stored column: ``name`` for a scalar attribute,
    ``name_0 … name_{k-1}`` for an ``(N, k)`` one (row-major for higher shapes)."""
    columns = []
    for name, dt in dims.items():
        dt = np.dtype(dt)
        size = int(np.prod(dt.shape))
        columns += [(name, dt.base)] if not dt.shape else [(f"{name}_{i}", dt.base) for i in range(size)]
    return columns


def describe_dims(dims: Mapping[str, np.dtype]) -> str:
    """``dims`` as one line of ``name:dtype`` or ``name:dtype:k`` tokens (``:k1xk2`` for 2-D),
    for formats whose own types cannot say bool, 64-bit integers or multi-valued attributes."""
    tokens = []
    for name, dt in dims.items():
        dt = np.dtype(dt)
        shape = f":{'x'.join(map(str, dt.shape))}" if dt.shape else ""
        tokens.append(f"{name}:{dt.base.name}{shape}")
    return " ".join(tokens)


def parse_dims(text: str) -> dict[str, np.dtype]:
    """The ``dims`` :func:`describe_dims` wrote; ``ValueError`` when malformed."""
    dims = {}
    for token in text.split():
        name, _, rest = token.partition(":")
        kind, _, shape = rest.partition(":")
        try:
            base = np.dtype(kind)
        except TypeError:
            raise ValueError(f"pcstream_dims: bad type in {token!r}") from None
        if not name or base.kind not in "biuf" or (shape and not re.fullmatch(r"[0-9]+(x[0-9]+)*", shape)):
            raise ValueError(f"pcstream_dims: bad entry {token!r}")
        dims[name] = np.dtype((base, tuple(int(k) for k in shape.split("x")))) if shape else base
    return dims


def attribute_layout(columns: Mapping[str, np.dtype], declared: Mapping[str, np.dtype] | None) -> dict[str, np.dtype]:
    """The header ``dims`` of a file whose stored ``columns`` (name → dtype, in file order) may
    carry a ``declared`` layout (:func:`parse_dims`); columns it does not cover stay as they are.
    ``ValueError`` naming a declared attribute whose columns are missing."""
    declared = declared or {}
    covered = dict(flat_columns(declared))
    absent = sorted(c for c in covered if c not in columns)
    if absent:
        raise ValueError(f"pcstream_dims: declared columns {absent} are not in the file")
    return {**declared, **{c: dt for c, dt in columns.items() if c not in covered}}


def group_columns(columns: Mapping[str, np.ndarray] | np.ndarray,
                  dims: Mapping[str, np.dtype]) -> dict[str, np.ndarray]:
    """Attributes per :func:`attribute_layout`'s ``dims`` from ``columns``: name → ``(N,)``
    arrays, or an ``(N,)`` structured array with those fields."""
    attrs = {}
    for name, dt in dims.items():
        dt = np.dtype(dt)
        if not dt.shape:
            attrs[name] = np.asarray(columns[name]).astype(dt)
        else:
            parts = [columns[c] for c, _ in flat_columns({name: dt})]
            attrs[name] = np.stack(parts, axis=1).astype(dt.base).reshape((-1,) + dt.shape)
    return attrs


def encode_text(text: str) -> str:
    """Any text (e.g. a multi-line WKT) as one base64 token for a header comment."""
    return base64.b64encode(text.encode("utf-8")).decode("ascii")


def decode_text(token: str) -> str:
    """The text :func:`encode_text` encoded; ``ValueError`` when malformed."""
    return base64.b64decode(token.encode("ascii"), validate=True).decode("utf-8")


def xyz_records(dtype: np.dtype, xyz: FloatArray) -> np.ndarray:
    """``(N,)`` records of the structured ``dtype`` with fields x/y/z filled from ``xyz: (N, 3)``."""
    records = np.zeros(len(xyz), dtype=dtype)
    for i, axis in enumerate("xyz"):
        records[axis] = xyz[:, i]
    return records


class PatchingWriter(Writer):
    """A writer of one binary file whose header holds fixed-width blanks filled in at close.

    Subclasses open ``_file``, set ``encoder``, and return their blanks (counts) from
    :meth:`_header_patches` as ``(offset, bytes)``; the recorded origin of ``offset_auto``
    (at ``_origin_at``, when the format has room for it) is patched here.
    """

    _file: BinaryIO
    encoder: "XyzEncoder"
    _origin_at: int | None = None

    def _header_patches(self) -> list[tuple[int, bytes]]:
        return []

    def _finish(self) -> None:
        patches = self._header_patches()
        if self._origin_at is not None:
            patches.append((self._origin_at, format_origin(self.encoder.origin).encode("ascii")))
        for offset, data in patches:
            self._file.seek(offset)
            self._file.write(data)
        self._file.close()

    def _discard(self) -> None:
        self._file.close()
