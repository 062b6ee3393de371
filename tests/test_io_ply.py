"""PLY reader / writer: every encoding and scalar type, real meshes, bad input, round trips."""
from __future__ import annotations

import struct
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcstream.errors import FormatError, InputError
from pcstream.io import CloudHeader, PointChunk, WriteOptions, open_reader, open_writer, read, write
from pcstream.io.ply import PLY_TYPES

# every scalar type by both its names; values at the ends of each range
PROPS = [("x", "float"), ("y", "double"), ("z", "float32"), ("c", "char"), ("uc", "uchar"), ("s", "short"),
         ("us", "ushort"), ("i", "int"), ("ui", "uint"), ("f", "float"), ("d", "double"), ("i8", "int8"),
         ("u8", "uint8"), ("i16", "int16"), ("u16", "uint16"), ("i32", "int32"), ("u32", "uint32"), ("f64", "float64")]


STRUCT = {"i1": "b", "u1": "B", "i2": "h", "u2": "H", "i4": "i", "u4": "I", "f4": "f", "f8": "d"}


def vertex_table(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    dtype = np.dtype([(name, PLY_TYPES[kind]) for name, kind in PROPS])
    table = np.zeros(n, dtype)
    for name in dtype.names:
        dt = dtype[name]
        if dt.kind == "f":
            table[name] = rng.normal(size=n) * 1000
        else:
            info = np.iinfo(dt)
            table[name] = rng.integers(info.min, info.max, n, endpoint=True, dtype=dt)
    return table


def ply_bytes(table: np.ndarray, fmt: str, *, faces: int = 2, before: int = 0) -> bytes:
    """A PLY file by hand: an optional scalar ``camera`` element before the vertices, the
    vertices, then a face element (list property) after them."""
    props = "".join(f"property {kind} {name}\n" for name, kind in PROPS)
    camera = f"element camera {before}\nproperty float view\nproperty uchar flag\n" if before else ""
    head = (f"ply\nformat {fmt} 1.0\ncomment made by hand\nobj_info test\n{camera}element vertex {len(table)}\n{props}"
            f"element face {faces}\nproperty list uchar int vertex_indices\nend_header\n").encode()
    if fmt == "ascii":
        cam = "".join("1.5 7\n" for _ in range(before))
        rows = "".join(" ".join(str(v) for v in row.tolist()) + " \n" for row in table)
        return head + (cam + rows + "".join("3 0 1 2\n" for _ in range(faces))).encode()
    # packed value by value with struct: an encoder independent of the reader's numpy dtypes
    order = "<" if fmt == "binary_little_endian" else ">"
    row = order + "".join(STRUCT[PLY_TYPES[kind]] for _, kind in PROPS)
    cam = struct.pack(order + "fB", 1.5, 7) * before
    vertices = b"".join(struct.pack(row, *r) for r in table.tolist())
    return head + cam + vertices + struct.pack(order + "B3i", 3, 0, 1, 2) * faces


def check_table(chunk: PointChunk, table: np.ndarray) -> None:
    assert np.array_equal(chunk.xyz, np.stack([table[c].astype(np.float64) for c in "xyz"], axis=1))
    assert list(chunk.attrs) == [name for name, _ in PROPS[3:]]
    for name in chunk.attrs:
        assert np.array_equal(chunk.attrs[name], table[name]), name
        assert chunk.attrs[name].dtype == table.dtype[name], name


@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
@pytest.mark.parametrize("before", [0, 3])
def test_every_encoding_reads_every_type(tmp_path, fmt, before):
    table = vertex_table(17)
    path = tmp_path / "v.ply"
    path.write_bytes(ply_bytes(table, fmt, before=before))
    with open_reader(path) as reader:
        assert reader.header.count == 17 and reader.header.bounds is None
        assert reader.header.xyz_dtype == np.float64
        whole = PointChunk.concat(reader.chunks())
        parts = list(reader.chunks(5))
    check_table(whole, table)
    assert [len(p) for p in parts] == [5, 5, 5, 2]
    check_table(PointChunk.concat(parts), table)


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 40), st.integers(1, 50), st.sampled_from(["ascii", "binary_big_endian"]))
def test_chunked_equals_whole(tmp_path_factory, n, size, fmt):
    table = vertex_table(n, seed=n)
    path = tmp_path_factory.mktemp("c") / "c.ply"
    path.write_bytes(ply_bytes(table, fmt))
    with open_reader(path) as reader:
        parts = list(reader.chunks(size))
    assert [len(p) for p in parts] == [min(size, n - i) for i in range(0, n, size)]
    check_table(PointChunk.concat(parts, {k: table.dtype[k] for k in table.dtype.names[3:]}), table)


def test_ascii_to_little_to_big_and_back(tmp_path):
    table = vertex_table(31)
    ascii_path, little, back = tmp_path / "a.ply", tmp_path / "l.ply", tmp_path / "b.ply"
    ascii_path.write_bytes(ply_bytes(table, "ascii"))
    chunk, header = read(ascii_path)
    write(little, chunk, header)
    assert little.read_bytes().startswith(b"ply\nformat binary_little_endian 1.0\n")
    again, header_again = read(little)
    check_table(again, table)
    big = tmp_path / "big.ply"
    big.write_bytes(ply_bytes(table, "binary_big_endian"))
    from_big, header_big = read(big)
    write(back, from_big, header_big)
    check_table(read(back)[0], table)
    assert header_again.dims == header_big.dims == header.dims


@pytest.mark.parametrize("name, count", [("bunny.ply", 8171), ("truck.ply", 5240)])
def test_real_meshes_match_open3d(shared, name, count):
    import open3d as o3d

    path = shared("meshes", "misc", name)
    with open_reader(path) as reader:
        assert reader.header.count == count
        chunk = PointChunk.concat(reader.chunks(1000))
    vertices = np.asarray(o3d.io.read_triangle_mesh(str(path)).vertices)
    assert len(chunk) == len(vertices) == count
    assert np.array_equal(chunk.xyz, vertices.astype(np.float32).astype(np.float64))
    if name == "bunny.ply":
        assert set(chunk.attrs) == {"confidence", "intensity"} and chunk.attrs["confidence"].dtype == np.float32


# --- bad input ----------------------------------------------------------------------------------

GOOD = ply_bytes(vertex_table(4), "binary_little_endian", faces=0)
XYZ_ONLY = b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"

BAD = {
    "wrong magic": b"PLY\nformat ascii 1.0\nend_header\n",
    "not ply at all": b"\x00\x01\x02" * 30,
    "bad header line": GOOD.replace(b"property uchar uc\n", b"property uchar\n"),
    "unknown type": GOOD.replace(b"property uchar uc\n", b"property quad uc\n"),
    "no format": GOOD.replace(b"format binary_little_endian 1.0\n", b""),
    "no end_header": GOOD.split(b"end_header")[0],
    "no z": XYZ_ONLY + b"end_header\n" + bytes(16),
    "face only": b"ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n"
                 b"3 0 1 2\n",
    "list in vertex": XYZ_ONLY + b"property float z\nproperty list uchar int idx\nend_header\n",
    "list before vertex": b"ply\nformat binary_little_endian 1.0\nelement face 1\nproperty list uchar int v\n"
                          b"element vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
                          + bytes(30),
    "binary short": GOOD[:-3],
    "huge count": GOOD.replace(b"element vertex 4\n", b"element vertex 1000000000000\n"),
    "ascii short": ply_bytes(vertex_table(4), "ascii", faces=0).rsplit(b"\n", 2)[0] + b"\n",
    "ascii huge": ply_bytes(vertex_table(4), "ascii").replace(b"element vertex 4\n", b"element vertex 1000000000000\n"),
    "ascii not a number": ply_bytes(vertex_table(4), "ascii", faces=0).replace(b" \n", b" nope \n", 2),
    "duplicate property": GOOD.replace(b"property uchar uc\n", b"property uchar c\n"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_a_format_error_naming_the_file(tmp_path, case):
    path = tmp_path / "bad.ply"
    path.write_bytes(BAD[case])
    start = time.perf_counter()
    with pytest.raises(FormatError, match=str(path)) as info:
        with open_reader(path) as reader:
            list(reader.chunks())
    assert time.perf_counter() - start < 2
    message = str(info.value)
    expected = {"face only": "no vertex element", "no z": "no z property", "huge count": "truncated",
                "binary short": "truncated", "wrong magic": "bad magic",
                "ascii not a number": "line 27: expected 18 values, got 19",
                "list in vertex": "list property", "unknown type": "bad header line 10"}
    assert expected.get(case, "") in message


def test_empty_file(tmp_path):
    path = tmp_path / "empty.ply"
    path.touch()
    with pytest.raises(FormatError, match="empty"):
        open_reader(path)


# --- writer -------------------------------------------------------------------------------------

def many_dtypes(n: int, seed: int = 1) -> PointChunk:
    rng = np.random.default_rng(seed)
    return PointChunk(rng.normal(size=(n, 3)) * 50, {
        "red": rng.integers(0, 65536, n).astype(np.uint16), "classification": rng.integers(0, 256, n).astype(np.uint8),
        "label": rng.integers(-2**31, 2**31, n).astype(np.int32), "score": rng.random(n).astype(np.float32),
        "gps_time": rng.random(n) * 1e6, "synthetic": rng.random(n) > 0.5, "normal": rng.normal(size=(n, 3)),
        "offset": rng.integers(0, 2**53, n).astype(np.uint64), "scan_angle": rng.integers(-90, 90, n).astype(np.int16),
        "half": rng.random(n).astype(np.float16)})


def header_for(chunk: PointChunk, **kw: object) -> CloudHeader:
    return CloudHeader("las", len(chunk), {k: np.dtype((v.dtype, v.shape[1:])) for k, v in chunk.attrs.items()},
                       **kw)  # type: ignore[arg-type]


def test_round_trip_many_dtypes_with_metadata(tmp_path):
    chunk = many_dtypes(77)
    wkt = 'PROJCS["WGS 84 / UTM zone 33N",\n  AUTHORITY["EPSG","32633"]]'
    like = header_for(chunk, meta={"pcstream_las": "eJzLSM3JyQcABiwCFQ=="}, crs_wkt=wkt)
    path = tmp_path / "rt.ply"
    assert write(path, [chunk.take(slice(0, 30)), chunk.take(slice(30, 30)), chunk.take(slice(30, None))], like) == 77
    head = path.read_bytes().split(b"end_header\n")[0].decode()
    assert "comment pcstream_las eJzLSM3JyQcABiwCFQ==\n" in head
    assert "element vertex 77 " in head and "property uint16 red\n" in head and "property uchar synthetic\n" in head
    assert "property double normal_0\nproperty double normal_1\nproperty double normal_2\n" in head
    back, header = read(path)
    assert header.count == 77 and header.crs_wkt == wkt and header.meta["pcstream_las"] == like.meta["pcstream_las"]
    assert np.array_equal(back.xyz, chunk.xyz) and header.dims == like.dims
    for name, values in chunk.attrs.items():
        assert np.array_equal(back.attrs[name], values) and back.attrs[name].dtype == values.dtype, name


def test_open3d_reads_our_output(tmp_path):
    import open3d as o3d

    chunk = many_dtypes(40)
    path = tmp_path / "o3d.ply"
    write(path, chunk, header_for(chunk))
    assert np.array_equal(np.asarray(o3d.io.read_point_cloud(str(path)).points), chunk.xyz)


def test_empty_cloud_round_trip(tmp_path):
    like = CloudHeader("las", 0, {"intensity": np.dtype(np.uint16)})
    path = tmp_path / "e.ply"
    assert write(path, [], like) == 0
    chunk, header = read(path)
    assert header.count == 0 and len(chunk) == 0 and header.dims == like.dims


def test_float32_refused_on_utm_then_offset_auto(tmp_path):
    rng = np.random.default_rng(5)
    scale, offset = np.full(3, 0.01), np.array([5e5, 5e6, 0.0])
    xyz = offset + rng.integers(-50_000, 50_000, (200, 3)) * scale
    like = CloudHeader("las", 200, {}, scale=scale, offset=offset)
    path = tmp_path / "utm.ply"
    with pytest.raises(InputError, match="float32 spacing .* exceeds the source scale"):
        write(path, PointChunk(xyz), like, WriteOptions(float32=True))
    assert list(tmp_path.iterdir()) == []
    write(path, [PointChunk(np.full((3, 3), np.nan)), PointChunk(xyz)], like,
          WriteOptions(float32=True, offset_auto=True))
    assert b"property float x\n" in path.read_bytes()
    back, header = read(path)
    origin = header.meta["pcstream_origin"]
    assert np.array_equal(origin, xyz.min(axis=0)) and header.xyz_dtype == np.float32
    shifted = xyz - origin
    assert np.all(np.abs(back.xyz[3:] - origin - shifted) <= np.spacing(np.abs(shifted).astype(np.float32)))
    assert np.array_equal(np.round((back.xyz[3:] - offset) / scale), np.round((xyz - offset) / scale))
    # the shifted float32 file is itself a precise source: rewriting it as float32 is accepted
    write(tmp_path / "again.ply", back.take(slice(3, None)), header, WriteOptions(float32=True, offset_auto=True))


def test_writer_refusals_and_atomicity(tmp_path):
    chunk = many_dtypes(10)
    path = tmp_path / "a.ply"
    with pytest.raises(ValueError, match="extra \\['oops'\\]"):
        with open_writer(path, header_for(chunk)) as writer:
            writer.write(PointChunk(chunk.xyz, {**chunk.attrs, "oops": np.zeros(10)}))
    huge = PointChunk(chunk.xyz, {**chunk.attrs, "offset": np.full(10, 2**60, np.uint64)})
    with pytest.raises(InputError, match="beyond 2\\*\\*53"):
        write(path, huge, header_for(chunk))
    with pytest.raises(RuntimeError):
        with open_writer(path, header_for(chunk)) as writer:
            writer.write(chunk)
            raise RuntimeError("interrupted")
    with pytest.raises(InputError, match="cannot store"):
        open_writer(path, CloudHeader("x", 0, {"name": np.dtype("U4")}))
    with pytest.raises(InputError, match="without spaces"):
        open_writer(path, CloudHeader("x", 0, {"two words": np.dtype("u1")}))
    assert list(tmp_path.iterdir()) == []


def test_foreign_split_columns_stay_separate(tmp_path):
    """Without a pcstream_dims comment, ``n_0 n_1`` are two attributes, as written."""
    path = tmp_path / "f.ply"
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
                     b"property uchar n_0\nproperty uchar n_1\nend_header\n1 2 3 4 5\n")
    chunk, header = read(path)
    assert header.dims == {"n_0": np.uint8, "n_1": np.uint8} and chunk.attrs["n_1"].tolist() == [5]


# --- deferred columns and memory-mapped chunks ------------------------------------------------

@pytest.mark.parametrize("fmt", ["ascii", "binary_little_endian", "binary_big_endian"])
def test_columns_stay_deferred_and_exact_after_close_and_later_chunks(tmp_path, fmt):
    table = vertex_table(203, seed=7)
    path = tmp_path / "v.ply"
    path.write_bytes(ply_bytes(table, fmt, before=2))
    with open_reader(path) as reader:
        parts = list(reader.chunks(50))
    assert all(p.attrs.deferred() == [name for name, _ in PROPS[3:]] for p in parts)
    check_table(parts[0], table[:50])  # the first chunk, decoded after every later one was read
    check_table(PointChunk.concat(parts), table)


# (property names, PLY types): x, y, z as consecutive doubles after another property (the one-copy
# path), then as doubles out of order and as mixed types (the per-axis path)
LAYOUTS = [(("i", "x", "y", "z", "c"), ("uchar", "double", "double", "double", "short")),
           (("x", "z", "y", "c"), ("double", "double", "double", "uchar")),
           (("c", "x", "y", "z"), ("ushort", "float", "int", "double"))]


@pytest.mark.parametrize("layout", LAYOUTS)
@pytest.mark.parametrize("order", ["<", ">"])
def test_xyz_of_any_layout_matches_a_struct_twin(tmp_path, layout, order):
    names, kinds = layout
    rng = np.random.default_rng(3)
    fmt = {"<": "binary_little_endian", ">": "binary_big_endian"}[order]
    rows = [tuple(float(rng.normal() * 1e5) if PLY_TYPES[k][0] == "f" else int(rng.integers(0, 100))
                  for k in kinds) for _ in range(77)]
    packing = order + "".join(STRUCT[PLY_TYPES[k]] for k in kinds)
    head = f"ply\nformat {fmt} 1.0\nelement vertex 77\n" + "".join(f"property {k} {n}\n" for n, k in zip(names, kinds))
    path = tmp_path / "l.ply"
    path.write_bytes((head + "end_header\n").encode() + b"".join(struct.pack(packing, *r) for r in rows))
    twin = [struct.unpack(packing, struct.pack(packing, *r)) for r in rows]  # values as stored
    with open_reader(path) as reader:
        chunk = PointChunk.concat(reader.chunks(20))
    assert chunk.xyz.tolist() == [[float(r[names.index(a)]) for a in "xyz"] for r in twin]
    assert chunk.attrs["c"].tolist() == [r[names.index("c")] for r in twin]
    assert chunk.attrs["c"].dtype == np.dtype(PLY_TYPES[kinds[names.index("c")]])


def test_binary_chunk_maps_only_its_own_vertices_and_outlives_a_replaced_file(tmp_path):
    import mmap
    import os

    table = vertex_table(500, seed=2)
    path = tmp_path / "v.ply"
    path.write_bytes(ply_bytes(table, "binary_little_endian", before=3))
    with open_reader(path) as reader:
        parts = list(reader.chunks(200))
    source = parts[1].attrs._data["s"].source
    base = source
    while isinstance(base, np.ndarray):
        base = base.base
    assert isinstance(base, mmap.mmap) and len(base) <= 200 * table.itemsize + mmap.ALLOCATIONGRANULARITY
    assert not source.flags.writeable
    os.replace(tmp_path / "v.ply", tmp_path / "moved.ply")
    path.write_bytes(ply_bytes(vertex_table(500, seed=3), "binary_little_endian"))  # a new file at the old name
    check_table(parts[1], table[200:400])
    check_table(PointChunk.concat(parts), table)
