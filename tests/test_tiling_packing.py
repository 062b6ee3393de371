"""The tile store keeps LAS sources' own point records (packed) and decodes them when a tile
is loaded: every tile loads exactly as from decoded columns, for every shared LAS/LAZ file and
for inputs whose offsets differ; sources that cannot share one record layout stay decoded."""
from __future__ import annotations

from pathlib import Path

import laspy
import numpy as np
import pytest
import zarr

from pcstream.io import open_reader
from pcstream.io.points import CloudHeader
from pcstream.tiling.grid import TileGrid
from pcstream.tiling.store import TileData, TileStore, create_store, las_packing, write_points

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
LARGE = {"las_with_several_extra_byte_bloc.laz", "lone-star.laz"}
LAS_FILES = sorted(p.name for p in DATA.joinpath("las").glob("*.la[sz]")) if DATA.exists() else []


def _headers(paths: list[Path]) -> list[CloudHeader]:
    headers = []
    for path in paths:
        with open_reader(path) as reader:
            headers.append(reader.header)
    return headers


def _grid(headers: list[CloudHeader], tiles: int) -> TileGrid:
    lo = np.min([h.bounds[0] for h in headers], axis=0)
    hi = np.max([h.bounds[1] for h in headers], axis=0)
    size = np.maximum((hi - lo) / [tiles, tiles, 1], 1e-3)
    return TileGrid(tuple(lo), tuple(size), (tiles, tiles, 1), tuple(size / 4))


def _store(path: Path, paths: list[Path], grid: TileGrid, packing: dict | None) -> TileStore:
    headers = _headers(paths)
    create_store(path, grid=grid, dims=headers[0].dims, attrs={"fingerprint": {}}, packing=packing)

    def sources():
        for number, src in enumerate(paths):
            with open_reader(src) as reader:
                yield number, reader.chunks(max(777, reader.header.count // 5), packed=packing is not None)  # several chunks

    write_points(path, sources(), slab_bytes=500_000)
    return TileStore.open(path)


def _assert_same(a: TileData, b: TileData) -> None:
    assert a.xyz.tobytes() == b.xyz.tobytes()
    assert list(a.attrs) == list(b.attrs)
    for name in a.attrs:
        assert a.attrs[name].dtype == b.attrs[name].dtype, name
        assert np.array_equal(a.attrs[name], b.attrs[name]), name
    assert (a.halo == b.halo).all() and (a.source == b.source).all() and (a.source_index == b.source_index).all()


@pytest.mark.parametrize("name", [n if n not in LARGE else pytest.param(n, marks=pytest.mark.slow) for n in LAS_FILES])
def test_packed_records_load_exactly_as_decoded_columns(tmp_path: Path, shared, name: str) -> None:
    src = shared("las", name)
    headers = _headers([src])
    packing = las_packing(headers, headers[0].dims)
    assert packing is not None and packing["record_size"] == headers[0].meta["point_record_length"]
    grid = _grid(headers, 3)
    packed = _store(tmp_path / "packed", [src], grid, packing)
    plain = _store(tmp_path / "plain", [src], grid, None)
    rows = packed.offsets[-1]
    assert rows == plain.offsets[-1] >= headers[0].count
    # a packed row is 11 bytes of bookkeeping (halo, source, index) and the LAS record as it was read
    width = {kind: zarr.open_array(str(tmp_path / kind / "points" / "records")).shape[1] for kind in ("packed", "plain")}
    assert width["packed"] == 11 + headers[0].meta["point_record_length"] < width["plain"]
    for tile in range(grid.count):
        _assert_same(packed.load(tile), plain.load(tile))


def _shifted_copy(src: Path, dst: Path, shift: tuple[float, float, float]) -> Path:
    """``src`` with its offset moved by ``shift`` (a whole number of scale steps) and the raw
    integers moved back: the same point format, other raw values."""
    las = laspy.read(src)
    steps = np.round(np.asarray(shift) / las.header.scales).astype(np.int64)
    las.header.offsets = las.header.offsets + steps * las.header.scales
    las.X, las.Y, las.Z = las.X - steps[0], las.Y - steps[1], las.Z - steps[2]
    las.write(dst)
    return dst


def test_sources_with_different_offsets_decode_each_with_its_own(tmp_path: Path, shared) -> None:
    src = shared("las", "simple.las")
    other = _shifted_copy(src, tmp_path / "shifted.las", (1000.0, -500.0, 20.0))
    paths = [src, other]
    headers = _headers(paths)
    assert not np.array_equal(headers[0].offset, headers[1].offset)
    packing = las_packing(headers, headers[0].dims)
    assert packing is not None and len(packing["sources"]) == 2
    one_tile = TileGrid(tuple(np.min([h.bounds[0] for h in headers], axis=0) - 1), (1e4, 1e4, 1e4), (1, 1, 1),
                        (0.0, 0.0, 0.0))
    packed = _store(tmp_path / "packed", paths, one_tile, packing).load(0)
    plain = _store(tmp_path / "plain", paths, one_tile, None).load(0)
    assert set(packed.source.tolist()) == {0, 1}  # one tile holding both inputs, interleaved by chunk
    _assert_same(packed, plain)


def test_sources_without_one_record_layout_are_stored_decoded(shared) -> None:
    pf3, pf7 = _headers([shared("las", "autzen_trim.laz"), shared("las", "autzen_trim_7.las")])
    assert las_packing([pf3, pf3], pf3.dims) is not None
    assert las_packing([pf3, pf7], pf3.dims) is None  # two point formats
    assert las_packing([pf3], {**pf3.dims, "extra": np.dtype("f4")}) is None  # not the dims the store holds
    ply = CloudHeader("ply", 10, {}, meta={})
    assert las_packing([ply], {}) is None
