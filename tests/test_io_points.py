"""PointChunk and its Columns: deferred columns decode on first access, all together, block by
block, exactly as a whole-array decode does; slicing keeps them deferred; pickling works."""
from __future__ import annotations

import pickle

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcstream.io import points
from pcstream.io.las_points import BitField, Copied, Scaled
from pcstream.io.ply import Cast, Grouped
from pcstream.io.points import Columns, Deferred, PointChunk

RECORD = np.dtype([("a", "<u2"), ("flags", "u1"), ("t", "<f8"), ("v", "<i2", (3,)), ("big", ">i4"),
                   ("n_0", "<f4"), ("n_1", "<f4")])


def records(n: int, seed: int = 0) -> np.ndarray:
    raw = np.random.default_rng(seed).integers(0, 256, n * RECORD.itemsize, dtype=np.uint8)
    rec = raw.view(RECORD)
    rec["t"] = np.random.default_rng(seed).normal(size=n)  # no NaN payloads: == must hold
    rec["n_0"], rec["n_1"] = np.random.default_rng(seed + 1).normal(size=(2, n))
    rec.flags.writeable = False  # as a read-only memory map is
    return rec


def decoders(rec: np.ndarray) -> dict[str, Deferred]:
    """One deferred column of each decoder kind, over field views of ``rec``."""
    u1, f8 = np.dtype(np.uint8), np.dtype(np.float64)
    return {"a": Deferred(Copied(), rec["a"], np.dtype("<u2")), "low": Deferred(BitField(0, 0b111), rec["flags"], u1),
            "high": Deferred(BitField(5, 0b111), rec["flags"], u1), "t": Deferred(Copied(), rec["t"], f8),
            "v": Deferred(Scaled(np.array([0.5, 0.01, 2.0]), np.array([1.0, -3.0, 0.25])), rec["v"],
                          np.dtype((np.float64, (3,)))),
            "big": Deferred(Cast(), rec["big"], np.dtype(np.int64)),
            "n": Deferred(Grouped("n", np.dtype((np.float64, (2,)))), rec[["n_0", "n_1"]], np.dtype((np.float64, (2,))))}


def whole(column: Deferred) -> np.ndarray:
    """``column`` decoded in one call over its whole source."""
    out = np.empty(len(column.source), column.dtype)
    column.decode(column.source, out)
    return out


def naive(rec: np.ndarray) -> dict[str, list[object]]:
    """Each column of :func:`decoders` one record at a time, in Python numbers."""
    return {"a": [int(r["a"]) for r in rec], "low": [int(r["flags"]) & 7 for r in rec],
            "high": [int(r["flags"]) >> 5 & 7 for r in rec], "t": [float(r["t"]) for r in rec],
            "v": [[float(x) * s + o for x, s, o in zip(r["v"], (0.5, 0.01, 2.0), (1.0, -3.0, 0.25))] for r in rec],
            "big": [int(r["big"]) for r in rec], "n": [[float(r["n_0"]), float(r["n_1"])] for r in rec]}


def test_deferred_columns_decode_like_a_per_record_twin() -> None:
    rec = records(300)
    columns = Columns(decoders(rec))
    assert columns.deferred() == list(decoders(rec))
    twin = naive(rec)
    for name, values in columns.items():
        assert values.tolist() == twin[name], name
    assert [columns[k].dtype for k in columns] == [np.dtype(t) for t in ("u2", "u1", "u1", "f8", "f8", "i8", "f8")]


@settings(max_examples=40, deadline=None)
@given(n=st.integers(0, 90), block=st.integers(1, 40), seed=st.integers(0, 2**16))
def test_blocked_decoding_equals_whole_array_decoding(n: int, block: int, seed: int) -> None:
    """Blocks of any size, including ones that do not divide ``n``, and empty columns."""
    rec = records(n, seed)
    columns = Columns(decoders(rec))
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(points, "DECODE_BLOCK", block)
        columns["a"]
    for name, column in decoders(rec).items():
        expected = whole(column)
        assert columns[name].dtype == expected.dtype and columns[name].shape == expected.shape, name
        assert np.array_equal(columns[name], expected), name


def test_first_access_decodes_every_pending_column_into_fresh_writable_arrays() -> None:
    rec = records(50)
    columns = Columns({**decoders(rec), "plain": np.arange(50)})
    assert columns.rows("a") == 50 and columns.deferred() == list(decoders(rec))
    columns["low"]
    assert columns.deferred() == []
    for name in decoders(rec):
        assert columns[name].flags.writeable and columns[name].flags.c_contiguous, name
        assert not np.shares_memory(columns[name], rec), name


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 60), seed=st.integers(0, 2**16), kind=st.sampled_from(["slice", "mask", "indices"]))
def test_take_keeps_columns_deferred_and_equals_indexing_the_decoded(n: int, seed: int, kind: str) -> None:
    rng = np.random.default_rng(seed)
    index: slice | np.ndarray = {"slice": slice(int(rng.integers(0, n)), int(rng.integers(0, n + 1)), 2),
                                 "mask": rng.random(n) < 0.5, "indices": rng.integers(0, n, 2 * n)}[kind]
    rec = records(n, seed)
    chunk = PointChunk(rng.normal(size=(n, 3)), Columns({**decoders(rec), "plain": np.arange(n)}))
    part = chunk.take(index)
    assert part.attrs.deferred() == list(decoders(rec))  # type: ignore[attr-defined]
    decoded = Columns(decoders(rec))
    assert np.array_equal(part.xyz, chunk.xyz[index])
    for name in decoded:
        assert np.array_equal(part.attrs[name], decoded[name][index]), name
    assert np.array_equal(part.attrs["plain"], np.arange(n)[index])


def test_concat_and_rechunk_of_deferred_chunks_equal_the_decoded_points() -> None:
    rec = records(100)
    xyz = np.random.default_rng(1).normal(size=(100, 3))
    chunks = [PointChunk(xyz[a:b], Columns(decoders(rec[a:b]))) for a, b in ((0, 30), (30, 31), (31, 100))]
    expected = Columns(decoders(rec))
    whole = PointChunk.concat(chunks)
    regrouped = list(PointChunk.rechunk(chunks, 33))
    assert [len(c) for c in regrouped] == [33, 33, 33, 1]
    again = PointChunk.concat(regrouped)
    for name in expected:
        assert np.array_equal(whole.attrs[name], expected[name]), name
        assert np.array_equal(again.attrs[name], expected[name]), name
    assert np.array_equal(again.xyz, xyz)


def test_pickled_chunk_keeps_its_columns() -> None:
    rec = records(40)
    chunk = PointChunk(np.zeros((40, 3)), Columns(decoders(rec)))
    back = pickle.loads(pickle.dumps(chunk.take(slice(5, 25))))
    expected = Columns(decoders(rec))
    for name in expected:
        assert np.array_equal(back.attrs[name], expected[name][5:25]), name


def test_columns_is_a_mutable_mapping_and_chunks_check_lengths_without_decoding() -> None:
    rec = records(10)
    chunk = PointChunk(np.zeros((10, 3)), {"a": Deferred(Copied(), rec["a"], rec.dtype["a"])})
    assert isinstance(chunk.attrs, Columns) and chunk.attrs.deferred() == ["a"]
    assert repr(chunk.attrs) == "Columns({'a': <deferred>})"
    chunk.attrs["extra"] = np.ones(10)
    assert list(chunk.attrs) == ["a", "extra"] and {**chunk.attrs}.keys() == {"a", "extra"}
    del chunk.attrs["extra"]
    assert len(chunk.attrs) == 1 and repr(chunk.attrs) == "Columns({'a': <array>})"
    with pytest.raises(ValueError, match="attribute 'a': 9 values for 10 points"):
        PointChunk(np.zeros((10, 3)), {"a": Deferred(Copied(), rec["a"][:9], rec.dtype["a"])})
