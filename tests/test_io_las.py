"""LAS/LAZ reader and writer: exact round trips on the shared real files, header carry-over,
non-LAS sources, the quantisation choice (with a naive twin)."""
from __future__ import annotations

import logging
import shutil
import struct
import tempfile
from pathlib import Path
from unittest import mock

import laspy
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcstream.errors import InputError
from pcstream.io import CloudHeader, PointChunk, WriteOptions, formats
from pcstream.io.las import Reader, Writer, decode_las_meta, encode_las_meta
from pcstream.io.las_meta import HeaderFixes, choose_quantisation, fix_header
from pcstream.io.las_points import raw_xyz
from pcstream.testing import las_records

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "las"
FILES = sorted(p.name for p in DATA.glob("*.la[sz]")) if DATA.is_dir() else []
LARGEST = "las_with_several_extra_byte_bloc.laz"
SMALLER = [f for f in FILES if f != LARGEST]
needs_data = pytest.mark.skipif(not FILES, reason=f"shared test data missing: {DATA}")


def copy_through(src: Path, dst: Path, *, n: int = 4999, options: WriteOptions = WriteOptions()) -> int:
    with Reader(src) as reader:
        return formats.write(dst, reader.chunks(n), reader.header, options)


@needs_data
@pytest.mark.parametrize("name", SMALLER)
def test_chunked_reading_equals_whole_file(name: str) -> None:
    with Reader(DATA / name) as reader:
        whole = list(reader.chunks(10**8))
        parts = list(reader.chunks(4999))
        n = reader.count
    assert [len(p) for p in parts] == [4999] * (n // 4999) + ([n % 4999] if n % 4999 else [])
    joined, single = PointChunk.concat(parts), PointChunk.concat(whole)
    assert np.array_equal(joined.xyz, single.xyz)
    assert joined.attrs.keys() == single.attrs.keys()
    for key in single.attrs:
        assert np.array_equal(joined.attrs[key], single.attrs[key]), key


@needs_data
@pytest.mark.parametrize("name", FILES)
def test_coordinates_equal_the_chunks_xyz(name: str) -> None:
    with Reader(DATA / name) as reader:
        xyz = [chunk.xyz for chunk in reader.chunks(4999)]
        coordinates = list(reader.coordinates(4999))
    assert [len(c) for c in coordinates] == [len(c) for c in xyz]
    assert all(np.array_equal(a, b) for a, b in zip(coordinates, xyz))


@needs_data
def test_coordinates_of_a_layered_laz_leave_the_other_layers_compressed() -> None:
    with Reader(DATA / LARGEST) as reader:  # point format 8
        assert reader.header.meta["point_format"] == 8
        full = next(reader._records(100_000))
        selected = next(reader._records(100_000, coordinates_only=True))
    assert all(np.array_equal(full[axis], selected[axis]) for axis in "XYZ")
    assert not np.array_equal(full["intensity"], selected["intensity"])
    assert not np.array_equal(full["gps_time"], selected["gps_time"])


@needs_data
@pytest.mark.parametrize("n", [4999, 50_000, 77_777])
def test_chunks_across_laz_chunks_match_laspy(n: int) -> None:
    path = DATA / "autzen_trim.laz"
    las = laspy.read(path)
    with Reader(path) as reader:
        cloud = PointChunk.concat(reader.chunks(n))
    assert len(cloud) == 110_000
    assert np.array_equal(cloud.xyz, np.column_stack([las.x, las.y, las.z]))
    for dim in las.point_format.dimension_names:
        if dim not in "XYZ":
            assert np.array_equal(cloud.attrs[dim], np.asarray(las[dim])), dim


@needs_data
def test_autzen_laz_and_las_hold_the_same_points() -> None:
    clouds = []
    for name in ("autzen_trim.laz", "autzen_trim_7.las"):
        with Reader(DATA / name) as reader:
            clouds.append(PointChunk.concat(reader.chunks(40_000)))
    a, b = clouds
    assert np.array_equal(a.xyz, b.xyz)
    for dim in ("intensity", "red", "green", "blue"):
        assert np.array_equal(a.attrs[dim], b.attrs[dim]), dim


@needs_data
@pytest.mark.parametrize("name", SMALLER)
def test_header_describes_the_file(name: str) -> None:
    las = laspy.read(DATA / name)
    with Reader(DATA / name) as reader:
        h = reader.header
        chunk = next(reader.chunks(10), PointChunk.empty(h.dims))
    assert h.count == las.header.point_count and h.format == ("laz" if name.endswith(".laz") else "las")
    assert np.array_equal(h.bounds[0], las.header.mins) and np.array_equal(h.bounds[1], las.header.maxs)
    assert np.array_equal(h.scale, las.header.scales) and np.array_equal(h.offset, las.header.offsets)
    assert {k: v for k, v in h.dims.items()} == {k: np.dtype((v.dtype, v.shape[1:])) if v.ndim > 1 else v.dtype
                                                for k, v in chunk.attrs.items()}
    assert set(h.dims) == set(las.point_format.dimension_names) - {"X", "Y", "Z"}
    assert h.meta["version"] == str(las.header.version) and h.meta["point_format"] == las.header.point_format.id
    assert decode_las_meta(h.meta["pcstream_las"]).head == (DATA / name).read_bytes()[:las.header.offset_to_point_data]


@needs_data
@pytest.mark.parametrize(("name", "epsg"), [("las_with_several_extra_byte_bloc.laz", 2154), ("fullwave.laz", 32723),
                                            ("file_with_both_wkt_and_geotiff_vlrs.las", 6880), ("epsg_4326.las", 4326)])
def test_crs_is_reported(name: str, epsg: int) -> None:
    with Reader(DATA / name) as reader:
        assert reader.header.meta["epsg"] == epsg
        assert reader.header.crs_wkt and reader.header.meta["crs_name"]


@needs_data
def test_a_files_crs_records_are_parsed_once_however_often_it_is_opened(monkeypatch: pytest.MonkeyPatch) -> None:
    from pcstream.io import las

    monkeypatch.setattr(las, "_CRS_WKT", {})
    calls = []
    parse = laspy.LasHeader.parse_crs
    monkeypatch.setattr(laspy.LasHeader, "parse_crs", lambda self, *a, **k: calls.append(1) or parse(self, *a, **k))
    wkts = []
    for name in ("fullwave.laz", "fullwave.laz", "epsg_4326.las", "fullwave.laz"):
        with Reader(DATA / name) as reader:
            wkts.append(reader.header.crs_wkt)
    assert len(calls) == 2  # one parse per distinct set of CRS records
    assert wkts[0] == wkts[1] == wkts[3] != wkts[2] and "4326" in wkts[2]


@needs_data
def test_unparsable_crs_reads_without_crs_and_warns(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="pcstream"):
        with Reader(DATA / "warsaw_small.las") as reader:
            assert reader.header.crs_wkt is None and reader.count == 3000
    assert "warsaw_small.las" in caplog.text and "CRS" in caplog.text


@needs_data
def test_geographic_crs_with_metre_coordinates_warns(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="pcstream"):
        Reader(DATA / "lone-star.laz").close()
    assert "geographic" in caplog.text


@needs_data
def test_second_extra_bytes_vlr_names_its_bytes() -> None:
    with Reader(DATA / LARGEST) as reader:
        assert reader.header.meta["extra_dims"] == ["Deviation", "confidence"]
        assert reader.header.dims["confidence"] == np.uint8


@needs_data
def test_copc_is_read_as_laz_and_written_without_copc_records(tmp_path: Path) -> None:
    copy_through(DATA / "simple.copc.laz", tmp_path / "out.laz")
    with Reader(tmp_path / "out.laz") as reader:
        assert not reader.header.meta["copc"] and reader.count == 1065
    vlrs, evlrs = las_records(tmp_path / "out.laz")
    assert not {(u, r) for u, r, _ in vlrs + evlrs} & {("copc", 1), ("copc", 1000)}


@needs_data
def test_header_carried_through_another_format_restores_the_file(tmp_path: Path) -> None:
    """LAS → (a float format that keeps only the pcstream_las string) → LAS."""
    src = DATA / "autzen_trim_7.las"
    with Reader(src) as reader:
        cloud = PointChunk.concat(reader.chunks())
        like = CloudHeader(format="ply", count=reader.count, dims=dict(reader.header.dims),
                           meta={"pcstream_las": reader.header.meta["pcstream_las"]})
    formats.write(tmp_path / "out.las", cloud, like)
    assert (tmp_path / "out.las").read_bytes() == src.read_bytes()


@needs_data
@pytest.mark.parametrize("name", FILES)
@pytest.mark.parametrize(("suffix", "version"), [(".las", None), (".laz", None), (".laz", "1.4")])
def test_conversion_passing_records_through_writes_the_bytes_of_decoding_them(tmp_path: Path, name: str,
                                                                               suffix: str, version: str | None) -> None:
    from pcstream.convert import convert

    options = WriteOptions(las_version=version)
    with Reader(DATA / name) as reader, Writer(tmp_path / f"probe{suffix}", reader.header, options) as writer:
        assert writer.takes_records(reader.header)
    convert(DATA / name, tmp_path / f"through{suffix}", chunk_size=4999, options=options)
    with mock.patch.object(Writer, "takes_records", return_value=False) as refused:
        convert(DATA / name, tmp_path / f"decoded{suffix}", chunk_size=4999, options=options)
    assert refused.called
    assert (tmp_path / f"through{suffix}").read_bytes() == (tmp_path / f"decoded{suffix}").read_bytes()


@needs_data
def test_records_of_another_layout_or_source_are_not_taken(tmp_path: Path) -> None:
    with Reader(DATA / "extrabytes.las") as reader:
        header, records = reader.header, next(reader.chunks(100, packed=True)).packed
    wider = CloudHeader(format="ply", count=0, dims={**header.dims, "score": np.dtype(np.float32)},
                        meta={"pcstream_las": header.meta["pcstream_las"]})
    with Writer(tmp_path / "wider.las", wider) as writer:
        assert not writer.takes_records(header)
        with pytest.raises(ValueError, match="records of another layout"):
            writer.write_records(records)
    moved = CloudHeader(format="las", count=0, dims=header.dims, meta=header.meta, scale=header.scale,
                        offset=header.offset + 1.0)
    with Writer(tmp_path / "moved.las", header) as writer:
        assert not writer.takes_records(moved)  # another offset: the same raw integers are other points
    with Writer(tmp_path / "plain.las", CloudHeader(format="ply", count=0, dims=header.dims)) as writer:
        assert not writer.takes_records(CloudHeader(format="ply", count=0, dims=header.dims))


@needs_data
def test_new_attribute_on_a_las_template_becomes_an_extra_dimension(tmp_path: Path) -> None:
    src = DATA / "extrabytes.las"
    with Reader(src) as reader:
        cloud = PointChunk.concat(reader.chunks())
        like = CloudHeader(format="ply", count=reader.count, dims={**reader.header.dims, "score": np.dtype(np.float32)},
                           meta={"pcstream_las": reader.header.meta["pcstream_las"]})
    cloud.attrs["score"] = np.linspace(0, 1, len(cloud), dtype=np.float32)
    formats.write(tmp_path / "out.laz", cloud, like)
    with Reader(tmp_path / "out.laz") as reader:
        back = PointChunk.concat(reader.chunks())
        assert reader.header.meta["extra_dims"] == ["Colors", "Reserved", "Flags", "Intensity", "Time", "score"]
    assert np.array_equal(back.xyz, cloud.xyz)
    for name, values in cloud.attrs.items():
        assert np.array_equal(back.attrs[name], values), name


@needs_data
def test_upgrade_to_1_4_keeps_points_and_legacy_counts(tmp_path: Path) -> None:
    copy_through(DATA / "simple.las", tmp_path / "up.las", options=WriteOptions(las_version="1.4"))
    a, b = laspy.read(DATA / "simple.las"), laspy.read(tmp_path / "up.las")
    assert str(b.header.version) == "1.4" and b.header.point_format.id == 3
    assert all(np.array_equal(np.asarray(a[d]), np.asarray(b[d])) for d in a.point_format.dimension_names)
    assert struct.unpack_from("<I", (tmp_path / "up.las").read_bytes(), 107)[0] == 1065


@needs_data
def test_downgrade_is_refused(tmp_path: Path) -> None:
    with Reader(DATA / "test1_4.las") as reader, pytest.raises(InputError, match="only upgrades"):
        Writer(tmp_path / "x.las", reader.header, WriteOptions(las_version="1.2"))


def test_las_1_0_round_trips_byte_for_byte(tmp_path: Path) -> None:
    las = laspy.create(point_format=1, file_version="1.1")
    las.x, las.y, las.z = np.arange(10.0), np.arange(10.0) * 2, np.arange(10.0) * 3
    las.intensity = np.arange(10)
    las.write(tmp_path / "v11.las")
    data = bytearray((tmp_path / "v11.las").read_bytes())
    data[25] = 0
    (tmp_path / "v10.las").write_bytes(bytes(data))
    copy_through(tmp_path / "v10.las", tmp_path / "out.las")
    assert (tmp_path / "out.las").read_bytes() == bytes(data)


@needs_data
def test_waveform_packets_file_is_copied_or_missing_is_warned(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    shutil.copyfile(DATA / "fullwave.laz", tmp_path / "fw.laz")
    with caplog.at_level(logging.WARNING, logger="pcstream"):
        copy_through(tmp_path / "fw.laz", tmp_path / "a.las")
    assert ".wdp" in caplog.text and not (tmp_path / "a.wdp").exists()
    (tmp_path / "fw.wdp").write_bytes(b"waveform packets")
    copy_through(tmp_path / "fw.laz", tmp_path / "b.las")
    assert (tmp_path / "b.wdp").read_bytes() == b"waveform packets"


@needs_data
@pytest.mark.parametrize("name", ["1_4_w_evlr.laz", "simple.las"])
@pytest.mark.parametrize("suffix", [".las", ".laz"])
def test_empty_cloud_with_a_las_template(name: str, suffix: str, tmp_path: Path) -> None:
    with Reader(DATA / name) as reader:
        formats.write(tmp_path / f"e{suffix}", [], reader.header)
    with Reader(tmp_path / f"e{suffix}") as reader:
        assert reader.count == 0 and list(reader.chunks()) == []
        assert reader.header.meta["point_format"] == laspy.read(DATA / name).header.point_format.id
    assert laspy.read(tmp_path / f"e{suffix}").header.point_count == 0


def test_empty_cloud_from_a_non_las_source(tmp_path: Path) -> None:
    formats.write(tmp_path / "e.laz", [], CloudHeader(format="ply", count=0, dims={"red": np.dtype(np.uint8)}))
    with Reader(tmp_path / "e.laz") as reader:
        assert reader.count == 0 and list(reader.chunks()) == [] and "red" in reader.header.dims


# ---------- non-LAS sources ----------

def synthetic(n: int = 5000, seed: int = 0) -> tuple[PointChunk, CloudHeader]:
    rng = np.random.default_rng(seed)
    xyz = (rng.random((n, 3)) * [900.0, 700.0, 60.0] + [512_000.0, 5_403_000.0, 180.0]).astype(np.float32)
    attrs = {"red": rng.integers(0, 256, n).astype(np.uint8), "green": rng.integers(0, 256, n).astype(np.uint8),
             "blue": rng.integers(0, 256, n).astype(np.uint8), "classification": rng.integers(0, 20, n).astype(np.uint8),
             "nx": rng.normal(size=n), "normal": rng.normal(size=(n, 3)).astype(np.float32),
             "features": rng.integers(0, 256, (n, 5)).astype(np.uint8), "keep": rng.random(n) > 0.5}
    dims = {k: np.dtype((v.dtype, v.shape[1:])) if v.ndim > 1 else v.dtype for k, v in attrs.items()}
    lo, hi = xyz.astype(np.float64).min(axis=0), xyz.astype(np.float64).max(axis=0)
    return PointChunk(xyz.astype(np.float64), attrs), CloudHeader(format="ply", count=n, dims=dims, bounds=(lo, hi),
                                                                   xyz_dtype=np.dtype(np.float32))


def test_float32_source_keeps_its_precision(tmp_path: Path) -> None:
    chunk, like = synthetic()
    with Writer(tmp_path / "o.las", like) as writer:
        writer.write(chunk)
    spacing = np.spacing(np.maximum(np.abs(like.bounds[0]), np.abs(like.bounds[1])).astype(np.float32))
    assert (writer.chosen_scale <= spacing).all() and np.array_equal(writer.chosen_offset, like.bounds[0])
    assert np.allclose(np.log10(writer.chosen_scale), np.round(np.log10(writer.chosen_scale)))
    with Reader(tmp_path / "o.las") as reader:
        back = PointChunk.concat(reader.chunks(1234))
        assert np.array_equal(reader.header.scale, writer.chosen_scale)
        assert reader.header.meta["point_format"] == 7 and reader.header.meta["version"] == "1.4"
    assert (np.abs(back.xyz - chunk.xyz) <= writer.chosen_scale / 2 * (1 + 1e-9)).all()


def test_non_las_attributes_map_to_standard_and_extra_dims(tmp_path: Path) -> None:
    chunk, like = synthetic()
    formats.write(tmp_path / "o.laz", chunk, like)
    with Reader(tmp_path / "o.laz") as reader:
        back = PointChunk.concat(reader.chunks())
        assert set(reader.header.meta["extra_dims"]) == {"nx", "normal", "features", "keep"}
    for colour in ("red", "green", "blue"):
        assert back.attrs[colour].dtype == np.uint16
        assert np.array_equal(back.attrs[colour], chunk.attrs[colour].astype(np.uint16) * 257)
    for name in ("classification", "nx", "normal", "features"):
        assert np.array_equal(back.attrs[name], chunk.attrs[name]) and back.attrs[name].dtype == chunk.attrs[name].dtype
    assert np.array_equal(back.attrs["keep"], chunk.attrs["keep"].astype(np.uint8))


def test_crs_wkt_of_a_non_las_source_is_written(tmp_path: Path) -> None:
    import pyproj

    chunk, like = synthetic(100)
    like.crs_wkt = pyproj.CRS.from_epsg(32633).to_wkt()
    formats.write(tmp_path / "o.las", chunk, like)
    with Reader(tmp_path / "o.las") as reader:
        assert reader.header.meta["epsg"] == 32633
        assert reader.header.meta["global_encoding"] & 16


def test_offset_from_the_first_chunk_when_bounds_are_unknown(tmp_path: Path) -> None:
    xyz = np.array([[10.123456, -3.5, 7.0], [11.0, 2.0, 8.0]])
    like = CloudHeader(format="npy", count=2)
    with Writer(tmp_path / "o.las", like) as writer:
        writer.write(PointChunk(xyz))
    assert np.array_equal(writer.chosen_scale, [1e-4] * 3)
    assert np.allclose(writer.chosen_offset, [10.1234, -3.5, 7.0], rtol=0, atol=1e-12)
    with Reader(tmp_path / "o.las") as reader:
        assert np.allclose(next(reader.chunks()).xyz, xyz, rtol=0, atol=0.5e-4)


def test_source_scale_and_offset_are_kept_without_a_las_header(tmp_path: Path) -> None:
    xyz = np.array([[100.25, 200.5, 0.75], [101.0, 201.0, 1.0]])
    like = CloudHeader(format="parquet", count=2, bounds=(xyz.min(axis=0), xyz.max(axis=0)),
                       scale=np.full(3, 0.25), offset=np.array([100.0, 200.0, 0.0]))
    with Writer(tmp_path / "o.las", like) as writer:
        writer.write(PointChunk(xyz))
    assert np.array_equal(writer.chosen_scale, like.scale) and np.array_equal(writer.chosen_offset, like.offset)
    assert np.array_equal(laspy.read(tmp_path / "o.las").X, [1, 4])


def test_float32_source_stored_relative_to_an_origin_gets_a_finer_scale() -> None:
    lo, hi = np.array([512_000.0, 5_403_000.0, 180.0]), np.array([513_000.0, 5_404_000.0, 240.0])
    absolute = choose_quantisation(lo, hi, xyz_dtype=np.dtype(np.float32))
    shifted = choose_quantisation(lo, hi, xyz_dtype=np.dtype(np.float32), origin=lo)
    assert absolute.scale.tolist() == [0.01, 0.1, 1e-5]
    assert shifted.scale.tolist() == [1e-5, 1e-5, 1e-6]


def test_intensity_is_rounded_and_clipped(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    intensity = np.array([-5.0, 0.4, 1000.6, 70000.0])
    like = CloudHeader(format="pcd", count=4, dims={"intensity": intensity.dtype})
    with caplog.at_level(logging.WARNING, logger="pcstream"):
        formats.write(tmp_path / "o.las", PointChunk(np.zeros((4, 3)), {"intensity": intensity}), like)
    assert "clipped" in caplog.text
    with Reader(tmp_path / "o.las") as reader:
        assert next(reader.chunks()).attrs["intensity"].tolist() == [0, 0, 1001, 65535]


@pytest.mark.parametrize(("name", "values"), [("classification", [300]), ("return_number", [16]), ("user_data", [-1])])
def test_standard_dimension_range_is_checked(name: str, values: list[int], tmp_path: Path) -> None:
    arr = np.array(values, dtype=np.int64)
    like = CloudHeader(format="csv", count=1, dims={name: arr.dtype})
    with pytest.raises(InputError, match=name):
        formats.write(tmp_path / "o.las", PointChunk(np.zeros((1, 3)), {name: arr}), like)
    assert list(tmp_path.iterdir()) == []


def test_scaled_extra_bytes_are_read_scaled_and_written_back_raw(tmp_path: Path) -> None:
    header = laspy.LasHeader(point_format=6, version="1.4")
    header.add_extra_dims([laspy.ExtraBytesParams("amplitude", "i2", scales=[0.01], offsets=[10.0])])
    las = laspy.LasData(header)
    las.x, las.y, las.z = np.arange(5.0), np.arange(5.0), np.arange(5.0)
    las.amplitude = np.array([9.5, 10.0, 10.25, 11.0, -300.0])
    las.write(tmp_path / "s.las")
    with Reader(tmp_path / "s.las") as reader:
        assert reader.header.dims["amplitude"] == np.float64
        assert np.allclose(next(reader.chunks()).attrs["amplitude"], [9.5, 10.0, 10.25, 11.0, -300.0], atol=1e-9)
    copy_through(tmp_path / "s.las", tmp_path / "o.laz")
    assert np.array_equal(laspy.read(tmp_path / "o.laz").points.array["amplitude"], las.points.array["amplitude"])


def test_attribute_las_cannot_hold_is_refused(tmp_path: Path) -> None:
    like = CloudHeader(format="npy", count=1, dims={"wide": np.dtype(("f8", (4,)))})
    with pytest.raises(InputError, match="wide"):
        Writer(tmp_path / "o.las", like)


# ---------- the quantisation choice, against a naive twin ----------

def naive_quantisation(lo: list[float], hi: list[float], xyz_dtype: type) -> tuple[list[float], list[float]]:
    """Per axis, by plain search: the largest power of ten ≤ the needed resolution, widened to fit int32."""
    scales = []
    for low, high in zip(lo, hi):
        if xyz_dtype is np.float32:
            needed = float(np.spacing(np.float32(max(abs(low), abs(high)))))
        else:
            needed = 1e-4
        exponent = 12
        while 10.0 ** exponent > needed * (1 + 1e-9) and exponent > -12:
            exponent -= 1
        while (high - low) / 10.0 ** exponent > 2**31 - 1:
            exponent += 1
        scales.append(10.0 ** exponent)
    return scales, list(lo)


coordinate = st.floats(-1e7, 1e7, allow_nan=False, width=32)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(coordinate, coordinate), min_size=3, max_size=3), st.sampled_from([np.float32, np.float64]))
def test_quantisation_matches_naive_twin_and_fits_int32(pairs: list[tuple[float, float]], dtype: type) -> None:
    lo = np.array([min(p) for p in pairs])
    hi = np.array([max(p) for p in pairs])
    q = choose_quantisation(lo, hi, xyz_dtype=np.dtype(dtype))
    scales, offsets = naive_quantisation(list(lo), list(hi), dtype)
    assert np.allclose(q.scale, scales, rtol=1e-12) and np.array_equal(q.offset, offsets)
    assert ((hi - q.offset) / q.scale <= 2**31 - 1).all()


@settings(max_examples=100, deadline=None)
@given(st.lists(st.floats(-1e5, 1e5, width=32), min_size=1, max_size=40))
def test_quantise_matches_a_plain_loop(values: list[float]) -> None:
    xyz = np.array([[v, -v, v / 3] for v in values])
    like = CloudHeader(format="npy", count=len(values), bounds=(xyz.min(axis=0), xyz.max(axis=0)))
    records = np.zeros(len(values), np.dtype("V20"))
    with tempfile.TemporaryDirectory() as folder, mock.patch("pcstream.io.las.DECODE_BLOCK", 7):
        writer = Writer(Path(folder) / "never-written.las", like)
        writer._quantise_into(xyz, raw_xyz(records))  # blocks of 7 rows: most lists span several
        writer.abort()
    raw = raw_xyz(records)
    for i, point in enumerate(xyz):
        for axis in range(3):
            assert raw[i, axis] == round((point[axis] - writer.chosen_offset[axis]) / writer.chosen_scale[axis])


# ---------- the header string and header fixes ----------

@needs_data
def test_las_meta_string_round_trips_and_is_one_ascii_word() -> None:
    with Reader(DATA / "1_4_w_evlr.laz") as reader:
        text = reader.header.meta["pcstream_las"]
    assert text.isascii() and not any(c.isspace() for c in text)
    template = decode_las_meta(text)
    assert encode_las_meta(template) == text
    assert template.head == (DATA / "1_4_w_evlr.laz").read_bytes()[:len(template.head)]


@pytest.mark.parametrize("text", ["", "pcslas1:", "pcslas1:!!!", "pcslas1:" + "A" * 40, "nope"])
def test_bad_las_meta_string_is_refused(text: str) -> None:
    with pytest.raises(ValueError, match="pcstream_las|LAS header"):
        decode_las_meta(text)


def test_fix_header_patches_only_what_it_is_asked() -> None:
    block = bytearray(235)
    block[24:26] = b"\x01\x04"
    struct.pack_into("<HH", block, 90, 40, 2020)
    fixed = fix_header(bytes(block), HeaderFixes(legacy_counts=True, blank_date=True), point_count=7,
                       by_return=[4, 3, 0, 0, 0, 0], evlr_offsets=[])
    assert struct.unpack_from("<6I", fixed, 107) == (7, 4, 3, 0, 0, 0)
    assert struct.unpack_from("<HH", fixed, 90) == (0, 0)
    untouched = [i for i in range(235) if fixed[i] != block[i] and not (107 <= i < 131 or 90 <= i < 94)]
    assert untouched == []
    too_many = fix_header(bytes(block), HeaderFixes(legacy_counts=True), point_count=2**32, by_return=[2**32],
                          evlr_offsets=[])
    assert struct.unpack_from("<6I", too_many, 107) == (0,) * 6 and len(too_many) == 235
