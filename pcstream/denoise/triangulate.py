"""Local greedy-projection triangulation in the spirit of PCL's GP3 (Marton et al. 2009).

For each point R (all at once, on padded (N, K) neighbour arrays):

1. candidates: neighbours within ``min(radius, mu * d1)`` (d1: distance to R's nearest
   distinct neighbour), at most ``max_neighbours`` of them, whose unoriented normal is within
   ``max_surface_angle`` of R's (|n_R · n_j| >= cos 45°);
2. project them on R's tangent plane and sort them by polar angle around R;
3. keep the ones GP3's visibility test would keep: the 2-D Delaunay neighbours of R among
   the candidates. They are found without any per-point loop: under the inversion
   p -> p / |p|^2 about R, a neighbour is a Delaunay neighbour iff its image is a vertex of
   the convex hull of the images and R; a vertex inside the triangle (R, previous, next) is
   not, so such vertices are peeled off all rows at once until none is left;
4. connect consecutive survivors into a fan, never across an angular gap >= 180° (R is on
   the boundary there), and drop triangles with an angle outside [min_angle, max_angle].

This is GP3's local projection without its sequential fringe, so each point's fan depends
only on its neighbourhood and tiles reproduce it. The fans are merged by vertex triple: a
triangle is kept when at least ``min_votes`` of its three vertices propose it (default 2:
a triangle only its own apex sees, typically from a point off the surface, is dropped,
which also leaves far outliers without any triangle). Last, on an edge shared by more
than two triangles, the two with the most votes (then the largest smallest angle) stay,
so the result has no non-manifold edge. ``spacing`` may replace d1 in mu·d1: on randomly
sampled points d1 is often tiny and GP3 leaves holes (PCL's tool does too).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from pcstream._typing import FloatArray, IntArray, as_points
from pcstream.denoise.normals import NORMAL_K, Neighbours, knn, tangent_basis

__all__ = ["Triangulation", "triangulate", "local_fans", "edge_adjacency", "count_edge_uses"]

_CHUNK = 65_536  # centre rows per vectorised batch: bounds the (B, K) working arrays
_AFTER = 10.0  # polar angle that sorts after every real one (> pi)


class Triangulation(NamedTuple):
    """Triangles over the input points.

    triangles: (T, 3) int64 point indices, ascending within a row, rows sorted.
    votes: (T,) int64 how many of the three vertices' fans proposed the triangle (1..3).
    adjacency: (E, 2) int64 pairs of triangle rows sharing an edge (first < second).
    """

    triangles: IntArray
    votes: IntArray
    adjacency: IntArray


def triangulate(xyz: FloatArray, normals: FloatArray, *, neighbours: Neighbours | None = None,
                spacing: FloatArray | None = None, mu: float = 2.5, radius: float = np.inf, max_neighbours: int = 100,
                max_surface_angle: float = 45.0, min_angle: float = 10.0, max_angle: float = 120.0,
                min_votes: int = 2) -> Triangulation:
    """Triangulate ``xyz``: (N, 3) float64 with unit ``normals``: (N, 3); angles in degrees.

    ``radius`` (coordinate units) caps the edge from a point to its fan neighbours like
    GP3's search radius; ``neighbours`` may pass ``knn(xyz, k=NORMAL_K)`` to reuse it;
    ``spacing``: (N,) float64 replaces d1 in ``mu * d1`` (None: d1, as GP3).
    """
    fans = local_fans(xyz, normals, neighbours=neighbours, spacing=spacing, mu=mu, radius=radius,
                      max_neighbours=max_neighbours, max_surface_angle=max_surface_angle,
                      min_angle=min_angle, max_angle=max_angle)
    if min_votes not in (1, 2, 3):
        raise ValueError(f"min_votes: expected 1, 2 or 3, got {min_votes}")
    triangles, votes = _unique_rows(np.sort(fans, axis=1), len(xyz))
    keep = votes >= min_votes
    triangles, votes = triangles[keep], votes[keep]
    keep = _manifold(xyz, triangles, votes)
    triangles, votes = triangles[keep], votes[keep]
    return Triangulation(triangles, votes, edge_adjacency(triangles))


def local_fans(xyz: FloatArray, normals: FloatArray, *, neighbours: Neighbours | None = None,
               spacing: FloatArray | None = None, mu: float = 2.5, radius: float = np.inf, max_neighbours: int = 100,
               max_surface_angle: float = 45.0, min_angle: float = 10.0,
               max_angle: float = 120.0) -> IntArray:
    """Every point's fan as (F, 3) int64 rows (centre, a, b), a before b counter-clockwise.

    Options as in :func:`triangulate`.
    """
    xyz = as_points("xyz", xyz)
    normals = as_points("normals", normals)
    if normals.shape != xyz.shape:
        raise ValueError(f"normals: expected shape {xyz.shape} like xyz, got {normals.shape}")
    if not mu > 0 or not radius > 0:
        raise ValueError(f"mu, radius: expected positive values, got {mu}, {radius}")
    if max_neighbours < 2:
        raise ValueError(f"max_neighbours: expected at least 2, got {max_neighbours}")
    nb = knn(xyz, k=min(NORMAL_K, max_neighbours)) if neighbours is None else neighbours
    positive = np.where(nb.dist > 0, nb.dist, np.inf).min(axis=1)
    if spacing is not None:
        positive = np.where(np.isfinite(positive), np.asarray(spacing, dtype=np.float64), np.inf)
    limit = np.where(np.isfinite(positive), np.minimum(radius, mu * positive), 0.0)
    cos_surface = np.cos(np.radians(max_surface_angle))
    angles = (np.radians(min_angle), np.radians(max_angle))
    u, v = tangent_basis(normals)
    out = [np.empty((0, 3), dtype=np.int64)]
    rows, dist, idx = np.arange(len(xyz)), nb.dist[:, :max_neighbours], nb.idx[:, :max_neighbours]
    tree = None
    while len(rows):
        # Rows whose K-th neighbour is still inside the limit need a wider query (tiers of 3x).
        more = (dist[:, -1] <= limit[rows]) & (dist.shape[1] < min(max_neighbours, len(xyz) - 1))
        done = rows[~more]
        for s in range(0, len(done), _CHUNK):
            part = slice(s, s + _CHUNK)
            out.append(_fan_rows(xyz, normals, u, v, done[part], dist[~more][part], idx[~more][part],
                                 limit[done[part]], cos_surface, angles))
        rows = rows[more]
        if len(rows):
            tree = cKDTree(xyz) if tree is None else tree
            k = min(3 * dist.shape[1], max_neighbours, len(xyz) - 1)
            dist, idx = tree.query(xyz[rows], k=k + 1)
            dist, idx = dist[:, 1:], np.where(idx[:, 1:] < len(xyz), idx[:, 1:], -1)
    return np.concatenate(out)


def _fan_rows(xyz: FloatArray, normals: FloatArray, u: FloatArray, v: FloatArray,
              centres: IntArray, dist: FloatArray, idx: IntArray, limit: FloatArray,
              cos_surface: float, angles: tuple[float, float]) -> IntArray:
    """Fans of B centre points from their (B, K) neighbour arrays."""
    safe = np.maximum(idx, 0)
    rel = xyz[safe] - xyz[centres][:, None, :]
    pu = np.einsum("bkj,bj->bk", rel, u[centres])
    pv = np.einsum("bkj,bj->bk", rel, v[centres])
    rho2 = pu * pu + pv * pv
    valid = (idx >= 0) & (dist > 0) & (dist <= limit[:, None]) & (rho2 > 0)
    valid &= np.abs(np.einsum("bkj,bj->bk", normals[safe], normals[centres])) >= cos_surface
    theta = np.where(valid, np.arctan2(pv, pu), _AFTER)
    width = max(int(valid.sum(axis=1).max(initial=0)), 1)  # columns past this are all invalid
    order = np.argsort(theta, axis=1, kind="stable")[:, :width]
    theta, safe, valid = (np.take_along_axis(a, order, axis=1) for a in (theta, safe, valid))
    rho2 = np.where(valid, np.take_along_axis(rho2, order, axis=1), 1.0)
    alive = _delaunay_ring(theta, np.take_along_axis(pu, order, axis=1) / rho2,
                           np.take_along_axis(pv, order, axis=1) / rho2, valid)
    m = alive.sum(axis=1)
    alive &= (m >= 2)[:, None]
    _, nxt = _cyclic_alive(alive | (m < 2)[:, None])  # rows with < 2 survivors make no triangle
    gap = np.mod(np.take_along_axis(theta, nxt, axis=1) - theta, 2 * np.pi)
    ok = alive & (gap < np.pi)
    b_rows, k_cols = np.nonzero(ok)
    fans = np.stack([centres[b_rows], safe[b_rows, k_cols], safe[b_rows, nxt[b_rows, k_cols]]], axis=1)
    cos = _corner_cosines(xyz, fans)  # angle in [low, high] <=> cos in [cos high, cos low]
    return fans[(cos.max(axis=1) <= np.cos(angles[0])) & (cos.min(axis=1) >= np.cos(angles[1]))]


def _delaunay_ring(theta: FloatArray, iu: FloatArray, iv: FloatArray, valid: np.ndarray) -> np.ndarray:
    """(B, K) bool: which angle-sorted candidates are 2-D Delaunay neighbours of the centre.

    (iu, iv) are the inverted projected positions. A candidate c with previous p and next n
    (cyclically, among those still alive) is peeled when the arc p -> n is < 180° and c lies
    on the centre's side of the line p n (or on it): it is then inside the triangle
    (centre, p, n), so not on the hull. Peeling several at once is safe (each stays inside
    the final hull); a row is revisited only while it still changes.
    """
    alive = valid.copy()
    rows = np.flatnonzero(alive.sum(axis=1) >= 3)
    while len(rows):
        al = alive[rows]
        prv, nxt = _cyclic_alive(al)
        t, a, b = theta[rows], iu[rows], iv[rows]
        pa, pb = np.take_along_axis(a, prv, axis=1), np.take_along_axis(b, prv, axis=1)
        na, nb = np.take_along_axis(a, nxt, axis=1), np.take_along_axis(b, nxt, axis=1)
        arc = np.mod(np.take_along_axis(t, nxt, axis=1) - np.take_along_axis(t, prv, axis=1), 2 * np.pi)
        side = (na - pa) * (b - pb) - (nb - pb) * (a - pa)
        scale = np.abs(na - pa) + np.abs(nb - pb) + np.abs(a - pa) + np.abs(b - pb)
        peel = al & (arc < np.pi) & (side > -1e-12 * scale * scale)
        al &= ~peel
        alive[rows] = al
        rows = rows[peel.any(axis=1) & (al.sum(axis=1) >= 3)]
    return alive


def _cyclic_alive(alive: np.ndarray) -> tuple[IntArray, IntArray]:
    """(R, K) column of the previous and of the next True entry of each row of ``alive``
    (cyclically), for every column; rows need at least one True."""
    k = alive.shape[1]
    pos = np.arange(k)
    before = np.maximum.accumulate(np.where(alive, pos, -1), axis=1)
    after = np.minimum.accumulate(np.where(alive, pos, k)[:, ::-1], axis=1)[:, ::-1]
    prv = np.concatenate([before[:, -1:], before[:, :-1]], axis=1)
    prv = np.where(prv < 0, before[:, -1:], prv)
    nxt = np.concatenate([after[:, 1:], after[:, :1]], axis=1)
    nxt = np.where(nxt >= k, after[:, :1], nxt)
    return prv, nxt


def _corner_cosines(xyz: FloatArray, tri: IntArray) -> FloatArray:
    """(F, 3) cosine of each triangle's interior angle at each of its three corners."""
    p = xyz[tri]
    cos = np.empty((len(tri), 3))
    for i in range(3):
        e1 = p[:, (i + 1) % 3] - p[:, i]
        e2 = p[:, (i + 2) % 3] - p[:, i]
        cos[:, i] = np.einsum("fj,fj->f", e1, e2) / np.sqrt(np.einsum("fj,fj->f", e1, e1) * np.einsum("fj,fj->f", e2, e2))
    return cos


def _manifold(xyz: FloatArray, triangles: IntArray, votes: IntArray) -> np.ndarray:
    """(T,) bool: drop triangles until no edge is shared by more than two.

    On an over-used edge the two triangles with the most votes, then the largest smallest
    angle, stay; repeated until every edge is manifold (each pass only removes).
    """
    keep = np.ones(len(triangles), dtype=bool)
    quality = -_corner_cosines(xyz, triangles).max(axis=1)  # larger smallest angle is better
    while True:
        live = np.flatnonzero(keep)
        keys, owner, starts = _edge_groups(triangles[live])
        size = np.diff(np.r_[starts, len(keys)])
        if len(size) == 0 or size.max() <= 2:
            return keep
        group = np.repeat(np.arange(len(starts)), size)
        t = live[owner]
        order = np.lexsort((-quality[t], -votes[t], group))
        rank = np.arange(len(order)) - starts[group[order]]
        keep[t[order][rank >= 2]] = False


def _unique_rows(rows: IntArray, n: int) -> tuple[IntArray, IntArray]:
    """Unique rows of (F, 3) int64 ``rows`` with values < n, sorted, with their counts."""
    if len(rows) == 0:
        return rows.reshape(0, 3), np.empty(0, dtype=np.int64)
    if n < 2_000_000:  # n**3 fits in int64: one key per row is much faster than axis=0
        keys, counts = np.unique((rows[:, 0] * n + rows[:, 1]) * n + rows[:, 2], return_counts=True)
        return np.stack([keys // (n * n), keys // n % n, keys % n], axis=1), counts
    uniq, counts = np.unique(rows, axis=0, return_counts=True)
    return uniq, counts


def _edge_groups(triangles: IntArray) -> tuple[IntArray, IntArray, IntArray]:
    """Edges of (T, 3) ``triangles`` sorted by key: (3T,) keys, (3T,) triangle rows, group starts."""
    t = np.sort(triangles, axis=1)
    n = int(t.max()) + 1 if len(t) else 1
    keys = np.concatenate([t[:, 0] * n + t[:, 1], t[:, 0] * n + t[:, 2], t[:, 1] * n + t[:, 2]])
    owner = np.tile(np.arange(len(t)), 3)
    order = np.argsort(keys, kind="stable")
    keys, owner = keys[order], owner[order]
    starts = np.flatnonzero(np.r_[True, keys[1:] != keys[:-1]]) if len(keys) else np.empty(0, np.int64)
    return keys, owner, starts


def edge_adjacency(triangles: IntArray) -> IntArray:
    """(E, 2) int64 pairs of rows of (T, 3) ``triangles`` sharing an edge (every pair on
    a non-manifold edge), first < second, sorted."""
    keys, owner, _ = _edge_groups(triangles)
    pairs = [np.empty((0, 2), dtype=np.int64)]
    d = 1
    while d < len(keys):
        same = np.flatnonzero(keys[d:] == keys[:-d])
        if len(same) == 0:
            break
        pairs.append(np.stack([owner[same], owner[same + d]], axis=1))
        d += 1
    out = np.sort(np.concatenate(pairs), axis=1)
    return np.unique(out, axis=0) if len(out) else out


def count_edge_uses(triangles: IntArray) -> IntArray:
    """(E,) int64: for every distinct edge of (T, 3) ``triangles``, how many triangles use it."""
    keys, _, starts = _edge_groups(triangles)
    return np.diff(np.r_[starts, len(keys)])
