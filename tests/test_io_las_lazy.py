"""LAS/LAZ chunks with deferred columns: bit for bit laspy's eager decode on every shared file,
valid after the reader is closed, after later chunks, after the file is replaced; a chunk maps
only its own records."""
from __future__ import annotations

import mmap
import os
import shutil
import weakref
from pathlib import Path

import laspy
import numpy as np
import pytest

from pcstream.io import PointChunk, formats
from pcstream.io.las import Reader
from pcstream.io.las_meta import merge_extra_bytes_vlrs

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "las"
FILES = sorted(p.name for p in DATA.glob("*.la[sz]")) if DATA.is_dir() else []
needs_data = pytest.mark.skipif(not FILES, reason=f"shared test data missing: {DATA}")
CHUNK = 49_999  # divides no file's count


def mapped(array: np.ndarray) -> object:
    """The object at the bottom of ``array``'s chain of bases (an mmap for a mapped chunk)."""
    base: object = array
    while isinstance(base, np.ndarray):
        base = base.base
    return base


def eager(path: Path) -> laspy.ScaleAwarePointRecord:
    """laspy's own whole-file decode, its point format completed as the reader completes it
    (every Extra Bytes VLR named)."""
    las = laspy.read(path)
    merge_extra_bytes_vlrs(las.header)
    fmt = las.header.point_format
    return laspy.ScaleAwarePointRecord(las.points.array.view(fmt.dtype()), fmt, las.header.scales, las.header.offsets)


def check_equals_laspy(chunk: PointChunk, las: laspy.ScaleAwarePointRecord, dims: dict[str, np.dtype]) -> None:
    raw = np.column_stack([las.X, las.Y, las.Z])
    assert np.array_equal(chunk.xyz, raw * las.scales + las.offsets)
    assert list(chunk.attrs) == list(dims)
    for name, dtype in dims.items():
        assert chunk.attrs[name].dtype == dtype.base and chunk.attrs[name].shape[1:] == dtype.shape, name
        assert np.array_equal(chunk.attrs[name], np.asarray(las[name])), name


@needs_data
@pytest.mark.parametrize("name", FILES)
def test_deferred_columns_equal_laspy_after_close_and_later_chunks(name: str) -> None:
    """Every chunk is read, and the reader closed, before any column is touched."""
    with Reader(DATA / name) as reader:
        chunks = list(reader.chunks(CHUNK))
        dims = reader.header.dims
    assert all(c.attrs.deferred() == list(dims) for c in chunks)  # type: ignore[attr-defined]
    check_equals_laspy(PointChunk.concat(chunks), eager(DATA / name), dims)


@needs_data
@pytest.mark.parametrize("name", ["autzen_trim_7.las", "autzen_trim.laz"])
def test_untouched_chunks_write_the_same_raw_integers_and_dimensions(tmp_path: Path, name: str) -> None:
    """Writers take deferred chunks as they come: LAS → LAS keeps raw X/Y/Z and every dimension."""
    with Reader(DATA / name) as reader:
        formats.write(tmp_path / "out.las", reader.chunks(CHUNK), reader.header)
    a, b = laspy.read(DATA / name), laspy.read(tmp_path / "out.las")
    for dim in a.point_format.dimension_names:
        assert np.array_equal(np.asarray(a[dim]), np.asarray(b[dim])), dim


@needs_data
def test_chunk_outlives_a_replaced_file(tmp_path: Path) -> None:
    """Writers rename into place (os.replace): a chunk of the old file keeps the old points."""
    path = tmp_path / "points.las"
    shutil.copyfile(DATA / "autzen_trim_7.las", path)
    with Reader(path) as reader:
        first = next(reader.chunks(CHUNK))
        dims = reader.header.dims
    shutil.copyfile(DATA / "simple.las", tmp_path / "other.las")
    os.replace(tmp_path / "other.las", path)
    check_equals_laspy(first, eager(DATA / "autzen_trim_7.las")[:CHUNK], dims)


@needs_data
def test_a_chunk_maps_only_its_own_records_until_decoded() -> None:
    with laspy.open(DATA / "autzen_trim_7.las") as las:
        record = las.header.point_format.size
    with Reader(DATA / "autzen_trim_7.las") as reader:
        chunks = list(reader.chunks(CHUNK))
    chunk = chunks[1]
    source = chunk.attrs._data["intensity"].source  # type: ignore[attr-defined]
    buffer = mapped(source)
    assert isinstance(buffer, mmap.mmap) and len(buffer) <= CHUNK * record + mmap.ALLOCATIONGRANULARITY
    assert not source.flags.writeable
    sliced, masked = chunk.take(slice(10, 20)), chunk.take(np.arange(len(chunk)) % 2 == 0)
    assert mapped(sliced.attrs._data["intensity"].source) is buffer  # type: ignore[attr-defined]
    assert not isinstance(mapped(masked.attrs._data["intensity"].source), mmap.mmap)  # type: ignore[attr-defined]
    gone = weakref.ref(buffer)
    del buffer, source, sliced
    chunk.attrs["intensity"]  # decodes every column: the chunk lets go of its records
    assert chunk.attrs.deferred() == [] and gone() is None  # type: ignore[attr-defined]
    las = laspy.read(DATA / "autzen_trim_7.las")
    assert np.array_equal(masked.attrs["classification"], np.asarray(las.classification)[CHUNK:2 * CHUNK][::2])
