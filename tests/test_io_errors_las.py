"""Bad LAS/LAZ input and bad writes: one clear FormatError / InputError naming the file, no
traceback from laspy or lazrs, no allocation beyond the file's size, no file left behind."""
from __future__ import annotations

import struct
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from pcstream.errors import FormatError, InputError
from pcstream.io import CloudHeader, PointChunk, WriteOptions, formats
from pcstream.io.las import Reader, Writer

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "las"


def damaged(shared: Callable[..., Path], tmp_path: Path, name: str, damage: Callable[[bytearray], None],
            suffix: str | None = None) -> Path:
    data = bytearray(shared("las", name).read_bytes())
    damage(data)
    path = tmp_path / f"damaged{suffix or Path(name).suffix}"
    path.write_bytes(bytes(data))
    return path


def read_all(path: Path, *, coordinates: bool = False, **options: object) -> int:
    with Reader(path, **options) as reader:
        return sum(len(c) for c in (reader.coordinates(20_000) if coordinates else reader.chunks(20_000)))


def test_wrong_magic_bytes(shared: Callable[..., Path], tmp_path: Path) -> None:
    path = damaged(shared, tmp_path, "simple.las", lambda b: b.__setitem__(slice(0, 4), b"LASX"))
    with pytest.raises(FormatError, match=r"damaged\.las: not a LAS/LAZ file.*LASX"):
        Reader(path)


def test_not_a_las_file_at_all(tmp_path: Path) -> None:
    path = tmp_path / "points.las"
    path.write_text("1 2 3\n4 5 6\n")
    with pytest.raises(FormatError, match=r"points\.las: not a LAS/LAZ file"):
        Reader(path)


def test_empty_file(tmp_path: Path) -> None:
    (tmp_path / "empty.laz").write_bytes(b"")
    with pytest.raises(FormatError, match=r"empty\.laz: the file is empty"):
        Reader(tmp_path / "empty.laz")


def test_header_cut_short(shared: Callable[..., Path], tmp_path: Path) -> None:
    path = damaged(shared, tmp_path, "simple.las", lambda b: b.__delitem__(slice(100, None)))
    with pytest.raises(FormatError, match=r"damaged\.las: only 100 bytes, too short for a LAS header"):
        Reader(path)


def test_truncated_las_is_refused_at_open(shared: Callable[..., Path], tmp_path: Path) -> None:
    path = damaged(shared, tmp_path, "simple.las", lambda b: b.__delitem__(slice(len(b) - 1000, None)))
    with pytest.raises(FormatError, match=r"damaged\.las: truncated: the header says 1065 points of 34 bytes, "
                                          r"the file holds 1035"):
        Reader(path)


@pytest.mark.parametrize(("name", "offset", "fmt"), [("simple.las", 107, "<I"), ("test1_4.las", 247, "<Q")])
def test_header_count_beyond_file_size_allocates_nothing(shared: Callable[..., Path], tmp_path: Path,
                                                         name: str, offset: int, fmt: str) -> None:
    huge = 2**32 - 1 if fmt == "<I" else 10**15
    path = damaged(shared, tmp_path, name, lambda b: struct.pack_into(fmt, b, offset, huge))
    tracemalloc.start()
    try:
        with pytest.raises(FormatError, match=rf"damaged\.las: truncated: the header says {huge} points"):
            Reader(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 10 * 2**20


def test_laz_count_beyond_data_fails_while_reading_in_bounded_memory(shared: Callable[..., Path],
                                                                     tmp_path: Path) -> None:
    path = damaged(shared, tmp_path, "autzen_trim.laz", lambda b: struct.pack_into("<I", b, 107, 4_000_000_000))
    tracemalloc.start()
    try:
        with pytest.raises(FormatError, match=r"damaged\.laz: corrupt or truncated point data after point 100000 "
                                              r"of 4000000000"):
            read_all(path)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 64 * 2**20


def flip(start: float, length: int) -> Callable[[bytearray], None]:
    def damage(b: bytearray) -> None:
        at = int(len(b) * start)
        b[at:at + length] = bytes(x ^ 0xFF for x in b[at:at + length])
    return damage


@pytest.mark.parametrize("damage", [flip(0.5, 64), flip(0.05, 64), lambda b: b.__delitem__(slice(len(b) // 2, None))],
                         ids=["flipped-middle", "flipped-first-chunk", "cut-in-half"])
@pytest.mark.parametrize("coordinates", [False, True], ids=["chunks", "coordinates"])
def test_corrupt_laz_raises_format_error(shared: Callable[..., Path], tmp_path: Path,
                                         damage: Callable[[bytearray], None], coordinates: bool) -> None:
    path = damaged(shared, tmp_path, "autzen_trim.laz", damage)
    with pytest.raises(FormatError, match=r"damaged\.laz: "):
        read_all(path, coordinates=coordinates)


@pytest.mark.parametrize("coordinates", [False, True], ids=["chunks", "coordinates"])
def test_zeroed_laz_chunk_decoding_to_garbage_is_caught_by_the_bounds(shared: Callable[..., Path],
                                                                       tmp_path: Path, coordinates: bool) -> None:
    path = damaged(shared, tmp_path, "autzen_trim.laz",
                   lambda b: b.__setitem__(slice(len(b) // 2, len(b) // 2 + 4096), bytes(4096)))
    with pytest.raises(FormatError, match=r"damaged\.laz: \d+ points after point \d+ decode outside the header bounds"):
        read_all(path, coordinates=coordinates)
    assert read_all(path, coordinates=coordinates, check_bounds=False) == 110_000


def test_a_layered_laz_whose_count_exceeds_its_data_fails_its_coordinates_pass(shared: Callable[..., Path],
                                                                             tmp_path: Path) -> None:
    path = damaged(shared, tmp_path, "las_with_several_extra_byte_bloc.laz",  # LAS 1.4: the 64-bit count
                   lambda b: struct.pack_into("<Q", b, 247, 800_000))
    with pytest.raises(FormatError, match=r"damaged\.laz: corrupt or truncated point data after point 680000 of 800000"):
        read_all(path, coordinates=True)


def test_stale_bounds_of_uncompressed_las_only_warn(shared: Callable[..., Path], tmp_path: Path,
                                                    caplog: pytest.LogCaptureFixture) -> None:
    path = damaged(shared, tmp_path, "simple.las", lambda b: struct.pack_into("<d", b, 179, 0.0))  # max x
    assert read_all(path) == 1065
    assert "outside the header bounds" in caplog.text


@pytest.mark.parametrize(("offset", "fmt", "value", "message"), [
    (375 + 20, "<H", 60_000, r"bad VLRs: VLR 0 \('LASF_Projection', 2112\) is longer than the bytes left for it"),
    (100, "<I", 60_000, r"bad VLRs: VLR 2 of 60000 starts past the bytes left for them"),
    (96, "<I", 10**9, r"bad LAS header: header size 375 and point data start 1000000000 do not fit a file of"),
    (104, "<B", 42, r"unsupported point format 42"),
    (105, "<H", 3, r"bad LAS header: Incoherent point size"),
], ids=["vlr-length", "vlr-count", "point-data-start", "point-format", "record-length"])
def test_inconsistent_header_fields(shared: Callable[..., Path], tmp_path: Path, offset: int, fmt: str, value: int,
                                    message: str) -> None:
    path = damaged(shared, tmp_path, "test1_4.las", lambda b: struct.pack_into(fmt, b, offset, value))
    with pytest.raises(FormatError, match=r"damaged\.las: " + message):
        Reader(path)


def test_evlr_running_past_the_end_of_the_file(shared: Callable[..., Path], tmp_path: Path) -> None:
    def damage(b: bytearray) -> None:
        start = struct.unpack_from("<Q", b, 235)[0]
        struct.pack_into("<Q", b, start + 20, 2**40)
    path = damaged(shared, tmp_path, "1_4_w_evlr.laz", damage)
    with pytest.raises(FormatError, match=r"damaged\.laz: EVLR 0 \('pylastest', 42\) runs past the end of the file"):
        Reader(path)


def test_unsupported_version(shared: Callable[..., Path], tmp_path: Path) -> None:
    path = damaged(shared, tmp_path, "simple.las", lambda b: b.__setitem__(24, 2))
    with pytest.raises(FormatError, match=r"damaged\.las: unsupported LAS version 2\.2"):
        Reader(path)


def test_chunk_size_must_be_positive(shared: Callable[..., Path]) -> None:
    with Reader(shared("las", "simple.las")) as reader, pytest.raises(ValueError, match="n: expected a positive"):
        next(reader.chunks(0))


# ---------- writing ----------

def cloud(xyz: np.ndarray) -> tuple[PointChunk, CloudHeader]:
    intensity = np.arange(len(xyz), dtype=np.uint16)
    like = CloudHeader(format="npy", count=len(xyz), dims={"intensity": intensity.dtype})
    return PointChunk(xyz, {"intensity": intensity}), like


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_coordinates_are_refused_with_their_count(bad: float, tmp_path: Path) -> None:
    xyz = np.arange(30.0).reshape(10, 3)
    xyz[[2, 5, 7], [0, 1, 2]] = bad
    chunk, like = cloud(xyz)
    with pytest.raises(InputError, match=r"o\.las: 3 of 10 points in this chunk have NaN or infinite"):
        formats.write(tmp_path / "o.las", chunk, like)
    assert list(tmp_path.iterdir()) == []


def test_non_finite_coordinates_are_dropped_on_request(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    xyz = np.arange(30.0).reshape(10, 3)
    xyz[[2, 5], 0] = np.nan
    chunk, like = cloud(xyz)
    with Writer(tmp_path / "o.laz", like, WriteOptions(drop_invalid=True)) as writer:
        writer.write(chunk)
        writer.write(PointChunk(np.full((4, 3), np.nan), {"intensity": np.zeros(4, np.uint16)}))
    assert writer.dropped_invalid == 6 and writer.count == 8
    assert "dropped 6 points" in caplog.text
    with Reader(tmp_path / "o.laz") as reader:
        back = next(reader.chunks())
    keep = np.isfinite(xyz).all(axis=1)
    assert np.allclose(back.xyz, xyz[keep], rtol=0, atol=0.5e-4)
    assert np.array_equal(back.attrs["intensity"], chunk.attrs["intensity"][keep])


def test_int32_overflow_names_the_axis(tmp_path: Path) -> None:
    _, like = cloud(np.zeros((0, 3)))
    with pytest.raises(InputError, match=r"p\.las: y coordinates overflow the LAS int32 range at scale 0\.0001"):
        with Writer(tmp_path / "p.las", like) as writer:
            writer.write(cloud(np.array([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]]))[0])  # fixes scale 1e-4, offset 0
            writer.write(cloud(np.array([[0.0, 3e5, 0.0]]))[0])
    assert list(tmp_path.iterdir()) == []


def test_failed_write_leaves_neither_target_nor_temporary(tmp_path: Path) -> None:
    chunk, like = cloud(np.arange(30.0).reshape(10, 3))
    with pytest.raises(RuntimeError, match="stop"):
        with Writer(tmp_path / "o.laz", like) as writer:
            writer.write(chunk)
            assert writer.tmp_path.exists()
            raise RuntimeError("stop")
    assert list(tmp_path.iterdir()) == []


def test_chunk_attributes_must_match_the_header(tmp_path: Path) -> None:
    chunk, like = cloud(np.zeros((2, 3)))
    with pytest.raises(InputError, match=r"missing \['intensity'\], extra \['red'\]"):
        formats.write(tmp_path / "o.las", PointChunk(chunk.xyz, {"red": np.zeros(2, np.uint8)}), like)
    assert list(tmp_path.iterdir()) == []


def test_corrupt_carried_header_is_an_input_error(tmp_path: Path) -> None:
    like = CloudHeader(format="ply", count=0, meta={"pcstream_las": "pcslas1:AAAA"}, source=Path("cloud.ply"))
    with pytest.raises(InputError, match=r"o\.las: the LAS header carried from cloud\.ply: pcstream_las"):
        Writer(tmp_path / "o.las", like)


def test_unknown_las_version_is_refused(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="las_version must be one of"):
        Writer(tmp_path / "o.las", CloudHeader(format="npy", count=0), WriteOptions(las_version="2.0"))
