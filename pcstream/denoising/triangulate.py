"""Local greedy-projection triangulation in the spirit of PCL's GP3 (Marton et al. 2009).

For each point R (all at once: (B, K) neighbour arrays, then the surviving candidates
flattened row by row, without padding):

1. candidates: neighbours within ``min(radius, mu * d1)`` (d1: distance to R's nearest
   distinct neighbour), at most ``max_neighbours`` of them, whose unoriented normal is within
   ``max_surface_angle`` of R's (|n_R · n_j| >= cos 45°);
2. project them on R's tangent plane and sort them by polar angle around R;
3. keep the ones GP3's visibility test would keep: the 2-D Delaunay neighbours of R among
   the candidates. They are found without any per-point loop: under the inversion
   p -> p / |p|^2 about R, a neighbour is a Delaunay neighbour iff its image is a vertex of
   the convex hull of the images and R; a vertex inside the triangle (R, previous, next) is
   not, so such vertices are peeled off all rows at once until none is left (each row's
   candidates form a cyclic linked list in the flat arrays);
4. connect consecutive survivors into a fan, never across an angular gap >= 180° (R is on
   the boundary there), and drop triangles with an angle outside [min_angle, max_angle].

This is GP3's local projection without its sequential fringe, so each point's fan depends
only on its neighbourhood and tiles reproduce it. The fans are merged by vertex triple: a
triangle is kept when at least ``min_votes`` of its three vertices propose it (default 2:
a triangle only its own apex sees, typically from a point off the surface, is dropped,
which also leaves far outliers without any triangle). Last, on an edge shared by more
than two triangles, the two with the most votes (then the largest smallest angle) stay,
so the result has no non-manifold edge (one pass; the edge groups it sorts are reused for
the adjacency). The angle filter runs once per distinct triangle, after the merge: a
triangle's corner cosines are the same bits whichever vertex proposed it. ``spacing`` may
replace d1 in mu·d1: on randomly sampled points d1 is often tiny and GP3 leaves holes
(PCL's tool does too).
"""
from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from functools import partial
from typing import NamedTuple

import numpy as np

from pcstream._typing import FloatArray, IntArray, as_points
from pcstream.denoising.blocks import map_blocks
from pcstream.denoising.edges import (count_edge_uses, edge_adjacency, edge_groups, manifold, pairs, sort_rows,
                                    unique_rows)
from pcstream.denoising.normals import NORMAL_K, Neighbours, NormalTerms, build_tree, knn, tangent_basis

__all__ = ["Triangulation", "triangulate", "local_fans", "corner_cosines", "edge_adjacency", "count_edge_uses"]

_CHUNK = 16_384  # centre rows per vectorised batch: bounds the (B, K) working arrays (~64 MiB a thread)
_AFTER = 10.0  # polar angle that sorts after every real one (> pi)


class Triangulation(NamedTuple):
    """Triangles over the input points.

    triangles: (T, 3) int64 point indices, ascending within a row, rows sorted.
    votes: (T,) int64 how many of the three vertices' fans proposed the triangle (1..3).
    adjacency: (E, 2) int64 pairs of triangle rows sharing an edge (first < second).
    cosines: (T, 3) float64 :func:`corner_cosines` of the triangles.
    """

    triangles: IntArray
    votes: IntArray
    adjacency: IntArray
    cosines: FloatArray


def triangulate(xyz: FloatArray, normals: FloatArray, *, neighbours: Neighbours | None = None,
                spacing: FloatArray | None = None, mu: float = 2.5, radius: float = np.inf, max_neighbours: int = 100,
                max_surface_angle: float = 45.0, min_angle: float = 10.0, max_angle: float = 120.0,
                min_votes: int = 2, rel: FloatArray | None = None, terms: NormalTerms | None = None,
                threads: int = 1) -> Triangulation:
    """Triangulate ``xyz``: (N, 3) float64 with unit ``normals``: (N, 3); angles in degrees.

    ``radius`` (coordinate units) caps the edge from a point to its fan neighbours like
    GP3's search radius; ``neighbours`` may pass ``knn(xyz, k=NORMAL_K)`` to reuse it, and
    with it ``rel`` its (N, K, 3) ``offsets`` and ``terms`` its ``normal_terms`` (both or
    neither); ``spacing``: (N,) float64 replaces d1 in ``mu * d1`` (None: d1, as GP3);
    ``threads``: for the fans (the result does not depend on it).
    """
    if min_votes not in (1, 2, 3):
        raise ValueError(f"min_votes: expected 1, 2 or 3, got {min_votes}")
    xyz, normals, nb, limit = _prepare(xyz, normals, neighbours, spacing, mu, radius, max_neighbours)
    local = None if rel is None or terms is None else (rel[:, :max_neighbours], terms.facing[:, :max_neighbours])
    fans = _raw_fans(xyz, normals, nb, limit, max_neighbours, max_surface_angle, local, threads)
    # A triangle's corner angles do not depend on which vertex proposed it, so the angle
    # filter runs once per distinct triangle; its cosines also rank triangles below.
    triangles, votes = unique_rows(sort_rows(fans), len(xyz))
    cos = corner_cosines(xyz, triangles, threads=threads)
    ok = _angles_ok(cos, min_angle, max_angle) & (votes >= min_votes)
    triangles, votes, cos = triangles[ok], votes[ok], cos[ok]
    keys, owner, starts = edge_groups(triangles)
    keep = manifold(keys, owner, starts, votes, -cos.max(axis=1))
    live = keep[owner]
    renumber = np.cumsum(keep) - 1
    return Triangulation(triangles[keep], votes[keep], pairs(keys[live], renumber[owner[live]], int(keep.sum())),
                         cos[keep])


def local_fans(xyz: FloatArray, normals: FloatArray, *, neighbours: Neighbours | None = None,
               spacing: FloatArray | None = None, mu: float = 2.5, radius: float = np.inf, max_neighbours: int = 100,
               max_surface_angle: float = 45.0, min_angle: float = 10.0,
               max_angle: float = 120.0) -> IntArray:
    """Every point's fan as (F, 3) int64 rows (centre, a, b), a before b counter-clockwise.

    Options as in :func:`triangulate`.
    """
    xyz, normals, nb, limit = _prepare(xyz, normals, neighbours, spacing, mu, radius, max_neighbours)
    fans = _raw_fans(xyz, normals, nb, limit, max_neighbours, max_surface_angle, None, 1)
    return fans[_angles_ok(corner_cosines(xyz, fans), min_angle, max_angle)]


def _prepare(xyz: FloatArray, normals: FloatArray, neighbours: Neighbours | None, spacing: FloatArray | None,
             mu: float, radius: float, max_neighbours: int) -> tuple[FloatArray, FloatArray, Neighbours, FloatArray]:
    """Validated inputs, the kNN and each point's (N,) edge limit min(radius, mu * d1 or spacing)."""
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
    return xyz, normals, nb, np.where(np.isfinite(positive), np.minimum(radius, mu * positive), 0.0)


def _raw_fans(xyz: FloatArray, normals: FloatArray, nb: Neighbours, limit: FloatArray, max_neighbours: int,
              max_surface_angle: float, local: tuple[FloatArray, FloatArray] | None, threads: int) -> IntArray:
    """(F, 3) fans before the triangle-angle filter, in batches of ``_CHUNK`` centres on
    ``threads`` threads (numpy releases the GIL in its loops; the batches' order is kept);
    ``local``: the (N, K, 3) offsets and (N, K) facing of ``nb`` when already computed."""
    cos_surface = np.cos(np.radians(max_surface_angle))
    u, v = tangent_basis(normals)
    out = [np.empty((0, 3), dtype=np.int64)]
    rows, dist, idx = np.arange(len(xyz)), nb.dist[:, :max_neighbours], nb.idx[:, :max_neighbours]
    tree = None
    with ThreadPoolExecutor(max_workers=threads) as pool:
        while len(rows):
            # Rows whose K-th neighbour is still inside the limit need a wider query (tiers of 3x).
            more = (dist[:, -1] <= limit[rows]) & (dist.shape[1] < min(max_neighbours, len(xyz) - 1))
            done = np.flatnonzero(~more)
            batch = partial(_batch, xyz, normals, u, v, limit, cos_surface, rows, dist, idx, local)
            out += pool.map(batch, [done[s:s + _CHUNK] for s in range(0, len(done), _CHUNK)])
            rows, local = rows[more], None
            if len(rows):
                tree = build_tree(xyz) if tree is None else tree
                k = min(3 * dist.shape[1], max_neighbours, len(xyz) - 1)
                dist, idx = tree.query(xyz[rows], k=k + 1, workers=threads)
                dist, idx = dist[:, 1:], np.where(idx[:, 1:] < len(xyz), idx[:, 1:], -1)
    return np.concatenate(out)


def _batch(xyz: FloatArray, normals: FloatArray, u: FloatArray, v: FloatArray, limit: FloatArray, cos_surface: float,
           rows: IntArray, dist: FloatArray, idx: IntArray, local: tuple[FloatArray, FloatArray] | None,
           part: IntArray) -> IntArray:
    """The fans of ``rows[part]``, whose neighbours are ``dist[part]``, ``idx[part]``."""
    centres, d, i = rows[part], dist[part], idx[part]
    rel, facing = _local(xyz, normals, centres, i) if local is None else (local[0][part], local[1][part])
    return _fan_rows(u[centres], v[centres], centres, d, i, rel, facing >= cos_surface, limit[centres])


def _local(xyz: FloatArray, normals: FloatArray, centres: IntArray, idx: IntArray) -> tuple[FloatArray, FloatArray]:
    """(B, K, 3) offsets from ``centres`` to their (B, K) neighbours ``idx`` and (B, K) |n_c · n_j|."""
    safe = np.maximum(idx, 0)
    rel = xyz[safe] - xyz[centres][:, None, :]
    return rel, np.abs(np.einsum("bkj,bj->bk", normals[safe], normals[centres]))


def _fan_rows(u: FloatArray, v: FloatArray, centres: IntArray, dist: FloatArray, idx: IntArray, rel: FloatArray,
              facing: np.ndarray, limit: FloatArray) -> IntArray:
    """Fans of B centre points (tangent bases ``u``, ``v``: (B, 3)) from their (B, K)
    neighbour arrays, (B, K, 3) offsets and (B, K) bool ``facing`` (surface-angle test).

    The E candidates that pass the filters are flattened row by row in angular order
    (no padding), and the ring is peeled on those flat arrays.
    """
    safe = np.maximum(idx, 0)
    pu = np.einsum("bkj,bj->bk", rel, u)
    pv = np.einsum("bkj,bj->bk", rel, v)
    rho2 = pu * pu + pv * pv
    valid = (idx >= 0) & (dist > 0) & (dist <= limit[:, None]) & (rho2 > 0) & facing
    theta = np.where(valid, np.arctan2(pv, pu), _AFTER)
    count = valid.sum(axis=1)
    k = theta.shape[1]
    # stable: collinear candidates (equal angles) keep their distance order
    order = np.argsort(theta, axis=1, kind="stable")
    flat = (order + (np.arange(len(theta)) * k)[:, None])[np.arange(k) < count[:, None]]
    r2, ids = rho2.ravel()[flat], safe.ravel()[flat]
    iu, iv = pu.ravel()[flat] / r2, pv.ravel()[flat] / r2
    alive, nxt, left, row = _delaunay_ring(count, iu, iv)
    ok = alive & (left[row] >= 2) & _turn_below_pi(iu, iv, iu[nxt], iv[nxt])
    return np.stack([centres[row[ok]], ids[ok], ids[nxt[ok]]], axis=1)


def _turn_below_pi(au: FloatArray, av: FloatArray, bu: FloatArray, bv: FloatArray) -> np.ndarray:
    """(E,) bool: the counter-clockwise angle from direction a to direction b is below 180°
    (0 included: a and b in the same direction)."""
    cross = au * bv - av * bu
    return (cross > 0) | ((cross == 0) & (au * bu + av * bv > 0))


def _delaunay_ring(count: IntArray, iu: FloatArray, iv: FloatArray) -> tuple[np.ndarray, IntArray, IntArray, IntArray]:
    """Which angle-sorted candidates are 2-D Delaunay neighbours of their centre.

    Input: (B,) candidates per centre and, for the E = sum(count) candidates flattened row
    by row in angular order, their inverted projected position (iu, iv). Returns (E,)
    alive, (E,) the entry of the next alive candidate of the same row (cyclically;
    meaningful for alive entries), (B,) alive count per row and (E,) each entry's row.

    A candidate c with previous p and next n (among those still alive) is peeled when the
    turn p -> n is < 180° and c lies on the centre's side of the line p n (or on it): it is
    then inside the triangle (centre, p, n), so not on the hull of the images. Peeling
    several at once is safe (each stays inside the final hull); a row is revisited only
    while it still changes and has three or more alive.
    """
    first = np.cumsum(count) - count
    row = np.repeat(np.arange(len(count)), count)
    entries = np.arange(len(iu))
    nxt, prv = entries + 1, entries - 1
    head = first[count > 0]
    tail = head + count[count > 0] - 1
    nxt[tail], prv[head] = head, tail
    alive = np.ones(len(iu), dtype=bool)
    left = count.copy()
    cand = np.flatnonzero(count[row] >= 3)
    while len(cand):
        p, n = prv[cand], nxt[cand]
        pa, pb, na, nb, a, b = iu[p], iv[p], iu[n], iv[n], iu[cand], iv[cand]
        side = (na - pa) * (b - pb) - (nb - pb) * (a - pa)
        scale = np.abs(na - pa) + np.abs(nb - pb) + np.abs(a - pa) + np.abs(b - pb)
        peel = _turn_below_pi(pa, pb, na, nb) & (side > -1e-12 * scale * scale)
        gone = cand[peel]
        alive[gone] = False
        _unlink(nxt, prv, alive, gone)
        left -= np.bincount(row[gone], minlength=len(count))
        again = np.zeros(len(count), dtype=bool)
        again[row[gone]] = True
        cand = cand[~peel & again[row[cand]] & (left[row[cand]] >= 3)]
    return alive, nxt, left, row


def _unlink(nxt: IntArray, prv: IntArray, alive: np.ndarray, gone: IntArray) -> None:
    """Point the survivors next to the just-removed ``gone`` entries past them, in place.
    The removed entries keep their links, so walking them crosses a removed run."""
    for fwd, back in ((nxt, prv), (prv, nxt)):
        s = back[gone]
        s = s[alive[s]]
        while len(s):
            fwd[s] = fwd[fwd[s]]
            s = s[~alive[fwd[s]]]


def corner_cosines(xyz: FloatArray, tri: IntArray, *, threads: int = 1) -> FloatArray:
    """(F, 3) float64 cosine of each (F, 3) ``tri`` triangle's interior angle at each of its
    three corners, over ``xyz`` (N, 3) float64 (the same bits whichever order the corners
    come in), in row blocks on ``threads`` threads."""
    cos = np.empty((len(tri), 3))

    def block(rows: slice) -> None:
        corners = tri[rows]
        p0, p1, p2 = xyz[corners[:, 0]], xyz[corners[:, 1]], xyz[corners[:, 2]]
        e01, e02, e12 = p1 - p0, p2 - p0, p2 - p1
        sq01, sq02, sq12 = (np.einsum("fj,fj->f", e, e) for e in (e01, e02, e12))
        cos[rows, 0] = np.einsum("fj,fj->f", e01, e02) / np.sqrt(sq01 * sq02)
        cos[rows, 1] = -np.einsum("fj,fj->f", e12, e01) / np.sqrt(sq12 * sq01)
        cos[rows, 2] = np.einsum("fj,fj->f", e02, e12) / np.sqrt(sq02 * sq12)

    map_blocks(block, len(tri), threads=threads)
    return cos


def _angles_ok(cos: FloatArray, min_angle: float, max_angle: float) -> np.ndarray:
    """(F,) bool: every corner angle in [min_angle, max_angle] degrees, from (F, 3) cosines."""
    return (cos.max(axis=1) <= np.cos(np.radians(min_angle))) & (cos.min(axis=1) >= np.cos(np.radians(max_angle)))
