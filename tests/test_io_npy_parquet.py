"""NPY and Parquet readers / writers, and the shared storage helpers in pcstream.io.precision."""
from __future__ import annotations

import io
import time

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcstream.errors import FormatError, InputError
from pcstream.io import CloudHeader, PointChunk, WriteOptions, open_reader, open_writer, read, write
from pcstream.io.npy import npy_header
from pcstream.io.base import checked_attributes
from pcstream.io.precision import (XyzEncoder, attribute_layout, describe_dims, finite_range,
                                   float32_problem, format_origin, group_columns, parse_dims, parse_origin)


def many_dtypes(n: int, seed: int = 1) -> PointChunk:
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3)) * 50
    if n > 3:
        xyz[3] = [np.nan, 1.0, np.inf]
    return PointChunk(xyz, {
        "red": rng.integers(0, 256, n).astype(np.uint8), "intensity": rng.integers(0, 65536, n).astype(np.uint16),
        "label": rng.integers(-2**31, 2**31, n).astype(np.int32), "score": rng.random(n).astype(np.float32),
        "gps_time": rng.random(n) * 1e6, "synthetic": rng.random(n) > 0.5, "normal": rng.normal(size=(n, 3)),
        "big": rng.integers(0, 2**64, n, dtype=np.uint64), "small": rng.integers(-128, 128, n).astype(np.int8),
        "half": rng.random(n).astype(np.float16)})


def header_for(chunk: PointChunk, **kw: object) -> CloudHeader:
    return CloudHeader("las", len(chunk), {k: np.dtype((v.dtype, v.shape[1:])) for k, v in chunk.attrs.items()},
                       **kw)  # type: ignore[arg-type]


def assert_same(back: PointChunk, chunk: PointChunk) -> None:
    assert np.array_equal(back.xyz, chunk.xyz, equal_nan=True)
    assert list(back.attrs) == list(chunk.attrs)
    for name, values in chunk.attrs.items():
        assert np.array_equal(back.attrs[name], values) and back.attrs[name].dtype == values.dtype, name


# --- precision.py -------------------------------------------------------------------------------

def test_float32_problem_cases():
    lo, hi = np.array([4.99e5, 4.99e6, 0.0]), np.array([5.01e5, 5.01e6, 100.0])
    scaled = CloudHeader("las", 1, {}, scale=np.full(3, 0.01))
    assert "x magnitude" in float32_problem(lo, hi, None, scaled)
    assert float32_problem(lo, hi, lo, scaled) is None
    assert float32_problem(lo, hi, lo, CloudHeader("las", 1, {}, scale=np.full(3, 1e-4))) is not None
    single = CloudHeader("ply", 1, {}, xyz_dtype=np.dtype(np.float32))
    assert float32_problem(lo, hi, None, single) is None and float32_problem(lo, hi, lo, single) is None
    double = CloudHeader("ply", 1, {})
    assert "float64 spacing" in float32_problem(np.zeros(3), np.ones(3), None, double)
    shifted = CloudHeader("ply", 1, {}, xyz_dtype=np.dtype(np.float32), meta={"pcstream_origin": lo})
    assert "float32 spacing" in float32_problem(lo, hi, None, shifted)


def test_float32_problem_matches_a_per_axis_loop():
    rng = np.random.default_rng(8)
    for _ in range(200):
        lo = rng.normal(size=3) * 10.0 ** rng.integers(0, 7)
        hi = lo + rng.random(3) * 10.0 ** rng.integers(0, 5)
        scale = 10.0 ** -rng.integers(0, 6, 3).astype(float)
        origin = lo if rng.random() < 0.5 else None
        lossy = False
        for axis in range(3):
            shift = 0.0 if origin is None else origin[axis]
            magnitude = max(abs(lo[axis] - shift), abs(hi[axis] - shift))
            lossy |= float(np.spacing(np.float32(magnitude))) > scale[axis]
        problem = float32_problem(lo, hi, origin, CloudHeader("las", 1, {}, scale=scale))
        assert (problem is not None) == lossy


def test_encoder_origin_from_first_finite_chunk():
    like = CloudHeader("las", 0, {}, scale=np.full(3, 0.01))
    encoder = XyzEncoder.create(like, WriteOptions(float32=True, offset_auto=True), "f.ply")
    assert encoder.origin is None
    assert np.isnan(encoder.encode(np.full((2, 3), np.nan))).all() and encoder.origin is None
    out = encoder.encode(np.array([[5e5, 5e6, 1.0], [5e5 + 1, 5e6 + 2, np.nan], [5e5 + 2, 5e6 + 1, 3.0]]))
    assert encoder.origin.tolist() == [5e5, 5e6, 1.0] and out.dtype == np.float32
    assert out[2].tolist() == [2.0, 1.0, 2.0]
    bounded = CloudHeader("las", 0, {}, bounds=(np.array([5e5, 5e6, 0]), np.array([5e5 + 9, 5e6 + 9, 9])),
                          scale=np.full(3, 0.01))
    with pytest.raises(InputError, match="f.ply: float32 spacing"):
        XyzEncoder.create(bounded, WriteOptions(float32=True), "f.ply")
    shifted = XyzEncoder.create(bounded, WriteOptions(float32=True, offset_auto=True), "f.ply")
    assert shifted.origin.tolist() == [5e5, 5e6, 0]
    assert finite_range(np.array([[np.nan, 0, 0]])) is None


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["bool", "uint8", "int16", "uint32", "int64", "uint64", "float16",
                                          "float32", "float64"]), st.sampled_from([(), (1,), (3,), (2, 2)])),
                max_size=6))
def test_dims_text_and_column_grouping_round_trip(spec):
    dims = {f"a{i}": np.dtype((np.dtype(kind), shape)) if shape else np.dtype(kind)
            for i, (kind, shape) in enumerate(spec)}
    assert parse_dims(describe_dims(dims)) == dims
    rng = np.random.default_rng(len(spec))
    attrs = {k: (rng.random((5,) + dt.shape) * 100).astype(dt.base) for k, dt in dims.items()}
    columns = {}
    for name, values in attrs.items():  # the naive split: one column per element, row-major
        flat = values.reshape(5, -1)
        names = [name] if not dims[name].shape else [f"{name}_{i}" for i in range(flat.shape[1])]
        columns.update({c: flat[:, i] for i, c in enumerate(names)})
    layout = attribute_layout({c: v.dtype for c, v in columns.items()}, dims)
    assert layout == dims
    grouped = group_columns(columns, layout)
    assert all(np.array_equal(grouped[k], attrs[k]) and grouped[k].dtype == attrs[k].dtype for k in attrs)


def test_origin_text_is_fixed_width_and_exact():
    origin = np.array([-1.2345678901234567e-308, 5e6 + 0.1, np.pi])
    assert len(format_origin(origin)) == len(format_origin(None))
    assert np.array_equal(parse_origin(format_origin(origin)), origin)
    with pytest.raises(ValueError, match="three finite"):
        parse_origin("1 nan 3")


def test_checked_attributes_casts_and_refuses():
    dims = {"c": np.dtype(np.uint8), "v": np.dtype(("f4", (3,)))}
    chunk = PointChunk(np.zeros((2, 3)), {"c": np.array([1, 255]), "v": np.ones((2, 3))})
    out = checked_attributes(chunk, dims)
    assert out["c"].dtype == np.uint8 and out["v"].dtype == np.float32
    for attrs, message in [({"c": np.array([1, 256]), "v": np.ones((2, 3))}, "out of the uint8 range"),
                           ({"c": np.array([1.5, 2]), "v": np.ones((2, 3))}, "cannot store float64 as uint8"),
                           ({"c": np.array([1, 2]), "v": np.ones((2, 2))}, "per-point shape"),
                           ({"c": np.array([1, 2])}, "missing \\['v'\\]")]:
        with pytest.raises(ValueError, match=message):
            checked_attributes(PointChunk(np.zeros((2, 3)), attrs), dims)


# --- NPY ----------------------------------------------------------------------------------------

def test_npy_header_is_what_numpy_reads():
    dtype = np.dtype([("x", "<f8"), ("v", "<f4", (3,)), ("b", "?")])
    for count in (0, 7, 10**15):
        blob = npy_header(dtype, count)
        assert len(blob) % 64 == 0 and len(blob) == len(npy_header(dtype, 0))
        stream = io.BytesIO(blob)
        assert np.lib.format.read_magic(stream) == (1, 0)
        assert np.lib.format.read_array_header_1_0(stream) == ((count,), False, dtype)


def test_npy_round_trip_streamed(tmp_path):
    chunk = many_dtypes(90)
    path = tmp_path / "rt.npy"
    assert write(path, [chunk.take(slice(0, 41)), chunk.take(slice(41, 41)), chunk.take(slice(41, None))],
                 header_for(chunk)) == 90
    array = np.load(path)
    assert array.shape == (90,) and array.dtype.names[:3] == ("x", "y", "z") and array["normal"].shape == (90, 3)
    with open_reader(path) as reader:
        assert reader.header.count == 90 and reader.header.dims == header_for(chunk).dims
        parts = list(reader.chunks(25))
    assert [len(p) for p in parts] == [25, 25, 25, 15]
    assert_same(PointChunk.concat(parts), chunk)


def test_npy_plain_arrays(tmp_path):
    values = np.arange(20, dtype=np.float32).reshape(4, 5)
    np.save(tmp_path / "p.npy", values)
    chunk, header = read(tmp_path / "p.npy")
    assert header.dims == {"f3": np.float32, "f4": np.float32} and header.xyz_dtype == np.float32
    assert np.array_equal(chunk.xyz, values[:, :3]) and np.array_equal(chunk.attrs["f4"], values[:, 4])
    assert chunk.attrs["f4"].dtype == np.float32
    np.save(tmp_path / "q.npy", np.asfortranarray(values[:, :3].astype(np.int32)))
    assert np.array_equal(read(tmp_path / "q.npy")[0].xyz, values[:, :3])


def test_npy_float32_and_metadata_limits(tmp_path):
    scale = np.full(3, 0.01)
    xyz = np.array([[5e5, 5e6, 0.0], [5e5 + 1, 5e6 + 1, 1.0]])
    like = CloudHeader("las", 2, {}, scale=scale)
    with pytest.raises(InputError, match="float32 spacing"):
        write(tmp_path / "u.npy", PointChunk(xyz), like, WriteOptions(float32=True))
    with pytest.raises(InputError, match="no room to record an origin"):
        open_writer(tmp_path / "u.npy", like, WriteOptions(float32=True, offset_auto=True))
    small = CloudHeader("las", 2, {}, scale=scale)
    write(tmp_path / "s.npy", PointChunk(xyz - xyz[0]), small, WriteOptions(float32=True))
    assert np.load(tmp_path / "s.npy").dtype["x"] == np.float32
    assert list(p.name for p in tmp_path.iterdir()) == ["s.npy"]


def _npy_bytes(array: np.ndarray) -> bytes:
    stream = io.BytesIO()
    np.save(stream, array, allow_pickle=True)
    return stream.getvalue()


NPY_BAD = {
    "wrong magic": lambda: b"\x93NUMPX" + bytes(200),
    "truncated": lambda: _npy_bytes(np.zeros((100, 3)))[:-10],
    "huge shape": lambda: _npy_bytes(np.zeros((1, 3))).replace(b"(1, 3)", b"(10000000000000, 3)"),
    "objects": lambda: _npy_bytes(np.array([{"a": 1}], dtype=object)),
    "one column": lambda: _npy_bytes(np.zeros(5)),
    "two columns": lambda: _npy_bytes(np.zeros((5, 2))),
    "strings": lambda: _npy_bytes(np.zeros((5, 3), dtype="U3")),
    "no z field": lambda: _npy_bytes(np.zeros(3, dtype=[("x", "f8"), ("y", "f8")])),
    "string field": lambda: _npy_bytes(np.zeros(3, dtype=[("x", "f8"), ("y", "f8"), ("z", "f8"), ("s", "U2")])),
    "bad header": lambda: _npy_bytes(np.zeros((2, 3))).replace(b"'descr'", b"'dexcr'"),
}


@pytest.mark.parametrize("case", sorted(NPY_BAD))
def test_npy_bad_input(tmp_path, case):
    path = tmp_path / "bad.npy"
    path.write_bytes(NPY_BAD[case]())
    start = time.perf_counter()
    with pytest.raises(FormatError, match=str(path)):
        with open_reader(path) as reader:
            list(reader.chunks())
    assert time.perf_counter() - start < 2


def test_npy_empty(tmp_path):
    path = tmp_path / "e.npy"
    path.touch()
    with pytest.raises(FormatError, match="empty"):
        open_reader(path)
    like = CloudHeader("las", 0, {"c": np.dtype(np.uint8)})
    assert write(path, [], like) == 0
    assert np.load(path).shape == (0,)
    chunk, header = read(path)
    assert header.count == 0 and header.dims == like.dims and len(chunk) == 0


# --- Parquet ------------------------------------------------------------------------------------

def test_parquet_round_trip_row_groups_and_metadata(tmp_path):
    chunk = many_dtypes(120)
    wkt = 'PROJCS["x",\n AUTHORITY["EPSG","32633"]]'
    like = header_for(chunk, meta={"pcstream_las": "eJzLSM3JyQcABiwCFQ=="}, crs_wkt=wkt)
    path = tmp_path / "rt.parquet"
    pieces = [chunk.take(slice(a, b)) for a, b in ((0, 50), (50, 50), (50, 110), (110, None))]
    assert write(path, pieces, like) == 120
    meta = pq.ParquetFile(path).metadata
    assert [meta.row_group(i).num_rows for i in range(meta.num_row_groups)] == [50, 60, 10]
    assert pq.read_schema(path).field("normal").type == pa.list_(pa.float64(), 3)
    with open_reader(path) as reader:
        header = reader.header
        parts = list(reader.chunks(32))
    assert [len(p) for p in parts] == [32, 32, 32, 24]
    assert header.count == 120 and header.crs_wkt == wkt and header.meta["pcstream_las"] == like.meta["pcstream_las"]
    assert header.dims == like.dims
    assert_same(PointChunk.concat(parts), chunk)
    finite = chunk.xyz[np.isfinite(chunk.xyz).all(axis=1)]
    # statistics skip NaN: the bounds are those of the finite values, per axis
    naive_lo = [min(v for v in chunk.xyz[:, a] if not np.isnan(v)) for a in range(3)]
    naive_hi = [max(v for v in chunk.xyz[:, a] if not np.isnan(v)) for a in range(3)]
    assert header.bounds[0].tolist() == naive_lo and header.bounds[1].tolist() == naive_hi
    assert len(finite) == 119


def test_parquet_float32_offset_auto(tmp_path):
    rng = np.random.default_rng(5)
    scale, offset = np.full(3, 0.01), np.array([5e5, 5e6, 0.0])
    xyz = offset + rng.integers(-50_000, 50_000, (300, 3)) * scale
    like = CloudHeader("las", 300, {}, scale=scale, offset=offset, meta={"pcstream_las": "abc"})
    path = tmp_path / "utm.parquet"
    with pytest.raises(InputError, match="float32 spacing"):
        write(path, PointChunk(xyz), like, WriteOptions(float32=True))
    assert list(tmp_path.iterdir()) == []
    write(path, [PointChunk(xyz[:100]), PointChunk(xyz[100:])], like, WriteOptions(float32=True, offset_auto=True))
    assert pq.read_schema(path).field("x").type == pa.float32()
    back, header = read(path)
    origin = header.meta["pcstream_origin"]
    assert np.array_equal(origin, xyz[:100].min(axis=0)) and header.meta["pcstream_las"] == "abc"
    shifted = xyz - origin
    assert np.all(np.abs(back.xyz - origin - shifted) <= np.spacing(np.abs(shifted).astype(np.float32)))
    assert np.array_equal(np.round((back.xyz - offset) / scale), np.round((xyz - offset) / scale))
    assert np.all(header.bounds[0] <= back.xyz.min(axis=0)) and np.all(header.bounds[1] >= back.xyz.max(axis=0))


def _parquet_bytes(table: pa.Table) -> bytes:
    stream = io.BytesIO()
    pq.write_table(table, stream)
    return stream.getvalue()


XYZ = {c: pa.array([1.0, 2.0]) for c in "xyz"}
PARQUET_BAD = {
    "wrong magic": lambda: b"PAR2" + bytes(100),
    "empty": lambda: b"",
    "truncated": lambda: _parquet_bytes(pa.table(XYZ))[:-20],
    "no z": lambda: _parquet_bytes(pa.table({"x": XYZ["x"], "y": XYZ["y"]})),
    "string column": lambda: _parquet_bytes(pa.table({**XYZ, "name": pa.array(["a", "b"])})),
    "nulls in ints": lambda: _parquet_bytes(pa.table({**XYZ, "c": pa.array([1, None], pa.uint8())})),
    "bool z": lambda: _parquet_bytes(pa.table({**XYZ, "z": pa.array([True, False])})),
}


@pytest.mark.parametrize("case", sorted(PARQUET_BAD))
def test_parquet_bad_input(tmp_path, case):
    path = tmp_path / "bad.parquet"
    path.write_bytes(PARQUET_BAD[case]())
    with pytest.raises(FormatError, match=str(path)):
        with open_reader(path) as reader:
            list(reader.chunks())


def test_parquet_foreign_file_and_empty(tmp_path):
    path = tmp_path / "f.parquet"
    pq.write_table(pa.table({"z": [3.0, 6.0], "y": [2.0, 5.0], "x": [1.0, 4.0], "v": pa.array([None, 1.5])}), path)
    chunk, header = read(path)
    assert chunk.xyz.tolist() == [[1, 2, 3], [4, 5, 6]] and np.isnan(chunk.attrs["v"][0])
    assert header.bounds[0].tolist() == [1, 2, 3] and header.bounds[1].tolist() == [4, 5, 6]
    like = CloudHeader("las", 0, {"c": np.dtype(np.uint8), "n": np.dtype(("f4", (2,)))})
    assert write(tmp_path / "e.parquet", [], like) == 0
    chunk, header = read(tmp_path / "e.parquet")
    assert header.count == 0 and header.dims == like.dims and len(chunk) == 0 and header.bounds is None
    with pytest.raises(InputError, match="Parquet cannot store"):
        open_writer(tmp_path / "m.parquet", CloudHeader("las", 0, {"m": np.dtype(("f4", (2, 2)))}))


@pytest.mark.parametrize("suffix", [".npy", ".parquet"])
def test_atomic_writes(tmp_path, suffix):
    chunk = many_dtypes(10)
    path = tmp_path / f"a{suffix}"
    with pytest.raises(RuntimeError):
        with open_writer(path, header_for(chunk)) as writer:
            writer.write(chunk)
            raise RuntimeError("interrupted")
    with pytest.raises(ValueError, match="extra \\['oops'\\]"):
        with open_writer(path, header_for(chunk)) as writer:
            writer.write(PointChunk(chunk.xyz, {**chunk.attrs, "oops": np.zeros(10)}))
    assert list(tmp_path.iterdir()) == []
