"""Tile store: every point once in its core tile, halo copies where the grid says, results."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from pcstream.io.points import PointChunk
from pcstream.tiling.grid import TileGrid
from pcstream.tiling.store import (TileStore, create_store, prefetched, read_marker, read_result, write_points,
                                   write_result)

DIMS = {"intensity": np.dtype("u2"), "classification": np.dtype("u1"), "normal": np.dtype(("f8", (3,)))}


def _cloud(n: int, seed: int) -> PointChunk:
    rng = np.random.default_rng(seed)
    xyz = np.round(rng.uniform(0, 40, (n, 3)), 1)
    xyz[:5] = [40.0, 40.0, 40.0]  # the max corner, duplicated
    return PointChunk(xyz, {"intensity": rng.integers(0, 65535, n).astype("u2"),
                            "classification": rng.integers(0, 20, n).astype("u1"),
                            "normal": rng.normal(size=(n, 3))})


def _chunks(cloud: PointChunk, size: int) -> list[PointChunk]:
    return [cloud.take(slice(i, i + size)) for i in range(0, len(cloud), size)]


GRID = TileGrid((0.0, 0.0, 0.0), (10.0, 10.0, 40.0), (4, 4, 1), (2.0, 2.0, 2.0))


def _build(path: Path, sources: list[PointChunk], slab_bytes: int = 2**20, chunk: int = 97) -> np.ndarray:
    create_store(path, grid=GRID, dims=DIMS, attrs={"fingerprint": {}})
    return write_points(path, [(i, iter(_chunks(c, chunk))) for i, c in enumerate(sources)], slab_bytes=slab_bytes)


def _expected_rows(sources: list[PointChunk]) -> list[tuple[int, bool, int, int]]:
    """(tile, halo, source, index) of every row, by a plain sort of all memberships."""
    rows = []
    for s, cloud in enumerate(sources):
        owner = GRID.owner(cloud.xyz)
        copies = GRID.halo_copies(cloud.xyz)
        rows += [(int(t), False, s, i) for i, t in enumerate(owner)]
        rows += [(int(t), True, s, int(i)) for i, t in zip(copies.point, copies.tile)]
    # stable by tile; within a tile, records come in reading order: per chunk, owners before copies
    return sorted(rows, key=lambda r: (r[0], r[2], r[3] // 97, r[1], r[3]))


# slabs of 3 and 11 rows (runs cross slab ends) and one larger than the store
@pytest.mark.parametrize("slab_bytes", [200, 700, 2**20])
def test_store_holds_each_point_once_in_core_and_copies_in_halos(tmp_path: Path, slab_bytes: int) -> None:
    sources = [_cloud(700, 1), _cloud(300, 2)]
    owned = _build(tmp_path / "s", sources, slab_bytes)
    store = TileStore.open(tmp_path / "s")
    assert owned.sum() == 1000 and store.attrs["tiled"]
    got = []
    for tile in range(GRID.count):
        data = store.load(tile)
        got += [(tile, bool(h), int(s), int(i)) for h, s, i in zip(data.halo, data.source, data.source_index)]
        for row in range(len(data.xyz)):
            cloud = sources[data.source[row]]
            assert np.array_equal(data.xyz[row], cloud.xyz[data.source_index[row]])
            for name in DIMS:
                assert np.array_equal(data.attrs[name][row], cloud.attrs[name][data.source_index[row]])
    assert got == _expected_rows(sources)
    assert not (tmp_path / "s" / "spill.bin").exists()


def test_owned_counts_match_the_grid(tmp_path: Path) -> None:
    cloud = _cloud(500, 3)
    owned = _build(tmp_path / "s", [cloud])
    assert owned.tolist() == np.bincount(GRID.owner(cloud.xyz), minlength=GRID.count).tolist()
    store = TileStore.open(tmp_path / "s")
    assert store.offsets[0] == 0 and (np.diff(store.offsets) >= 0).all()
    assert store.offsets[-1] == sum(len(store.load(t).xyz) for t in range(GRID.count))


def test_result_is_visible_only_after_its_marker(tmp_path: Path) -> None:
    _build(tmp_path / "s", [_cloud(200, 4)])
    store = TileStore.open(tmp_path / "s")
    assert read_marker(store.path, 5, 0) is None
    with pytest.raises(KeyError):
        read_result(store, 5, 0)
    data = store.load(5).take(~store.load(5).halo)
    first = write_result(store.path, 5, 0, data, {"input": len(data.xyz)})
    second = write_result(store.path, 5, 0, data, {"input": len(data.xyz)})
    assert first != second and read_marker(store.path, 5, 0)["attempt"] == second
    back = read_result(store, 5, 0)
    assert np.array_equal(back.xyz, data.xyz) and np.array_equal(back.source_index, data.source_index)
    assert all(np.array_equal(back.attrs[k], data.attrs[k]) for k in DIMS)


def test_empty_result_round_trips(tmp_path: Path) -> None:
    _build(tmp_path / "s", [_cloud(50, 5)])
    store = TileStore.open(tmp_path / "s")
    empty = store.load(0).take(np.zeros(len(store.load(0).xyz), bool))
    write_result(store.path, 0, 0, empty, {})
    back = read_result(store, 0, 0)
    assert len(back.xyz) == 0 and back.attrs["normal"].shape == (0, 3)


def test_prefetched_yields_every_chunk_in_order_and_passes_errors_on() -> None:
    from pcstream.tiling.store import prefetched

    chunks = _chunks(_cloud(50, 6), 7)
    assert [len(c) for c in prefetched(iter(chunks))] == [len(c) for c in chunks]

    def failing():
        yield chunks[0]
        raise OSError("disk gone")

    got = prefetched(failing())
    assert len(next(got)) == 7
    with pytest.raises(OSError, match="disk gone"):
        next(got)


def test_read_ahead_decodes_the_attributes_off_the_callers_thread(shared) -> None:
    from pcstream.io import open_reader

    path = shared("las", "autzen_trim_7.las")
    with open_reader(path) as reader:
        fresh = next(reader.chunks(5_000))
        assert fresh.attrs.deferred()  # LAS chunks arrive with their attributes deferred
        chunks = list(prefetched(reader.chunks(5_000)))
    assert all(not c.attrs.deferred() for c in chunks)
    with open_reader(path) as reader:
        for ahead, plain in zip(chunks, reader.chunks(5_000)):
            assert all(np.array_equal(ahead.attrs[k], plain.attrs[k]) for k in plain.attrs)
