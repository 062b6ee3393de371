"""NumPy ``.npy`` clouds: a structured array with fields x, y, z (+ attributes), or a plain
``(N, C ≥ 3)`` numeric array whose columns 3, 4 … become attributes ``f3``, ``f4`` … of its dtype.

Reading memory-maps the file and copies one slice per chunk. Writing streams a 1-D
structured array: x/y/z float64 (float32 with ``float32``), each attribute a field of its own
dtype and shape (bool stays bool, ``(N, k)`` becomes a ``(k,)`` sub-array field). The header
is written with a fixed length and the final shape is patched in when the writer closes.

NPY has no room for metadata: ``pcstream_las``, the CRS and an origin cannot be carried, so
``offset_auto`` is refused and LAS → NPY → LAS does not restore the LAS header.
"""
from __future__ import annotations

import os
import tokenize
from collections.abc import Iterator

import numpy as np

from pcstream.errors import InputError
from pcstream.io import base
from pcstream.io.points import CloudHeader, PointChunk
from pcstream.io.precision import PatchingWriter, XyzEncoder, xyz_records

__all__ = ["Reader", "Writer", "npy_header"]

_MAGIC = b"\x93NUMPY"
_COUNT_WIDTH = 20
_ALIGN = 64


def npy_header(dtype: np.dtype, count: int, *, length: int | None = None) -> bytes:
    """A version 1.0 .npy header for a 1-D ``(count,)`` array of ``dtype``, space-padded to
    ``length`` bytes (default: room for a 20-digit count, rounded up to 64 bytes)."""
    text = "{'descr': %r, 'fortran_order': False, 'shape': (%d,), }" % (np.lib.format.dtype_to_descr(dtype), count)
    if length is None:
        room = len(_MAGIC) + 4 + len(text) + _COUNT_WIDTH + 1
        length = -(-room // _ALIGN) * _ALIGN
    body = text.ljust(length - len(_MAGIC) - 4 - 1) + "\n"
    if len(body) + len(_MAGIC) + 4 != length or len(body) > 0xFFFF:
        raise ValueError(f"npy header of {len(body)} bytes does not fit {length}")
    return _MAGIC + bytes([1, 0]) + len(body).to_bytes(2, "little") + body.encode("latin-1")


class Reader(base.Reader):
    """Chunked reader of a memory-mapped .npy array."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        super().__init__(path)
        shape, dtype = self._read_header()
        self._plain = dtype.names is None
        if not self._plain:
            if len(shape) != 1:
                raise self.fail(f"expected a 1-D structured array, got shape {shape}")
            names = dtype.names or ()
            missing = [c for c in "xyz" if c not in names or dtype[c].shape or dtype[c].kind not in "iuf"]
            if missing:
                raise self.fail(f"no numeric scalar {'/'.join(missing)} field (fields: {list(names)})")
            dims = {k: np.dtype((dtype[k].base.newbyteorder("="), dtype[k].shape)) if dtype[k].shape
                    else dtype[k].newbyteorder("=") for k in names if k not in ("x", "y", "z")}
            xyz_dtype = np.result_type(*(dtype[c] for c in "xyz"))
        else:
            if len(shape) != 2 or shape[1] < 3 or dtype.kind not in "iuf":
                raise self.fail(f"expected an (N, >=3) numeric array or a structured array with x, y, z; "
                                f"got shape {shape} of {dtype}")
            dims = {f"f{i}": dtype.newbyteorder("=") for i in range(3, shape[1])}
            xyz_dtype = dtype
        unsupported = [k for k, dt in dims.items() if dt.base.kind not in "biuf"]
        if unsupported:
            raise self.fail(f"unsupported field types for {unsupported}")
        self.header = CloudHeader(format="npy", count=int(shape[0]), dims=dims,
                                  xyz_dtype=np.dtype(xyz_dtype).newbyteorder("="), source=self.path)

    def _read_header(self) -> tuple[tuple[int, ...], np.dtype]:
        with open(self.path, "rb") as f:
            if f.read(len(_MAGIC)) != _MAGIC:
                raise self.fail("not a .npy file (bad magic)")
            f.seek(0)
            try:
                version = np.lib.format.read_magic(f)
                read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
                shape, _, dtype = read(f)
            except (ValueError, SyntaxError, TypeError, tokenize.TokenError) as exc:  # numpy parses it as Python literals
                raise self.fail(f"bad .npy header: {exc}") from None
            offset = f.tell()
        if dtype.hasobject:
            raise self.fail("holds Python objects, not numbers")
        needed = int(np.prod(shape, dtype=object)) * dtype.itemsize
        available = self.path.stat().st_size - offset
        if needed > available:
            raise self.fail(f"truncated: header declares shape {shape} ({needed} bytes) but only {available} bytes "
                            "follow the header")
        row = int(np.prod(shape[1:], dtype=object)) * dtype.itemsize if shape else 0
        if row and available - needed >= row:
            raise self.fail(f"the header declares shape {shape}, but {available - needed:,} bytes more follow its "
                            f"data, room for {(available - needed) // row:,} more rows: its shape is wrong (the "
                            "file was edited or cut); refusing to read only part of it")
        return shape, dtype

    def _load(self) -> np.ndarray:
        try:
            return np.load(self.path, mmap_mode="r", allow_pickle=False)
        except (ValueError, OSError) as exc:
            raise self.fail(f"unreadable .npy: {exc}") from None

    def _chunks(self, n: int) -> Iterator[PointChunk]:
        array = self._load()
        for start in range(0, self.header.count, n):
            part = np.array(array[start:start + n])
            if self._plain:
                attrs = {f"f{i}": part[:, i].astype(self.header.dims[f"f{i}"]) for i in range(3, part.shape[1])}
                yield PointChunk(part[:, :3].astype(np.float64), attrs)
            else:
                xyz = np.stack([part["x"], part["y"], part["z"]], axis=1).astype(np.float64)
                yield PointChunk(xyz, {k: part[k].astype(dt.base) for k, dt in self.header.dims.items()})


class Writer(PatchingWriter):
    """Streaming writer of a 1-D structured .npy array."""

    def __init__(self, path: str | os.PathLike[str], like: CloudHeader,
                 options: base.WriteOptions = base.WriteOptions()) -> None:
        super().__init__(path, like, options)
        if options.offset_auto:
            raise InputError(f"{self.path}: NPY has no room to record an origin; offset_auto needs PLY, PCD, "
                             "text or Parquet")
        unsupported = {k: str(dt) for k, dt in like.dims.items() if np.dtype(dt).base.kind not in "biuf"}
        if unsupported:
            raise InputError(f"{self.path}: NPY cannot store attributes of these dtypes: {unsupported}")
        self.encoder = XyzEncoder.create(like, options, str(self.path))
        self._dtype = np.dtype([(c, self.encoder.dtype.newbyteorder("<")) for c in "xyz"] + [
            (k, np.dtype(dt).base.newbyteorder("<"), np.dtype(dt).shape) for k, dt in like.dims.items()])
        self._header = npy_header(self._dtype, 0)
        self._file = self._open_temporary()
        self._file.write(self._header)

    def _write(self, chunk: PointChunk) -> None:
        attrs = chunk.attrs
        records = xyz_records(self._dtype, self.encoder.encode(chunk.xyz))
        for name, values in attrs.items():
            records[name] = values
        self._file.write(records.tobytes())
        self.count += len(chunk)

    def _header_patches(self) -> list[tuple[int, bytes]]:
        return [(0, npy_header(self._dtype, self.count, length=len(self._header)))]
