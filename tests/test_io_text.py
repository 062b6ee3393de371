"""Text (.xyz / .txt / .csv) reader / writer and the line helpers ASCII PLY / PCD share."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import pcstream.io.text as text
from pcstream.errors import FormatError, InputError
from pcstream.io import CloudHeader, PointChunk, WriteOptions, open_reader, open_writer, read, write
from pcstream.io.text import count_data_lines, xyz_decimals


def naive_count(blob: bytes) -> int:
    """Data lines by a plain loop: not blank, not starting with '#'."""
    return sum(1 for line in blob.split(b"\n") if line.strip() and not line.startswith(b"#"))


LINE = st.sampled_from([b"1 2 3", b"# note", b"", b"   ", b"\r", b"4,5,6\r", b"#", b" # not a comment", b"x y z",
                        b"\t7 8 9", b"1e3 -2 nan"])


@settings(max_examples=60, deadline=None)
@given(st.lists(LINE, max_size=40), st.booleans(), st.integers(0, 9), st.integers(1, 7))
def test_count_data_lines_matches_naive(tmp_path_factory, lines, final_newline, offset, block):
    blob = b"\n".join(lines) + (b"\n" if final_newline and lines else b"")
    path = tmp_path_factory.mktemp("count") / "c.txt"
    path.write_bytes(b"H" * offset + blob)
    saved = text._BLOCK
    text._BLOCK = block  # tiny blocks: lines straddle block boundaries
    try:
        assert count_data_lines(path, offset) == naive_count(blob)
    finally:
        text._BLOCK = saved


@pytest.mark.parametrize("body, delimiter", [
    ("1 2 3 4 5\n6 7 8 9 10\n", None),
    ("1,2,3,4,5\n6,7,8,9,10\n", ","),
    ("1;2;3;4;5\r\n6;7;8;9;10\r\n", ";"),
    ("1\t2\t3\t4\t5\n\n6\t7\t8\t9\t10", "\t"),
])
def test_no_header_columns_are_f3_f4(tmp_path, body, delimiter):
    path = tmp_path / "p.xyz"
    path.write_text(body)
    with open_reader(path) as reader:
        assert reader.delimiter == delimiter and reader.header.count == 2
        assert reader.header.dims == {"f3": np.float64, "f4": np.float64} and reader.header.format == "xyz"
        chunk = PointChunk.concat(reader.chunks())
    assert chunk.xyz.tolist() == [[1, 2, 3], [6, 7, 8]]
    assert chunk.attrs["f4"].tolist() == [5, 10]


@pytest.mark.parametrize("body", [
    "X,Y,Z,intensity\n1,2,3,4\n",
    "# x y z intensity\n1 2 3 4\n",
    "# some file\n#x,y,z,intensity\n\n1, 2, 3, 4\n",
    "intensity z y x\n4 3 2 1\n",
    "# x y z intensity\n\n# pcstream_dims intensity:float64\n1 2 3 4\n",
])
def test_named_columns(tmp_path, body):
    path = tmp_path / "n.csv"
    path.write_text(body)
    chunk, header = read(path)
    assert header.count == 1 and header.dims == {"intensity": np.float64}
    assert chunk.xyz.tolist() == [[1, 2, 3]] and chunk.attrs["intensity"].tolist() == [4]


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 30), st.integers(1, 12))
def test_chunked_equals_whole(tmp_path_factory, n, size):
    rng = np.random.default_rng(n)
    values = rng.normal(size=(n, 4))
    path = tmp_path_factory.mktemp("t") / "c.txt"
    path.write_text("# header comment\nx y z a\n" + "".join(" ".join(map(repr, row)) + "\n" for row in values.tolist()))
    with open_reader(path) as reader:
        parts = list(reader.chunks(size))
    assert [len(p) for p in parts] == [min(size, n - i) for i in range(0, n, size)]
    whole = PointChunk.concat(parts, {"a": np.dtype(np.float64)})
    assert np.array_equal(whole.xyz, values[:, :3]) and np.array_equal(whole.attrs["a"], values[:, 3])


@pytest.mark.parametrize("body, message", [
    ("x y z\n1 2 3\n4 5 6\n7 oops 9\n1 2 3\n", "line 4: column 'y': 'oops' is not a valid float64"),
    ("1 2 3\n4 5 6 7\n", "line 2: expected 3 values, got 4"),
    ("a b c\n1 2 3\n", "x, y, z"),
    ("x x y z\n1 2 3 4\n", "unique"),
    ("# pcstream_dims a:uint8\nx y z\n1 2 3\n", "not in the file"),
    ("# pcstream_dims a:str\nx y z a\n1 2 3 4\n", "bad header"),
    ("# pcstream_origin 1 2\nx y z\n1 2 3\n", "three finite numbers"),
    ("# pcstream_dims a:uint8\nx y z a\n1 2 3 256\n", "line 3: column 'a': '256' is not a valid uint8"),
])
def test_bad_text_names_the_file_and_line(tmp_path, body, message):
    path = tmp_path / "bad.txt"
    path.write_text(body)
    with pytest.raises(FormatError, match=str(path)) as info:
        with open_reader(path) as reader:
            list(reader.chunks(2))
    assert message in str(info.value)


def test_unicode_names_round_trip(tmp_path):
    like = CloudHeader("las", 1, {"Intensität": np.dtype(np.uint16)})
    write(tmp_path / "u.csv", PointChunk(np.ones((1, 3)), {"Intensität": np.array([7], np.uint16)}), like)
    chunk, header = read(tmp_path / "u.csv")
    assert header.dims == like.dims and chunk.attrs["Intensität"].tolist() == [7]


def test_empty_and_header_only(tmp_path):
    path = tmp_path / "e.txt"
    path.touch()
    with pytest.raises(FormatError, match="empty"):
        open_reader(path)
    path.write_text("x y z i\n")
    with open_reader(path) as reader:
        assert reader.header.count == 0 and list(reader.chunks()) == []
    like = CloudHeader("las", 0, {"intensity": np.dtype(np.uint16)})
    assert write(tmp_path / "w.csv", [], like) == 0
    chunk, header = read(tmp_path / "w.csv")
    assert header.count == 0 and header.dims == like.dims and len(chunk) == 0


@pytest.mark.parametrize("scale, offset, decimals", [
    (0.01, 0.0, 2), (0.001, 500000.0, 3), (1.0, 0.0, 0), (0.025, 0.0, 3), (0.01, 0.005, 3), (0.5, 10.0, 1),
    (1e-7, 0.0, 7), (0.1, 0.0, 1),
])
def test_xyz_decimals(scale, offset, decimals):
    assert xyz_decimals(scale, offset) == decimals


def test_xyz_decimals_print_every_grid_value_exactly():
    rng = np.random.default_rng(2)
    for scale, offset in [(0.01, 0.0), (0.025, 100.0), (0.001, 123.456), (0.1, -7.5)]:
        d = xyz_decimals(scale, offset)
        k = rng.integers(-10**6, 10**6, 500)
        values = offset + k * scale
        back = np.array([float(f"{v:.{d}f}") for v in values])
        assert np.array_equal(np.round((back - offset) / scale), k)


def many_dtypes(n: int, seed: int = 1) -> PointChunk:
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3)) * 50
    xyz[3] = [np.nan, np.inf, -np.inf]
    return PointChunk(xyz, {
        "red": rng.integers(0, 256, n).astype(np.uint8), "intensity": rng.integers(0, 65536, n).astype(np.uint16),
        "label": rng.integers(-2**31, 2**31, n).astype(np.int32), "score": rng.random(n).astype(np.float32),
        "gps_time": rng.random(n) * 1e6, "synthetic": rng.random(n) > 0.5, "normal": rng.normal(size=(n, 3)),
        "big": rng.integers(0, 2**64, n, dtype=np.uint64), "half": rng.random(n).astype(np.float16)})


def header_for(chunk: PointChunk, **kw: object) -> CloudHeader:
    return CloudHeader("las", len(chunk), {k: np.dtype((v.dtype, v.shape[1:])) for k, v in chunk.attrs.items()},
                       **kw)  # type: ignore[arg-type]


@pytest.mark.parametrize("suffix", [".xyz", ".txt", ".csv"])
def test_round_trip_many_dtypes_exact(tmp_path, suffix):
    chunk = many_dtypes(60)
    wkt = 'GEOGCS["WGS 84",\n  AUTHORITY["EPSG","4326"]]'
    like = header_for(chunk, meta={"pcstream_las": "eJzLSM3JyQcABiwCFQ=="}, crs_wkt=wkt)
    path = tmp_path / f"rt{suffix}"
    assert write(path, [chunk.take(slice(0, 25)), chunk.take(slice(25, None))], like) == 60
    lines = path.read_text().splitlines()
    assert lines[0] == "# pcstream_las eJzLSM3JyQcABiwCFQ=="
    sep = "," if suffix == ".csv" else " "
    names = "x y z red intensity label score gps_time synthetic normal_0 normal_1 normal_2 big half"
    assert lines[3] == sep.join(names.split())
    assert lines[7].split(sep)[:3] == ["nan", "inf", "-inf"]
    back, header = read(path)
    assert header.count == 60 and header.crs_wkt == wkt and header.meta["pcstream_las"] == like.meta["pcstream_las"]
    assert header.dims == like.dims
    assert np.array_equal(back.xyz, chunk.xyz, equal_nan=True)
    for name, values in chunk.attrs.items():
        assert np.array_equal(back.attrs[name], values) and back.attrs[name].dtype == values.dtype, name


def test_scale_sets_decimals_and_offset_auto(tmp_path):
    rng = np.random.default_rng(4)
    scale, offset = np.array([0.01, 0.01, 0.001]), np.array([5e5, 5e6, 0.0])
    k = rng.integers(-50_000, 50_000, (30, 3))
    xyz = offset + k * scale
    like = CloudHeader("las", 30, {}, scale=scale, offset=offset)
    path = tmp_path / "s.txt"
    write(path, PointChunk(xyz), like)
    first = path.read_text().splitlines()[1].split()
    assert [len(v.split(".")[1]) for v in first] == [2, 2, 3]
    assert np.array_equal(np.round((read(path)[0].xyz - offset) / scale), k)
    write(path, PointChunk(xyz), like, WriteOptions(offset_auto=True))
    back, header = read(path)
    assert np.array_equal(header.meta["pcstream_origin"], xyz.min(axis=0))
    assert np.array_equal(np.round((back.xyz - offset) / scale), k)
    with pytest.raises(InputError, match="float32"):
        open_writer(tmp_path / "f.txt", like, WriteOptions(float32=True))


def test_writer_validation_and_atomicity(tmp_path):
    chunk = many_dtypes(5)
    path = tmp_path / "a.csv"
    with pytest.raises(ValueError, match="missing \\['big'\\]"):
        with open_writer(path, header_for(chunk)) as writer:
            writer.write(PointChunk(chunk.xyz, {k: v for k, v in chunk.attrs.items() if k != "big"}))
    with pytest.raises(ValueError, match="cannot store float64 as uint8"):
        with open_writer(path, header_for(chunk)) as writer:
            writer.write(PointChunk(chunk.xyz, {**chunk.attrs, "red": np.zeros(5)}))
    with pytest.raises(RuntimeError):
        with open_writer(path, header_for(chunk)) as writer:
            writer.write(chunk)
            raise RuntimeError("interrupted")
    with pytest.raises(InputError, match="column names"):
        open_writer(path, CloudHeader("x", 0, {"a,b": np.dtype("u1")}))
    assert list(tmp_path.iterdir()) == []
