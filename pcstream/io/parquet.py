"""Parquet clouds (pyarrow): columns x, y, z and one column per attribute.

Scalar attributes are columns of their own type (bool, int8 … uint64, float16/32/64); an
``(N, k)`` attribute is one ``fixed_size_list<k>`` column (not split into ``name_0 …``).
Schema metadata keys ``pcstream_las``, ``crs_wkt`` and ``pcstream_origin`` carry the LAS
header, the CRS and an ``offset_auto`` origin. The writer writes one row group per chunk;
the reader streams ``iter_batches`` (no read-ahead, one decoding thread: memory stays at
a batch and a row group) and takes the count from the footer and the bounds from
the x/y/z column statistics when every row group has them.
"""
from __future__ import annotations

import os
from collections.abc import Iterator

import numpy as np

from pcstream.extras import require

require("pyarrow", "Parquet input and output")
import pyarrow as pa  # noqa: E402 - after the check that names the extra
import pyarrow.parquet as pq  # noqa: E402

from pcstream.errors import InputError
from pcstream.io import base
from pcstream.io.points import CloudHeader, PointChunk
from pcstream.io.precision import XyzEncoder, format_origin, parse_origin

__all__ = ["Reader", "Writer", "arrow_type"]


def arrow_type(dtype: np.dtype) -> pa.DataType:
    """The Arrow type of a column holding ``dtype`` (a ``(k,)`` sub-array → fixed_size_list)."""
    dtype = np.dtype(dtype)
    if dtype.shape:
        if len(dtype.shape) != 1:
            raise ValueError(f"only (N, k) attributes fit a fixed_size_list column, got per-point shape {dtype.shape}")
        return pa.list_(pa.from_numpy_dtype(dtype.base), dtype.shape[0])
    return pa.from_numpy_dtype(dtype)


def _numpy_dtype(kind: pa.DataType) -> np.dtype | None:
    """The attribute dtype of an Arrow column type, or None when unsupported."""
    if pa.types.is_fixed_size_list(kind):
        inner = _numpy_dtype(kind.value_type)
        return None if inner is None or inner.shape else np.dtype((inner, (kind.list_size,)))
    if pa.types.is_integer(kind) or pa.types.is_floating(kind) or pa.types.is_boolean(kind):
        return np.dtype(kind.to_pandas_dtype())
    return None


class Reader(base.Reader):
    """Chunked Parquet reader."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        super().__init__(path)
        try:
            # no pre-buffering: it reads ahead of the batch asked for, so memory grew with the file
            self._file = pq.ParquetFile(self.path, pre_buffer=False)
        except (pa.ArrowException, OSError) as exc:
            raise self.fail(f"not a readable Parquet file: {exc}") from None
        try:
            self.header = self._header()
        except BaseException:
            self._file.close()
            raise

    def _header(self) -> CloudHeader:
        schema = self._file.schema_arrow
        types = {f.name: _numpy_dtype(f.type) for f in schema}
        missing = [c for c in "xyz" if (t := types.get(c)) is None or t.shape or t.kind == "b"]
        if missing:
            raise self.fail(f"no numeric {'/'.join(missing)} column (columns: {schema.names})")
        unsupported = {f.name: str(f.type) for f in schema if types[f.name] is None}
        if unsupported:
            raise self.fail(f"unsupported column types {unsupported}")
        stored = {**(schema.metadata or {}), **(self._file.metadata.metadata or {})}  # the origin is in the footer
        raw = {k.decode(): v.decode() for k, v in stored.items() if k != b"ARROW:schema"}
        meta: dict[str, object] = {k: v for k, v in raw.items() if k == "pcstream_las"}
        if "pcstream_origin" in raw:
            try:
                meta["pcstream_origin"] = parse_origin(raw["pcstream_origin"])
            except ValueError as exc:
                raise self.fail(f"bad metadata: {exc}") from None
        self._names = ["x", "y", "z"] + [c for c in schema.names if c not in ("x", "y", "z")]
        dims = {c: types[c] for c in self._names[3:]}
        return CloudHeader(format="parquet", count=self._file.metadata.num_rows, dims=dims,  # type: ignore[arg-type]
                           bounds=self._bounds(meta.get("pcstream_origin")), crs_wkt=raw.get("crs_wkt"),
                           xyz_dtype=np.result_type(*(types[c] for c in "xyz")), source=self.path, meta=meta)

    def _bounds(self, origin: object) -> tuple[np.ndarray, np.ndarray] | None:
        """Per-axis min / max from row-group statistics, or None when any is missing."""
        meta = self._file.metadata
        index = [self._file.schema_arrow.names.index(c) for c in "xyz"]
        lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
        for g in range(meta.num_row_groups):
            for axis, i in enumerate(index):
                stats = meta.row_group(g).column(i).statistics
                if stats is None or not stats.has_min_max:
                    return None
                lo[axis], hi[axis] = min(lo[axis], stats.min), max(hi[axis], stats.max)
        if meta.num_row_groups == 0:
            return None
        shift = np.zeros(3) if origin is None else np.asarray(origin)
        return lo + shift, hi + shift

    def _chunks(self, n: int) -> Iterator[PointChunk]:
        origin = self.header.meta.get("pcstream_origin")
        try:
            # one decoding thread: threaded decoding holds several row groups' buffers at a time
            for batch in self._file.iter_batches(batch_size=n, columns=self._names, use_threads=False):
                columns = {name: self._column(name, batch.column(name)) for name in self._names}
                xyz = np.stack([columns.pop(c) for c in "xyz"], axis=1).astype(np.float64)
                yield PointChunk(xyz if origin is None else xyz + origin, columns)
        except pa.ArrowException as exc:
            raise self.fail(f"corrupt data: {exc}") from None

    def _column(self, name: str, column: pa.Array) -> np.ndarray:
        if column.null_count and not pa.types.is_floating(column.type):
            raise self.fail(f"column {name!r} has {column.null_count} nulls")
        if pa.types.is_fixed_size_list(column.type):
            values = column.flatten().to_numpy(zero_copy_only=False)
            return values.reshape(len(column), column.type.list_size)
        return column.to_numpy(zero_copy_only=False)

    def close(self) -> None:
        self._file.close()


class Writer(base.Writer):
    """Streaming Parquet writer: one row group per chunk."""

    def __init__(self, path: str | os.PathLike[str], like: CloudHeader,
                 options: base.WriteOptions = base.WriteOptions()) -> None:
        super().__init__(path, like, options)
        try:
            fields = [pa.field(k, arrow_type(dt)) for k, dt in like.dims.items()]
        except (ValueError, pa.ArrowException) as exc:
            raise InputError(f"{self.path}: Parquet cannot store these attributes: {exc}") from None
        self.encoder = XyzEncoder.create(like, options, str(self.path))
        xyz_type = pa.from_numpy_dtype(self.encoder.dtype)
        metadata = {k: v for k, v in (("pcstream_las", like.meta.get("pcstream_las")), ("crs_wkt", like.crs_wkt)) if v}
        self._schema = pa.schema([pa.field(c, xyz_type) for c in "xyz"] + fields, metadata=metadata)
        self._file = self._open_temporary()
        self._writer = pq.ParquetWriter(self._file, self._schema)

    def _write(self, chunk: PointChunk) -> None:
        attrs = chunk.attrs
        xyz = self.encoder.encode(chunk.xyz)
        if not len(chunk):
            return
        arrays = [pa.array(xyz[:, i]) for i in range(3)]
        for name, values in attrs.items():
            if values.ndim == 2:
                arrays.append(pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1]))
            else:
                arrays.append(pa.array(values))
        self._writer.write_table(pa.Table.from_arrays(arrays, schema=self._schema), row_group_size=len(chunk))
        self.count += len(chunk)

    def _finish(self) -> None:
        if self.encoder.offset_auto:
            self._writer.add_key_value_metadata({"pcstream_origin": format_origin(self.encoder.origin).strip()})
        self._writer.close()
        self._file.close()

    def _discard(self) -> None:
        try:
            self._writer.close()
        finally:
            self._file.close()
