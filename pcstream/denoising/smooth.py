"""Feature-preserving smoothing: every point moved onto a robust local quadric of its neighbours.

TPDn removes the points it judges noise and leaves the rest where they were measured; the
Gaussian jitter of every kept point survives it, and PU-Net reproduces that jitter around
each point. This stage moves points instead of removing them.

Per point p and iteration: its K nearest neighbours (itself included) in a local frame
from their weighted PCA; a quadric height h(u, v) fitted to them by iteratively reweighted
least squares, with spatial Gaussian weights and Welsch weights on the residuals. The
residual weights are what keeps sharp features: at a crease, the neighbours across it sit
far from the quadric of p's own face and lose their weight within a round or two, so p is
fitted to its own face instead of to the rounded mean of both (plain MLS). p then moves to
its foot on the quadric, along the quadric's normal, by at most ``CAP`` robust residual
scales (1.4826 × the median absolute residual of its neighbours). A quadric follows a
sphere or cylinder to second order, so curved surfaces keep their radius (no shrinkage, as
Laplacian or plane-projection smoothing has).

No knob: the neighbourhood is K points, so its radius follows the local density (frames
whose spacing grows with range included); the Gaussian's width is a fixed fraction of that
radius; the residual scale is measured per point. The cloud's noise level σ bounds every
move (at most ``NOISE_CAP`` σ). It is measured from the medians over all points of the
robust residual scales of small quadric fits, at ``NOISE_K`` neighbours and at
``NOISE_K_WIDE``: a fit's residual holds the noise, the same at both sizes once corrected
for the fit's 6 degrees of freedom, plus the surface's departure from a quadric, which
grows as r³ with the neighbourhood's radius r, so its square as K³; two sizes separate the
two. A clean scan measures σ ≈ 0 and its points stay where they are; bounded by the median
scale alone, points near creases and on tight curves of a clean scan moved by the fits'
model error (the upsampler's training meshes at 2 048 points: mean point-to-surface
distance 0 → 3.0e-3, Chamfer distance +7 %). The medians come from histograms of log₂
scales (:class:`NoiseHistogram`) that tiles merge exactly, so a tiled run measures the
same level.

The constants K, ITERATIONS, WIDTH and NOISE_CAP were chosen by
``benchmarks/smooth_tune.py`` on the upsampler's training meshes and procedural parts,
never on the PU-GAN test meshes (``benchmarks/results/smooth_tune.json``): 48, 2, 0.6 and
6 give a mean point-to-surface distance over σ = 0.5–2 % of the diagonal of 11.2e-3,
against 21.6e-3 unsmoothed and 12.3e-3 for PCL's MLS at its best radius there (4 spacings),
within 1 % of the best setting tried at two thirds of its cost.

Letters: N points, B a block of them, K neighbours.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from pcstream._typing import FloatArray, IntArray, as_points
from pcstream.denoising.blocks import map_blocks
from pcstream.denoising.tpdn import reference_spacing

__all__ = ["smooth", "SmoothResult", "NoiseHistogram", "noise_scales", "noise_histogram", "noise_level",
           "merge_histograms", "K", "ITERATIONS", "reach"]

K = 48  # neighbours per fit, the point itself included
ITERATIONS = 2  # each fit uses the positions the previous iteration gave
ROBUST_ROUNDS = 3  # reweighted fits per point and iteration
WIDTH = 0.6  # the spatial Gaussian's width, in units of the K-th neighbour's distance
WELSCH = 2.5  # residuals this many robust scales off the quadric keep weight e^-1
CAP = 3.0  # the largest move, in robust residual scales
NOISE_K, NOISE_K_WIDE = 10, 16  # neighbours of the fits that measure the noise level
NOISE_CAP = 6.0  # the largest move, in noise levels (benchmarks/smooth_tune.py)
_BINS_PER_OCTAVE = 64  # resolution of the noise histogram: 1.1 % in scale
_LOWEST, _OCTAVES = -80, 120  # log₂ range of the histogram: 2⁻⁸⁰ … 2⁴⁰ coordinate units
# No fit uses a neighbour farther than this many spacings: the K-th neighbour lies at
# √(K/π)/√ρ ≈ 8.3 spacings at random sampling's density ρ ≈ 0.22/s², so the cut only
# shortens the fits of sparse points and small classes, whose K nearest would otherwise
# reach past any halo.
RADIUS = 10.0
_LEAST = 10  # fewer neighbours of its own label than this: the point stays where it is
_BLOCK = 2_048  # rows per block: its (B, 15, K) monomials (8 MB) stay in cache


class SmoothResult(NamedTuple):
    """xyz: (N, 3) float64 smoothed coordinates, row for row; moved: (N,) float64 distance
    each point moved; noise: (N,) float64 the last iteration's robust residual scale per
    point (a local noise estimate, coordinate units)."""

    xyz: FloatArray
    moved: FloatArray
    noise: FloatArray


class NoiseHistogram(NamedTuple):
    """counts: class label → (2, _OCTAVES · _BINS_PER_OCTAVE) int64 points per log₂ bin of
    their robust residual scales at NOISE_K and NOISE_K_WIDE neighbours (the ends take what
    falls outside); merged by adding, class by class."""

    counts: dict[int, np.ndarray]


def reach(spacing: float) -> float:
    """How far from a point its answer can depend on other points (coordinate units), for a
    surface of median nearest-neighbour distance ``spacing``: ``RADIUS`` spacings per
    iteration (no fit uses a point farther than that, see :func:`smooth`)."""
    return ITERATIONS * RADIUS * spacing


# The quadric's terms u^a v^b, and every product of two of them (degree ≤ 4): the normal
# equations of a weighted fit are weighted sums of these 15 monomials, so a round costs
# 15 + 6 sums over the neighbours instead of a (K, 6) design's (6, 6) products.
_TERMS = ((0, 0), (1, 0), (0, 1), (2, 0), (1, 1), (0, 2))
_MONOMIALS = tuple((a, d - a) for d in range(5) for a in range(d, -1, -1))
_PRODUCT = np.array([[_MONOMIALS.index((a + c, b + e)) for c, e in _TERMS] for a, b in _TERMS])


def _monomials(u: FloatArray, v: FloatArray) -> FloatArray:
    """(B, 15, K) u^a v^b of (B, K) tangent coordinates, in the order of ``_MONOMIALS``
    (the first six are the quadric's terms)."""
    pu, pv = [np.ones_like(u), u], [np.ones_like(v), v]
    for _ in range(3):
        pu.append(pu[-1] * u)
        pv.append(pv[-1] * v)
    out = np.empty((len(u), len(_MONOMIALS), u.shape[1]))
    for m, (a, b) in enumerate(_MONOMIALS):
        np.multiply(pu[a], pv[b], out=out[:, m])
    return out


def _weighted_fit(monomials: FloatArray, height: FloatArray, w: FloatArray) -> FloatArray:
    """(B, 6) weighted least-squares quadric coefficients of (B, K) ``height`` over (B, 15, K)
    ``monomials`` with (B, K) weights; a 1e-10 relative ridge keeps degenerate
    neighbourhoods (a line, few labelled points) solvable."""
    moments = np.einsum("bk,bmk->bm", w, monomials)
    lhs = moments[:, _PRODUCT]
    lhs += 1e-10 * np.trace(lhs, axis1=1, axis2=2)[:, None, None] * np.eye(6)
    rhs = np.einsum("bk,bmk->bm", w * height, monomials[:, :6])
    return np.linalg.solve(lhs, rhs[..., None])[..., 0]


def _clip_length(vectors: FloatArray, limit: FloatArray | float) -> FloatArray:
    """(B, 3) ``vectors`` scaled down where longer than ``limit`` ((B,) or one value); no
    division by the length of a vector short enough to keep (a zero one included)."""
    length = np.linalg.norm(vectors, axis=1)
    long = length > limit
    return vectors * np.where(long, limit / np.where(long, length, 1.0), 1.0)[:, None]


def _row_median(values: FloatArray, valid: np.ndarray, count: np.ndarray) -> FloatArray:
    """(B,) median of each row of (B, K) ``values`` over its ``valid`` entries (``count`` of them)."""
    ordered = np.sort(np.where(valid, values, np.inf), axis=1)
    low = np.take_along_axis(ordered, np.maximum(count - 1, 0)[:, None] // 2, axis=1)[:, 0]
    high = np.take_along_axis(ordered, np.maximum(count, 1)[:, None] // 2, axis=1)[:, 0]
    return 0.5 * (low + np.where(count > 0, high, low))


def _project(xyz: FloatArray, rows: slice, idx: IntArray, within: np.ndarray) -> tuple[FloatArray, FloatArray]:
    """(B, 3) moves and (B,) robust residual scales of the points ``rows`` of ``xyz``, whose
    neighbours (the point itself included) are ``idx: (B, K)``, those with ``within``
    ((B, K) bool) False left out."""
    tiny = np.finfo(np.float64).tiny
    centre = xyz[rows]
    rel = xyz[idx] - centre[:, None]
    dist = np.sqrt(np.einsum("bkd,bkd->bk", rel, rel))
    near = np.where(within, dist, 0.0)
    width = np.maximum(WIDTH * near.max(axis=1), tiny)
    with np.errstate(over="ignore"):  # a point with no neighbour in reach has width ~0
        w = np.where(within, np.exp(-np.minimum(near / width[:, None], 30.0) ** 2), 0.0)
    mean = np.einsum("bk,bkd->bd", w, rel) / w.sum(1)[:, None]
    centred = rel - mean[:, None]
    _, vecs = np.linalg.eigh((centred * w[..., None]).transpose(0, 2, 1) @ centred)
    t1, t2, normal = vecs[:, :, 2], vecs[:, :, 1], vecs[:, :, 0]
    u, v = np.einsum("bkd,bd->bk", rel, t1), np.einsum("bkd,bd->bk", rel, t2)
    height = np.einsum("bkd,bd->bk", rel, normal)
    monomials = _monomials(u, v)
    valid = w > 0
    count = valid.sum(1)
    weight = w
    for _ in range(ROBUST_ROUNDS):
        coeffs = _weighted_fit(monomials, height, weight)
        residual = height - np.einsum("bmk,bm->bk", monomials[:, :6], coeffs)
        residual = np.where(valid, residual, 0.0)  # neighbours left out weigh nothing, whatever they are
        scale = np.maximum(1.4826 * _row_median(np.abs(residual), valid, count), 1e-9 * width)
        with np.errstate(over="ignore"):  # a lone point's scale is ~0: its ratios go to inf, weight 0
            weight = w * np.exp(-np.minimum(np.abs(residual) / (WELSCH * scale[:, None]), 30.0) ** 2)
    c0, c1, c2 = coeffs[:, 0], coeffs[:, 1], coeffs[:, 2]
    slope = 1.0 + c1 * c1 + c2 * c2
    move = _clip_length((c0 / slope)[:, None] * (normal - c1[:, None] * t1 - c2[:, None] * t2), CAP * scale)
    move[count < _LEAST] = 0.0
    return move, scale


class _Neighbours(NamedTuple):
    """Each point's nearest points, nearest first (rows: (N, k) int), and which of them lie
    within its fits' radius (within: (N, k) bool)."""

    rows: IntArray
    within: np.ndarray


def _neighbours(xyz: FloatArray, k: int, radius: FloatArray, threads: int) -> _Neighbours:
    """The k nearest points of every point of ``xyz``, and which lie within (N,) ``radius``."""
    dist, rows = cKDTree(xyz).query(xyz, k=min(k, len(xyz)), workers=threads)
    return _Neighbours(rows, dist <= radius[:, None])


def _fits(xyz: FloatArray, k: int, threads: int, near: _Neighbours) -> tuple[FloatArray, FloatArray]:
    """(N, 3) moves onto, and (N,) robust residual scales of, every point's fit over its k
    nearest points (the first k columns of ``near``)."""
    idx, within = near.rows[:, :k], near.within[:, :k]

    def block(rows: slice) -> tuple[FloatArray, FloatArray]:
        return _project(xyz, rows, idx[rows], within[rows])

    parts = map_blocks(block, len(xyz), threads=threads, block=_BLOCK)
    return np.concatenate([move for move, _ in parts]), np.concatenate([scale for _, scale in parts])


def _radius(xyz: FloatArray, spacing: float | FloatArray | None) -> FloatArray:
    """(N,) fit radius: ``RADIUS`` × the spacing at each point (one value, (N,) values, or
    None: the cloud's median nearest-neighbour distance over its distinct points, as the
    engine measures the dataset's)."""
    if spacing is None:
        spacing = reference_spacing(xyz)
    spacing = np.broadcast_to(np.asarray(spacing, np.float64), (len(xyz),))
    if not (np.isfinite(spacing).all() and (spacing >= 0).all()):
        raise ValueError("spacing: expected finite values ≥ 0")
    return RADIUS * spacing


def _classes(xyz: FloatArray, labels: np.ndarray | None) -> list[tuple[int, np.ndarray]]:
    """(label, rows) of each class of ``labels`` ((N,) integers; None: one class, label 0)."""
    if labels is None:
        return [(0, np.arange(len(xyz)))]
    labels = np.asarray(labels)
    if labels.shape != (len(xyz),):
        raise ValueError(f"labels: expected ({len(xyz)},), got {labels.shape}")
    if labels.dtype.kind not in "iub":
        raise ValueError(f"labels: expected integers, got {labels.dtype}")
    order = np.argsort(labels, kind="stable")
    values, starts = np.unique(labels[order], return_index=True)
    return [(int(v), rows) for v, rows in zip(values, np.split(order, starts[1:]))]


def noise_scales(xyz: FloatArray, *, labels: np.ndarray | None = None, spacing: float | FloatArray | None = None,
                 threads: int = 1) -> FloatArray:
    """(N, 2) robust residual scales of each point's quadrics over its ``NOISE_K`` and
    ``NOISE_K_WIDE`` nearest points of its own class (coordinate units), within ``RADIUS``
    spacings (``spacing``: as for :func:`smooth`); NaN for the points of a class of at most
    ``NOISE_K_WIDE`` points."""
    xyz = as_points("xyz", xyz)
    radius = _radius(xyz, spacing)
    out = np.full((len(xyz), 2), np.nan)
    for _, rows in _classes(xyz, labels):
        if len(rows) > NOISE_K_WIDE:
            points = xyz[rows]
            out[rows] = _class_scales(points, threads, _neighbours(points, NOISE_K_WIDE, radius[rows], threads))
    return out


def _class_scales(xyz: FloatArray, threads: int, near: _Neighbours) -> FloatArray:
    return np.column_stack([_fits(xyz, k, threads, near)[1] for k in (NOISE_K, NOISE_K_WIDE)])


def noise_histogram(scales: FloatArray, labels: np.ndarray | None = None) -> NoiseHistogram:
    """The :class:`NoiseHistogram` of (N, 2) ``scales`` (see :func:`noise_scales`) by class
    (``labels``: (N,) integers, or None: one class 0); NaN rows are left out."""
    scales = np.asarray(scales, np.float64).reshape(-1, 2)
    counts = {}
    for label, rows in _classes(scales, labels):
        part = scales[rows]
        part = part[np.isfinite(part).all(axis=1)]
        octave = np.log2(np.maximum(part, np.finfo(np.float64).tiny))
        bins = np.clip(np.floor((octave - _LOWEST) * _BINS_PER_OCTAVE), 0, _OCTAVES * _BINS_PER_OCTAVE - 1)
        counts[label] = np.stack([np.bincount(bins[:, i].astype(np.int64), minlength=_OCTAVES * _BINS_PER_OCTAVE)
                                  for i in range(2)])
    return NoiseHistogram(counts)


def merge_histograms(a: NoiseHistogram, b: NoiseHistogram) -> NoiseHistogram:
    none = np.zeros((2, _OCTAVES * _BINS_PER_OCTAVE), np.int64)
    return NoiseHistogram({label: a.counts.get(label, none) + b.counts.get(label, none)
                           for label in sorted(set(a.counts) | set(b.counts))})


def _median(counts: np.ndarray) -> float:
    """The median of one row of a histogram of log₂ scales (its bin's geometric centre)."""
    total = int(counts.sum())
    median = int(np.searchsorted(np.cumsum(counts), (total + 1) // 2))
    return float(2.0 ** (_LOWEST + (median + 0.5) / _BINS_PER_OCTAVE))


def noise_level(histogram: NoiseHistogram, label: int = 0) -> float:
    """The noise level σ (coordinate units) a :class:`NoiseHistogram` measures for class
    ``label``; 0 when it holds none of that class.

    With a and b the two median scales over √(1 − 6/K) (the fit's own degrees of freedom),
    a² = σ² + m² and b² = σ² + m²·(K_wide/K)³, m the model error at K: σ² = a² − m²."""
    counts = histogram.counts.get(label)
    if counts is None or not int(counts[0].sum()):
        return 0.0
    small = _median(counts[0]) / np.sqrt(1 - 6 / NOISE_K)
    wide = _median(counts[1]) / np.sqrt(1 - 6 / NOISE_K_WIDE)
    model = max(wide * wide - small * small, 0.0) / ((NOISE_K_WIDE / NOISE_K) ** 3 - 1)
    return float(np.sqrt(max(small * small - model, 0.0)))


def smooth(xyz: FloatArray, *, noise: NoiseHistogram | float | None = None, labels: np.ndarray | None = None,
           spacing: float | FloatArray | None = None, threads: int = 1, iterations: int = ITERATIONS) -> SmoothResult:
    """xyz: (N, 3) float64, any units → :class:`SmoothResult` (see the module docstring).

    labels: (N,) integer class per point, or None (one surface): each class is smoothed as
    a cloud of its own, at its own noise level. noise: the noise levels, as the
    :class:`NoiseHistogram` of a whole dataset (a tile's run gets the merged one), or one
    level for every class (coordinate units), or None to measure them on ``xyz``. spacing:
    the dataset's median nearest-neighbour distance (coordinate units), or (N,) the spacing
    expected at each point (a sensor frame's, growing with range), or None: ``xyz``'s own
    median over its distinct points; no fit uses a point farther than ``RADIUS`` spacings.
    A class of at most K points is returned unchanged. Deterministic: the same bits whatever ``threads``.
    """
    xyz = as_points("xyz", xyz)
    classes = _classes(xyz, labels)
    if iterations < 0:
        raise ValueError(f"iterations: expected ≥ 0, got {iterations}")
    if not np.isfinite(xyz).all():
        raise ValueError("xyz: coordinates must be finite")
    if not (noise is None or isinstance(noise, NoiseHistogram) or noise >= 0):
        raise ValueError(f"noise: expected a level ≥ 0, got {noise}")
    radius = _radius(xyz, spacing)
    out, scale = xyz.copy(), np.zeros(len(xyz))
    for label, rows in classes:
        if len(rows) <= K or iterations == 0:
            continue
        # Every iteration fits a point to the K points nearest it before smoothing: they
        # move by a fraction of the spacing, and a second search cost a quarter of the run.
        points = xyz[rows]
        near = _neighbours(points, K, radius[rows], threads)
        if noise is None:
            level = noise_level(noise_histogram(_class_scales(points, threads, near)))
        else:
            level = noise_level(noise, label) if isinstance(noise, NoiseHistogram) else float(noise)
        for _ in range(iterations):
            move, scale[rows] = _fits(points, K, threads, near)
            points = points + _clip_length(move, NOISE_CAP * level)
        out[rows] = points
    return SmoothResult(out, np.linalg.norm(out - xyz, axis=1), scale)
