"""Cross-format round trips of every shared LAS/LAZ file: LAS → LAZ → LAS, and LAS → each float
format → LAS, all through :mod:`pcstream.io.formats` in chunks of 4 999 points (a size that
divides no file). The copy must equal the source in raw X/Y/Z, every dimension, the header
fields, the VLRs and EVLRs (less the COPC / LASzip layout records, dropped by design) and the CRS.

Files of more than 50 000 points go through the float formats as their first 50 000 points
(the copy is then compared with that prefix of the source), which keeps the whole file under
a minute and a half; the LAS → LAZ → LAS leg copies every file whole, the largest included.
NPY has no room for metadata, so its copy back to LAS is written ``like=`` the source header.
"""
from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator
from pathlib import Path

import laspy
import numpy as np
import pytest

from pcstream.io import PointChunk, formats, open_reader
from pcstream.io.las_meta import DROPPED_RECORDS
from pcstream.testing import Records, las_records

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "las"
FILES = sorted(p.name for p in DATA.glob("*.la[sz]")) if DATA.is_dir() else []
FLOAT_FORMATS = [".ply", ".pcd", ".txt", ".csv", ".parquet", ".npy"]
CHUNK = 4_999
PREFIX = 50_000

pytestmark = pytest.mark.skipif(not FILES, reason=f"shared test data missing: {DATA}")



def first(chunks: Iterable[PointChunk], limit: int) -> Iterator[PointChunk]:
    """The first ``limit`` points of ``chunks``."""
    left = limit
    for chunk in chunks:
        if left <= 0:
            return
        yield chunk.take(slice(0, left)) if len(chunk) > left else chunk
        left -= len(chunk)


def copy(src: Path, dst: Path, *, limit: int | None = None, like: Path | None = None) -> None:
    """``src`` → ``dst`` streamed in :data:`CHUNK` s, shaped like ``like``'s header (default ``src``'s)."""
    with open_reader(src) as reader:
        chunks = reader.chunks(CHUNK)
        header = reader.header
        if like is not None:
            with open_reader(like) as template:
                header = template.header
        formats.write(dst, chunks if limit is None else first(chunks, limit), header)


def kept(found: Records) -> Records:
    return [r for r in found if (r[0], r[1]) not in DROPPED_RECORDS]


def assert_same_las(src: Path, out: Path, count: int) -> None:
    """``out`` holds the first ``count`` points of ``src`` exactly, under ``src``'s header."""
    with laspy.open(src) as f:
        ha, a = f.header, f.read_points(count)
    b = laspy.read(out)
    hb = b.header
    assert hb.point_count == len(b.points) == count
    assert list(b.point_format.dimension_names) == list(a.point_format.dimension_names)
    for dim in a.point_format.dimension_names:  # X, Y, Z first: the raw integers
        assert np.array_equal(np.asarray(a[dim]), np.asarray(b[dim])), dim
    assert (str(hb.version), hb.point_format.id) == (str(ha.version), ha.point_format.id)
    assert np.array_equal(hb.scales, ha.scales) and np.array_equal(hb.offsets, ha.offsets)
    for field in ("system_identifier", "generating_software", "creation_date", "file_source_id", "uuid"):
        assert getattr(hb, field) == getattr(ha, field), field
    assert hb.global_encoding.value == ha.global_encoding.value
    raw = np.column_stack([a.X, a.Y, a.Z])
    assert np.array_equal(hb.mins, raw.min(axis=0) * ha.scales + ha.offsets)
    assert np.array_equal(hb.maxs, raw.max(axis=0) * ha.scales + ha.offsets)
    slots = 15 if ha.version.minor >= 4 else 5
    by_return = np.bincount(np.asarray(a.return_number), minlength=slots + 1)[1:slots + 1]
    assert [int(c) for c in hb.number_of_points_by_return[:slots]] == [int(c) for c in by_return]
    legacy = struct.unpack_from("<I", src.read_bytes(), 107)[0]
    assert struct.unpack_from("<I", out.read_bytes(), 107)[0] == (count if legacy else 0)
    vlrs_a, evlrs_a = las_records(src)
    vlrs_b, evlrs_b = las_records(out)
    assert vlrs_b == kept(vlrs_a)
    assert evlrs_b == kept(evlrs_a)
    with open_reader(src) as ra, open_reader(out) as rb:
        assert rb.header.crs_wkt == ra.header.crs_wkt
        assert rb.header.dims == ra.header.dims


@pytest.mark.parametrize("name", FILES)
def test_las_laz_las_is_exact(name: str, tmp_path: Path) -> None:
    src = DATA / name
    copy(src, tmp_path / "mid.laz")
    copy(tmp_path / "mid.laz", tmp_path / "out.las")
    with laspy.open(src) as f:
        count = f.header.point_count
    assert_same_las(src, tmp_path / "out.las", count)


@pytest.mark.parametrize("suffix", FLOAT_FORMATS)
@pytest.mark.parametrize("name", FILES)
def test_las_through_a_float_format_and_back_is_exact(name: str, suffix: str, tmp_path: Path) -> None:
    src = DATA / name
    with laspy.open(src) as f:
        count = min(f.header.point_count, PREFIX)
    mid = tmp_path / f"mid{suffix}"
    copy(src, mid, limit=PREFIX)
    with open_reader(mid) as reader:
        assert reader.count == count
    copy(mid, tmp_path / "out.las", like=src if suffix == ".npy" else None)
    assert_same_las(src, tmp_path / "out.las", count)
