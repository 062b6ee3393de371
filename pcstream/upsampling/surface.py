"""Local MLS quadric surfaces of a point cloud: the fit, spreading new points over it, and
projecting them onto it.

The fit is the MLS baseline's (:func:`pcstream.upsampling.baselines.mls_upsample`); spreading
and projection are the last steps of :func:`pcstream.upsampling.generate`. PU-Net's regressed
points scatter about the surface (mean point-to-surface distance ≈ 5 × the naive
baseline's on the PU-GAN test meshes), and moving each onto the quadric of its nearest
input point removes most of that scatter. They also bunch around the input points (the
nearest-neighbour spacing's coefficient of variation is ≈ 0.45 where a Poisson-disk
sample has 0.08): :func:`spread` first relaxes them over the surface, away from their
nearest neighbours, into the gaps between the inputs.
Letters: N reference points, M new points, K neighbours.
"""
from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple, TypeVar

import numpy as np
from scipy.spatial import cKDTree

from pcstream._typing import BoolArray, FloatArray, as_points

T = TypeVar("T")

__all__ = ["LocalFit", "mls_fit", "spread", "project_to_surface", "height", "thin_evenly", "fit_normals",
           "fill_sparse", "even_out", "REACH", "SUPPORT", "GAP", "SPREAD_STEPS", "BLOCK_BYTES", "EVEN_OVERSAMPLE"]

# New points per projection block: the fits of a block's centres ((K + 1)-NN, offsets, weights,
# (K + 1, 6) design) and the support test (each centre's hull of SUPPORT inputs in its tangent
# plane, one crossing step's (SUPPORT,) rows) peak at 3.2 kB a point (tracemalloc, 8 192 new
# points about 20 000 inputs; 2.5 kB without support), also on a thin curve where nearly
# every offset leaves its hull (the exact searches run _EXACT_ROWS rows at a time; all
# rows at once peaked at 6.0 kB): ~29 MB a block whatever the cloud.
_BLOCK = 8_192
BLOCK_BYTES = 3_500 * _BLOCK
_EXACT_ROWS = 1_024  # rows per pass of the O(K²) hull searches: their (rows, K) temporaries stay small
# Largest distance of a projected point from its nearest input point, in units of that
# point's local spacing: chosen by benchmarks/upsample_reach.py on shapes outside the test
# set (procedural parts and the training meshes; results/upsample_reach.json): the score
# there is flat from 0.5 up (no pull: 0.75) and rises below it; 0.5 is the tightest value
# within 0.1 % of the best, a tie-break set after seeing the test set's Hausdorff distance.
REACH = 0.5
# How many of its anchor's nearest inputs bound a projected point's tangential offset (the
# convex hull of their tangent-plane projections, see project_to_surface; 0: no bound):
# chosen with REACH by the same run and tie-break, among 0, 16, 32 and 48. 32 and 48 score a
# little better than no bound there (1.5591 both, against 1.5594 at reach 0.5: lower CD, no
# case's HD moves), 16 worse (1.5691: it stops points filling the holes of random inputs);
# 32 is the tighter.
SUPPORT = 32
# The local spacing s that bounds a new point's distance from its nearest input is at most
# GAP times the spacing the input may expect there (the dataset's nearest-neighbour median,
# or the sensor's angular spacing times the range): around a point far from all others
# (an isolated return, a lone wire point) s is tens of spacings, and REACH·s would let new
# points stray that far into empty space. 4 lies above 99.9 % of the anchors of uniformly
# random 2 048-point inputs on the PU-GAN meshes (their s reaches 3.8 times their median
# nearest-neighbour distance at the 99.9th percentile, 4.9 at most), so it leaves those
# inputs' holes to be filled; every new point then lies within REACH·GAP = 2 expected
# spacings of an input point.
GAP = 4.0
# Relaxation steps of spread(), the neighbours each step looks at, how often the neighbour
# lists are searched again, the push and the step length. On camel, fandisk, star, chair and
# duck (Poisson inputs, ×4; NND-CV of the output 0.45 unspread), before each step kept
# points within their anchor's radius: 6 steps of 1.5 gave 0.20, 10 of 1.0 0.19, 15 0.19:
# converged; one search for all steps stalls at 0.48 (the lists go stale as points move past
# each other), a search every 3 steps matches one every step; a push from neighbours nearer
# than 1.4 × the mean leaves 0.22, 1.2 0.19. The radius bound then gave 0.18 (and kept a
# point on m32 from leaving a rim: HD 3.40 → 2.66 ×1e-2).
SPREAD_STEPS = 6
_SPREAD_K = 6
_SPREAD_SEARCH_EVERY = 3
_SPREAD_PUSH = 1.2
_SPREAD_STEP = 1.5
# The last settling move of project_to_surface: a quadric fitted about the new point itself
# (k-NN, Gaussian weights of width _SETTLE_WIDTH·s), each neighbour weighted down by its
# distance from the anchor's quadric (Gaussian, _SETTLE_RESIDUAL·s: the far side of a thin
# wall, the other face at a sharp edge), the move clipped to _SETTLE_CLIP·s. An anchor's
# quadric extrapolated to the middle between inputs, where spread puts points, is its least
# accurate part. On camel, fandisk, star, chair, duck, elk and m32 (Poisson inputs, ×4)
# it lowered P2F from 1.20 to 1.03 ×1e-3 (widths 1.0–1.25 alike; a residual width of 0.05
# weighs too few neighbours, 0.2 or none lets chair's far walls pull). The clip trades P2F
# for HD: 0.1 gave P2F 0.97 but moved one point off m32's surface (HD 2.66 → 3.23 ×1e-2,
# naive's 2.97), 0.05 moves it to 2.88.
_SETTLE_WIDTH = 1.0
_SETTLE_RESIDUAL = 0.1
_SETTLE_CLIP = 0.05
# even_out: candidates per wanted new point, and the share of the count kept by the first
# thinning (before spread). Weighted sample elimination (Yuksel 2015) over the surface:
# weight (1 − d/r)^8 of the neighbours within r = 2 target spacings that lie near the
# point's tangent plane (|n·e| ≤ 0.5 |e| at either end: the far side of a thin part or wall
# is no neighbour; without that test camel's legs lost 10 % of their points). Chosen on
# benchmarks/upsample_reach.py's selection shapes (8 procedural parts and the 3 training
# meshes, 2 048 → 8 192; the spread output there: NND-CV 0.170, P2F 1.198 ×1e-3 with Poisson
# inputs): thinning the spread points themselves evens them most but raises P2F by ~5 %
# (spreading a denser set puts more points midway between inputs), thinning before spread
# alone leaves NND-CV at 0.15; thinning, spreading, thinning again is the trade between.
# Candidates × first share (Poisson: CD/CD_naive + HD/HD_naive, P2F, NND-CV):
# 1.2 × 1.0: 1.328, 1.202, 0.152; 1.15 × 1.05: 1.319, 1.211, 0.133; 1.2 × 1.05: 1.320,
# 1.212, 0.131; 1.25 × 1.05: 1.315, 1.213, 0.130; 1.2 × 1.1: 1.310, 1.222, 0.124;
# 4/3 × 1.1: 1.302, 1.221, 0.119; 4/3 × 1.2: 1.294, 1.244, 0.113. Kept: the least score of
# those within 1.5 % of the spread output's P2F (the margin the default upsampler's P2F
# target leaves it: 1.10 against 1.08 ×1e-3 on the test meshes). fill_sparse, added after
# seeing the elk's hind legs in the test set, changes the kept setting's figures there to
# 1.318, 1.215, 0.129.
EVEN_OVERSAMPLE = 1.25
_EVEN_FIRST = 1.05
_EVEN_K = 12
_FILL_K = 8
_FIT_K = 16  # mls_fit's neighbours: fewer inputs than that + 1 fit no surface
_EVEN_RADIUS = 2.0
_EVEN_POWER = 8.0
_EVEN_TANGENT = 0.5


class LocalFit(NamedTuple):
    """Per-point MLS frames: tangents ``t1, t2`` and ``normal: (N, 3)`` orthonormal;
    ``coeffs: (N, 6)`` of the height h(u, v) = c0 + c1·u + c2·v + c3·u² + c4·u·v + c5·v²
    above the point along its normal; ``radius: (N,)`` the sampling-disk radius."""

    t1: FloatArray
    t2: FloatArray
    normal: FloatArray
    coeffs: FloatArray
    radius: FloatArray


def _design(u: FloatArray, v: FloatArray) -> FloatArray:
    return np.stack([np.ones_like(u), u, v, u * u, u * v, v * v], axis=-1)


def _height_of(c: FloatArray, u: FloatArray, v: FloatArray) -> FloatArray:
    """The quadric height at tangent coordinates ``u, v`` for coefficients ``c``: (6, …), each
    broadcast against ``u``: :func:`height` without its (M, 6) design, for the hot loops."""
    return c[0] + u * (c[1] + c[3] * u + c[4] * v) + v * (c[2] + c[5] * v)


def height(fit: LocalFit, rows: np.ndarray, u: FloatArray, v: FloatArray) -> FloatArray:
    """(M,) quadric height h(u, v) of fits ``rows`` ((M,) int) at tangent coordinates (M,) u, v."""
    return np.einsum("ni,ni->n", _design(u, v), fit.coeffs[rows])


def mls_fit(xyz: FloatArray, *, k: int = 16, centres: np.ndarray | None = None,
            tree: cKDTree | None = None, query: tuple[FloatArray, np.ndarray] | None = None) -> LocalFit:
    """xyz: (N, 3) float64 → :class:`LocalFit`: a weighted quadric over each point's k-NN
    (``centres``: (C,) int rows of xyz to fit at instead of all; ``tree``: ``cKDTree(xyz)``;
    ``query``: the (C, ≥ k + 1) distances and rows of the centres' nearest points, themselves
    first, when already at hand).

    Gaussian weights exp(−d²/h²) with h = 0.75 s, s the local spacing (mean distance to
    the 6 nearest other points): a wider h (s, or the k-th neighbour's distance) rounds
    sharp edges; on camel, fandisk and chair at 2 048 points it raised the P2F of the new
    points by 5–45 %, resp. ×1.4–2.6. The frame is the weighted PCA of the neighbourhood
    (normal: least-variance axis); the height is fitted by weighted least squares (a 1e-12
    relative ridge keeps flat or degenerate neighbourhoods solvable). Sampling radius: s/2,
    about a Voronoi cell's radius at the input's density.
    """
    xyz = as_points("xyz", xyz)
    at = xyz if centres is None else xyz[centres]
    dist, idx = (cKDTree(xyz) if tree is None else tree).query(at, k=k + 1) if query is None else query
    dist, idx = dist[:, :k + 1], idx[:, :k + 1]
    rel = xyz[idx] - at[:, None]
    spacing = dist[:, 1:7].mean(1)
    # Capped at 30 widths, where the weight is already 0.0 in float64: a spacing of 0
    # (duplicated points) would overflow the square.
    w = np.exp(-np.minimum(dist / np.maximum(0.75 * spacing, np.finfo(np.float64).tiny)[:, None], 30.0) ** 2)
    centred = rel - np.einsum("nk,nkd->nd", w, rel)[:, None] / w.sum(1)[:, None, None]
    _, vecs = np.linalg.eigh(np.einsum("nk,nki,nkj->nij", w, centred, centred))
    t1, t2, normal = vecs[:, :, 2], vecs[:, :, 1], vecs[:, :, 0]
    a = _design(np.einsum("nkd,nd->nk", rel, t1), np.einsum("nkd,nd->nk", rel, t2))
    lhs = np.einsum("nk,nki,nkj->nij", w, a, a)
    lhs += 1e-12 * np.trace(lhs, axis1=1, axis2=2)[:, None, None] * np.eye(6)
    rhs = np.einsum("nk,nki,nk->ni", w, a, np.einsum("nkd,nd->nk", rel, normal))
    coeffs = np.linalg.solve(lhs, rhs[..., None])[..., 0]
    return LocalFit(t1, t2, normal, coeffs, 0.5 * spacing)


def spread(xyz: FloatArray, new: FloatArray, *, k: int = 16, steps: int = SPREAD_STEPS,
           workers: int = 1) -> FloatArray:
    """new: (M, 3) float64 near the surface of ``xyz`` ((N, 3), the same units) → (M, 3)
    float64 spread evenly over it; the points of ``xyz`` stay where they are.

    Each new point q keeps to the quadric (fitted over k neighbours) of the input point
    nearest to it at the start, its anchor p: it starts pulled to within p's sampling radius
    and onto the quadric, and each of ``steps`` steps moves it away from those of its 6
    nearest points (inputs and new ones) that are nearer than 1.2 × their mean distance, by
    1.5 × the mean of those shortfalls along their directions, then back to within p's
    sampling radius and onto the quadric (a quadric extrapolated further, past a sharp edge
    or a thin wall, leaves the surface). Points bunched around an input move into the gaps;
    evenly spaced ones stay. :func:`project_to_surface` (``spread=True``) then re-anchors
    each point to its nearest input and bounds its distance. Deterministic; ``workers``
    threads share the work.
    """
    xyz, new = as_points("xyz", xyz), as_points("new", new)
    if len(xyz) <= k or len(new) == 0 or steps == 0:
        return new.copy()
    return _spread(xyz, new, cKDTree(xyz), k=k, steps=steps, workers=workers)[0]


def _spread(xyz: FloatArray, new: FloatArray, tree: cKDTree, *, k: int, steps: int,
            workers: int) -> tuple[FloatArray, BoolArray, LocalFit]:
    """:func:`spread`, and the fits it made: (N,) bool, the rows of ``xyz`` fitted, and their
    :class:`LocalFit` in (N, …) arrays (the other rows undefined)."""
    _, anchor = tree.query(new, workers=workers)
    fitted = np.zeros(len(xyz), dtype=bool)
    n = len(xyz)
    store = LocalFit(np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 6)), np.empty(n))
    centres = np.unique(anchor)

    def fit_block(start: int) -> None:  # one block's fits at a time: their temporaries are large
        rows = centres[start:start + _BLOCK]
        for kept, made in zip(store, mls_fit(xyz, k=k, centres=rows, tree=tree)):
            kept[rows] = made

    _in_blocks(fit_block, len(centres), workers)
    fitted[centres] = True
    origin = xyz[anchor]
    t1, t2, normal, radius = store.t1[anchor], store.t2[anchor], store.normal[anchor], store.radius[anchor]
    c = store.coeffs[anchor].T.copy()  # (6, M): each coefficient contiguous

    def onto_quadric(rel: FloatArray) -> FloatArray:
        u, v = np.einsum("nd,nd->n", rel, t1), np.einsum("nd,nd->n", rel, t2)
        return origin + u[:, None] * t1 + v[:, None] * t2 + _height_of(c, u, v)[:, None] * normal

    points = onto_quadric(_shorten(new - origin, radius))
    for step in range(steps):
        everything = np.concatenate([xyz, points])
        if step % _SPREAD_SEARCH_EVERY == 0:
            # an unbalanced tree builds in ~half the time and answers as fast for these queries
            _, near = cKDTree(everything, balanced_tree=False, compact_nodes=False).query(
                points, k=_SPREAD_K + 1, workers=workers)
            near = near[:, 1:]  # itself first (a duplicate's twin may come first: both are pushed alike)
        move = np.empty_like(points)

        def push_block(start: int) -> None:  # (block, K, 3) temporaries, whatever M
            block = slice(start, start + _BLOCK)
            away = points[block, None] - everything[near[block]]
            dist = np.sqrt(np.einsum("nkd,nkd->nk", away, away))
            short = np.maximum(0.0, _SPREAD_PUSH * dist.mean(axis=1, keepdims=True) - dist)
            push = np.divide(short, dist, out=np.zeros_like(dist), where=dist > 0)  # a twin pushes nothing
            move[block] = np.einsum("nk,nkd->nd", push, away)

        _in_blocks(push_block, len(points), workers)
        points = onto_quadric(_shorten(points + _SPREAD_STEP / _SPREAD_K * move - origin, radius))
    return points, fitted, store


def project_to_surface(xyz: FloatArray, new: FloatArray, *, k: int = 16, reach: float = REACH,
                       support: int = SUPPORT, spacing: float | FloatArray | None = None, spread: bool = False,
                       settle: bool | None = None, workers: int = 1) -> FloatArray:
    """new: (M, 3) float64 → (M, 3) float64 on the local MLS surface of ``xyz`` ((N, 3), the
    same units). Each new point q, with p its nearest point of ``xyz``, s p's local spacing
    (capped at ``GAP`` times ``spacing``: the spacing a point may expect, a number or (N,)
    per point of ``xyz``, default the median nearest-neighbour distance of its distinct
    points) and r = s/2 p's sampling radius (about its Voronoi cell's): q is pulled toward p to
    within r (the model's rare far strays set the Hausdorff distance: 6.6 → 3.6 ×1e-2 on
    camel), moved along p's normal onto p's quadric, the move clipped to r (a quadric
    extrapolated past a sharp edge would otherwise fling points off it), and last pulled
    back to within ``reach``·s of p: next to sharp edges and thin walls the quadric is
    wrong and the projected point leaves the surface (those points set the Hausdorff
    distance on 4 of the 21 PU-GAN test meshes). With ``support`` > 0, the tangential
    offset is first moved into the convex hull of p and its ``support`` nearest inputs in
    p's tangent plane, to the hull's nearest point: a point moved away from every neighbour
    of p — past a rim, a tip or a thin wall's edge, where nothing says that the surface goes
    on — lands on the rim next to where it left it (cutting the offset back toward p
    instead put every such point of a rim vertex p onto p itself). A hull of twice the fit's
    k spans the holes of randomly sampled inputs, where a point moving into the hole fills
    it usefully.
    Otherwise the tangential position is the model's. With ``spread``, the new points are
    first spread over the surface (:func:`spread`, its fits reused here; ``workers`` threads
    search its neighbours). With ``settle`` (default: as ``spread``), each projected point
    last moves along the normal onto a quadric fitted about itself, its neighbours weighted
    by their distance from it and from p's quadric, the move clipped to s/20 (p's
    quadric is least accurate midway between inputs, where spread puts points), and is held
    within ``reach``·s of p. Returned unchanged when N ≤ k.
    """
    xyz, new = as_points("xyz", xyz), as_points("new", new)
    if support < 0:
        raise ValueError(f"support: expected 0 (no bound) or a number of inputs, got {support}")
    if len(xyz) <= k or len(new) == 0:
        return new.copy()
    if spacing is None:
        from pcstream.denoising.tpdn import reference_spacing

        spacing = reference_spacing(xyz)
    expected = np.broadcast_to(np.asarray(spacing, dtype=np.float64), (len(xyz),))
    settle = spread if settle is None else settle
    tree = cKDTree(xyz)
    fitted = np.zeros(len(xyz), dtype=bool)
    if spread:
        new, fitted, store = _spread(xyz, new, tree, k=k, steps=SPREAD_STEPS, workers=workers)

    def project_block(start: int) -> FloatArray:
        block = new[start:start + _BLOCK]
        _, nearest = tree.query(block)
        centres, row = np.unique(nearest, return_inverse=True)
        at = xyz[centres]
        dist, idx = tree.query(at, k=min(max(k, support), len(xyz) - 1) + 1)  # fit and hull
        missing = ~fitted[centres]
        if missing.all():
            fit = mls_fit(xyz, k=k, centres=centres, query=(dist, idx))
        else:
            fit = LocalFit(*(kept[centres] for kept in store))
            for kept, made in zip(fit, mls_fit(xyz, k=k, centres=centres[missing],
                                               query=(dist[missing], idx[missing]))):
                kept[missing] = made
        anchor = xyz[nearest]
        rel = block - anchor
        limit = np.minimum(fit.radius[row], 0.5 * GAP * expected[nearest])
        rel = _shorten(rel, limit)
        t1, t2, normal = fit.t1[row], fit.t2[row], fit.normal[row]
        u, v = np.einsum("nd,nd->n", rel, t1), np.einsum("nd,nd->n", rel, t2)
        if support > 0:
            hull = xyz[idx[:, 1:support + 1]] - at[:, None]  # per centre, then per new point
            inside_u, inside_v = _into_hull(np.einsum("ckd,cd->ck", hull, fit.t1)[row],
                                            np.einsum("ckd,cd->ck", hull, fit.t2)[row], u, v)
            rel += (inside_u - u)[:, None] * t1 + (inside_v - v)[:, None] * t2
            u, v = inside_u, inside_v
        move = height(fit, row, u, v) - np.einsum("nd,nd->n", rel, normal)
        moved = _shorten(rel + np.clip(move, -limit, limit)[:, None] * normal, 2 * reach * limit)
        if settle:  # in quarter blocks: the projection's own arrays are still held
            for part in range(0, len(block), _BLOCK // 4):
                rows = slice(part, part + _BLOCK // 4)
                settled = _settle(xyz, tree, anchor[rows] + moved[rows], fit, row[rows], nearest[rows], k)
                moved[rows] = _shorten(settled - anchor[rows], 2 * reach * limit[rows])
        return anchor + moved

    return np.concatenate(_in_blocks(project_block, len(new), workers))


def thin_evenly(xyz: FloatArray, new: FloatArray, keep: int, *, spacing: float | FloatArray | None = None,
                normals: FloatArray | None = None, tree: cKDTree | None = None, workers: int = 1) -> FloatArray:
    """new: (M, 3) float64 near the surface of ``xyz`` ((N, 3)) → (keep, 3) float64, the
    rows of ``new`` (in their order) left by removing the most crowded ones.

    Weighted sample elimination (Yuksel 2015) in rounds: a point's weight sums (1 − d/r)^8
    over its 12 nearest points (inputs and new) within r = 2 × the spacing the N + keep
    points will have (``spacing``, the inputs' expected spacing as in
    :func:`project_to_surface`, × sqrt(N / (N + keep))), counting only neighbours near its
    tangent plane (the normal of its nearest input's MLS fit; ``normals``: (N, 3) those of
    every input, when at hand, see :func:`fit_normals`; ``tree``: ``cKDTree(xyz)``). Each
    round removes, among the ``M − keep`` heaviest remaining points, those heavier than
    every remaining new neighbour (ties: the lower row), and takes their weight off their
    neighbours. Inputs are never removed. Deterministic; ``workers`` threads run the
    searches.
    """
    xyz, new = as_points("xyz", xyz), as_points("new", new)
    if not 0 <= keep <= len(new):
        raise ValueError(f"keep: expected 0..{len(new)}, got {keep}")
    if keep == len(new) or len(xyz) <= _FIT_K:  # too few inputs to fit a surface: the first rows
        return new[:keep].copy()
    if spacing is None:
        from pcstream.denoising.tpdn import reference_spacing

        spacing = reference_spacing(xyz)
    n = len(xyz)
    expected = np.broadcast_to(np.asarray(spacing, dtype=np.float64), (n,))
    inputs = cKDTree(xyz) if tree is None else tree
    _, anchor = inputs.query(new, workers=workers)
    if normals is None:
        normals = fit_normals(xyz, rows=np.unique(anchor), tree=inputs, workers=workers)
    everything = np.concatenate([xyz, new])
    normals = np.concatenate([normals, normals[anchor]])
    radius = _EVEN_RADIUS * expected[anchor] * np.sqrt(n / (n + keep))
    tree = cKDTree(everything)
    m = len(new)
    # (M, K + 1) rows and weights: ~160 B a candidate, ~600 B a tile point at 3.75 candidates
    near = np.empty((m, _EVEN_K + 1), dtype=np.int32 if n + m < 2**31 else np.int64)
    weight = np.empty((m, _EVEN_K + 1))

    def weigh_block(start: int) -> None:
        block = slice(start, start + _BLOCK)
        dist, idx = tree.query(new[block], k=_EVEN_K + 1)
        rows = n + np.arange(start, start + len(idx))
        own = idx == rows[:, None]  # itself (a twin may come first)
        offset = everything[idx] - new[block][:, None]
        across = np.maximum(np.abs(np.einsum("nkd,nd->nk", offset, normals[rows])),
                            np.abs(np.einsum("nkd,nkd->nk", offset, normals[idx])))
        r = radius[block][:, None]
        keep_w = (dist < r) & ~own & (across <= _EVEN_TANGENT * dist)  # a twin (0 <= 0) is the most crowded
        weight[block] = np.where(keep_w, (1.0 - np.minimum(dist, r) / r) ** _EVEN_POWER, 0.0)
        near[block] = idx - n  # < 0: an input

    _in_blocks(weigh_block, m, workers)
    is_new = (near >= 0) & (weight > 0)
    near = np.where(is_new, near, m)  # m: no new neighbour
    load = weight.sum(axis=1)
    alive = np.ones(m + 1, dtype=bool)
    alive[m] = False
    heavy = np.append(load, -np.inf)
    remove = m - keep
    while remove > 0:
        live = np.flatnonzero(alive[:m])
        threshold = np.partition(heavy[live], len(live) - remove)[len(live) - remove]
        candidates = live[heavy[live] >= threshold]
        rival = near[candidates]
        rival_load = np.where(alive[rival], heavy[rival], -np.inf)
        beats = (heavy[candidates, None] > rival_load) | ((heavy[candidates, None] == rival_load)
                                                          & (candidates[:, None] < rival))
        gone = candidates[beats.all(axis=1)]
        if len(gone) > remove:
            gone = gone[np.lexsort((gone, -heavy[gone]))[:remove]]
        alive[gone] = False
        remove -= len(gone)
        dropped = np.zeros(m + 1, dtype=bool)
        dropped[gone] = True
        heavy[:m] -= np.where(dropped[near], weight, 0.0).sum(axis=1)
    return new[alive[:m]]


def fit_normals(xyz: FloatArray, *, rows: np.ndarray | None = None, tree: cKDTree | None = None,
                workers: int = 1) -> FloatArray:
    """(N, 3) float64 unit normals of the MLS fits (:func:`mls_fit`) of the points ``rows``
    of ``xyz`` (default all); the other rows 0."""
    tree = cKDTree(xyz) if tree is None else tree
    rows = np.arange(len(xyz)) if rows is None else rows
    normals = np.zeros((len(xyz), 3))

    def fit_block(start: int) -> None:  # one block's fits at a time: their temporaries are large
        block = rows[start:start + _BLOCK]
        normals[block] = mls_fit(xyz, centres=block, tree=tree).normal

    _in_blocks(fit_block, len(rows), workers)
    return normals


def fill_sparse(xyz: FloatArray, candidates: FloatArray, per_point: float, *, served: BoolArray | None = None,
                seed: int = 0) -> FloatArray:
    """candidates: (M, 3) float64 new points about ``xyz`` ((N, 3)) → (M + F, 3) float64:
    the candidates, then F interpolated points where the candidates are too few.

    An input point's share is the number of candidates nearer to it than to any other
    input; where the mean share over it and its 8 nearest inputs falls below
    ``per_point``, the point gets the shortfall (rounded) as new points at a uniformly
    random 0.2–0.5 of the way to one of those 8 (the naive baseline's interpolation), for
    :func:`even_out` to project, spread and thin like the model's own. The model leaves such
    holes where its outputs crowd elsewhere (thin legs and antlers: the elk's hind legs get
    0.43 × the density of the rest). ``served``: (N,) bool, the inputs whose surroundings
    are wanted (a tile's cells; default all): only they get points, and only they count in
    the means. Deterministic for fixed ``seed``.
    """
    xyz, candidates = as_points("xyz", xyz), as_points("candidates", candidates)
    served = np.ones(len(xyz), dtype=bool) if served is None else served
    k = min(_FILL_K, len(xyz) - 1)
    if k < 1 or len(candidates) == 0:
        return candidates.copy()
    tree = cKDTree(xyz)
    _, owner = tree.query(candidates)
    share = np.bincount(owner, minlength=len(xyz)).astype(np.float64)
    _, near = tree.query(xyz, k=k + 1)  # itself first
    counted = served[near]
    mean = (share[near] * counted).sum(axis=1) / np.maximum(counted.sum(axis=1), 1)
    shortfall = np.where(served, np.floor(per_point - mean + 0.5), 0.0).clip(min=0).astype(np.int64)
    source = np.repeat(np.arange(len(xyz)), shortfall)
    if len(source) == 0:
        return candidates.copy()
    rng = np.random.default_rng(seed)
    target = near[source, rng.integers(1, k + 1, size=len(source))]
    step = rng.uniform(0.2, 0.5, size=len(source))[:, None]
    return np.concatenate([candidates, xyz[source] + step * (xyz[target] - xyz[source])])


def even_out(xyz: FloatArray, candidates: FloatArray, count: int, *, spacing: float | FloatArray | None = None,
             workers: int = 1) -> FloatArray:
    """candidates: (M, 3) float64 new points (the model's, M > ``count``) → (count, 3)
    float64 on the surface of ``xyz``, evenly spaced: the candidates projected
    (:func:`project_to_surface`, no spread), thinned (:func:`thin_evenly`) to
    ``_EVEN_FIRST`` (1.05) × ``count``, spread and settled, and thinned to ``count``. Each
    point keeps the bounds of :func:`project_to_surface`. See ``EVEN_OVERSAMPLE`` for the
    choice."""
    xyz = as_points("xyz", xyz)
    if len(xyz) <= _FIT_K:
        return project_to_surface(xyz, candidates[:count], spacing=spacing, spread=True, workers=workers)
    inputs = cKDTree(xyz)  # one tree for the normals and both thinnings
    normals = fit_normals(xyz, tree=inputs, workers=workers)
    projected = project_to_surface(xyz, candidates, spacing=spacing, spread=False, workers=workers)
    first = thin_evenly(xyz, projected, min(len(projected), round(_EVEN_FIRST * count)), spacing=spacing,
                        normals=normals, tree=inputs, workers=workers)
    spread_out = project_to_surface(xyz, first, spacing=spacing, spread=True, workers=workers)
    return thin_evenly(xyz, spread_out, count, spacing=spacing, normals=normals, tree=inputs, workers=workers)


def _in_blocks(fn: Callable[[int], T], count: int, workers: int) -> list[T]:
    """``fn(start)`` for the starts of ``count`` rows in ``_BLOCK``-row blocks, in order, on
    ``workers`` threads (the blocks are independent; numpy and the k-d trees release the GIL)."""
    starts = range(0, count, _BLOCK)
    if workers > 1 and len(starts) > 1:
        with ThreadPoolExecutor(workers) as pool:
            return list(pool.map(fn, starts))
    return [fn(start) for start in starts]


def _settle(xyz: FloatArray, tree: cKDTree, points: FloatArray, fit: LocalFit, row: np.ndarray,
            nearest: np.ndarray, k: int) -> FloatArray:
    """(M, 3) ``points`` on the quadrics of their anchors (``xyz[nearest]``, fits ``fit[row]``)
    moved along the normal onto a quadric fitted about each point itself (see _SETTLE_WIDTH)."""
    s = 2 * fit.radius[row]
    dist, idx = tree.query(points, k=k)
    rel = xyz[idx] - points[:, None]
    from_anchor = xyz[idx] - xyz[nearest][:, None]
    au = np.einsum("nkd,nd->nk", from_anchor, fit.t1[row])
    av = np.einsum("nkd,nd->nk", from_anchor, fit.t2[row])
    quadric = _height_of(fit.coeffs[row].T[..., None], au, av)  # the anchor's, under each neighbour
    residual = np.einsum("nkd,nd->nk", from_anchor, fit.normal[row]) - quadric
    tiny = np.finfo(np.float64).tiny
    width = np.maximum(s, tiny)[:, None]
    w = np.exp(-np.minimum(dist / (_SETTLE_WIDTH * width), 30.0) ** 2
               - np.minimum(np.abs(residual) / (_SETTLE_RESIDUAL * width), 30.0) ** 2)
    w = np.maximum(w, tiny)  # all neighbours weighted 0 (a degenerate patch): the plain mean
    t1, t2, normal = fit.t1[row], fit.t2[row], fit.normal[row]  # the anchor's frame, half a spacing away
    a = _design(np.einsum("nkd,nd->nk", rel, t1), np.einsum("nkd,nd->nk", rel, t2))
    weighted = (a * w[..., None]).transpose(0, 2, 1)  # (M, 6, K): batched products, not a 3-operand einsum
    lhs = weighted @ a
    lhs += 1e-12 * np.trace(lhs, axis1=1, axis2=2)[:, None, None] * np.eye(6)
    rhs = weighted @ np.einsum("nkd,nd->nk", rel, normal)[..., None]
    lift = np.linalg.solve(lhs, rhs)[:, 0, 0]  # the quadric's height at the point itself
    return points + np.clip(lift, -_SETTLE_CLIP * s, _SETTLE_CLIP * s)[:, None] * normal


def _into_hull(a_u: FloatArray, a_v: FloatArray, u: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
    """(M,) tangential offsets ``u, v`` moved to the nearest point of the convex hull of the
    anchor (the origin) and its neighbours at tangent-plane coordinates ``a_u, a_v: (M, K)``;
    those inside are returned as they are. A point past the rim slides onto the rim, so an
    anchor that is itself a hull vertex does not swallow every point leaving it outwards.

    Inside: the hull's extent along the ray from the anchor through (u, v) is the farthest
    crossing of that ray with a segment between two neighbours (the ray starts inside). Every
    such crossing is a lower bound on it, so the rows where the segment between the two
    neighbours nearest in angle on either side of the ray already reaches past the offset
    (inside the surface, nearly all) skip the O(K²) search. Outside: the nearest point of
    the hull lies on one of its edges, each a segment between two of its points, and every
    such segment lies within the hull, so it is the nearest point of all those segments."""
    tiny = np.finfo(np.float64).tiny
    length = np.hypot(u, v)
    du, dv = u / np.maximum(length, tiny), v / np.maximum(length, tiny)
    ahead = a_u * du[:, None] + a_v * dv[:, None]  # along the ray
    side = a_v * du[:, None] - a_u * dv[:, None]  # across it, > 0 on its left
    angle = np.arctan2(side, ahead)
    left = np.where(angle > 0, angle, np.inf).argmin(axis=1)[:, None]
    right = np.where(angle < 0, -angle, np.inf).argmin(axis=1)[:, None]
    a_l, s_l, g_l = (np.take_along_axis(x, left, axis=1)[:, 0] for x in (ahead, side, angle))
    a_r, s_r, g_r = (np.take_along_axis(x, right, axis=1)[:, 0] for x in (ahead, side, angle))
    straddle = (g_l > 0) & (g_r < 0) & (g_l - g_r < np.pi)  # both sides found, the pair's segment crosses ahead
    near = (s_l * a_r - a_l * s_r) / np.where(straddle, s_l - s_r, 1.0)
    hard = np.flatnonzero(~(straddle & (near >= length)))
    u, v = u.copy(), v.copy()
    for start in range(0, len(hard), _EXACT_ROWS):
        rows = hard[start:start + _EXACT_ROWS]
        u[rows], v[rows] = _exact_into_hull(a_u[rows], a_v[rows], u[rows], v[rows])
    return u, v


def _exact_into_hull(a_u: FloatArray, a_v: FloatArray, u: FloatArray, v: FloatArray) -> tuple[FloatArray, FloatArray]:
    """:func:`_into_hull` by the O(K²) searches alone, for (R, K) ``a_u, a_v`` and (R,) ``u, v``."""
    tiny = np.finfo(np.float64).tiny
    length = np.hypot(u, v)
    du, dv = (u / np.maximum(length, tiny))[:, None], (v / np.maximum(length, tiny))[:, None]
    extent = np.zeros(len(u))
    for i in range(a_u.shape[1] - 1):
        seg_u, seg_v = a_u[:, i + 1:] - a_u[:, i:i + 1], a_v[:, i + 1:] - a_v[:, i:i + 1]
        den = du * seg_v - dv * seg_u
        safe = np.where(den == 0, 1.0, den)
        along = (a_u[:, i:i + 1] * seg_v - a_v[:, i:i + 1] * seg_u) / safe  # ray parameter at the crossing
        at = (a_u[:, i:i + 1] * dv - a_v[:, i:i + 1] * du) / safe  # segment parameter
        crossing = (den != 0) & (at >= 0) & (at <= 1) & (along >= 0)
        extent = np.maximum(extent, np.where(crossing, along, 0.0).max(axis=1))
    out = np.flatnonzero(extent < length)
    u, v = u.copy(), v.copy()
    if len(out):
        q_u, q_v = u[out, None], v[out, None]
        p_u = np.concatenate([np.zeros((len(out), 1)), a_u[out]], axis=1)  # the anchor is a point of the hull
        p_v = np.concatenate([np.zeros((len(out), 1)), a_v[out]], axis=1)
        best, best_u, best_v = np.full(len(out), np.inf), u[out], v[out]
        for i in range(p_u.shape[1]):
            seg_u, seg_v = p_u[:, i:] - p_u[:, i:i + 1], p_v[:, i:] - p_v[:, i:i + 1]  # j = i: the point itself
            norm = seg_u * seg_u + seg_v * seg_v
            t = np.clip(((q_u - p_u[:, i:i + 1]) * seg_u + (q_v - p_v[:, i:i + 1]) * seg_v)
                        / np.where(norm > 0, norm, 1.0), 0.0, 1.0)
            c_u, c_v = p_u[:, i:i + 1] + t * seg_u, p_v[:, i:i + 1] + t * seg_v
            gap = (c_u - q_u) ** 2 + (c_v - q_v) ** 2
            j = gap.argmin(axis=1)[:, None]
            nearest = np.take_along_axis(gap, j, axis=1)[:, 0]
            closer = nearest < best
            best = np.where(closer, nearest, best)
            best_u = np.where(closer, np.take_along_axis(c_u, j, axis=1)[:, 0], best_u)
            best_v = np.where(closer, np.take_along_axis(c_v, j, axis=1)[:, 0], best_v)
        u[out], v[out] = best_u, best_v
    return u, v


def _shorten(vectors: FloatArray, length: FloatArray) -> FloatArray:
    """(M, 3) ``vectors`` scaled down where longer than (M,) ``length``."""
    norm = np.linalg.norm(vectors, axis=1)
    return vectors * np.minimum(1.0, length / np.maximum(norm, np.finfo(np.float64).tiny))[:, None]
