"""TPDn: the parameter-free triangulation-based denoiser (pure numpy/scipy).

Pipeline, all on a locally centred float64 copy (translation, scale and rotation
invariant): points put in Z-order (``spatial_order``: neighbours near in memory, about
twice as fast on large clouds; decisions do not depend on point order), exact duplicates
merged (they share their representative's decision and count once in the statistics),
one kNN query (``NORMAL_K``) whose offsets feed the PCA normals, the fans and the
features → PCA normals → local GP3-style triangulation (every triangle proposed by at
least one of its vertices, so every point with a fan has features; mu·r with r the
umbrella radius instead of PCL's d1, which is unstable on randomly sampled points) →
per-point features (``features``) → histograms → thresholds (``threshold``) → soft mask.

The patch size compares each point's umbrella radius with the dataset's reference spacing.
A single sensor frame (``sensor``: a depth camera, one scanner station) samples at a fixed
angular step, so its spacing grows with range: there the reference is an angle (the
median nearest-neighbour distance over range) and a point's expected spacing that angle
times its range. With one spacing for the whole frame the far part reads as noise: on
``table_scene_mug_stereo_textured.pcd`` TPDn removed 98.7 % of the farthest range quartile
that way, 2.0 % per range. (The paper normalises by one scale and tests no depth frame: a
departure for sensor frames only; without ``sensor`` the arithmetic is unchanged.)

Soft mask, per feature f with fit (mode m, inflection T, spread w = T − m ≈ one standard
deviation of the valid peak): p_f = sigmoid((x − (T + w)) / (w / 2)), a soft threshold
centred two spreads past the mode (where a Gaussian keeps 97.7 % of its mass). Fusion:

    p = 1 − (1 − p_angle · c · (1 − ω) · p_size) · (1 − p_size),
    c = sigmoid((contrast − w_angle) / (w_angle / 2)),   ω = clip(1 − elevation / sin 45°, 0, 1)

The normal variation counts only where the patch is also stretched (the factor p_size:
points lifted off a surface stretch their triangles; thin, curved or creased valid parts
only bend them), only where it stands out from the neighbours' by more than one spread
(c: inside uniformly rough structure, vegetation or the irregular roofs of LiDAR scans,
every point's normal varies alike and none is singled out; the earlier rule, without c
and with the stretch gate centred at the size mode, removed 35 % of the high vegetation
and 14 % of the building points of ``file_with_both_wkt_and_geotiff_vlrs.las``), and not
for points lying on their neighbours' tangent planes (retention weight ω: a point on a sharp crease or corner lies
on both planes and keeps ω ≈ 1 whatever its normal variation; a point seen more than
GP3's 45° surface angle above them gets ω = 0).
``keep`` is p < 0.5. The patch-size term is never protected: an isolated point is far
from everything wherever it is (``features`` only corrects it on a surface's boundary).
"""
from __future__ import annotations

import logging
from typing import NamedTuple

import numpy as np
from scipy.special import expit

from pcstream._typing import BoolArray, FloatArray, IntArray, as_points, count_nonfinite
from pcstream.denoising.features import UMBRELLA, PointFeatures, in_surface, point_features, triangle_features
from pcstream.denoising.normals import NORMAL_K, knn, normal_terms, normals_from_offsets, offsets, spatial_order
from pcstream.denoising.threshold import (EDGES, Histograms, ThresholdFit, Thresholds, check_degree, fit_thresholds,
                                       histograms)
from pcstream.denoising.triangulate import Triangulation, triangulate

__all__ = ["DenoiseResult", "Analysis", "Evidence", "MIN_POINTS", "SOFT_CENTRE_SPREADS", "analyse", "distinct_rows",
           "reference_spacing",
           "spacing_over_range", "tpdn_partial", "analysis_histograms", "denoise", "noise_probability", "soft_centre"]

log = logging.getLogger(__name__)

MIN_POINTS = NORMAL_K + 1  # fewer distinct points than one neighbourhood: nothing to judge
#: the soft threshold's centre in spreads w past the inflection point T (module docstring):
#: 1 puts it at T + w; the paper thresholds at T itself (0), which removes 15 % of the building
#: points of a real LiDAR scan (``benchmarks/denoise_quality.py --soft-centre-spreads``)
SOFT_CENTRE_SPREADS = 1.0
_FAN_NEIGHBOURS = NORMAL_K  # a point's 2-D Delaunay ring lies well inside its 16 nearest


class DenoiseResult(NamedTuple):
    """keep: (N,) bool, True for points judged valid; scores: (N,) float64 noise
    probability in [0, 1]; thresholds: the fits used (None when nothing was fitted)."""

    keep: BoolArray
    scores: FloatArray
    thresholds: Thresholds | None


class Analysis(NamedTuple):
    """Everything TPDn computes before thresholds, for the N input points.

    features: per-point features (indexed like the input), None for degenerate input;
    protection: (N,) retention weight ω in [0, 1]; unique: (U, 3) the centred distinct points the triangulation is on;
    inverse: (N,) int64 row of ``unique`` for each input point; representative: (U,) int64
    the input row that stands for each distinct point in the statistics; triangulation:
    over ``unique``, or None when there are fewer than ``MIN_POINTS`` distinct points.
    """

    features: PointFeatures | None
    protection: FloatArray
    unique: FloatArray
    inverse: IntArray
    representative: IntArray
    triangulation: Triangulation | None

    def counted(self, core: BoolArray | None) -> BoolArray:
        """(N,) bool: the input rows the feature histograms count, one per distinct point of
        ``core`` ((N,) bool, default all): duplicates do not move the thresholds."""
        mask = np.zeros(len(self.inverse), dtype=bool)
        mask[self.representative] = True
        return mask if core is None else mask & np.asarray(core, dtype=bool)


def _validated(xyz: object) -> FloatArray:
    pts = as_points("xyz", xyz)
    bad = count_nonfinite(pts)
    if bad:
        raise ValueError(f"xyz: {bad} of {len(pts)} rows contain NaN or inf; drop them before denoising")
    return pts


def reference_spacing(xyz: FloatArray, *, sensor: FloatArray | None = None) -> float:
    """The median distance from each distinct point of ``xyz`` ((N, 3) float64) to its
    nearest neighbour: the scale that makes TPDn's patch size scale-free (0 if undefined).

    With ``sensor`` ((3,) the scanner's position, same frame) each distance is divided by
    the point's range first: the angular spacing (radians) of a sensor whose samples spread
    with range, so the expected spacing at a point is this times its range."""
    pts, _, _ = _distinct(_validated(xyz))
    if len(pts) < 2:
        return 0.0
    return _median_spacing(knn(pts, k=1).dist[:, 0], _ranges(pts, _centred_sensor(xyz, sensor)))


def _centred_sensor(xyz: FloatArray, sensor: FloatArray | None) -> FloatArray | None:
    """``sensor`` ((3,) or None) in the centred frame of :func:`_distinct`."""
    if sensor is None:
        return None
    origin = np.asarray(sensor, dtype=np.float64)
    if origin.shape != (3,) or not np.isfinite(origin).all():
        raise ValueError(f"sensor: expected 3 finite coordinates, got {sensor!r}")
    pts = np.asarray(xyz, dtype=np.float64)
    return origin - pts.mean(axis=0) if len(pts) else origin


def _ranges(unique: FloatArray, sensor: FloatArray | None) -> FloatArray:
    """(U,) float64 distance of each point to the centred ``sensor`` (ones when None)."""
    return np.ones(len(unique)) if sensor is None else np.linalg.norm(unique - sensor, axis=1)


def spacing_over_range(d1: FloatArray, ranges: FloatArray) -> FloatArray:
    """(M,) float64 nearest-neighbour distances ``d1`` ((U,)) over the points' (U,) ``ranges``,
    for the M points not at the sensor (range 0 gives no direction): what the angular
    spacing is the median of, here and in the engine's out-of-core pass."""
    off = ranges > 0
    return np.asarray(d1[off] / ranges[off], dtype=np.float64)


def _median_spacing(d1: FloatArray, ranges: FloatArray) -> float:
    """The median of :func:`spacing_over_range`; 0 when no point is off the sensor."""
    values = spacing_over_range(d1, ranges)
    return float(np.median(values)) if len(values) else 0.0


def _distinct(pts: FloatArray) -> tuple[FloatArray, IntArray, IntArray]:
    """The distinct rows of (N, 3) ``pts``, centred: :func:`distinct_rows` of ``pts`` less their mean."""
    return distinct_rows(pts - pts.mean(axis=0) if len(pts) else pts)


def distinct_rows(pts: FloatArray) -> tuple[FloatArray, IntArray, IntArray]:
    """The distinct rows of (N, 3) ``pts`` in :func:`spatial_order` (the rows ``np.unique(pts,
    axis=0)`` holds, in another order, at a third of its time and without holding the GIL
    in its sort), the (N,) int64 row of each input point among them and the (U,) int64 input
    row of each."""
    order = spatial_order(pts)
    ordered = pts[order]
    first = np.ones(len(pts), dtype=bool)
    first[1:] = (ordered[1:] != ordered[:-1]).any(axis=1)  # equal rows are adjacent in the order
    inverse = np.empty(len(pts), dtype=np.int64)
    inverse[order] = np.cumsum(first) - 1
    return ordered[first], inverse, order[first]


def analyse(xyz: FloatArray, *, spacing: float | None = None, sensor: FloatArray | None = None,
            threads: int = 1) -> Analysis:
    """TPDn's features of ``xyz``: (N, 3) float64; ``spacing``: the dataset's reference
    spacing (coordinate units, default :func:`reference_spacing` of ``xyz``); ``sensor``:
    (3,) the scanner's position for a single sensor frame (a depth camera, one scanner
    station), whose spacing grows with range: the patch size is then judged against
    ``spacing`` (radians, :func:`reference_spacing` with ``sensor``) times each point's
    range, so the far part of a frame is not taken for noise; ``threads`` for the k-d tree
    queries, the normals and the fans."""
    pts = _validated(xyz)
    if threads < 1:
        raise ValueError(f"threads: expected at least 1, got {threads}")
    origin = _centred_sensor(pts, sensor)
    unique, inverse, representative = _distinct(pts)
    if len(unique) < MIN_POINTS:
        return Analysis(None, np.zeros(len(pts)), unique, inverse, representative, None)
    nb = knn(unique, k=_FAN_NEIGHBOURS, workers=threads)  # the one query: normals, fans, features
    ranges = _ranges(unique, origin)
    spacing = _median_spacing(nb.dist[:, 0], ranges) if spacing is None else float(spacing)
    if not spacing > 0:  # every distinct point coincides within rounding: no scale to judge by
        return Analysis(None, np.zeros(len(pts)), unique, inverse, representative, None)
    rel = offsets(unique, nb, threads=threads)
    normals = normals_from_offsets(rel, nb.idx >= 0, threads=threads).normals
    terms = normal_terms(rel, normals, nb, threads=threads)
    radius = nb.dist[:, :UMBRELLA].mean(axis=1)
    tri = triangulate(unique, normals, neighbours=nb, spacing=radius, min_votes=1, max_neighbours=_FAN_NEIGHBOURS,
                      rel=rel, terms=terms, threads=threads)
    feats = point_features(unique, normals, nb, tri.triangles, triangle_features(unique, tri.triangles, tri.adjacency),
                           spacing=spacing * ranges, terms=terms, cosines=tri.cosines, threads=threads)
    protection = in_surface(feats.elevation)
    expanded = PointFeatures._make(field[inverse] for field in feats)
    return Analysis(expanded, protection[inverse], unique, inverse, representative, tri)


class Evidence(NamedTuple):
    """What the soft mask reads for each of N input points, all (N,) float64: angle, size
    and contrast (:class:`PointFeatures`' units) and the retention weight ω (protection)."""

    angle: FloatArray
    size: FloatArray
    contrast: FloatArray
    protection: FloatArray

    @classmethod
    def of(cls, analysis: Analysis) -> Evidence | None:
        """The evidence in ``analysis``; None for degenerate input (no features)."""
        f = analysis.features
        return None if f is None else cls(f.angle, f.size, f.contrast, analysis.protection)


def analysis_histograms(analysis: Analysis, core: BoolArray | None = None) -> Histograms:
    """The mergeable statistic of an analysed tile: fine feature histograms of its ``core``
    points ((N,) bool, default all); all zeros for degenerate input."""
    if analysis.features is None:
        return Histograms(*(np.zeros(len(EDGES[name]) - 1, dtype=np.int64) for name in Histograms._fields))
    return histograms(analysis.features, analysis.counted(core))


def tpdn_partial(xyz: FloatArray, core: BoolArray | None = None, *, spacing: float | None = None,
                 sensor: FloatArray | None = None, threads: int = 1) -> Histograms:
    """:func:`analysis_histograms` of the :func:`analyse` of ``xyz``: (N, 3) float64, the
    halo included, over its ``core`` points."""
    return analysis_histograms(analyse(xyz, spacing=spacing, sensor=sensor, threads=threads), core)


def soft_centre(fit: ThresholdFit) -> float:
    """The feature value where :func:`noise_probability` is 0.5: ``SOFT_CENTRE_SPREADS``
    spreads past the inflection point, in the feature's units."""
    return fit.threshold + SOFT_CENTRE_SPREADS * fit.spread


def noise_probability(x: FloatArray, fit: ThresholdFit | None) -> FloatArray:
    """(N,) soft threshold of feature values ``x`` under ``fit`` (zeros when fit is None)."""
    if fit is None:
        return np.zeros(len(x))
    return expit((x - soft_centre(fit)) / (0.5 * fit.spread))


def denoise(xyz: FloatArray, *, stat: Histograms | None = None, core: BoolArray | None = None,
            spacing: float | None = None, sensor: FloatArray | None = None, thin: bool = False,
            degree: int | None = None, threads: int = 1, evidence: Evidence | None = None) -> DenoiseResult:
    """TPDn on ``xyz``: (N, 3) float64 → which points to keep (an exact subset: index your
    own arrays with ``keep``).

    stat: globally merged histograms (the engine's two-pass statistic); default: this
    cloud's own, over ``core`` ((N,) bool, default all). spacing: the dataset's reference
    spacing (default: this cloud's; radians with ``sensor``). sensor: (3,) the scanner's
    position for a single sensor frame (see :func:`analyse`; None: one spacing for the
    whole cloud). thin: also thin flat, redundant regions (see ``_redundant``; off by
    default). degree: force the threshold polynomials' degree (4, 5 or 6; default None:
    chosen by AIC). threads: for the k-d tree queries, the normals and the fans.
    evidence: ``Evidence.of(analyse(xyz, ...))`` kept from an earlier pass over the same
    points (with ``stat``, not with ``thin``): the analysis, most of the cost, is skipped.
    Degenerate input (fewer than ``MIN_POINTS`` distinct points, no spread) keeps every
    point with a logged warning; NaN/inf rows are a ValueError naming their count.
    """
    check_degree(degree)
    if evidence is not None:
        if stat is None or thin:
            raise ValueError("evidence: only with stat and without thin (thinning needs the triangulation)")
        if len(evidence.angle) != len(xyz):
            raise ValueError(f"evidence: {len(evidence.angle)} rows for {len(xyz)} points")
        return _decide(evidence, fit_thresholds(stat, degree=degree))
    analysis = analyse(xyz, spacing=spacing, sensor=sensor, threads=threads)
    found = Evidence.of(analysis)
    if found is None:
        n = len(analysis.inverse)
        if n:
            log.warning("tpdn: %d points, %d distinct: fewer than %d, every point kept",
                        n, len(analysis.unique), MIN_POINTS)
        return DenoiseResult(np.ones(n, dtype=bool), np.zeros(n), None)
    thresholds = fit_thresholds(analysis_histograms(analysis, core) if stat is None else stat, degree=degree)
    result = _decide(found, thresholds)
    if thin and thresholds.angle is not None:
        flat = (result.scores < 0.05) & (found.angle <= thresholds.angle.threshold)
        result = result._replace(keep=result.keep & ~_redundant(analysis, flat))
    return result


def _decide(evidence: Evidence, thresholds: Thresholds) -> DenoiseResult:
    """The soft mask (module docstring) of ``evidence`` under ``thresholds``."""
    p_size = noise_probability(evidence.size, thresholds.size)
    p_angle = noise_probability(evidence.angle, thresholds.angle) * (1.0 - evidence.protection)
    if thresholds.angle is not None:  # only normal variation that stands out from the neighbours' counts
        spread = thresholds.angle.spread
        p_angle *= expit((evidence.contrast - spread) / (0.5 * spread))
    if thresholds.size is not None:  # the fusion: normal variation counts where the patch is stretched
        p_angle *= p_size
    scores = 1.0 - (1.0 - p_angle) * (1.0 - p_size)
    if thresholds.angle is None and thresholds.size is None:
        log.warning("tpdn: no feature histogram could be fitted; every point kept")
    return DenoiseResult(scores < 0.5, scores, thresholds)


def _redundant(analysis: Analysis, flat: BoolArray) -> BoolArray:
    """(N,) bool: ``flat`` points (certainly valid, normal variation inside the valid peak,
    below its inflection) whose nearest distinct neighbour is also flat and has a lower
    index: in a flat patch roughly one point in three goes, and a chain of drops always
    ends at a kept point."""
    nb = knn(analysis.unique, k=1)
    flat_u = np.zeros(len(analysis.unique), dtype=bool)
    flat_u[analysis.inverse] = flat
    j = nb.idx[:, 0]
    drop_u = flat_u & (j >= 0) & flat_u[np.maximum(j, 0)] & (j < np.arange(len(j)))
    return drop_u[analysis.inverse]
