"""Automatic thresholds: polynomial fits to feature histograms, degree by AIC, the
inflection point on the tail side of the mode (TPDn, section 3).

Histograms are mergeable across tiles: every tile counts its core points into the same
FIXED fine bins (``EDGES``), partial results add, and only the merged histogram is fitted.
The data-driven bin rule is applied at fit time by coarsening the fine bins: the
Freedman–Diaconis width 2·IQR·n^(-1/3) (IQR read off the cumulative counts), rounded to a
whole number of fine bins, but never fewer than ``MIN_BINS`` bins over the fitted range.

Fit: counts against bin centres, ``np.polynomial.Polynomial.fit`` (x mapped to [-1, 1]) of
degree 4, 5 and 6, AIC = n·ln(RSS/n) + 2(d+1), lowest AIC wins (ties: lower degree), unless a
degree is forced (the paper's Table 1 sensitivity study). The
fitted range runs from the first occupied bin to the 99th percentile: the sparse far tail
only makes the polynomial oscillate. Threshold: the smallest real root of f'' in the
fitted range above the histogram mode at which f'' turns from negative to positive (the
shoulder where the peak gives way to the tail). If there is none, the fallback is
mode + 2·1.4826·MAD (MAD about the median, from the histogram), logged.
"""
from __future__ import annotations

import logging
from typing import NamedTuple

import numpy as np

from pcstream._typing import FloatArray, IntArray
from pcstream.denoising.features import PointFeatures

__all__ = ["EDGES", "DEGREES", "MIN_BINS", "MIN_SAMPLES", "Histograms", "ThresholdFit", "Thresholds", "histograms",
           "merge_histograms", "fit_threshold", "fit_thresholds", "check_degree"]

log = logging.getLogger(__name__)

#: fixed fine bin edges per feature (the same for every tile, so histograms merge by sum):
#: angle 0-90° in 1/8° bins; size log2((r/s)²), s the dataset's reference spacing, over
#: [-16, 16] in 1/32 bins.
EDGES = {"angle": np.linspace(0.0, 90.0, 721), "size": np.linspace(-16.0, 16.0, 1025)}
DEGREES = (4, 5, 6)
MIN_BINS = 24  # > 3 × the largest coefficient count, so the AIC comparison is meaningful
MIN_SAMPLES = 32  # a histogram with fewer counts is not fitted (that feature does not vote)


class Histograms(NamedTuple):
    """Fine-bin counts of the per-point features: angle of the points in at least one
    triangle, (720,) int64 over ``EDGES["angle"]``; size of all, (1024,) over ``EDGES["size"]``.
    """

    angle: IntArray
    size: IntArray


class ThresholdFit(NamedTuple):
    """One feature's fit. edges: (B+1,) coarse bin edges; counts: (B,) int64; lo, hi: the
    fitted range; degree; coefficients: (degree+1,) in the [-1, 1] window over (lo, hi);
    aics: (3,) float64 for ``DEGREES``; mode, threshold, spread (threshold - mode, > 0), in
    feature units; fallback: True when no inflection point was found."""

    edges: FloatArray
    counts: IntArray
    lo: float
    hi: float
    degree: int
    coefficients: FloatArray
    aics: FloatArray
    mode: float
    threshold: float
    spread: float
    fallback: bool


class Thresholds(NamedTuple):
    """The two fits TPDn uses: angle (degrees) and size (log2 spacing² units); None for a
    feature with fewer than ``MIN_SAMPLES`` counts."""

    angle: ThresholdFit | None
    size: ThresholdFit | None


def histograms(features: PointFeatures, core: np.ndarray | None = None) -> Histograms:
    """Fine histograms of ``features`` over ``core`` points ((N,) bool, default all)."""
    use = np.ones(len(features.angle), dtype=bool) if core is None else np.asarray(core, dtype=bool)
    picked = {"angle": features.angle[use & (features.triangles > 0)], "size": features.size[use]}
    counts = [np.histogram(np.clip(picked[name], EDGES[name][0], EDGES[name][-1]), bins=EDGES[name])[0]
              for name in Histograms._fields]
    return Histograms(*(c.astype(np.int64) for c in counts))


def merge_histograms(a: Histograms, b: Histograms) -> Histograms:
    """The histogram of the union of two disjoint point sets (associative, commutative)."""
    return Histograms(*(x + y for x, y in zip(a, b)))


def fit_thresholds(h: Histograms, *, degree: int | None = None) -> Thresholds:
    """Fit both features' merged histograms (see :func:`fit_threshold`)."""
    return Thresholds(*(fit_threshold(counts, EDGES[name], name=name, degree=degree)
                        if counts.sum() >= MIN_SAMPLES else None for name, counts in zip(Histograms._fields, h)))


def check_degree(degree: int | None) -> None:
    """ValueError unless ``degree`` is None (AIC choice) or one of ``DEGREES``."""
    if degree is not None and degree not in DEGREES:
        raise ValueError(f"degree: expected None (chosen by AIC) or one of {DEGREES}, got {degree!r}")


def _quantile(counts: IntArray, edges: FloatArray, q: float) -> float:
    """q-quantile of a histogram, linear inside the bin."""
    cum = np.cumsum(counts)
    target = q * cum[-1]
    i = int(np.searchsorted(cum, target, side="left"))
    before = cum[i - 1] if i else 0
    frac = (target - before) / counts[i] if counts[i] else 0.0
    return float(edges[i] + frac * (edges[i + 1] - edges[i]))


def _coarse(counts: IntArray, edges: FloatArray) -> tuple[IntArray, FloatArray]:
    """Freedman–Diaconis coarsening of the fine bins over the fitted range."""
    lo = int(np.flatnonzero(counts)[0])
    span = max(int(np.searchsorted(edges, _quantile(counts, edges, 0.99), side="right")) - lo, 1)
    iqr = _quantile(counts, edges, 0.75) - _quantile(counts, edges, 0.25)
    width = 2.0 * iqr * counts.sum() ** (-1.0 / 3.0)
    factor = int(np.clip(round(width / (edges[1] - edges[0])), 1, max(span // MIN_BINS, 1)))
    n_bins = min(-(-span // factor), (len(counts) - lo) // factor)
    merged = counts[lo:lo + n_bins * factor].reshape(n_bins, factor).sum(axis=1)
    return merged, edges[lo:lo + n_bins * factor + 1:factor]


def fit_threshold(counts: IntArray, edges: FloatArray, *, name: str = "feature",
                  degree: int | None = None) -> ThresholdFit:
    """Threshold of one feature from its fine histogram ((B,) counts over (B+1,) edges).

    Needs at least one count; see the module docstring for the rules. ``degree`` forces
    one of ``DEGREES`` instead of the AIC choice (the AICs of all are still reported).
    With fewer bins than the degree needs, no polynomial is fitted (degree 0) and the
    fallback is used.
    """
    check_degree(degree)
    counts = np.asarray(counts, dtype=np.int64)
    edges = np.asarray(edges, dtype=np.float64)
    if counts.ndim != 1 or edges.shape != (len(counts) + 1,):
        raise ValueError(f"counts: expected (B,) counts for (B+1,) edges, got {counts.shape}, {edges.shape}")
    if counts.sum() == 0:
        raise ValueError(f"counts: the {name} histogram is empty")
    coarse, cedges = _coarse(counts, edges)
    x = 0.5 * (cedges[:-1] + cedges[1:])
    lo, hi = float(cedges[0]), float(cedges[-1])
    mode = float(x[int(np.argmax(coarse))])
    fits: list[np.polynomial.Polynomial | None] = []
    aics = []
    for d in DEGREES:
        if len(x) <= d + 1:
            fits.append(None)
            aics.append(np.inf)
            continue
        poly = np.polynomial.Polynomial.fit(x, coarse.astype(np.float64), d, domain=[lo, hi])
        rss = max(float(np.sum((poly(x) - coarse) ** 2)), 1e-300)
        fits.append(poly)
        aics.append(len(x) * np.log(rss / len(x)) + 2 * (d + 1))
    best = int(np.argmin(aics)) if degree is None else DEGREES.index(degree)
    chosen = fits[best]
    threshold = None if chosen is None else _inflection(chosen, mode, hi)
    fallback = threshold is None
    if threshold is None:
        threshold = _mad_fallback(counts, edges, mode)
        log.warning("tpdn: no inflection point past the %s mode %.4g; threshold %.4g = mode + 2*MAD",
                    name, mode, threshold)
    spread = max(threshold - mode, float(cedges[1] - cedges[0]))
    return ThresholdFit(cedges, coarse, lo, hi, 0 if chosen is None else DEGREES[best],
                        np.zeros(1) if chosen is None else np.asarray(chosen.coef, dtype=np.float64).copy(),
                        np.array(aics, dtype=np.float64), mode, float(threshold), spread, fallback)


def _inflection(poly: np.polynomial.Polynomial, mode: float, hi: float) -> float | None:
    """Smallest real root of f'' in (mode, hi) where f'' goes from negative to positive."""
    second = poly.deriv(2)
    roots = second.roots()
    real = np.sort(roots.real[np.abs(roots.imag) <= 1e-9 * (1.0 + np.abs(roots.real))])
    step = 1e-6 * (hi - mode + 1e-300)
    for r in real[(real > mode) & (real < hi)]:
        if second(r - step) < 0 < second(r + step):
            return float(r)
    return None


def _mad_fallback(counts: IntArray, edges: FloatArray, mode: float) -> float:
    centres = 0.5 * (edges[:-1] + edges[1:])
    median = _quantile(counts, edges, 0.5)
    dev = np.abs(centres - median)
    order = np.argsort(dev, kind="stable")
    cum = np.cumsum(counts[order])
    mad = float(dev[order][int(np.searchsorted(cum, 0.5 * cum[-1]))])
    return mode + 2.0 * 1.4826 * max(mad, float(edges[1] - edges[0]))
