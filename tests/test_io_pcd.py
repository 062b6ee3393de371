"""PCD reader / writer: real PCL scans, hand-built files of every DATA kind, bad input, round trips."""
from __future__ import annotations

import struct
import time
from pathlib import Path

import lzf
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcstream.errors import FormatError, InputError
from pcstream.io import CloudHeader, PointChunk, WriteOptions, open_reader, open_writer, read, write
from pcstream.io.pcd import unpack_rgb

SCANS = Path(__file__).resolve().parents[2] / "shared" / "data" / "scans"
REAL = sorted(SCANS.glob("*.pcd")) if SCANS.is_dir() else []


def naive_lzf_decompress(data: bytes) -> bytes:
    """LZF by the book: control byte < 32 → literal run of ctrl+1 bytes; else a back reference
    of length (ctrl >> 5) + 2 (7 → + next byte) at distance ((ctrl & 31) << 8 | next) + 1."""
    out = bytearray()
    i = 0
    while i < len(data):
        ctrl = data[i]
        i += 1
        if ctrl < 32:
            out += data[i:i + ctrl + 1]
            i += ctrl + 1
            continue
        length = ctrl >> 5
        if length == 7:
            length += data[i]
            i += 1
        ref = len(out) - ((ctrl & 31) << 8) - data[i] - 1
        i += 1
        for _ in range(length + 2):
            out.append(out[ref])
            ref += 1
    return bytes(out)


def header_of(path: Path) -> tuple[dict[str, list[str]], int]:
    """A test-side PCD header parse: keyword → values, and the data offset."""
    keys: dict[str, list[str]] = {}
    with open(path, "rb") as f:
        for raw in f:
            words = raw.decode("latin-1").split()
            if words and not words[0].startswith("#"):
                keys[words[0]] = words[1:]
            if words and words[0] == "DATA":
                return keys, f.tell()
    raise AssertionError("no DATA line")


def pcd_bytes(fields: list[tuple[str, str, int, int]], columns: dict[str, np.ndarray], data: str, *,
              width: int | None = None, height: int = 1, version: str = "0.7", extra: str = "") -> bytes:
    """A PCD file built by hand: ``fields`` as (name, TYPE, SIZE, COUNT), ``columns`` name → values."""
    n = len(next(iter(columns.values())))
    kinds = {"F": "f", "I": "i", "U": "u"}
    dtype = np.dtype([(name, f"<{kinds[t]}{s}", (c,) if c > 1 else ()) for name, t, s, c in fields])
    records = np.zeros(n, dtype)
    for name, values in columns.items():
        records[name] = values
    head = (f"# .PCD v{version} - Point Cloud Data file format\nVERSION {version}\n{extra}"
            f"FIELDS {' '.join(f[0] for f in fields)}\nSIZE {' '.join(str(f[2]) for f in fields)}\n"
            f"TYPE {' '.join(f[1] for f in fields)}\nCOUNT {' '.join(str(f[3]) for f in fields)}\n"
            f"WIDTH {width or n}\nHEIGHT {height}\nVIEWPOINT 1 2 3 1 0 0 0\nPOINTS {n}\nDATA {data}\n").encode()
    if data == "binary":  # packed value by value with struct, independent of the reader's dtypes
        codes = {"F4": "f", "F8": "d", "I1": "b", "I2": "h", "I4": "i", "I8": "q", "U1": "B", "U2": "H", "U4": "I",
                 "U8": "Q"}
        row = "<" + "".join(f"{c}{codes[t + str(s)]}" for _, t, s, c in fields)
        flat = ([x for v in r for x in (v.tolist() if isinstance(v, np.ndarray) else [v])] for r in records.tolist())
        return head + b"".join(struct.pack(row, *values) for values in flat)
    if data == "binary_compressed":
        raw = b"".join(np.ascontiguousarray(records[name]).tobytes() for name, *_ in fields)
        packed = lzf.compress(raw, 2 * len(raw) + 16) if raw else b""
        return head + struct.pack("<II", len(packed), len(raw)) + packed
    cols = [np.asarray(records[name]).reshape(n, count) for name, _, _, count in fields]
    lines = [" ".join(str(v) for col in cols for v in col[i]) for i in range(n)]
    return head + "".join(line + "\n" for line in lines).encode()


FIELDS = [("x", "F", 4, 1), ("y", "F", 4, 1), ("z", "F", 4, 1), ("normal_x", "F", 4, 1), ("rgb", "F", 4, 1),
          ("_", "U", 1, 3), ("hist", "U", 2, 3), ("label", "I", 4, 1), ("t", "F", 8, 1)]


def sample_columns(n: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3)).astype(np.float32)
    xyz[::5, 1] = np.nan
    colours = rng.integers(0, 256, (n, 3), dtype=np.uint32)
    packed = ((colours[:, 0] << 16) | (colours[:, 1] << 8) | colours[:, 2]).view(np.float32)
    return {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2], "normal_x": rng.normal(size=n).astype(np.float32),
            "rgb": packed, "hist": rng.integers(0, 65535, (n, 3)).astype(np.uint16),
            "label": rng.integers(-5, 5, n).astype(np.int32), "t": rng.random(n) * 1e9,
            "_colours": colours.astype(np.uint8)}


def check_sample(chunk: PointChunk, cols: dict[str, np.ndarray]) -> None:
    xyz = np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float64)
    assert np.array_equal(chunk.xyz, xyz, equal_nan=True)
    assert np.array_equal(chunk.attrs["nx"], cols["normal_x"]) and chunk.attrs["nx"].dtype == np.float32
    for i, c in enumerate(("red", "green", "blue")):
        assert np.array_equal(chunk.attrs[c], cols["_colours"][:, i]) and chunk.attrs[c].dtype == np.uint8
    assert np.array_equal(chunk.attrs["hist"], cols["hist"]) and chunk.attrs["hist"].shape[1] == 3
    assert np.array_equal(chunk.attrs["label"], cols["label"]) and chunk.attrs["label"].dtype == np.int32
    assert np.array_equal(chunk.attrs["t"], cols["t"])
    assert set(chunk.attrs) == {"nx", "red", "green", "blue", "hist", "label", "t"}


# --- LZF: the naive twin ------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["milk.pcd", "noisy_slice_displaced.pcd"])
def test_naive_lzf_matches_python_lzf_on_real_block(shared, name):
    path = shared("scans", name)
    keys, offset = header_of(path)
    assert keys["DATA"] == ["binary_compressed"]
    blob = path.read_bytes()[offset:]
    compressed, uncompressed = struct.unpack("<II", blob[:8])
    block = blob[8:8 + compressed]
    expected = naive_lzf_decompress(block)
    assert len(expected) == uncompressed
    assert lzf.decompress(block, uncompressed) == expected


@settings(max_examples=40, deadline=None)
@given(st.lists(st.sampled_from([b"ab", b"abc", b"\x00" * 40, b"xyz" * 90, b"q", bytes(range(40))]),
                min_size=1, max_size=30))
def test_naive_lzf_matches_python_lzf_on_random_data(parts):
    raw = b"".join(parts)
    packed = lzf.compress(raw)
    if packed is None:  # incompressible input: python-lzf declines
        return
    assert naive_lzf_decompress(packed) == raw == lzf.decompress(packed, len(raw))


# --- real scans ---------------------------------------------------------------------------------

@pytest.mark.skipif(not REAL, reason=f"shared test data missing: {SCANS}")
@pytest.mark.parametrize("path", REAL, ids=[p.name for p in REAL])
def test_real_scans_count_and_drop_nan(path):
    import open3d as o3d

    keys, _ = header_of(path)
    points = int(keys["WIDTH"][0]) * int(keys["HEIGHT"][0])
    with open_reader(path) as reader:
        assert reader.header.count == points
        assert reader.header.meta["width"] == int(keys["WIDTH"][0])
        assert reader.header.meta["height"] == int(keys["HEIGHT"][0])
        assert reader.header.meta["viewpoint"] == [float(v) for v in keys["VIEWPOINT"]]
        whole = PointChunk.concat(reader.chunks(), reader.header.dims)
    assert len(whole) == points
    reference = o3d.io.read_point_cloud(str(path), remove_nan_points=True)
    finite = np.isfinite(whole.xyz).all(axis=1)
    with open_reader(path, drop_nan=True) as reader:
        assert reader.header.count == len(reference.points) == int(finite.sum())
        chunks = list(reader.chunks(40_000))
    assert all(len(c) == 40_000 for c in chunks[:-1])
    kept = PointChunk.concat(chunks)
    assert np.array_equal(kept.xyz, np.asarray(reference.points).astype(np.float32).astype(np.float64))
    assert np.array_equal(kept.xyz, whole.xyz[finite])
    if reference.has_colors():
        rgb = np.stack([kept.attrs[c] for c in ("red", "green", "blue")], axis=1)
        assert np.array_equal(rgb, np.round(np.asarray(reference.colors) * 255).astype(np.uint8))


# --- hand-built files ---------------------------------------------------------------------------

@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_every_data_kind_reads_all_fields(tmp_path, data):
    cols = sample_columns(23)
    path = tmp_path / f"{data}.pcd"
    path.write_bytes(pcd_bytes(FIELDS, {k: v for k, v in cols.items() if not k.startswith("_")}, data))
    with open_reader(path) as reader:
        assert reader.header.count == 23
        assert reader.header.dims["hist"] == np.dtype(("u2", (3,)))
        whole = PointChunk.concat(reader.chunks())
        parts = list(reader.chunks(5))
    check_sample(whole, cols)
    assert [len(p) for p in parts] == [5, 5, 5, 5, 3]
    check_sample(PointChunk.concat(parts), cols)


@pytest.mark.parametrize("data", ["ascii", "binary", "binary_compressed"])
def test_drop_nan_counts_and_rechunks(tmp_path, data):
    cols = sample_columns(23)
    path = tmp_path / "n.pcd"
    path.write_bytes(pcd_bytes(FIELDS, {k: v for k, v in cols.items() if not k.startswith("_")}, data))
    finite = np.isfinite(cols["y"])
    with open_reader(path, drop_nan=True) as reader:
        assert reader.header.count == int(finite.sum()) == 18
        parts = list(reader.chunks(4))
    assert [len(p) for p in parts] == [4, 4, 4, 4, 2]
    assert np.array_equal(PointChunk.concat(parts).attrs["label"], cols["label"][finite])


def test_rechunk_matches_concatenation():
    rng = np.random.default_rng(3)
    parts = [PointChunk(rng.random((k, 3)), {"a": np.arange(k)}) for k in (0, 3, 7, 1, 0, 12)]
    out = list(PointChunk.rechunk(parts, 5))
    assert [len(p) for p in out] == [5, 5, 5, 5, 3]
    assert np.array_equal(PointChunk.concat(out).xyz, PointChunk.concat(parts).xyz)


def test_unpack_rgb_matches_a_byte_loop():
    values = np.random.default_rng(9).integers(0, 2**32, 200, dtype=np.uint32)
    out = unpack_rgb(values.view(np.float32), alpha=True)
    for i, value in enumerate(values.tolist()):
        blue, green, red, alpha = value.to_bytes(4, "little")
        assert (out["red"][i], out["green"][i], out["blue"][i], out["alpha"][i]) == (red, green, blue, alpha)
    assert set(unpack_rgb(values, alpha=False)) == {"red", "green", "blue"}


def test_version_06_header_and_organised_cloud(tmp_path):
    path = tmp_path / "old.pcd"
    body = np.arange(12, dtype=np.float32).reshape(4, 3)
    path.write_bytes(b"VERSION .6\nCOLUMNS x y z\nPOINTS 4\nDATA binary\n" + body.tobytes())
    chunk, header = read(path)
    assert header.count == 4 and header.meta["width"] == 4 and header.meta["height"] == 1
    assert np.array_equal(chunk.xyz, body)
    organised = tmp_path / "org.pcd"
    cols = {c: np.arange(6, dtype=np.float32) for c in "xyz"}
    organised.write_bytes(pcd_bytes([(c, "F", 4, 1) for c in "xyz"], cols, "binary", width=3, height=2))
    _, header = read(organised)
    assert (header.count, header.meta["width"], header.meta["height"]) == (6, 3, 2)
    assert header.meta["viewpoint"] == [1.0, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0]


def test_empty_cloud(tmp_path):
    for data in ("ascii", "binary", "binary_compressed"):
        path = tmp_path / f"e_{data}.pcd"
        path.write_bytes(pcd_bytes([(c, "F", 4, 1) for c in "xyz"], {c: np.empty(0, np.float32) for c in "xyz"},
                                   data, width=0))
        with open_reader(path) as reader:
            assert reader.header.count == 0 and list(reader.chunks()) == []
    out = tmp_path / "out.pcd"
    assert write(out, [], CloudHeader("pcd", 0, {"intensity": np.dtype(np.uint16)})) == 0
    chunk, header = read(out)
    assert header.count == 0 and len(chunk) == 0 and header.dims == {"intensity": np.dtype(np.uint16)}


# --- bad input ----------------------------------------------------------------------------------

XYZ = [(c, "F", 4, 1) for c in "xyz"]
ONE = {c: np.ones(4, np.float32) for c in "xyz"}


def _replace(blob: bytes, old: bytes, new: bytes) -> bytes:
    assert old in blob
    return blob.replace(old, new, 1)


def _corrupt(blob: bytes) -> bytes:
    head, _, data = blob.partition(b"DATA binary_compressed\n")
    return head + b"DATA binary_compressed\n" + data[:8] + b"\xff" * (len(data) - 8)


BAD = {
    "wrong magic": lambda: b"\x89PNG\r\n\x1a\n" + bytes(100),
    "bad header": lambda: _replace(pcd_bytes(XYZ, ONE, "binary"), b"SIZE 4 4 4", b"SIZE 4 4"),
    "unsupported type": lambda: _replace(pcd_bytes(XYZ, ONE, "binary"), b"TYPE F F F", b"TYPE F F X"),
    "unsupported size": lambda: _replace(pcd_bytes(XYZ, ONE, "binary"), b"SIZE 4 4 4", b"SIZE 4 4 2"),
    "no z": lambda: pcd_bytes(XYZ[:2] + [("w", "F", 4, 1)], {"x": ONE["x"], "y": ONE["y"], "w": ONE["z"]}, "binary"),
    "binary short": lambda: pcd_bytes(XYZ, ONE, "binary")[:-5],
    "huge count": lambda: _replace(_replace(pcd_bytes(XYZ, ONE, "binary"), b"WIDTH 4", b"WIDTH 1000000000000"),
                                   b"POINTS 4", b"POINTS 1000000000000"),
    "huge compressed": lambda: _replace(_replace(pcd_bytes(XYZ, ONE, "binary_compressed"), b"WIDTH 4",
                                                 b"WIDTH 1000000000000"), b"POINTS 4", b"POINTS 1000000000000"),
    "compressed short": lambda: pcd_bytes(XYZ, ONE, "binary_compressed")[:-3],
    "corrupt lzf": lambda: _corrupt(pcd_bytes(XYZ, ONE, "binary_compressed")),
    "ascii short": lambda: pcd_bytes(XYZ, ONE, "ascii").rsplit(b"\n", 2)[0] + b"\n",
    "ascii not a number": lambda: pcd_bytes(XYZ, ONE, "ascii").replace(b"1.0 1.0 1.0\n", b"1.0 oops 1.0\n", 1),
    "width x height": lambda: _replace(pcd_bytes(XYZ, ONE, "binary"), b"HEIGHT 1", b"HEIGHT 2"),
    "unknown data": lambda: _replace(pcd_bytes(XYZ, ONE, "binary"), b"DATA binary", b"DATA zstd"),
    "no data line": lambda: pcd_bytes(XYZ, ONE, "binary").split(b"DATA")[0],
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_input_is_a_format_error_naming_the_file(tmp_path, case):
    path = tmp_path / "bad.pcd"
    path.write_bytes(BAD[case]())
    start = time.perf_counter()
    with pytest.raises(FormatError, match=str(path)) as info:
        with open_reader(path) as reader:
            list(reader.chunks())
    assert time.perf_counter() - start < 2
    if case == "ascii not a number":
        assert "line 12" in str(info.value)


def test_empty_file(tmp_path):
    path = tmp_path / "empty.pcd"
    path.touch()
    with pytest.raises(FormatError, match="empty"):
        open_reader(path)


# --- writer -------------------------------------------------------------------------------------

def many_dtypes(n: int, seed: int = 1) -> PointChunk:
    rng = np.random.default_rng(seed)
    return PointChunk(rng.normal(size=(n, 3)) * 50, {
        "red": rng.integers(0, 256, n).astype(np.uint8), "green": rng.integers(0, 256, n).astype(np.uint8),
        "blue": rng.integers(0, 256, n).astype(np.uint8), "intensity": rng.integers(0, 65536, n).astype(np.uint16),
        "label": rng.integers(-2**31, 2**31, n).astype(np.int32), "score": rng.random(n).astype(np.float32),
        "gps_time": rng.random(n) * 1e6, "synthetic": rng.random(n) > 0.5, "nx": rng.normal(size=n),
        "ny": rng.normal(size=n), "nz": rng.normal(size=n), "feature": rng.normal(size=(n, 3)),
        "big": rng.integers(-2**62, 2**62, n)})


def header_for(chunk: PointChunk, **kw: object) -> CloudHeader:
    return CloudHeader("las", len(chunk), {k: np.dtype((v.dtype, v.shape[1:])) for k, v in chunk.attrs.items()},
                       **kw)  # type: ignore[arg-type]


def test_round_trip_many_dtypes(tmp_path):
    chunk = many_dtypes(101)
    path = tmp_path / "rt.pcd"
    wkt = 'PROJCS["x",\n AUTHORITY["EPSG","32633"]]'
    like = header_for(chunk, meta={"pcstream_las": "eJzLSM3JyQcABiwCFQ=="}, crs_wkt=wkt)
    assert write(path, [chunk.take(slice(0, 40)), chunk.take(slice(40, None))], like) == 101
    text = path.read_bytes().split(b"DATA binary\n")[0].decode()
    assert "FIELDS x y z rgb intensity label score gps_time synthetic normal_x normal_y normal_z feature big" in text
    assert "TYPE F F F F U I F F U F F F F I" in text and "COUNT 1 1 1 1 1 1 1 1 1 1 1 1 3 1" in text
    back, header = read(path)
    assert header.count == 101 and header.meta["pcstream_las"] == like.meta["pcstream_las"]
    assert header.crs_wkt == like.crs_wkt
    assert np.array_equal(back.xyz, chunk.xyz)
    for name, values in chunk.attrs.items():
        assert np.array_equal(back.attrs[name], values), name
        expected = np.uint8 if values.dtype == bool else values.dtype
        assert back.attrs[name].dtype == expected, name


def test_uint16_colours_stay_separate_and_organised_size_is_kept(tmp_path):
    n = 6
    chunk = PointChunk(np.zeros((n, 3)), {c: np.arange(n, dtype=np.uint16) * 1000 for c in ("red", "green", "blue")})
    like = header_for(chunk, meta={"width": 3, "height": 2, "viewpoint": [0, 0, 0, 0, 1, 0, 0]})
    path = tmp_path / "c.pcd"
    write(path, chunk, like)
    assert b"FIELDS x y z red green blue\nSIZE 8 8 8 2 2 2\nTYPE F F F U U U" in path.read_bytes()
    back, header = read(path)
    assert (header.meta["width"], header.meta["height"]) == (3, 2)
    assert header.meta["viewpoint"] == [0, 0, 0, 0, 1, 0, 0]
    assert all(np.array_equal(back.attrs[c], chunk.attrs[c]) and back.attrs[c].dtype == np.uint16 for c in chunk.attrs)
    write(path, chunk.take(slice(0, 5)), like)
    _, header = read(path)
    assert (header.meta["width"], header.meta["height"]) == (5, 1)


def test_open3d_reads_float32_output(tmp_path):
    import open3d as o3d

    chunk = many_dtypes(50)
    like = header_for(chunk, xyz_dtype=np.dtype(np.float32))
    path = tmp_path / "o3d.pcd"
    write(path, PointChunk(chunk.xyz.astype(np.float32), chunk.attrs), like, WriteOptions(float32=True))
    cloud = o3d.io.read_point_cloud(str(path))
    assert np.array_equal(np.asarray(cloud.points), chunk.xyz.astype(np.float32))
    rgb = np.stack([chunk.attrs[c] for c in ("red", "green", "blue")], axis=1)
    assert np.array_equal(np.round(np.asarray(cloud.colors) * 255), rgb)


def test_float32_refused_on_utm_then_offset_auto(tmp_path):
    rng = np.random.default_rng(5)
    scale, offset = np.full(3, 0.01), np.array([5e5, 5e6, 0.0])
    xyz = offset + rng.integers(-50_000, 50_000, (200, 3)) * scale
    like = CloudHeader("las", 200, {}, scale=scale, offset=offset, meta={"pcstream_las": "abc"})
    path = tmp_path / "utm.pcd"
    with pytest.raises(InputError, match="float32 spacing"):
        write(path, PointChunk(xyz), like, WriteOptions(float32=True))
    assert not path.exists() and list(tmp_path.iterdir()) == []
    write(path, PointChunk(xyz), like, WriteOptions(float32=True, offset_auto=True))
    back, header = read(path)
    origin = header.meta["pcstream_origin"]
    assert np.array_equal(origin, xyz.min(axis=0))
    shifted = xyz - origin
    assert np.all(np.abs(back.xyz - origin - shifted) <= np.spacing(np.abs(shifted).astype(np.float32)))
    assert np.array_equal(np.round((back.xyz - offset) / scale), np.round((xyz - offset) / scale))


def test_writer_validates_chunks_and_is_atomic(tmp_path):
    chunk = many_dtypes(10)
    path = tmp_path / "a.pcd"
    with pytest.raises(ValueError, match="missing \\['big'\\]"):
        with open_writer(path, header_for(chunk)) as writer:
            writer.write(chunk)
            writer.write(PointChunk(chunk.xyz, {k: v for k, v in chunk.attrs.items() if k != "big"}))
    with pytest.raises(RuntimeError):
        with open_writer(path, header_for(chunk)) as writer:
            writer.write(chunk)
            raise RuntimeError("interrupted")
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(InputError, match="cannot store"):
        open_writer(path, CloudHeader("x", 0, {"name": np.dtype("U4")}))
    assert list(tmp_path.iterdir()) == []
