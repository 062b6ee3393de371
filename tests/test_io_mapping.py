"""README "Attribute mapping": one test per row, checking what each format stores (read from the
file itself, not through pcstream) and what reading it back gives."""
from __future__ import annotations

import logging
import struct
from pathlib import Path

import laspy
import numpy as np
import pyarrow.parquet as pq
import pytest

from pcstream.io import CloudHeader, PointChunk, WriteOptions, read, write

FLOAT_FORMATS = [".ply", ".pcd", ".txt", ".parquet", ".npy"]
ALL_FORMATS = [".las", ".laz", *FLOAT_FORMATS]


def cloud(n: int = 200, seed: int = 0, **attrs: np.ndarray) -> tuple[PointChunk, CloudHeader]:
    """``n`` points on a 1 mm grid near (500, 1000, 20) m, with ``attrs``, and a non-LAS header."""
    rng = np.random.default_rng(seed)
    xyz = rng.integers(0, 100_000, size=(n, 3)) * 0.001 + np.array([500.0, 1000.0, 20.0])
    dims = {k: np.dtype((v.dtype, v.shape[1:])) if v.ndim > 1 else v.dtype for k, v in attrs.items()}
    return PointChunk(xyz, dict(attrs)), CloudHeader(format="ply", count=n, dims=dims)


def ply_properties(path: Path) -> dict[str, str]:
    """Vertex property name → PLY type, from the file's header."""
    props = {}
    with open(path, "rb") as f:
        for raw in f:
            words = raw.decode("ascii").split()
            if words[0] == "property":
                props[words[2]] = words[1]
            if words[0] == "end_header":
                return props
    raise AssertionError("no end_header")


def pcd_fields(path: Path) -> dict[str, tuple[str, int, int]]:
    """Field name → (TYPE, SIZE, COUNT), from the file's header."""
    keys = {}
    with open(path, "rb") as f:
        for raw in f:
            words = raw.decode("ascii").split()
            keys[words[0]] = words[1:]
            if words[0] == "DATA":
                break
    return {n: (t, int(s), int(c)) for n, t, s, c in zip(keys["FIELDS"], keys["TYPE"], keys["SIZE"], keys["COUNT"])}


def stored_types(path: Path) -> dict[str, str]:
    """Column name → the type a float format's file declares for it."""
    suffix = path.suffix
    if suffix == ".ply":
        return ply_properties(path)
    if suffix == ".pcd":
        return {name: f"{t}{s}" for name, (t, s, _) in pcd_fields(path).items()}
    if suffix == ".npy":
        dtype = np.load(path, mmap_mode="r").dtype
        return {name: dtype[name].base.name for name in dtype.names}
    if suffix == ".parquet":
        return {f.name: str(f.type) for f in pq.read_schema(path)}
    dims_line = next((line for line in path.read_text().splitlines() if line.startswith("# pcstream_dims")), "")
    return {"x": "float64", "y": "float64", "z": "float64",
            **{token.split(":")[0]: token.split(":")[1] for token in dims_line.split()[2:]}}


def round_trip(chunk: PointChunk, like: CloudHeader, path: Path, options: WriteOptions = WriteOptions()) -> PointChunk:
    write(path, [chunk.take(slice(0, 77)), chunk.take(slice(77, None))], like, options)
    back, header = read(path)
    assert header.count == len(chunk)
    return back


# ---------- x, y, z ----------

@pytest.mark.parametrize(("suffix", "double", "single"), [
    (".ply", "double", "float"), (".pcd", "F8", "F4"), (".npy", "float64", "float32"),
    (".parquet", "double", "float"), (".txt", "float64", None)])
def test_xyz_float_storage_and_exact_values(tmp_path: Path, suffix: str, double: str, single: str | None) -> None:
    chunk, like = cloud()
    back = round_trip(chunk, like, tmp_path / f"a{suffix}")
    assert [stored_types(tmp_path / f"a{suffix}")[c] for c in "xyz"] == [double] * 3
    assert np.array_equal(back.xyz, chunk.xyz)
    if single is None:
        return
    like.scale, like.offset = np.full(3, 0.001), np.array([500.0, 1000.0, 20.0])  # float32 needs a known precision
    options = WriteOptions(float32=True, offset_auto=suffix != ".npy")  # NPY has no room for an origin
    back = round_trip(chunk, like, tmp_path / f"b{suffix}", options)
    assert [stored_types(tmp_path / f"b{suffix}")[c] for c in "xyz"] == [single] * 3
    grid = np.round((chunk.xyz - like.offset) / like.scale)
    assert np.array_equal(np.round((back.xyz - like.offset) / like.scale), grid)  # float32 offsets keep the 1 mm grid


def test_xyz_las_keeps_scale_offset_and_raw_integers(tmp_path: Path) -> None:
    chunk, like = cloud()
    like.scale, like.offset = np.full(3, 0.001), np.array([500.0, 1000.0, 20.0])
    for suffix in (".las", ".laz"):
        back = round_trip(chunk, like, tmp_path / f"a{suffix}")
        las = laspy.read(tmp_path / f"a{suffix}")
        assert np.array_equal(las.header.scales, like.scale) and np.array_equal(las.header.offsets, like.offset)
        expected = np.round((chunk.xyz - like.offset) / like.scale).astype(np.int32)
        assert np.array_equal(np.column_stack([las.X, las.Y, las.Z]), expected)
        assert np.array_equal(back.xyz, chunk.xyz)


# ---------- colour ----------

def test_uint8_colour_is_times_257_in_las_and_divides_back(tmp_path: Path) -> None:
    rgb = np.random.default_rng(1).integers(0, 256, size=(3, 200), dtype=np.uint8)
    chunk, like = cloud(red=rgb[0], green=rgb[1], blue=rgb[2])
    back = round_trip(chunk, like, tmp_path / "c.las")
    las = laspy.read(tmp_path / "c.las")
    assert las.header.point_format.id == 7  # LAS 1.4 with RGB
    for i, c in enumerate(("red", "green", "blue")):
        assert las[c].dtype == np.uint16 and np.array_equal(las[c], rgb[i].astype(np.uint16) * 257)
        assert back.attrs[c].dtype == np.uint16 and np.array_equal(back.attrs[c] // 257, rgb[i])
        assert np.array_equal(back.attrs[c] % 257, np.zeros(200))


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_colour_dtype_in_float_formats(tmp_path: Path, dtype: type) -> None:
    rgb = np.random.default_rng(2).integers(0, np.iinfo(dtype).max + 1, size=(3, 200)).astype(dtype)
    chunk, like = cloud(red=rgb[0], green=rgb[1], blue=rgb[2])
    expected = {np.uint8: {".ply": "uchar", ".npy": "uint8", ".parquet": "uint8", ".txt": "uint8"},
                np.uint16: {".ply": "uint16", ".npy": "uint16", ".parquet": "uint16", ".txt": "uint16"}}[dtype]
    for suffix in FLOAT_FORMATS:
        back = round_trip(chunk, like, tmp_path / f"c{suffix}")
        types = stored_types(tmp_path / f"c{suffix}")
        if suffix == ".pcd":
            assert ({"rgb": "F4"}.items() <= types.items() and "red" not in types) if dtype == np.uint8 else \
                all(types[c] == "U2" for c in ("red", "green", "blue"))
        else:
            assert all(types[c] == expected[suffix] for c in ("red", "green", "blue")), suffix
        for i, c in enumerate(("red", "green", "blue")):
            assert back.attrs[c].dtype == dtype and np.array_equal(back.attrs[c], rgb[i]), (suffix, c)


def test_pcd_packed_rgb_to_las_uint16_and_las_rgb_to_pcd(tmp_path: Path) -> None:
    rgb = np.array([[0, 255, 17, 128], [0, 255, 34, 1], [0, 255, 51, 254]], dtype=np.uint8)
    packed = (rgb[0].astype(np.uint32) << 16) | (rgb[1].astype(np.uint32) << 8) | rgb[2]
    xyz = np.arange(12, dtype=np.float32).reshape(4, 3)
    records = np.empty(4, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4")])
    for i, c in enumerate("xyz"):
        records[c] = xyz[:, i]
    records["rgb"] = packed.view(np.float32)
    head = ("VERSION 0.7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\nWIDTH 4\nHEIGHT 1\n"
            "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 4\nDATA binary\n")
    (tmp_path / "p.pcd").write_bytes(head.encode("ascii") + records.tobytes())
    chunk, header = read(tmp_path / "p.pcd")
    assert {c: chunk.attrs[c].tolist() for c in ("red", "green", "blue")} == \
        {c: rgb[i].tolist() for i, c in enumerate(("red", "green", "blue"))}
    write(tmp_path / "p.las", chunk, header)
    las = laspy.read(tmp_path / "p.las")
    for i, c in enumerate(("red", "green", "blue")):
        assert np.array_equal(las[c], rgb[i].astype(np.uint16) * 257)
    chunk16, header16 = read(tmp_path / "p.las")
    write(tmp_path / "back.pcd", chunk16, header16)
    fields = pcd_fields(tmp_path / "back.pcd")
    assert all(fields[c] == ("U", 2, 1) for c in ("red", "green", "blue")) and "rgb" not in fields
    back, _ = read(tmp_path / "back.pcd")
    assert all(np.array_equal(back.attrs[c], las[c]) for c in ("red", "green", "blue"))


# ---------- intensity ----------

def test_intensity_rounded_and_clipped_into_las_uint16(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    values = np.array([-3.4, 0.5, 1.5, 2.5, 12.7, 65535.4, 70000.2, np.nan], dtype=np.float32)
    chunk, like = cloud(8, intensity=values)
    with caplog.at_level(logging.WARNING, logger="pcstream"):
        back = round_trip(chunk, like, tmp_path / "i.las")
    assert back.attrs["intensity"].dtype == np.uint16
    assert back.attrs["intensity"].tolist() == [0, 0, 2, 2, 13, 65535, 65535, 0]  # np.rint: halves to even; NaN → 0
    assert "2 intensity values clipped" in caplog.text


@pytest.mark.parametrize("dtype", [np.float32, np.uint16, np.int32])
def test_intensity_keeps_its_dtype_in_float_formats(tmp_path: Path, dtype: type) -> None:
    values = (np.arange(200) * 7 % 1000).astype(dtype)
    chunk, like = cloud(intensity=values)
    for suffix in FLOAT_FORMATS:
        back = round_trip(chunk, like, tmp_path / f"i{suffix}")
        assert back.attrs["intensity"].dtype == dtype and np.array_equal(back.attrs["intensity"], values), suffix


# ---------- normals ----------

def test_normals_are_pcd_normal_fields_las_extra_bytes_and_same_names_elsewhere(tmp_path: Path) -> None:
    normals = np.random.default_rng(3).normal(size=(3, 200)).astype(np.float32)
    chunk, like = cloud(nx=normals[0], ny=normals[1], nz=normals[2])
    for suffix in ALL_FORMATS:
        back = round_trip(chunk, like, tmp_path / f"n{suffix}")
        for i, c in enumerate(("nx", "ny", "nz")):
            assert back.attrs[c].dtype == np.float32 and np.array_equal(back.attrs[c], normals[i]), (suffix, c)
    assert {k: v for k, v in pcd_fields(tmp_path / "n.pcd").items() if k.startswith("n")} == \
        {f"normal_{a}": ("F", 4, 1) for a in "xyz"}
    las = laspy.read(tmp_path / "n.las")
    assert list(las.point_format.extra_dimension_names) == ["nx", "ny", "nz"]
    assert all(las.point_format.dimension_by_name(c).dtype == np.float32 for c in ("nx", "ny", "nz"))
    for suffix in (".ply", ".npy", ".parquet", ".txt"):
        assert {"nx", "ny", "nz"} <= set(stored_types(tmp_path / f"n{suffix}")), suffix


# ---------- LAS dimensions ----------

@pytest.mark.parametrize("suffix", ALL_FORMATS)
def test_las_dimensions_keep_name_dtype_and_values(shared, tmp_path: Path, suffix: str) -> None:
    src = shared("las", "extrabytes.las")  # standard dimensions, bit fields and (N, k) extra bytes
    chunk, header = read(src)
    write(tmp_path / f"d{suffix}", chunk, header)
    back, back_header = read(tmp_path / f"d{suffix}")
    assert back_header.dims == header.dims
    assert list(back.attrs) == list(chunk.attrs)
    for name, values in chunk.attrs.items():
        assert back.attrs[name].dtype == values.dtype and np.array_equal(back.attrs[name], values), name
    if suffix == ".txt":  # decimals printed to the scale: the raw integers come back, the doubles within an ulp
        raw = np.round((chunk.xyz - header.offset) / header.scale)
        assert np.array_equal(np.round((back.xyz - header.offset) / header.scale), raw)
        assert np.all(np.abs(back.xyz - chunk.xyz) <= np.spacing(np.abs(chunk.xyz)))
    else:
        assert np.array_equal(back.xyz, chunk.xyz)


# ---------- any other attribute ----------

def test_other_attributes_become_las_extra_bytes_and_come_back(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    attrs = {"i8": rng.integers(-128, 128, 200).astype(np.int8), "u16": rng.integers(0, 65536, 200).astype(np.uint16),
             "i32": rng.integers(-2**31, 2**31, 200).astype(np.int32), "u64": rng.integers(0, 2**63, 200).astype(np.uint64),
             "f32": rng.normal(size=200).astype(np.float32), "f64": rng.normal(size=200),
             "vec": rng.normal(size=(200, 3)), "flag": rng.integers(0, 2, 200).astype(bool),
             "half": rng.normal(size=200).astype(np.float16)}
    chunk, like = cloud(**attrs)
    for suffix in (".las", ".laz"):
        back = round_trip(chunk, like, tmp_path / f"o{suffix}")
        las = laspy.read(tmp_path / f"o{suffix}")
        assert list(las.point_format.extra_dimension_names) == list(attrs)
        for name, values in attrs.items():
            if name == "flag":  # LAS has no bool: stored and read back as uint8 0 / 1
                assert back.attrs[name].dtype == np.uint8 and np.array_equal(back.attrs[name], values.astype(np.uint8))
            elif name == "half":  # nor float16: stored as float32, which holds every float16 exactly
                assert back.attrs[name].dtype == np.float32 and np.array_equal(back.attrs[name], values.astype(np.float32))
            else:
                assert back.attrs[name].dtype == values.dtype and np.array_equal(back.attrs[name], values), name


@pytest.mark.parametrize("suffix", FLOAT_FORMATS)
def test_other_attributes_are_a_property_field_or_column(tmp_path: Path, suffix: str) -> None:
    score = np.linspace(0, 1, 200, dtype=np.float32)
    label = (np.arange(200) % 7).astype(np.int16)
    chunk, like = cloud(score=score, label=label)
    back = round_trip(chunk, like, tmp_path / f"s{suffix}")
    types = stored_types(tmp_path / f"s{suffix}")
    assert {"score", "label"} <= set(types)
    assert np.array_equal(back.attrs["score"], score) and np.array_equal(back.attrs["label"], label)
    assert back.attrs["score"].dtype == np.float32 and back.attrs["label"].dtype == np.int16


# ---------- LAS header and VLRs ----------

MARKERS = {".ply": b"\ncomment pcstream_las pcslas1:", ".pcd": b"\n# pcstream_las pcslas1:",
           ".txt": b"# pcstream_las pcslas1:", ".parquet": b"pcstream_las"}


@pytest.mark.parametrize("suffix", [*MARKERS, ".npy"])
def test_las_header_and_vlrs_carried_by_each_format(shared, tmp_path: Path, suffix: str) -> None:
    src = shared("las", "test1_4.las")  # LAS 1.4 with VLRs and an EVLR
    chunk, header = read(src)
    write(tmp_path / f"h{suffix}", chunk, header)
    mid, mid_header = read(tmp_path / f"h{suffix}")
    write(tmp_path / "h.las", mid, mid_header)
    data = (tmp_path / f"h{suffix}").read_bytes()
    if suffix == ".npy":  # no room for metadata: the copy gets a new LAS 1.4 header, the VLRs are lost
        assert b"pcstream_las" not in data and "pcstream_las" not in mid_header.meta
        las = laspy.read(tmp_path / "h.las")
        assert str(las.header.version) == "1.4" and las.header.generating_software.startswith("pcstream")
        assert len(las.header.vlrs) == 0 and len(las.header.evlrs or []) == 0
        return
    assert MARKERS[suffix] in data
    assert mid_header.meta["pcstream_las"] == header.meta["pcstream_las"]
    a, b = src.read_bytes(), (tmp_path / "h.las").read_bytes()
    assert len(b) == len(a) and b[:179] + b[227:] == a[:179] + a[227:]
    las = laspy.read(src)  # the bounds (bytes 179-226) are recomputed from the points, as laspy computes them
    raw = np.column_stack([las.X, las.Y, las.Z])
    bounds = np.stack([raw.max(axis=0), raw.min(axis=0)], axis=1) * las.header.scales[:, None] + las.header.offsets[:, None]
    assert struct.unpack_from("<6d", b, 179) == tuple(bounds.reshape(-1))


def test_las_through_ply_and_back_is_byte_identical(shared, tmp_path: Path) -> None:
    """Where the source's header bounds are laspy's own (simple.las), the whole file comes back."""
    src = shared("las", "simple.las")
    chunk, header = read(src)
    write(tmp_path / "s.ply", chunk, header)
    mid, mid_header = read(tmp_path / "s.ply")
    write(tmp_path / "s.las", mid, mid_header)
    a, b = src.read_bytes(), (tmp_path / "s.las").read_bytes()
    assert b == a and struct.unpack_from("<I", b, 107)[0] == 1065
