"""Automatic thresholds: histograms that merge, AIC degree choice, inflection rules."""
from __future__ import annotations

import logging
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcstream.denoising.features import PointFeatures
from pcstream.denoising.threshold import (DEGREES, EDGES, MIN_BINS, Histograms, fit_threshold, fit_thresholds,
                                        histograms, merge_histograms)


def fine(values: np.ndarray, name: str = "size") -> np.ndarray:
    return np.histogram(np.clip(values, EDGES[name][0], EDGES[name][-1]), bins=EDGES[name])[0]


def features(n: int, seed: int) -> PointFeatures:
    rng = np.random.default_rng(seed)
    return PointFeatures(rng.uniform(0, 90, n), rng.normal(0, 1, n), rng.random(n), rng.integers(0, 3, n),
                         rng.uniform(-90, 90, n))


@settings(max_examples=20, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 400))
def test_histograms_merge_like_the_union(seed, split):
    feats = features(400, seed)
    core = np.random.default_rng(seed).random(400) < 0.7
    left, right = core.copy(), core.copy()
    left[split:] = False
    right[:split] = False
    merged = merge_histograms(histograms(feats, left), histograms(feats, right))
    whole = histograms(feats, core)
    assert all(np.array_equal(a, b) for a, b in zip(merged, whole))
    assert whole.angle.sum() == (core & (feats.triangles > 0)).sum()  # isolated points: no angle
    assert whole.size.sum() == core.sum()


def test_gaussian_threshold_is_its_inflection():
    x = np.random.default_rng(0).normal(1.0, 0.5, 200_000)
    fit = fit_threshold(fine(x), EDGES["size"])
    assert fit.degree in DEGREES and not fit.fallback
    assert abs(fit.mode - 1.0) < 0.1
    # A Gaussian's inflection is one sigma (0.5) past the mode; a degree <= 6 fit over the
    # skewed fitted range (first bin to the 99th percentile) lands within half a sigma.
    assert abs(fit.threshold - 1.5) < 0.25
    assert len(fit.counts) >= MIN_BINS and fit.counts.sum() > 0.98 * len(x)


def aic_naive(x: np.ndarray, y: np.ndarray, degree: int) -> float:
    poly = np.polynomial.Polynomial.fit(x, y, degree)
    rss = sum((poly(xi) - yi) ** 2 for xi, yi in zip(x, y))
    return len(x) * np.log(rss / len(x)) + 2 * (degree + 1)


def test_aic_and_degree_choice_match_a_loop():
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.normal(0, 1, 50_000), rng.uniform(0, 8, 3_000)])
    fit = fit_threshold(fine(x), EDGES["size"])
    centres = 0.5 * (fit.edges[:-1] + fit.edges[1:])
    expected = [aic_naive(centres, fit.counts.astype(float), d) for d in DEGREES]
    np.testing.assert_allclose(fit.aics, expected, rtol=1e-9)
    assert fit.degree == DEGREES[int(np.argmin(expected))]
    poly = np.polynomial.Polynomial(fit.coefficients, domain=[fit.lo, fit.hi])
    second = poly.deriv(2)
    assert abs(second(fit.threshold)) < 1e-6 * np.abs(poly.deriv(2).coef).max() * 10
    assert second(fit.threshold - 1e-3) < 0 < second(fit.threshold + 1e-3)
    assert fit.mode < fit.threshold < fit.hi
    assert fit.spread == pytest.approx(fit.threshold - fit.mode)


def test_no_inflection_falls_back_and_logs(caplog):
    x = np.random.default_rng(2).exponential(1.0, 100_000)  # convex decay: f'' > 0 past the mode
    with caplog.at_level(logging.WARNING, logger="pcstream.denoising.threshold"):
        fit = fit_threshold(fine(x), EDGES["size"], name="size")
    assert fit.fallback and "no inflection point past the size mode" in caplog.text
    median = np.median(x)
    mad = np.median(np.abs(x - median))
    assert fit.threshold == pytest.approx(fit.mode + 2 * 1.4826 * mad, abs=0.1)


def test_too_few_bins_fall_back_without_a_polynomial():
    counts = np.zeros(720, dtype=np.int64)
    counts[[3, 4]] = [50, 10]
    fit = fit_threshold(counts, EDGES["angle"])
    assert fit.degree == 0 and fit.fallback and np.isinf(fit.aics).all()
    assert fit.threshold > fit.mode


def test_small_histograms_are_not_fitted():
    h = Histograms(np.zeros(720, dtype=np.int64), fine(np.random.default_rng(3).normal(0, 1, 10)))
    assert fit_thresholds(h) == (None, None)


def test_fit_is_fast_and_deterministic():
    x = np.random.default_rng(4).normal(0, 1, 1_000_000)
    counts = fine(x)
    start = time.perf_counter()
    first = fit_threshold(counts, EDGES["size"])
    assert time.perf_counter() - start < 0.05
    second = fit_threshold(counts, EDGES["size"])
    assert first.threshold == second.threshold and first.degree == second.degree


def test_bin_count_follows_freedman_diaconis():
    rng = np.random.default_rng(5)
    few = fit_threshold(fine(rng.normal(0, 1, 2_000)), EDGES["size"])
    many = fit_threshold(fine(rng.normal(0, 1, 2_000_000)), EDGES["size"])
    assert len(few.counts) < len(many.counts)  # width 2 IQR n^(-1/3) shrinks with n
    assert len(few.counts) >= MIN_BINS


@pytest.mark.parametrize("counts,edges", [(np.zeros(10), np.linspace(0, 1, 11)),
                                          (np.ones(10), np.linspace(0, 1, 10)),
                                          (np.ones((2, 5)), np.linspace(0, 1, 6))])
def test_bad_histograms_raise(counts, edges):
    with pytest.raises(ValueError, match="counts"):
        fit_threshold(counts, edges)


@pytest.mark.parametrize("degree", DEGREES)
def test_forced_degree_is_used_and_its_inflection_is_a_root(degree):
    rng = np.random.default_rng(6)
    counts = fine(np.concatenate([rng.normal(0, 1, 50_000), rng.uniform(0, 8, 3_000)]))
    auto, forced = fit_threshold(counts, EDGES["size"]), fit_threshold(counts, EDGES["size"], degree=degree)
    assert forced.degree == degree and np.array_equal(forced.aics, auto.aics)
    if degree == auto.degree:
        assert forced.threshold == auto.threshold
    if not forced.fallback:
        second = np.polynomial.Polynomial(forced.coefficients, domain=[forced.lo, forced.hi]).deriv(2)
        assert second(forced.threshold - 1e-3) < 0 < second(forced.threshold + 1e-3)


@pytest.mark.parametrize("degree", [3, 7, 4.5, "5"])
def test_bad_degree_raises(degree):
    with pytest.raises(ValueError, match="degree"):
        fit_threshold(fine(np.random.default_rng(7).normal(0, 1, 1000)), EDGES["size"], degree=degree)
