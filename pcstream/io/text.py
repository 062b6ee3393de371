"""Delimited text clouds (.xyz / .txt / .csv), and the line-body helpers ASCII PLY / PCD share.

A file is optional ``#`` comment lines, an optional line of column names (``x y z …``, or a
``# x y z …`` comment), then one point per line, whitespace-, comma- or semicolon-separated
(sniffed from the first non-comment line). Without names the columns are x, y, z, then
``f3``, ``f4`` … as float64; named columns are float64 unless a ``# pcstream_dims`` line (which
the writer always emits) declares their dtypes and groups ``name_0 … name_{k-1}`` columns
back into ``(N, k)`` attributes. ``# pcstream_las``, ``# pcstream_crs`` (base64 WKT) and
``# pcstream_origin`` comment lines carry the LAS header, the CRS and an ``offset_auto`` origin;
a value longer than :data:`COMMENT_WIDTH` is split over repeated lines (:func:`split_comment`:
Open3D's xyz reader reads nothing from a file with a line over 1 022 characters).

The writer prints x/y/z with the decimals ``like.scale`` and ``like.offset`` need (e.g. scale
0.01 → 2), else the shortest repr that reads back exactly; integers as integers; float32
attributes by their shortest float32 repr. ``float32=True`` does not apply to text.
"""
from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator
from typing import BinaryIO

import numpy as np

from pcstream.errors import FormatError, InputError
from pcstream.io import base
from pcstream.io.formats import format_of
from pcstream.io.points import CloudHeader, PointChunk
from pcstream.io.precision import (PatchingWriter, XyzEncoder, attribute_layout, decode_text, describe_dims,
                                   encode_text, flat_columns, format_origin, group_columns, parse_dims, parse_origin)

__all__ = ["Reader", "Writer", "COMMENT_WIDTH", "count_data_lines", "iter_rows", "join_comment", "split_comment",
           "xyz_decimals"]

COMMENT_WIDTH = 160  # characters of a pcstream_* value per PLY / PCD header line (see split_comment)

_BLOCK = 1 << 23
_WHITESPACE = np.zeros(256, dtype=bool)
_WHITESPACE[[9, 10, 11, 12, 13, 32]] = True


def split_comment(value: str, width: int = COMMENT_WIDTH) -> list[str]:
    """``value`` in pieces of at most ``width`` characters, one per repeated ``pcstream_*``
    header comment line: at spaces when it has them (``pcstream_dims``), else anywhere (a
    base64 token). Open3D's PLY reader (RPly) aborts the process on a header line of 1 024
    characters or more, and its PCD reader reads header lines in 1 023-character pieces, each
    taken for a new line; its xyz reader gives up on the whole file at a line over 1 022
    characters. :func:`join_comment` puts the value back together."""
    if len(value) <= width:
        return [value]
    if " " not in value:
        return [value[i:i + width] for i in range(0, len(value), width)]
    pieces, line = [], ""
    for token in value.split():
        if line and len(line) + 1 + len(token) > width:
            pieces.append(line)
            line = token
        else:
            line = f"{line} {token}" if line else token
    return pieces + [line]


def join_comment(key: str, pieces: list[str]) -> str:
    """The value :func:`split_comment` split into ``pieces`` (the lines of comment ``key``, in
    file order): ``pcstream_dims`` pieces joined by a space, others (base64) directly."""
    return (" " if key == "pcstream_dims" else "").join(pieces)


def _data_lines(buf: np.ndarray, ends: np.ndarray) -> int:
    """Lines ``buf[start:end]`` (starts follow ``ends``) with content not starting with ``#``."""
    starts = np.concatenate([[0], ends[:-1] + 1])
    content = np.concatenate([[0], np.cumsum(~_WHITESPACE[buf], dtype=np.int64)])
    has_content = content[ends] > content[starts]
    comment = buf[np.minimum(starts, len(buf) - 1)] == ord("#")
    return int(np.count_nonzero(has_content & ~comment))


def count_data_lines(path: str | os.PathLike[str], offset: int) -> int:
    """Lines from byte ``offset`` to the end that are neither blank nor ``#`` comments,
    counted in 8 MiB blocks without decoding."""
    count, carry = 0, np.empty(0, dtype=np.uint8)
    with open(path, "rb") as f:
        f.seek(offset)
        while block := f.read(_BLOCK):
            buf = np.concatenate([carry, np.frombuffer(block, dtype=np.uint8)])
            ends = np.flatnonzero(buf == ord("\n"))
            if len(ends):
                count += _data_lines(buf, ends)
                carry = buf[ends[-1] + 1:]
            else:
                carry = buf
    if len(carry):
        count += _data_lines(carry, np.array([len(carry)]))
    return count


def _bad_line(line: str, dtype: np.dtype, delimiter: str | None) -> str:
    tokens = line.strip().split(delimiter)
    names = dtype.names or ()
    if len(tokens) != len(names):
        return f"expected {len(names)} values, got {len(tokens)}"
    for token, name in zip(tokens, names):
        try:
            np.loadtxt([token], dtype=dtype[name], comments=None, ndmin=1)
        except ValueError:
            return f"column {name!r}: {token.strip()!r} is not a valid {dtype[name].name}"
    return "unparsable values"


def iter_rows(f: BinaryIO, dtype: np.dtype, n: int, *, delimiter: str | None, first_line: int,
              limit: int | None, skip: int = 0, fail: Callable[[str], FormatError]) -> Iterator[np.ndarray]:
    """Structured ``(≤ n,)`` arrays of ``dtype`` (one field per column) from the lines of ``f``.

    Blank and ``#`` lines are skipped; ``first_line`` is the 1-based number of ``f``'s next
    line (for messages); the first ``skip`` rows are dropped; at most ``limit`` rows are read
    and fewer is an error (``fail`` builds it, as for any line that does not parse).
    """
    lines: list[str] = []
    numbers: list[int] = []
    done = 0
    if limit == 0:
        return
    for number, raw in enumerate(f, start=first_line):
        if raw[:1] == b"#" or not raw.strip():
            continue
        if skip:
            skip -= 1
            continue
        lines.append(raw.decode("latin-1"))
        numbers.append(number)
        if len(lines) == n or done + len(lines) == limit:
            yield _parse(lines, numbers, dtype, delimiter, fail)
            done += len(lines)
            lines, numbers = [], []
            if done == limit:
                return
    if lines:
        yield _parse(lines, numbers, dtype, delimiter, fail)
        done += len(lines)
    if limit is not None and done < limit:
        raise fail(f"truncated: {done} of {limit} rows")


def _parse(lines: list[str], numbers: list[int], dtype: np.dtype, delimiter: str | None,
           fail: Callable[[str], FormatError]) -> np.ndarray:
    try:
        return np.loadtxt(lines, dtype=dtype, delimiter=delimiter, comments=None, ndmin=1)
    except ValueError:
        for line, number in zip(lines, numbers):
            try:
                np.loadtxt([line], dtype=dtype, delimiter=delimiter, comments=None, ndmin=1)
            except ValueError:
                raise fail(f"line {number}: {_bad_line(line, dtype, delimiter)}") from None
        raise


def _sniff(line: str) -> str | None:
    return next((d for d in (",", ";", "\t") if d in line), None)


def _tokens(line: str, delimiter: str | None) -> list[str]:
    return [t.strip() for t in line.strip().split(delimiter)]


def _axis(name: str) -> str:
    """Column names X / Y / Z are the coordinates too."""
    return name.lower() if name.lower() in ("x", "y", "z") else name


def _is_numeric(tokens: list[str]) -> bool:
    try:
        [float(t) for t in tokens]
    except ValueError:
        return False
    return True


class Reader(base.Reader):
    """Chunked reader of a delimited text cloud; the count comes from one fast line scan."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        super().__init__(path)
        comments, names, first, first_size = self._prelude()
        self.delimiter = _sniff(first or " ".join(names or []))
        tokens = _tokens(first, self.delimiter) if first else []
        if first is not None and not _is_numeric(tokens):
            names = tokens
            self._offset += first_size
            self._first_line += 1
        names = [_axis(c) for c in names] if names else ["x", "y", "z"] + [f"f{i}" for i in range(3, len(tokens))]
        if len(set(names)) != len(names) or not {"x", "y", "z"} <= set(names):
            raise self.fail(f"expected unique column names including x, y, z; got {names}")
        try:
            declared = parse_dims(comments.pop("pcstream_dims")) if "pcstream_dims" in comments else None
            stored = dict(flat_columns(declared or {}))
            self._columns = np.dtype([(c, _parse_dtype(stored.get(c, np.dtype(np.float64)))) for c in names])
            dims = attribute_layout({c: stored.get(c, np.dtype(np.float64)) for c in names if c not in ("x", "y", "z")},
                                    declared)
            crs = decode_text(comments.pop("pcstream_crs")) if "pcstream_crs" in comments else None
            meta: dict[str, object] = dict(comments)
            if "pcstream_origin" in comments:
                meta["pcstream_origin"] = parse_origin(comments["pcstream_origin"])
        except ValueError as exc:
            raise self.fail(f"bad header: {exc}") from None
        self.header = CloudHeader(format=format_of(self.path), count=count_data_lines(self.path, self._offset),
                                  dims=dims, crs_wkt=crs, source=self.path, meta=meta)

    def _prelude(self) -> tuple[dict[str, str], list[str] | None, str | None, int]:
        """The ``pcstream_*`` comments, names from a ``# x y z …`` comment, the first other line
        and its size in bytes."""
        pieces: dict[str, list[str]] = {}
        names = None
        self._offset, self._first_line = 0, 1

        def joined() -> dict[str, str]:
            return {key: join_comment(key, lines) for key, lines in pieces.items()}
        with open(self.path, "rb") as f:
            for raw in f:
                line = raw.decode("utf-8", errors="replace")
                if line.strip() and not line.startswith("#"):
                    return joined(), names, line, len(raw)
                key, _, value = line.lstrip("#").strip().partition(" ")
                if key in ("pcstream_las", "pcstream_crs", "pcstream_dims", "pcstream_origin"):
                    pieces.setdefault(key, []).append(value.strip())
                elif [_axis(c) for c in _tokens(line.lstrip("#"), _sniff(line))[:3]] == ["x", "y", "z"]:
                    names = _tokens(line.lstrip("#"), _sniff(line))
                self._offset += len(raw)
                self._first_line += 1
        return joined(), names, None, 0

    def _chunks(self, n: int) -> Iterator[PointChunk]:
        origin = self.header.meta.get("pcstream_origin")
        with open(self.path, "rb") as f:
            f.seek(self._offset)
            for rows in iter_rows(f, self._columns, n, delimiter=self.delimiter, first_line=self._first_line,
                                  limit=self.header.count, fail=self.fail):
                xyz = np.stack([rows["x"], rows["y"], rows["z"]], axis=1).astype(np.float64)
                yield PointChunk(xyz if origin is None else xyz + origin, group_columns(rows, self.header.dims))


def _parse_dtype(dtype: np.dtype) -> np.dtype:
    """How a column of ``dtype`` is parsed: bools are written as 0 / 1."""
    return np.dtype(np.uint8) if dtype.kind == "b" else dtype


def xyz_decimals(scale: float, offset: float) -> int:
    """Decimals that print every ``offset + k * scale`` exactly (at most 17)."""
    def decimals(value: float) -> int:
        return next((d for d in range(18) if math.isclose(round(value, d), value, rel_tol=1e-9, abs_tol=0.0)), 17)
    return max(decimals(scale), decimals(offset))


def _format(values: np.ndarray, decimals: int | None) -> list[str]:
    if values.dtype.kind in "biu":
        return list(map(str, values.astype(np.uint8, copy=False).tolist() if values.dtype.kind == "b"
                        else values.tolist()))
    if values.dtype != np.float64:
        return list(values.astype(str))
    if decimals is not None:
        return list(map(f"{{:.{decimals}f}}".format, values.tolist()))
    return list(map(repr, values.tolist()))


class Writer(PatchingWriter):
    """Streaming text writer: comment lines, a names line, one point per line."""

    def __init__(self, path: str | os.PathLike[str], like: CloudHeader,
                 options: base.WriteOptions = base.WriteOptions()) -> None:
        super().__init__(path, like, options)
        if options.float32:
            raise InputError(f"{self.path}: text stores decimal numbers; the float32 option applies to binary formats")
        self.delimiter = "," if self.path.suffix.lower() == ".csv" else " "
        columns = ["x", "y", "z"] + [c for c, _ in flat_columns(like.dims)]
        bad = [c for c in columns if not c or any(ch.isspace() or ch in ",;#" for ch in c)]
        if bad or len(set(columns)) != len(columns):
            raise InputError(f"{self.path}: column names must be unique, without spaces, ',', ';' or '#': {columns}")
        self.encoder = XyzEncoder.create(like, options, str(self.path))
        self._decimals: list[int | None] = [None] * 3
        if like.scale is not None:
            offset = like.offset if like.offset is not None else np.zeros(3)
            self._decimals = [xyz_decimals(float(s), float(o)) for s, o in zip(like.scale, offset)]
        values = [("pcstream_las", like.meta["pcstream_las"])] if "pcstream_las" in like.meta else []
        values += [("pcstream_crs", encode_text(like.crs_wkt))] if like.crs_wkt else []
        values += [("pcstream_dims", describe_dims(like.dims))] if like.dims else []
        lines = [f"# {key} {piece}" for key, value in values for piece in split_comment(value)]
        head = bytearray("".join(line + "\n" for line in lines).encode("utf-8"))
        self._origin_at = None
        if options.offset_auto:
            head += b"# pcstream_origin "
            self._origin_at = len(head)
            head += format_origin(None).encode("ascii") + b"\n"
        head += (self.delimiter.join(columns) + "\n").encode("utf-8")
        self._file = self._open_temporary()
        self._file.write(head)

    def _write(self, chunk: PointChunk) -> None:
        attrs = chunk.attrs
        xyz = self.encoder.encode(chunk.xyz)
        columns = [_format(xyz[:, i], self._decimals[i]) for i in range(3)]
        for name, values in attrs.items():
            flat = values.reshape(len(values), int(np.prod(values.shape[1:])))
            columns += [_format(flat[:, i], None) for i in range(flat.shape[1])]
        if len(chunk):
            self._file.write(("\n".join(map(self.delimiter.join, zip(*columns))) + "\n").encode("utf-8"))
        self.count += len(chunk)


