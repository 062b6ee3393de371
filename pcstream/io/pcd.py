"""PCD point clouds (PCL): VERSION 0.7 (0.6 headers tolerated), DATA ascii / binary / binary_compressed.

Fields become attributes by name with their TYPE/SIZE dtype, ``COUNT k > 1`` as ``(N, k)``;
``normal_x/y/z`` are renamed ``nx/ny/nz``; a packed ``rgb`` / ``rgba`` field (F 4 or U 4)
is unpacked into uint8 ``red``, ``green``, ``blue`` (, ``alpha``); ``_`` padding fields are
dropped. An organised cloud keeps ``meta["width"]`` / ``meta["height"]``; ``VIEWPOINT`` goes
to ``meta["viewpoint"]``. ``meta["sensor_frame"]``: the cloud is one sensor image, so its
VIEWPOINT is the sensor (organised, or written by pcstream from such a cloud: a denoised
frame loses its grid, so the writer keeps the fact in a ``# pcstream_sensor_frame``
comment). NaN points (an organised cloud's empty pixels) are kept;
``open_reader(path, drop_nan=True)`` leaves them out (any format). Binary data is read
``chunk × record`` bytes at a time (zero bytes after them, fewer than 4 096, are PCL's
padding and ignored); binary_compressed is one LZF block of column-major data
and is decompressed whole (its sizes are checked against the file before allocating).

The writer writes DATA binary: x/y/z as F 8, or F 4 with ``float32`` or when the source's own
coordinates are float32 (``like.xyz_dtype``; not with ``offset_auto`` or a source shifted by a
``pcstream_origin``): exact at the source's precision, as PCL writes them; uint8 colours packed
into ``rgb`` F 4 (``rgba`` U 4 with alpha) as PCL does, uint16 colours as U 2 fields, others
by dtype (bool → U 1, float16 → F 4); WIDTH / HEIGHT / POINTS are patched in when it closes; ``pcstream_*`` comments longer than
:data:`pcstream.io.text.COMMENT_WIDTH` are split over repeated lines. Open3D's legacy reader
(0.20) reads F 8 coordinates as zeros (it unpacks only F 4): write ``float32`` for it, with
``offset_auto`` where float32 cannot hold the coordinates (Open3D then sees them relative to
the ``# pcstream_origin`` comment).
"""
from __future__ import annotations

import os
import struct
from collections.abc import Iterator
from dataclasses import replace
from typing import BinaryIO

import lzf
import numpy as np

from pcstream.errors import FormatError, InputError
from pcstream.io import base
from pcstream.io.points import CloudHeader, PointChunk
from pcstream.io.precision import PatchingWriter, XyzEncoder, decode_text, encode_text, format_origin, parse_origin, xyz_records
from pcstream.io.text import count_data_lines, iter_rows, join_comment, split_comment

__all__ = ["Reader", "Writer", "frame_origin"]

_SIZES = {"F": (4, 8), "I": (1, 2, 4, 8), "U": (1, 2, 4, 8)}
_KIND = {"F": "f", "I": "i", "U": "u"}
_RENAME = {"normal_x": "nx", "normal_y": "ny", "normal_z": "nz"}
_DATA = ("ascii", "binary", "binary_compressed")
_KEYS = ("VERSION", "FIELDS", "COLUMNS", "SIZE", "TYPE", "COUNT", "WIDTH", "HEIGHT", "VIEWPOINT", "POINTS", "DATA")
_PACKED = (("rgba", ("red", "green", "blue", "alpha")), ("rgb", ("red", "green", "blue")))
_WIDTH = 20
_PCL_PAGE = 4096  # PCL pads DATA binary with zeros up to less than this many bytes
_LZF_MAX_RATIO = 90  # one 3-byte LZF back reference expands to at most 264 bytes



def _width(dtype: np.dtype) -> int:
    return int(np.prod(dtype.shape))


def unpack_rgb(packed: np.ndarray, *, alpha: bool) -> dict[str, np.ndarray]:
    """``packed: (N,)`` 4-byte values (float or uint bits 0xAARRGGBB) → uint8 channels."""
    bits = np.ascontiguousarray(packed).view(np.uint32)
    channels = {"red": bits >> 16, "green": bits >> 8, "blue": bits}
    if alpha:
        channels["alpha"] = bits >> 24
    return {k: (v & 0xFF).astype(np.uint8) for k, v in channels.items()}


class Reader(base.Reader):
    """Chunked PCD reader."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        super().__init__(path)
        with open(self.path, "rb") as f:
            keys, comments, self._first_line = self._read_header(f)
            self._offset = f.tell()
        self._layout(keys)
        meta = self._meta(keys, comments)
        count = self._points
        self._check_size()
        try:
            crs = decode_text(comments["pcstream_crs"]) if "pcstream_crs" in comments else None
        except ValueError as exc:
            raise self.fail(f"bad pcstream_crs comment: {exc}") from None
        xyz_dtype = np.result_type(*(self._fields[c] for c in "xyz"))
        self.header = CloudHeader(format="pcd", count=count, dims=self._dims(), crs_wkt=crs, xyz_dtype=xyz_dtype,
                                  source=self.path, meta=meta)

    def _read_header(self, f: BinaryIO) -> tuple[dict[str, list[str]], dict[str, str], int]:
        keys: dict[str, list[str]] = {}
        pieces: dict[str, list[str]] = {}
        for number, raw in enumerate(f, start=1):
            words = raw.decode("latin-1").split()
            if not words:
                continue
            if words[0].startswith("#"):
                if len(words) >= 2 and words[0] == "#" and words[1].startswith("pcstream_"):
                    pieces.setdefault(words[1], []).append(" ".join(words[2:]))
                continue
            key = words[0].upper()
            if key not in _KEYS:
                problem = "not a PCD file (bad magic)" if not keys else f"bad header line {number}"
                raise self.fail(f"{problem}: {raw[:60].decode('latin-1').strip()!r}")
            keys["FIELDS" if key == "COLUMNS" else key] = words[1:]
            if key == "DATA":
                return keys, {key: join_comment(key, lines) for key, lines in pieces.items()}, number + 1
        raise self.fail("bad header: no DATA line")

    def _layout(self, keys: dict[str, list[str]]) -> None:
        """Stored fields in file order (``self._stored``, padding included) and ``self._fields``
        (name → dtype, padding dropped)."""
        names = keys.get("FIELDS")
        if not names:
            raise self.fail("bad header: no FIELDS line")
        sizes = keys.get("SIZE", ["4"] * len(names))
        types = [t.upper() for t in keys.get("TYPE", ["F"] * len(names))]
        counts = keys.get("COUNT", ["1"] * len(names))
        if not len(names) == len(sizes) == len(types) == len(counts):
            raise self.fail("bad header: FIELDS, SIZE, TYPE and COUNT have different lengths")
        if not all(v.isascii() and v.isdigit() and int(v) > 0 for v in sizes + counts):
            raise self.fail("bad header: SIZE and COUNT must be positive integers")
        stored: list[tuple[str, np.dtype]] = []
        fields: dict[str, np.dtype] = {}
        for i, (name, size, kind, count) in enumerate(zip(names, map(int, sizes), types, map(int, counts))):
            if int(size) not in _SIZES.get(kind, ()):
                raise self.fail(f"field {name!r}: unsupported TYPE/SIZE {kind} {size}")
            dtype = np.dtype((f"<{_KIND[kind]}{size}", (count,))) if count > 1 else np.dtype(f"<{_KIND[kind]}{size}")
            key = f"_pad{i}" if name == "_" else name
            if key in fields:
                raise self.fail(f"duplicate field {name!r}")
            stored.append((key, dtype))
            fields[key] = dtype
        missing = [c for c in "xyz" if c not in fields or fields[c].shape]
        if missing:
            raise self.fail(f"no scalar {'/'.join(missing)} field (fields: {names})")
        self._fields = {k: dt for k, dt in fields.items() if not k.startswith("_pad")}
        self._stored = stored
        self._record = np.dtype(stored)

    def _meta(self, keys: dict[str, list[str]], comments: dict[str, str]) -> dict[str, object]:
        def integer(key: str, default: int | None) -> int:
            value = keys.get(key, [str(default)] if default is not None else [])
            if len(value) != 1 or not (value[0].isascii() and value[0].isdigit()):
                raise self.fail(f"bad header: {key} must be one non-negative integer, got {value}")
            return int(value[0])
        points = integer("POINTS", None) if "POINTS" in keys else None
        width = integer("WIDTH", points)
        height = integer("HEIGHT", 1)
        if points is not None and width * height != points:
            raise self.fail(f"bad header: WIDTH {width} x HEIGHT {height} != POINTS {points}")
        data = keys["DATA"][0].lower() if keys["DATA"] else ""
        if data not in _DATA:
            raise self.fail(f"unsupported DATA {data!r} (expected one of {_DATA})")
        try:
            viewpoint = [float(v) for v in keys.get("VIEWPOINT", ["0", "0", "0", "1", "0", "0", "0"])]
            meta: dict[str, object] = {k: v for k, v in comments.items() if k == "pcstream_las"}
            if "pcstream_origin" in comments:
                meta["pcstream_origin"] = parse_origin(comments["pcstream_origin"])
        except ValueError as exc:
            raise self.fail(f"bad header: {exc}") from None
        self.data = data
        self._points = width * height
        return {**meta, "width": width, "height": height, "viewpoint": viewpoint, "pcd_data": data,
                "pcd_version": (keys.get("VERSION") or ["0.7"])[0],
                "sensor_frame": height > 1 or "pcstream_sensor_frame" in comments}

    def _check_size(self) -> None:
        available = self.path.stat().st_size - self._offset
        if self.data == "ascii":
            lines = count_data_lines(self.path, self._offset)
            if lines < self._points:
                raise self.fail(f"truncated: header declares {self._points} points but holds {lines} data lines")
            if lines > self._points:
                raise self._short_count(f"{lines:,} data lines follow it")
            return
        needed = self._points * self._record.itemsize
        if self.data == "binary" and needed > available:
            raise self.fail(f"truncated: header declares {self._points} points ({needed} bytes) "
                            f"but only {available} bytes follow the header")
        if self.data == "binary" and available - needed >= self._record.itemsize and not self._page_padding(needed):
            raise self._short_count(f"{available - needed:,} bytes more follow its data, room for "
                                    f"{(available - needed) // self._record.itemsize:,} more points")
        if self.data == "binary_compressed" and self._points:
            with open(self.path, "rb") as f:
                f.seek(self._offset)
                sizes = f.read(8)
            if len(sizes) < 8:
                raise self.fail("truncated: no compressed-size words after DATA binary_compressed")
            compressed, uncompressed = struct.unpack("<II", sizes)
            if uncompressed != needed:
                raise self.fail(f"compressed block holds {uncompressed} bytes, header needs {needed} "
                                f"({self._points} points of {self._record.itemsize} bytes)")
            if compressed > available - 8 or needed > _LZF_MAX_RATIO * compressed + 64:
                raise self.fail(f"truncated: compressed block of {compressed} bytes cannot hold {needed} bytes "
                                f"({available - 8} bytes follow the header)")
            self._compressed = compressed

    def _page_padding(self, needed: int) -> bool:
        """True when the bytes after the ``needed`` bytes of DATA binary are fewer than a page and
        all zero: PCL (1.13) writes binary PCD through a memory map and leaves that padding."""
        extra = self.path.stat().st_size - self._offset - needed
        if extra >= _PCL_PAGE:
            return False
        with open(self.path, "rb") as f:
            f.seek(self._offset + needed)
            return not any(f.read(extra))

    def _short_count(self, more: str) -> FormatError:
        return self.fail(f"the header declares {self._points:,} points (WIDTH x HEIGHT), but {more}: its counts "
                         "are wrong (the file was edited or cut); refusing to read only part of it")

    def _dims(self) -> dict[str, np.dtype]:
        dims: dict[str, np.dtype] = {}
        for name, dtype in self._fields.items():
            if name in ("x", "y", "z"):
                continue
            if name in ("rgb", "rgba") and dtype.itemsize == 4 and not dtype.shape:
                new = {c: np.dtype(np.uint8) for c in ("red", "green", "blue", "alpha")[:3 + (name == "rgba")]}
            else:
                new = {_RENAME.get(name, name): dtype.newbyteorder("=") if not dtype.shape else dtype}
            clash = sorted(set(new) & set(dims))
            if clash:
                raise self.fail(f"fields map to duplicate attributes {clash}")
            dims.update(new)
        return dims

    @staticmethod
    def _xyz(columns: dict[str, np.ndarray]) -> np.ndarray:
        with np.errstate(invalid="ignore", over="ignore"):  # float16 or garbage: NaN/inf, refused where it matters
            return np.stack([columns["x"], columns["y"], columns["z"]], axis=1).astype(np.float64)

    def _columns(self, n: int) -> Iterator[dict[str, np.ndarray]]:
        """Field name → ``(≤ n,)`` or ``(≤ n, k)`` arrays, for every stored point in order."""
        with open(self.path, "rb") as f:
            f.seek(self._offset)
            if self.data == "ascii":
                yield from self._ascii(f, n)
            elif self.data == "binary":
                for start in range(0, self._points, n):
                    rows = min(n, self._points - start)
                    buf = f.read(rows * self._record.itemsize)
                    if len(buf) < rows * self._record.itemsize:
                        raise self.fail("truncated: point data ends early")
                    rec = np.frombuffer(buf, dtype=self._record)
                    yield {k: rec[k] for k in self._fields}
            elif self._points:
                columns = self._decompress(f)
                for start in range(0, self._points, n):
                    yield {k: v[start:start + n] for k, v in columns.items()}

    def _ascii(self, f: BinaryIO, n: int) -> Iterator[dict[str, np.ndarray]]:
        flat = np.dtype([(f"{k}_{i}" if dt.shape else k, dt.base) for k, dt in self._stored for i in range(_width(dt))])
        for rows in iter_rows(f, flat, n, delimiter=None, first_line=self._first_line, limit=self._points,
                              fail=self.fail):
            yield {k: np.stack([rows[f"{k}_{i}"] for i in range(_width(dt))], axis=1) if dt.shape else rows[k]
                   for k, dt in self._fields.items()}

    def _decompress(self, f: BinaryIO) -> dict[str, np.ndarray]:
        f.seek(self._offset + 8)
        raw = f.read(self._compressed)
        try:
            data = lzf.decompress(raw, self._points * self._record.itemsize)
        except ValueError:
            data = None
        if data is None or len(data) != self._points * self._record.itemsize:
            raise self.fail("corrupt binary_compressed data (LZF decompression failed)")
        columns, at = {}, 0
        for key, dtype in self._stored:
            if key in self._fields:
                values = np.frombuffer(data, dtype=dtype.base, count=self._points * _width(dtype), offset=at)
                columns[key] = values.reshape((self._points,) + dtype.shape)
            at += self._points * dtype.itemsize
        return columns

    def _chunk(self, columns: dict[str, np.ndarray]) -> PointChunk:
        origin = self.header.meta.get("pcstream_origin")
        xyz = self._xyz(columns)
        attrs: dict[str, np.ndarray] = {}
        for name, values in columns.items():
            if name in ("x", "y", "z"):
                continue
            if name in ("rgb", "rgba") and values.dtype.itemsize == 4 and values.ndim == 1:
                attrs.update(unpack_rgb(values, alpha=name == "rgba"))
            else:
                attrs[_RENAME.get(name, name)] = values.astype(self.header.dims[_RENAME.get(name, name)].base)
        return PointChunk(xyz if origin is None else xyz + origin, attrs)

    def _chunks(self, n: int) -> Iterator[PointChunk]:
        return (self._chunk(columns) for columns in self._columns(n))


def _pcd_type(dtype: np.dtype) -> tuple[str, int] | None:
    """PCD ``(TYPE, SIZE)`` storing ``dtype`` exactly, or None."""
    if dtype.kind == "b":
        return "U", 1
    if dtype.kind == "f" and dtype.itemsize <= 8:
        return "F", max(4, dtype.itemsize)
    if dtype.kind in "iu":
        return dtype.kind.upper(), dtype.itemsize
    return None


def frame_origin(header: CloudHeader) -> tuple[float, float, float] | None:
    """The sensor position of a PCD cloud that is one sensor image (``meta["sensor_frame"]``:
    organised, or pcstream's output from one; its VIEWPOINT translation), else None."""
    viewpoint = header.meta.get("viewpoint")
    if header.format != "pcd" or header.meta.get("sensor_frame") is not True or viewpoint is None:
        return None
    x, y, z = (float(v) for v in list(viewpoint)[:3])
    return (x, y, z)


class Writer(PatchingWriter):
    """Streaming PCD writer (DATA binary)."""

    def __init__(self, path: str | os.PathLike[str], like: CloudHeader,
                 options: base.WriteOptions = base.WriteOptions()) -> None:
        if np.dtype(like.xyz_dtype) == np.float32 and not options.offset_auto and "pcstream_origin" not in like.meta:
            options = replace(options, float32=True)  # exact: the source's own coordinates are float32
        super().__init__(path, like, options)
        dims = {k: np.dtype(v) for k, v in like.dims.items()}
        packing: tuple[str | None, tuple[str, ...]] = next(
            ((field, channels) for field, channels in _PACKED if all(dims.get(c) == np.uint8 for c in channels)),
            (None, ()))
        self._packed, packed = packing
        fields: list[tuple[str, str, int, int]] = [(c, "F", 4 if options.float32 else 8, 1) for c in "xyz"]
        if self._packed:
            fields.append((self._packed, "U" if self._packed == "rgba" else "F", 4, 1))
        self._sources: list[str] = []
        for name, dtype in dims.items():
            if name in packed:
                continue
            kind = _pcd_type(dtype.base)
            if kind is None:
                raise InputError(f"{self.path}: PCD cannot store attribute {name!r} of dtype {dtype}")
            fields.append(({v: k for k, v in _RENAME.items()}.get(name, name), kind[0], kind[1], _width(dtype)))
            self._sources.append(name)
        names = [f[0] for f in fields]
        if len(set(names)) != len(names) or not all(c.isascii() and c.isprintable() and " " not in c for c in names):
            raise InputError(f"{self.path}: PCD field names must be unique printable ASCII without spaces: {names}")
        self.encoder = XyzEncoder.create(like, options, str(self.path))
        self._dtype = np.dtype([(n, f"<{_KIND[t]}{s}", (c,) if c > 1 else ()) for n, t, s, c in fields])
        self._fields = names[len(names) - len(self._sources):]
        head = self._header(fields)
        self._file = self._open_temporary()
        self._file.write(head)

    def _header(self, fields: list[tuple[str, str, int, int]]) -> bytes:
        """The header, with blank WIDTH / HEIGHT / POINTS (and origin) fields whose offsets it records."""
        like = self.like
        lines = ["# .PCD v0.7 - Point Cloud Data file format"]
        values = [("pcstream_las", like.meta["pcstream_las"])] if "pcstream_las" in like.meta else []
        values += [("pcstream_crs", encode_text(like.crs_wkt))] if like.crs_wkt else []
        lines += [f"# {key} {piece}" for key, value in values for piece in split_comment(value)]
        lines += ["# pcstream_sensor_frame (one sensor image: VIEWPOINT is the sensor)"] \
            if like.meta.get("sensor_frame") is True else []
        head = bytearray("".join(line + "\n" for line in lines).encode("ascii"))
        self._origin_at = None
        if self.options.offset_auto:
            head += b"# pcstream_origin "
            self._origin_at = len(head)
            head += format_origin(None).encode("ascii") + b"\n"
        names, types, sizes, counts = zip(*fields)
        head += ("VERSION 0.7\n" + "".join(f"{key} {' '.join(map(str, values))}\n" for key, values in
                                           (("FIELDS", names), ("SIZE", sizes), ("TYPE", types),
                                            ("COUNT", counts)))).encode("ascii")
        viewpoint = like.meta.get("viewpoint")
        if not (isinstance(viewpoint, (list, tuple)) and len(viewpoint) == 7):
            viewpoint = (0, 0, 0, 1, 0, 0, 0)
        self._patch: dict[str, int] = {}
        for key in ("WIDTH", "HEIGHT", "POINTS"):
            if key == "POINTS":
                head += f"VIEWPOINT {' '.join(repr(float(v)) for v in viewpoint)}\n".encode("ascii")
            head += f"{key} ".encode("ascii")
            self._patch[key] = len(head)
            head += b" " * _WIDTH + b"\n"
        return bytes(head + b"DATA binary\n")

    def _write(self, chunk: PointChunk) -> None:
        attrs = chunk.attrs
        records = xyz_records(self._dtype, self.encoder.encode(chunk.xyz))
        if self._packed:
            bits = (attrs["red"].astype(np.uint32) << 16) | (attrs["green"].astype(np.uint32) << 8) | attrs["blue"]
            if self._packed == "rgba":
                bits |= attrs["alpha"].astype(np.uint32) << 24
            records[self._packed] = bits.view(records.dtype[self._packed])
        for field, name in zip(self._fields, self._sources):
            records[field] = attrs[name]
        self._file.write(records.tobytes())
        self.count += len(chunk)

    def _header_patches(self) -> list[tuple[int, bytes]]:
        width, height = self.like.meta.get("width"), self.like.meta.get("height")
        if not (isinstance(width, int) and isinstance(height, int) and width * height == self.count):
            width, height = self.count, 1
        return [(self._patch[key], str(value).encode("ascii"))
                for key, value in (("WIDTH", width), ("HEIGHT", height), ("POINTS", self.count))]
