"""Edge bookkeeping of triangle soups: distinct rows, edges grouped by key, adjacency,
non-manifold clean-up.

Letters: T triangles (rows of three point indices), E edges. An edge's key is
``low * n + high`` (n: one more than the largest index), so sorting keys groups the
triangles that share an edge.
"""
from __future__ import annotations

import numpy as np

from pcstream._typing import FloatArray, IntArray

__all__ = ["sort_rows", "unique_rows", "edge_groups", "manifold", "pairs", "edge_adjacency", "count_edge_uses"]


def manifold(keys: IntArray, owner: IntArray, starts: IntArray, votes: IntArray, quality: FloatArray) -> np.ndarray:
    """(T,) bool: on every edge shared by more than two triangles (from :func:`edge_groups`),
    only the two with the most votes, then the best ``quality``, then the first in the
    edge list, stay.

    One pass suffices: it only removes, and leaves at most two triangles on every edge.
    """
    keep = np.ones(len(votes), dtype=bool)
    size = np.diff(np.r_[starts, len(keys)])
    over = np.flatnonzero(size > 2)
    if len(over) == 0:
        return keep
    lengths = size[over]
    first = np.cumsum(lengths) - lengths
    entry = np.repeat(starts[over] - first, lengths) + np.arange(int(lengths.sum()))
    t = owner[entry]
    _, rank = np.unique(-quality[t], return_inverse=True)  # dense: equal qualities, equal rank
    # one unique integer per entry, smaller is better: (fewer missing votes, quality, position)
    key = ((3 - votes[t]) * (int(rank.max()) + 1) + rank.reshape(-1)) * len(keys) + entry
    best = np.repeat(np.minimum.reduceat(key, first), lengths)
    second = np.repeat(np.minimum.reduceat(np.where(key == best, np.iinfo(np.int64).max, key), first), lengths)
    keep[t[key > second]] = False
    return keep


def sort_rows(rows: IntArray) -> IntArray:
    """(F, 3) rows sorted ascending within each row (a three-element sorting network)."""
    a, b, c = rows[:, 0], rows[:, 1], rows[:, 2]
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    mid, top = np.minimum(hi, c), np.maximum(hi, c)
    return np.stack([np.minimum(lo, mid), np.maximum(lo, mid), top], axis=1)


def unique_rows(rows: IntArray, n: int) -> tuple[IntArray, IntArray]:
    """Unique rows of (F, 3) int64 ``rows`` with values < n, sorted, with their counts."""
    if len(rows) == 0:
        return rows.reshape(0, 3), np.empty(0, dtype=np.int64)
    if n < 2_000_000:  # n**3 fits in int64: one key per row is much faster than axis=0
        keys, counts = np.unique((rows[:, 0] * n + rows[:, 1]) * n + rows[:, 2], return_counts=True)
        return np.stack([keys // (n * n), keys // n % n, keys % n], axis=1), counts
    uniq, counts = np.unique(rows, axis=0, return_counts=True)
    return uniq, counts


def edge_groups(triangles: IntArray) -> tuple[IntArray, IntArray, IntArray]:
    """Edges of (T, 3) ``triangles`` sorted by key: (3T,) keys, (3T,) triangle rows (ascending
    within a key), group starts."""
    t = sort_rows(triangles) if len(triangles) else triangles
    n = int(t.max()) + 1 if len(t) else 1
    keys = np.concatenate([t[:, 0] * n + t[:, 1], t[:, 0] * n + t[:, 2], t[:, 1] * n + t[:, 2]])
    owner = np.tile(np.arange(len(t)), 3)
    order = np.argsort(keys, kind="stable")
    keys, owner = keys[order], owner[order]
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]]) if len(keys) else np.empty(0, np.int64)
    return keys, owner, starts


def pairs(keys: IntArray, owner: IntArray, n_triangles: int) -> IntArray:
    """(E, 2) int64 sorted pairs (first < second) of triangle rows whose entries in the
    key-sorted edge list (``keys``, ``owner``) share a key (distinct: two triangles share
    at most one edge)."""
    pairs = [np.empty((0, 2), dtype=np.int64)]
    d = 1
    while d < len(keys):
        same = np.flatnonzero(keys[d:] == keys[:-d])
        if len(same) == 0:
            break
        pairs.append(np.stack([owner[same], owner[same + d]], axis=1))
        d += 1
    out = np.concatenate(pairs)
    lo, hi = np.minimum(out[:, 0], out[:, 1]), np.maximum(out[:, 0], out[:, 1])
    packed = np.sort(lo * max(n_triangles, 1) + hi)
    return np.stack([packed // max(n_triangles, 1), packed % max(n_triangles, 1)], axis=1)


def edge_adjacency(triangles: IntArray) -> IntArray:
    """(E, 2) int64 pairs of rows of (T, 3) ``triangles`` sharing an edge (every pair on
    a non-manifold edge), first < second, sorted."""
    keys, owner, _ = edge_groups(triangles)
    return pairs(keys, owner, len(triangles))


def count_edge_uses(triangles: IntArray) -> IntArray:
    """(E,) int64: for every distinct edge of (T, 3) ``triangles``, how many triangles use it."""
    keys, _, starts = edge_groups(triangles)
    return np.diff(np.r_[starts, len(keys)])
