"""PLY point clouds: the ``vertex`` element of ascii / binary_little_endian / binary_big_endian files.

Reading: every scalar vertex property (char … double and the int8 … float64 aliases) other
than x/y/z becomes an attribute with its dtype; other elements (faces, …) are skipped.
Binary vertices are memory-mapped one chunk at a time at the computed data offset (either
endianness); ascii vertex lines are parsed in chunks. ``xyz`` is built at once (float64);
every other property is a deferred column over its field of the records, cast to its native
dtype when the chunk's attributes are first read (:mod:`pcstream.io.points` says what a
chunk keeps mapped until then). A ``comment pcstream_dims`` line (written by
:class:`Writer`) restores dtypes PLY cannot say (bool, 64-bit integers) and groups
``name_0 … name_{k-1}`` properties into ``(N, k)`` attributes; ``comment pcstream_las``,
``pcstream_crs`` (base64 WKT) and ``pcstream_origin`` carry the LAS header, the CRS and an
``offset_auto`` origin.

Writing: binary little endian, x/y/z as double (float with ``float32``), each attribute as a
property of its dtype (bool → uchar, 64-bit integers → double, refused beyond 2**53,
float16 → float), the vertex count patched into a fixed-width field when the writer closes.
Header comments longer than :data:`pcstream.io.text.COMMENT_WIDTH` are split over repeated
lines, joined again when read: Open3D's PLY readers (RPly) abort the process on a header line
of 1 024 characters or more (a LAS source's ``pcstream_las`` is longer).
"""
from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, BinaryIO, NamedTuple

import numpy as np

from pcstream.errors import InputError
from pcstream.io import base
from pcstream.io.points import CloudHeader, Columns, Deferred, PointChunk
from pcstream.io.precision import (PatchingWriter, XyzEncoder, attribute_layout, decode_text, describe_dims,
                                   encode_text, flat_columns, format_origin, group_columns, parse_dims, parse_origin,
                                   xyz_records)
from pcstream.io.text import count_data_lines, iter_rows, join_comment, split_comment

__all__ = ["Reader", "Writer", "PLY_TYPES", "Cast", "Grouped"]

PLY_TYPES = {"char": "i1", "uchar": "u1", "short": "i2", "ushort": "u2", "int": "i4", "uint": "u4",
             "float": "f4", "double": "f8", "int8": "i1", "uint8": "u1", "int16": "i2", "uint16": "u2",
             "int32": "i4", "uint32": "u4", "float32": "f4", "float64": "f8"}
_ENDIAN = {"ascii": "<", "binary_little_endian": "<", "binary_big_endian": ">"}
# numpy kind + itemsize → PLY type, the types Open3D's tensor reader keeps: it drops char, short,
# ushort and uint (also by their sized names) but takes uint16, so 8/16-bit signed and 32-bit unsigned
# integers are widened exactly (64-bit ones: exact up to 2**53, checked); pcstream_dims restores the dtype
_WRITE_TYPES = {
    "i1": "int", "u1": "uchar", "i2": "int", "u2": "uint16", "i4": "int", "u4": "double", "f4": "float",
    "f8": "double", "b1": "uchar", "f2": "float", "i8": "double", "u8": "double"}
_COUNT_WIDTH = 20
_BLOCK = 1 << 13  # vertices per block of the xyz copy: the block's records stay in L2
_EXACT_DOUBLE = 2 ** 53


class Element(NamedTuple):
    """One header element: name, instance count, scalar property dtype (None if it has lists)."""

    name: str
    rows: int
    dtype: np.dtype | None


class Reader(base.Reader):
    """Chunked reader of a PLY file's vertices."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        super().__init__(path)
        with open(self.path, "rb") as f:
            fmt, elements, comments = self._parse_header(f)
            self._offset = f.tell()
        self.ascii = fmt == "ascii"
        names = [e.name for e in elements]
        if "vertex" not in names:
            raise self.fail(f"no vertex element (elements: {names or 'none'})")
        index = names.index("vertex")
        vertex = elements[index]
        if vertex.dtype is None:
            raise self.fail("the vertex element has a list property; only scalar vertex properties are supported")
        missing = [c for c in "xyz" if c not in (vertex.dtype.names or ())]
        if missing:
            raise self.fail(f"vertex element has no {'/'.join(missing)} property")
        self._dtype = vertex.dtype
        self._skip = self._check_size(elements[:index], vertex, elements[index + 1:])
        self.header = self._header(vertex, comments)

    def _parse_header(self, f: BinaryIO) -> tuple[str, list[Element], dict[str, str]]:
        if f.readline(8).rstrip(b"\r\n") != b"ply":
            raise self.fail("not a PLY file (bad magic, expected 'ply')")
        fmt: str | None = None
        pieces: dict[str, list[str]] = {}
        elements: list[tuple[str, int, list[tuple[str, str]] | None]] = []
        for number, raw in enumerate(f, start=2):
            words = raw.decode("latin-1").split()
            if not words or words[0] == "obj_info":
                continue
            if words[0] == "end_header":
                self._first_line = number + 1
                break
            if words[0] == "comment":
                if len(words) >= 2 and words[1].startswith("pcstream_"):
                    pieces.setdefault(words[1], []).append(" ".join(words[2:]))
            elif words[0] == "format" and len(words) == 3 and words[1] in _ENDIAN and fmt is None:
                fmt = words[1]
            elif words[0] == "element" and len(words) == 3 and words[2].isascii() and words[2].isdigit():
                elements.append((words[1], int(words[2]), []))
            elif words[0] == "property" and elements and len(words) == 3 and words[1] in PLY_TYPES:
                props = elements[-1][2]
                if props is not None:
                    props.append((words[2], PLY_TYPES[words[1]]))
            elif words[0] == "property" and elements and len(words) == 5 and words[1] == "list":
                elements[-1] = (elements[-1][0], elements[-1][1], None)
            else:
                raise self.fail(f"bad header line {number}: {raw.decode('latin-1').strip()!r}")
        else:
            raise self.fail("bad header: no end_header line")
        if fmt is None:
            raise self.fail("bad header: no valid 'format' line")
        comments = {key: join_comment(key, lines) for key, lines in pieces.items()}
        return fmt, [self._element(fmt, *e) for e in elements], comments

    def _element(self, fmt: str, name: str, count: int, props: list[tuple[str, str]] | None) -> Element:
        if props is None:
            return Element(name, count, None)
        if len({p for p, _ in props}) != len(props):
            raise self.fail(f"element {name!r} has duplicate property names")
        return Element(name, count, np.dtype([(p, _ENDIAN[fmt] + t) for p, t in props]))

    def _check_size(self, before: list[Element], vertex: Element, after: list[Element]) -> int:
        """Rows (ascii) or bytes (binary) before the vertices; FormatError if the file is short,
        or holds more rows than its elements declare (a vertex count smaller than the data)."""
        if self.ascii:
            skip = sum(e.rows for e in before)
            available = count_data_lines(self.path, self._offset)
            if available < skip + vertex.rows:
                where = f" after {skip} rows of other elements" if skip else ""
                raise self.fail(f"truncated: header declares {vertex.rows} vertices{where} but only {available} "
                                "data lines follow the header")
            declared = skip + vertex.rows + sum(e.rows for e in after)
            if available > declared:
                raise self.fail(f"the header declares {declared:,} data lines ({vertex.rows:,} vertices), but "
                                f"{available:,} follow it: its counts are wrong (the file was edited or cut); "
                                "refusing to read only part of it")
            return skip
        if any(e.dtype is None for e in before):
            raise self.fail("an element with list properties precedes the vertices; cannot locate them")
        skip = sum(e.rows * e.dtype.itemsize for e in before if e.dtype is not None)
        needed = skip + vertex.rows * self._dtype.itemsize
        available = self.path.stat().st_size - self._offset
        if needed > available:
            raise self.fail(f"truncated: header declares {vertex.rows} vertices ({needed} bytes of data) "
                            f"but only {available} bytes follow the header")
        if all(e.dtype is not None for e in after):  # elements with lists after the vertices have no fixed size
            declared = needed + sum(e.rows * e.dtype.itemsize for e in after if e.dtype is not None)
            if available - declared >= self._dtype.itemsize:
                raise self.fail(f"the header declares {vertex.rows:,} vertices, but {available - declared:,} bytes "
                                f"more follow its data, room for {(available - declared) // self._dtype.itemsize:,} "
                                "more: its counts are wrong (the file was edited or cut); refusing to read only "
                                "part of it")
        return skip

    def _header(self, vertex: Element, comments: dict[str, str]) -> CloudHeader:
        stored = {p: self._dtype[p].newbyteorder("=") for p in self._dtype.names or () if p not in ("x", "y", "z")}
        meta: dict[str, object] = {k: v for k, v in comments.items() if k == "pcstream_las"}
        try:
            declared = parse_dims(comments["pcstream_dims"]) if "pcstream_dims" in comments else None
            dims = attribute_layout(stored, declared)
            crs = decode_text(comments["pcstream_crs"]) if "pcstream_crs" in comments else None
            if "pcstream_origin" in comments:
                meta["pcstream_origin"] = parse_origin(comments["pcstream_origin"])
        except ValueError as exc:
            raise self.fail(f"bad header comment: {exc}") from None
        xyz_dtype = np.result_type(*(self._dtype[c] for c in "xyz")).newbyteorder("=")
        return CloudHeader(format="ply", count=vertex.rows, dims=dims, crs_wkt=crs, xyz_dtype=xyz_dtype,
                           source=self.path, meta=meta)

    def _records(self, n: int) -> Iterator[np.ndarray]:
        """Vertex record arrays of at most ``n`` rows: binary ones memory-mapped one chunk at a
        time (no copy; a chunk maps only its own bytes), ascii ones parsed."""
        if self.ascii:
            with open(self.path, "rb") as f:
                f.seek(self._offset)
                yield from iter_rows(f, self._dtype, n, delimiter=None, first_line=self._first_line,
                                     limit=self.header.count, skip=self._skip, fail=self.fail)
            return
        with open(self.path, "rb") as f:
            for start in range(0, self.header.count, n):
                rows = min(n, self.header.count - start)
                try:
                    records = np.memmap(f, dtype=self._dtype, mode="r", shape=(rows,),
                                        offset=self._offset + self._skip + start * self._dtype.itemsize)
                except ValueError:  # the file shrank since it was opened
                    raise self.fail(f"truncated: vertex data ends before vertex {start + rows} "
                                    f"of {self.header.count}") from None
                yield np.asarray(records)  # a plain view: np.memmap's subclass must not leak into columns

    def _chunks(self, n: int) -> Iterator[PointChunk]:
        origin = self.header.meta.get("pcstream_origin")
        for rec in self._records(n):
            xyz = _xyz(rec)
            if origin is not None:
                xyz += origin
            yield PointChunk(xyz, Columns({name: _deferred(rec, name, np.dtype(dt))
                                           for name, dt in self.header.dims.items()}))


def _xyz(rec: np.ndarray) -> np.ndarray:
    """``(N, 3) float64`` from the x, y, z fields of ``rec: (N,)``: one 24-byte copy per vertex
    when they are consecutive native doubles (what :class:`Writer` writes), else cast axis by
    axis, block by block so each block's records are read from memory once."""
    xyz = np.empty((len(rec), 3))
    fields: Mapping[str, tuple[Any, ...]] = rec.dtype.fields or {}
    start = fields["x"][1]
    if all(fields[c][:2] == (np.dtype("=f8"), start + 8 * i) for i, c in enumerate("xyz")):
        packed = np.dtype({"names": ["xyz"], "formats": ["V24"], "offsets": [start], "itemsize": rec.itemsize})
        xyz.view("V24").reshape(-1)[...] = rec.view(packed)["xyz"]
        return xyz
    for first in range(0, len(rec), _BLOCK):
        part, block = rec[first:first + _BLOCK], xyz[first:first + _BLOCK]
        for axis, name in enumerate("xyz"):
            block[:, axis] = part[name]
    return xyz


@dataclass(frozen=True, eq=False)
class Cast:
    """Decoder of a scalar property: ``source`` cast into ``out`` (native endian, any dtype, as ``astype``)."""

    def __call__(self, source: np.ndarray, out: np.ndarray) -> None:
        np.copyto(out, source, casting="unsafe")


@dataclass(frozen=True, eq=False)
class Grouped:
    """Decoder of an ``(N, k)`` attribute ``name`` of ``dtype`` from its ``name_0 … name_{k-1}`` fields."""

    name: str
    dtype: np.dtype

    def __call__(self, source: np.ndarray, out: np.ndarray) -> None:
        out[...] = group_columns(source, {self.name: self.dtype})[self.name]


def _deferred(rec: np.ndarray, name: str, dtype: np.dtype) -> Deferred:
    if not dtype.shape:
        return Deferred(Cast(), rec[name], dtype)
    return Deferred(Grouped(name, dtype), rec[[column for column, _ in flat_columns({name: dtype})]], dtype)


def _stored_type(dtype: np.dtype) -> str | None:
    """The PLY property type storing ``dtype`` (widened where PLY lacks it), or None."""
    return _WRITE_TYPES.get(f"{dtype.kind}{dtype.itemsize}")


class Writer(PatchingWriter):
    """Streaming binary little-endian PLY writer (vertices only)."""

    def __init__(self, path: str | os.PathLike[str], like: CloudHeader,
                 options: base.WriteOptions = base.WriteOptions()) -> None:
        super().__init__(path, like, options)
        columns = flat_columns(like.dims)
        unsupported = {k: str(dt) for k, dt in like.dims.items() if _stored_type(np.dtype(dt).base) is None}
        if unsupported:
            raise InputError(f"{self.path}: PLY cannot store attributes of these dtypes: {unsupported}")
        names = ["x", "y", "z"] + [c for c, _ in columns]
        if len(set(names)) != len(names) or not all(c.isascii() and c.isprintable() and " " not in c for c in names):
            raise InputError(f"{self.path}: property names must be unique printable ASCII without spaces: {names}")
        self.encoder = XyzEncoder.create(like, options, str(self.path))
        types = ["float" if options.float32 else "double"] * 3 + [str(_stored_type(dt)) for _, dt in columns]
        self._dtype = np.dtype([(c, np.dtype(PLY_TYPES[t]).newbyteorder("<")) for c, t in zip(names, types)])
        head = bytearray(b"ply\nformat binary_little_endian 1.0\ncomment written by pcstream\n")
        values = [("pcstream_las", like.meta["pcstream_las"])] if "pcstream_las" in like.meta else []
        values += [("pcstream_crs", encode_text(like.crs_wkt))] if like.crs_wkt else []
        values += [("pcstream_dims", describe_dims(like.dims))] if like.dims else []
        lines = [f"comment {key} {piece}" for key, value in values for piece in split_comment(value)]
        head += "".join(line + "\n" for line in lines).encode("ascii")
        self._origin_at = None
        if options.offset_auto:
            head += b"comment pcstream_origin "
            self._origin_at = len(head)
            head += format_origin(None).encode("ascii") + b"\n"
        head += b"element vertex "
        self._count_at = len(head)
        head += "".join([" " * _COUNT_WIDTH] + [f"\nproperty {t} {c}" for c, t in zip(names, types)]).encode("ascii")
        self._file = self._open_temporary()
        self._file.write(head + b"\nend_header\n")

    def _write(self, chunk: PointChunk) -> None:
        attrs = chunk.attrs
        records = xyz_records(self._dtype, self.encoder.encode(chunk.xyz))
        for name, values in attrs.items():
            if values.dtype.kind in "iu" and values.dtype.itemsize == 8 and (
                    np.any(values > _EXACT_DOUBLE) or np.any(values < -_EXACT_DOUBLE)):
                raise InputError(f"{self.path}: attribute {name!r} has values beyond 2**53, which PLY "
                                 "(no 64-bit integers) cannot store exactly")
            flat = values.reshape(len(values), int(np.prod(values.shape[1:])))
            for i, (column, _) in enumerate(flat_columns({name: self.like.dims[name]})):
                records[column] = flat[:, i]
        self._file.write(records.tobytes())
        self.count += len(chunk)

    def _header_patches(self) -> list[tuple[int, bytes]]:
        return [(self._count_at, str(self.count).encode("ascii"))]
