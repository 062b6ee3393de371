"""The reader / writer interface every format shares: ``chunks(n)`` and ``coordinates(n)`` check
``n`` once in the base class, ``write`` checks each chunk against ``like.dims`` once in the base class,
:meth:`PointChunk.rechunk` (with a naive twin), and the LAS record decoder and bit-field packing
(with a per-point twin and laspy as references, on every point format)."""
from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from laspy.point.dims import COMPOSED_FIELDS

from pcstream.errors import FormatError, InputError
from pcstream.io import CloudHeader, PointChunk, open_reader, read, write
from pcstream.io.las_points import BLOCK, RecordDecoder
from pcstream.testing import las_records

SUFFIXES = [".las", ".laz", ".ply", ".pcd", ".txt", ".csv", ".npy", ".parquet"]


def sample(n: int = 50) -> tuple[PointChunk, CloudHeader]:
    rng = np.random.default_rng(0)
    chunk = PointChunk(rng.integers(0, 10_000, size=(n, 3)) * 0.01, {"intensity": rng.integers(0, 999, n).astype(np.uint16),
                                                                     "score": rng.random(n).astype(np.float32)})
    return chunk, CloudHeader(format="ply", count=n, dims={"intensity": np.dtype(np.uint16), "score": np.dtype(np.float32)})


@pytest.mark.parametrize("suffix", SUFFIXES)
@pytest.mark.parametrize("n", [0, -3, 2.5, True, "10", None])
def test_every_reader_refuses_a_bad_chunk_size_naming_n(tmp_path: Path, suffix: str, n: object) -> None:
    chunk, like = sample()
    write(tmp_path / f"a{suffix}", chunk, like)
    with open_reader(tmp_path / f"a{suffix}") as reader:
        with pytest.raises(ValueError, match=r"^n: expected a positive number of points, got "):
            reader.chunks(n)  # type: ignore[arg-type]
        assert [len(c) for c in reader.chunks(np.int64(20))] == [20, 20, 10]
        with pytest.raises(ValueError, match=r"^n: expected a positive number of points, got "):
            reader.coordinates(n)  # type: ignore[arg-type]


@pytest.mark.parametrize("suffix", SUFFIXES)
def test_every_readers_coordinates_are_its_chunks_xyz(tmp_path: Path, suffix: str) -> None:
    chunk, like = sample(53)
    write(tmp_path / f"a{suffix}", chunk, like)
    with open_reader(tmp_path / f"a{suffix}") as reader:
        xyz = [c.xyz for c in reader.chunks(20)]
        coordinates = list(reader.coordinates(20))
    assert [c.shape for c in coordinates] == [(20, 3), (20, 3), (13, 3)]
    assert all(a.dtype == np.float64 and np.array_equal(a, b) for a, b in zip(coordinates, xyz))


@pytest.mark.parametrize("suffix", [s for s in SUFFIXES if s not in (".las", ".laz")])  # LAS has no NaN
def test_drop_nan_leaves_out_non_finite_points_in_every_format(tmp_path: Path, suffix: str) -> None:
    chunk, like = sample(53)
    bad = np.zeros(53, dtype=bool)
    bad[[0, 7, 8, 30, 52]] = True
    chunk.xyz[bad] = [[np.nan, 0, 0], [0, np.inf, 0], [0, 0, -np.inf], [np.nan] * 3, [1, np.nan, 1]]
    write(tmp_path / f"a{suffix}", chunk, like)
    with open_reader(tmp_path / f"a{suffix}") as reader:
        assert reader.header.count == 53  # kept unless asked
    with open_reader(tmp_path / f"a{suffix}", drop_nan=True) as reader:
        assert reader.header.count == 48 and reader.dropped == 5
        parts = list(reader.chunks(20))
        coordinates = list(reader.coordinates(20))
    assert [len(p) for p in parts] == [20, 20, 8] and [len(c) for c in coordinates] == [20, 20, 8]
    kept = PointChunk.concat(parts)
    assert np.array_equal(kept.xyz, chunk.xyz[~bad]) and np.array_equal(np.concatenate(coordinates), kept.xyz)
    assert np.array_equal(kept.attrs["intensity"], chunk.attrs["intensity"][~bad])


@pytest.mark.parametrize("suffix", SUFFIXES)
@pytest.mark.parametrize(("change", "message"), [
    (lambda a: {k: v for k, v in a.items() if k != "score"}, r"missing \['score'\], extra \[\]"),
    (lambda a: {**a, "oops": a["score"]}, r"missing \[\], extra \['oops'\]"),
    (lambda a: {**a, "score": np.stack([a["score"]] * 2, axis=1)}, r"'score': expected per-point shape \(\), got \(2,\)"),
    (lambda a: {**a, "intensity": a["intensity"] + 0.5}, r"'intensity': cannot store float64 as uint16"),
    (lambda a: {**a, "intensity": a["intensity"].astype(np.int64) - 1000}, r"'intensity': values out of the uint16"),
], ids=["missing", "extra", "shape", "kind", "range"])
def test_every_writer_checks_chunks_against_the_header(tmp_path: Path, suffix: str, change, message: str) -> None:
    chunk, like = sample()
    bad = PointChunk(chunk.xyz, change(chunk.attrs))
    with pytest.raises(InputError, match=rf"b{suffix}: .*{message}"):
        write(tmp_path / f"b{suffix}", [chunk, bad], like)
    assert list(tmp_path.iterdir()) == []  # atomic: neither the target nor a temporary file


def test_writers_cast_attributes_to_the_declared_dtype(tmp_path: Path) -> None:
    chunk, like = sample()
    wider = PointChunk(chunk.xyz, {"intensity": chunk.attrs["intensity"].astype(np.int64),
                                   "score": chunk.attrs["score"].astype(np.float16)})
    for suffix in SUFFIXES:
        write(tmp_path / f"c{suffix}", wider, like)
        back, header = read(tmp_path / f"c{suffix}")
        assert back.attrs["intensity"].dtype == np.uint16 and np.array_equal(back.attrs["intensity"], chunk.attrs["intensity"])
        assert np.array_equal(back.attrs["score"], chunk.attrs["score"].astype(np.float16).astype(np.float32)), suffix


def naive_rechunk(chunks: list[PointChunk], n: int) -> list[PointChunk]:
    whole = PointChunk.concat(chunks, {"i": np.dtype(np.int64)})
    return [whole.take(slice(start, start + n)) for start in range(0, len(whole), n)]


@settings(max_examples=60, deadline=None)
@given(sizes=st.lists(st.integers(0, 40), max_size=12), n=st.integers(1, 25))
def test_rechunk_matches_split_of_the_concatenation(sizes: list[int], n: int) -> None:
    ends = np.cumsum([0, *sizes])
    chunks = [PointChunk(np.arange(a, b, dtype=np.float64)[:, None].repeat(3, axis=1), {"i": np.arange(a, b)})
              for a, b in zip(ends[:-1], ends[1:])]
    got, expected = list(PointChunk.rechunk(iter(chunks), n)), naive_rechunk(chunks, n)
    assert [len(c) for c in got] == [len(c) for c in expected]
    assert all(np.array_equal(g.xyz, e.xyz) and np.array_equal(g.attrs["i"], e.attrs["i"]) for g, e in zip(got, expected))


def test_rechunk_refuses_a_bad_n() -> None:
    with pytest.raises(ValueError, match="^n: expected a positive"):
        PointChunk.rechunk([], 0)


# ---------- LAS records ----------

def las_version(point_format_id: int) -> str:
    return "1.4" if point_format_id >= 6 else "1.3" if point_format_id >= 4 else "1.2"


def point_format_with_extra_bytes(point_format_id: int) -> laspy.PointFormat:
    header = laspy.LasHeader(point_format=point_format_id, version=las_version(point_format_id))
    header.add_extra_dims([laspy.ExtraBytesParams("temp", "int16", scales=np.array([0.01]), offsets=np.array([5.0])),
                           laspy.ExtraBytesParams("vec", "3int32", scales=np.array([0.5, 0.25, 2.0]),
                                                  offsets=np.array([1.0, 2.0, 3.0])),
                           laspy.ExtraBytesParams("plain", "uint64"), laspy.ExtraBytesParams("pair", "2float32")])
    return header.point_format


def random_records(point_format: laspy.PointFormat, n: int, seed: int) -> np.ndarray:
    raw = np.random.default_rng(seed).integers(0, 256, size=n * point_format.size, dtype=np.uint8)
    records = raw.view(point_format.dtype())
    for name in records.dtype.names or ():
        if records.dtype[name].base.kind == "f":  # no NaN payloads: == must hold
            records[name] = np.random.default_rng(seed).normal(size=records[name].shape)
    return records


def naive_decode(records: np.ndarray, point_format: laspy.PointFormat, scale: np.ndarray,
                 offset: np.ndarray) -> tuple[list[list[float]], dict[str, list[object]]]:
    """One point and one dimension at a time, in Python numbers; bit fields bit by bit."""
    subs = {sub.name: (composed, sub.mask) for composed, group in COMPOSED_FIELDS[point_format.id].items()
            for sub in group}
    xyz = [[float(r[a]) * float(scale[i]) + float(offset[i]) for i, a in enumerate("XYZ")] for r in records]
    attrs: dict[str, list[object]] = {}
    for dim in point_format.dimensions:
        if dim.name in ("X", "Y", "Z"):
            continue
        if dim.kind == laspy.DimensionKind.BitField:
            composed, mask = subs[dim.name]
            bits = [b for b in range(8) if mask >> b & 1]
            attrs[dim.name] = [sum((int(r[composed]) >> b & 1) << i for i, b in enumerate(bits)) for r in records]
        elif not dim.is_standard and dim.is_scaled:
            s, o = np.atleast_1d(dim.scales), np.atleast_1d(dim.offsets)
            attrs[dim.name] = [[float(v) * float(s[k]) + float(o[k]) for k, v in enumerate(np.atleast_1d(r[dim.name]))]
                               for r in records]
        else:
            attrs[dim.name] = [np.atleast_1d(r[dim.name]).tolist() for r in records]
    return xyz, attrs


@pytest.mark.parametrize("point_format_id", range(11))
def test_record_decoder_matches_a_per_point_twin_and_laspy(point_format_id: int) -> None:
    point_format = point_format_with_extra_bytes(point_format_id)
    scale, offset = np.array([0.001, 0.01, 0.25]), np.array([1e5, -3.5, 0.0])
    records = random_records(point_format, BLOCK + 37, point_format_id)  # two blocks, the second partial
    decoded = RecordDecoder(point_format, scale, offset).decode(records)
    twin_xyz, twin_attrs = naive_decode(records[::97], point_format, scale, offset)
    assert decoded.chunk.xyz[::97].tolist() == twin_xyz
    laspy_view = laspy.ScaleAwarePointRecord(records, point_format, scale, offset)
    assert np.array_equal(decoded.chunk.xyz, np.column_stack([laspy_view.x, laspy_view.y, laspy_view.z]))
    for name, values in decoded.chunk.attrs.items():
        assert values.reshape(len(values), -1)[::97].tolist() == [np.atleast_1d(v).tolist() for v in twin_attrs[name]], name
        assert np.array_equal(values, np.asarray(laspy_view[name])), name
        assert values.flags.c_contiguous
    ints = np.column_stack([records["X"], records["Y"], records["Z"]])
    assert decoded.raw_lo.tolist() == ints.min(axis=0).tolist() and decoded.raw_hi.tolist() == ints.max(axis=0).tolist()


@pytest.mark.parametrize("point_format_id", range(11))
def test_writer_packs_every_dimension_as_laspy_reads_it(tmp_path: Path, point_format_id: int) -> None:
    """Bit fields are or-ed into their byte by the writer; laspy must read back what went in."""
    point_format = point_format_with_extra_bytes(point_format_id)
    records = random_records(point_format, 3000, 100 + point_format_id)
    records["X"] %= 10**6  # a range LAS can hold after any offset
    header = laspy.LasHeader(point_format=point_format, version=las_version(point_format_id))
    source = laspy.LasData(header, laspy.PackedPointRecord(records.copy(), point_format))
    source.write(tmp_path / "src.las")
    chunk, like = read(tmp_path / "src.las")
    write(tmp_path / "out.las", [chunk.take(slice(0, 1234)), chunk.take(slice(1234, None))], like)
    a, b = laspy.read(tmp_path / "src.las"), laspy.read(tmp_path / "out.las")
    for name in a.point_format.dimension_names:
        assert np.array_equal(np.asarray(a[name]), np.asarray(b[name])), name
    # the header sums (count, bounds, points by return, from random return numbers 0..7 or
    # 0..15) and the extra-bytes VLR's min / max are pcstream's own: laspy's are the twin
    assert b.header.point_count == a.header.point_count
    assert b.header.mins.tolist() == a.header.mins.tolist() and b.header.maxs.tolist() == a.header.maxs.tolist()
    assert b.header.number_of_points_by_return.tolist() == a.header.number_of_points_by_return.tolist()
    assert las_records(tmp_path / "out.las") == las_records(tmp_path / "src.las")
    # from a non-LAS header the extra-bytes VLR is new, its min / max pcstream's alone
    write(tmp_path / "new.las", chunk, CloudHeader(format="ply", count=len(chunk), dims=like.dims))
    laspy.read(tmp_path / "new.las").write(tmp_path / "twin.las")  # laspy recomputes the header sums
    assert las_records(tmp_path / "new.las") == las_records(tmp_path / "twin.las")


def test_las_that_shrinks_after_open_is_a_format_error(shared, tmp_path: Path) -> None:
    """Uncompressed points are memory-mapped a chunk at a time: a file cut short while open fails cleanly."""
    path = tmp_path / "cut.las"
    path.write_bytes(shared("las", "autzen_trim_7.las").read_bytes())
    with open_reader(path) as reader:
        chunks = reader.chunks(30_000)
        assert len(next(chunks)) == 30_000
        with open(path, "r+b") as f:
            f.truncate(2_000_000)
        with pytest.raises(FormatError, match=r"cut\.las: truncated point data after point 30000 of 110000"):
            next(chunks)
