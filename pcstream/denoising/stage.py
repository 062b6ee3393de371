"""Engine declarations of the denoising stages: ``TPDN``, ``SMOOTH``, ``SOR``, ``RADIUS``.

Halos, in multiples of the dataset spacing s (median nearest-neighbour distance), for a
surface sampled at about uniform density (k neighbours then reach sqrt(k / pi) / sqrt(rho)
with rho ≈ 0.22 / s² for random sampling, so r_6 ≈ 2.4 s, r_16 ≈ 4.8 s, r_32 ≈ 6.8 s):

* TPDn: a core point's angle feature is the median dihedral of its incident triangles; a
  dihedral needs the triangles across each edge; which triangles exist needs the fans of
  their vertices (and the manifold clean-up the fans of the edge ends), each fan its
  min(mu·r_6, r_16) ≈ 5 s neighbourhood plus those neighbours' normals (r_16); the angle
  contrast takes the median angle of the point's 16 neighbours (r_16). Three fan radii,
  one normal radius and one contrast radius: 3 · 5 s + 5 s + 5 s = 25 s. Checked: two
  tiles with a 25 s halo give the untiled decision on every surface point; a sparse
  outlier whose 16 neighbours lie farther than the halo can differ
  (tests/test_denoise_tpdn.py).
* smooth: each iteration fits a point to those of its K = 48 nearest points within 10 s
  (r_48 ≈ 8.3 s), as they were after the previous one: 20 s for two
  (:func:`pcstream.denoising.smooth.reach`). The noise levels are a global statistic
  (histograms of the core points' scales per class, merged exactly by adding counts).
* SOR: the k-NN of a core point, k ≤ 50: r_50 ≈ 8.5 s → 10 s; the cloud mean and std come
  from a global statistic (count, sum, sum of squares of the core points' mean distances),
  so tiles match the untiled result up to rounding in the last bits of the limit.
* radius: the search radius, ``radius`` spacings (≤ 10) → 10 s.

bytes_per_point and thread_bytes: TPDn's come from the growth of a process's peak RSS
(VmHWM) over one partial-pass call (the analysis, the larger pass) at two sizes, which
separates what grows with the tile from what each thread's batch of fans costs (16 384
centres a batch): autzen_trim 30 000 / 110 000 points 111 / 274 MiB on one thread, 170 /
312 MiB on two; a lone-star crop 40 000 / 320 000 points 132 / 604 MiB on two. That is
1.9–2.0 kB per point plus 55–60 MiB per thread, declared as 2.2 kB and 64 MiB. (Fan
batches of 65 536 centres, before, made a thread's batch cost ~250 MiB, which the 6 kB per
point declared then folded into the tile: 849 MiB at 320 000 points on two threads.) An
earlier tracemalloc figure (2.6 kB, which misses the allocator's slack and C++ memory) let
a 1 GiB lone-star plan's workers be killed. SOR and
radius: tracemalloc peak on 100 000 points (camel, random sampling, σ 1 % + 5 % outliers)
plus ~10 % for the k-d tree: SOR(20) 336, SOR(50) 816, radius 32 bytes per point.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from pcstream._typing import FloatArray, is_number, is_whole
from pcstream.denoising.outliers import radius_outlier, sor_means
from pcstream.denoising.explain import write_explanation
from pcstream.denoising.smooth import NoiseHistogram, merge_histograms as merge_noise, noise_histogram, noise_scales
from pcstream.denoising.smooth import reach, smooth
from pcstream.denoising.threshold import DEGREES, Histograms, fit_thresholds, merge_histograms
from pcstream.denoising.tpdn import Evidence, analyse, analysis_histograms, denoise
from pcstream.stages import GlobalStat, Partial, Stage, StageContext, StageResult, declare_options, require

__all__ = ["TPDN", "SMOOTH", "SOR", "RADIUS", "SorStat"]


TPDN_DEFAULTS: dict[str, Any] = {"degree": None, "thin": False}  # degree None: chosen by AIC


def _spacing(ctx: StageContext) -> dict[str, Any]:
    """TPDn's spacing arguments: the angular spacing and the sensor in a sensor frame, else the
    dataset's spacing."""
    if ctx.sensor is not None and ctx.angular_spacing is not None:
        return {"spacing": ctx.angular_spacing, "sensor": ctx.sensor}
    return {"spacing": ctx.spacing}


def _tpdn_partial(xyz: FloatArray, attrs: dict[str, np.ndarray], ctx: StageContext) -> Partial[Histograms] | Histograms:
    """The tile's histograms, carrying its evidence: the final pass then skips the analysis."""
    analysis = analyse(xyz, **_spacing(ctx), threads=ctx.threads)
    stat, evidence = analysis_histograms(analysis, ctx.core), Evidence.of(analysis)
    return stat if evidence is None else Partial(stat, evidence._asdict())


def _tpdn_run(xyz: FloatArray, attrs: dict[str, np.ndarray], ctx: StageContext) -> StageResult:
    o = {**TPDN_DEFAULTS, **ctx.options}
    degree, thin = o["degree"], bool(o["thin"])
    evidence = Evidence(**ctx.carry) if ctx.carry is not None and not thin else None
    result = denoise(xyz, stat=ctx.stat, core=ctx.core, **_spacing(ctx), thin=thin,
                     degree=None if degree is None else int(degree), threads=ctx.threads, evidence=evidence)
    return StageResult(keep=result.keep, scores=result.scores)


def _tpdn_explain(stat: Histograms, options: Mapping[str, Any], prefix: Path) -> list[Path]:
    degree = options.get("degree")
    return list(write_explanation(fit_thresholds(stat, degree=None if degree is None else int(degree)), prefix))


def _tpdn_check(options: Mapping[str, Any]) -> None:
    o = {**TPDN_DEFAULTS, **options}
    degree, thin = o["degree"], o["thin"]
    require(degree is None or (is_whole(degree) and degree in DEGREES), "tpdn", "degree",
            f"one of {', '.join(map(str, DEGREES))} (unset: chosen by AIC)", degree)
    require(isinstance(thin, bool), "tpdn", "thin", "true or false", thin)


TPDN = Stage(
    name="tpdn",
    summary="TPDn: parameter-free triangulation-based denoiser (automatic thresholds, soft mask)",
    run=_tpdn_run,
    halo=lambda spacing: 25.0 * spacing,
    bytes_per_point=2200.0,
    thread_bytes=64.0 * 2**20,
    global_stat=GlobalStat(partial=_tpdn_partial, merge=merge_histograms, explain=_tpdn_explain,
                           carry_bytes=8.0 * len(Evidence._fields)),
    uses_spacing=True,
    options=declare_options(TPDN_DEFAULTS, {
        "degree": f"degree of the threshold polynomials, one of {', '.join(map(str, DEGREES))} (default: chosen by AIC)",
        "thin": "also thin flat, redundant regions (true/false)"}),
    check=_tpdn_check,
    scores=True,
)


def _classes(attrs: dict[str, np.ndarray]) -> np.ndarray | None:
    """Per-point labels that keep classes on their own surfaces (LAS classification), if any."""
    return attrs.get("classification")


def _smooth_partial(xyz: FloatArray, attrs: dict[str, np.ndarray], ctx: StageContext) -> NoiseHistogram:
    labels = _classes(attrs)
    core = np.asarray(ctx.core, dtype=bool)
    scales = noise_scales(xyz, labels=labels, spacing=ctx.expected_spacing(xyz), threads=ctx.threads)
    return noise_histogram(scales[core], None if labels is None else labels[core])


def _smooth_run(xyz: FloatArray, attrs: dict[str, np.ndarray], ctx: StageContext) -> StageResult:
    return StageResult(moved=smooth(xyz, noise=ctx.stat, labels=_classes(attrs), spacing=ctx.expected_spacing(xyz),
                                    threads=ctx.threads).xyz)


# Memory: the K-NN rows of every point (384 bytes) and the k-d tree's query distances
# (another 384 while it runs), the cloud's copies and the moves (~150 bytes); per thread
# one block of fits (2 048 points × 48 neighbours × 15 monomials and the offsets and
# weights, ~20 MB).
SMOOTH = Stage(
    name="smooth",
    summary="feature-preserving smoothing: each point moved onto a robust local quadric (parameter-free)",
    run=_smooth_run,
    halo=reach,
    bytes_per_point=1024.0,
    thread_bytes=64.0 * 2**20,
    global_stat=GlobalStat(partial=_smooth_partial, merge=merge_noise),
    uses_spacing=True,
)


class SorStat(NamedTuple):
    """Count, sum and sum of squares of the positive per-point mean k-NN distances."""

    n: int
    total: float
    squares: float


SOR_DEFAULTS = {"k": 20, "std_ratio": 2.0}  # Open3D's tutorial settings
RADIUS_DEFAULTS = {"radius": 5.0, "min_points": 8}  # radius in dataset spacings


def _sor_k(ctx: StageContext) -> int:
    return int(ctx.options.get("k", SOR_DEFAULTS["k"]))


def _sor_stat(mean: FloatArray) -> SorStat:
    mean = mean[mean > 0]
    return SorStat(len(mean), float(mean.sum()), float(np.dot(mean, mean)))


def _sor_partial(xyz: FloatArray, attrs: dict[str, np.ndarray], ctx: StageContext) -> Partial[SorStat]:
    """The tile's mean-distance sums, carrying every row's mean distance: the final pass then
    needs no k-NN query of its own."""
    mean = sor_means(xyz, k=_sor_k(ctx), workers=ctx.threads)
    return Partial(_sor_stat(mean[np.asarray(ctx.core, dtype=bool)]), {"mean": mean})


def _sor_merge(a: SorStat, b: SorStat) -> SorStat:
    return SorStat(a.n + b.n, a.total + b.total, a.squares + b.squares)


def _sor_run(xyz: FloatArray, attrs: dict[str, np.ndarray], ctx: StageContext) -> StageResult:
    mean = ctx.carry["mean"] if ctx.carry is not None else sor_means(xyz, k=_sor_k(ctx), workers=ctx.threads)
    stat: SorStat = _sor_stat(mean[np.asarray(ctx.core, dtype=bool)]) if ctx.stat is None else ctx.stat
    if stat.n < 2:
        return StageResult(keep=mean > 0, scores=mean)
    centre = stat.total / stat.n
    std = np.sqrt(max(stat.squares - stat.n * centre * centre, 0.0) / (stat.n - 1))
    limit = centre + float(ctx.options.get("std_ratio", SOR_DEFAULTS["std_ratio"])) * std
    return StageResult(keep=(mean > 0) & (mean < limit), scores=mean)


def _sor_check(options: Mapping[str, Any]) -> None:
    o = {**SOR_DEFAULTS, **options}
    k, ratio = o["k"], o["std_ratio"]
    require(is_whole(k) and k >= 1, "sor", "k", "a whole number of neighbours ≥ 1", k)
    require(is_number(ratio) and ratio > 0, "sor", "std_ratio", "a positive number", ratio)


SOR = Stage(
    name="sor",
    summary="statistical outlier removal, Open3D's definition (options k=20, std_ratio=2.0)",
    run=_sor_run,
    halo=lambda spacing: 10.0 * spacing,
    bytes_per_point=900.0,
    global_stat=GlobalStat(partial=_sor_partial, merge=_sor_merge, carry_bytes=8.0),
    options=declare_options(SOR_DEFAULTS, {
        "k": "neighbours whose mean distance is judged (a count; PDAL mean_k, Open3D nb_neighbors)",
        "std_ratio": "points farther than mean + std_ratio standard deviations of those mean distances are noise "
                     "(PDAL multiplier)"}),
    aliases={"mean_k": "k", "nb_neighbors": "k", "multiplier": "std_ratio"},
    check=_sor_check,
    scores=True,
)


def _radius_run(xyz: FloatArray, attrs: dict[str, np.ndarray], ctx: StageContext) -> StageResult:
    o = {**RADIUS_DEFAULTS, **ctx.options}
    radius, min_points = float(o["radius"]) * ctx.spacing, int(o["min_points"])
    return StageResult(keep=radius_outlier(xyz, radius=radius, min_points=min_points, workers=ctx.threads))


def _radius_check(options: Mapping[str, Any]) -> None:
    o = {**RADIUS_DEFAULTS, **options}
    radius, least = o["radius"], o["min_points"]
    require(is_number(radius) and radius > 0, "radius", "radius", "a positive number of spacings", radius)
    require(is_whole(least) and least >= 1, "radius", "min_points", "a whole number ≥ 1", least)


RADIUS = Stage(
    name="radius",
    summary="radius outlier removal, Open3D's definition (options radius=5 spacings, min_points=8)",
    run=_radius_run,
    halo=lambda spacing: 10.0 * spacing,
    bytes_per_point=100.0,
    uses_spacing=True,
    options=declare_options(RADIUS_DEFAULTS, {
        "radius": "search radius in DATASET SPACINGS (the median nearest-neighbour distance), not coordinate "
                  "units as in PDAL and Open3D",
        "min_points": "fewest other points within the radius for a point to be kept (PDAL min_k, Open3D nb_points)"}),
    aliases={"min_k": "min_points", "nb_points": "min_points"},
    check=_radius_check,
)
