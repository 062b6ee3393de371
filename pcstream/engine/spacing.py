"""The dataset's reference spacing, exactly as an untiled run would measure it.

Stages with spatial neighbourhoods get ``ctx.spacing``; TPDn normalises its patch-size
feature by it, so tiled decisions equal untiled ones only when every tile gets the untiled
value: the median, over the distinct points (those a stage may judge), of the distance to
the nearest other distinct point (``pcstream.denoising.tpdn.reference_spacing``).

Computed out of core in one pass over the tasks plus a client-side selection: each task
finds its core's distinct points' nearest-neighbour distances (the halo holds their
neighbours), saves them beside its results and returns a histogram over fine log2 bins;
the merged histogram names the bins holding the middle ranks, and the client reads only
those bins' values back, one task's file at a time, to pick the exact median.

With a sensor origin (:mod:`pcstream.engine.sensor`) a second pass measures the angular
spacing the same way: the median of each distance over the point's range, among the
points not at the sensor (``reference_spacing(xyz, sensor=...)`` of an untiled run).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace

import numpy as np
import zarr
from scipy.spatial import cKDTree

from pcstream.denoising.tpdn import distinct_rows, spacing_over_range
from pcstream.engine.plan import TaskSpec
from pcstream.engine.schedule import TaskMapper
from pcstream.engine.tasks import TaskConfig, eligible, load_task
from pcstream.tiling.location import Location

__all__ = ["nearest_distances", "spacing_task", "reference_spacing", "dataset_spacing", "BINS_PER_OCTAVE"]

BINS_PER_OCTAVE = 4096  # a bin spans a ratio of 1.00017: the middle bins hold few values


def _file(cfg: TaskConfig, spec: TaskSpec, angular: bool) -> Location:
    kind = "angular" if angular else "metric"
    return Location(cfg.store) / "spacing" / f"{kind}-tile-{spec.tile:06d}-part-{spec.part:03d}.npy"


def _bins(dist: np.ndarray) -> np.ndarray:
    return np.floor(np.log2(dist) * BINS_PER_OCTAVE).astype(np.int64)


def nearest_distances(xyz: np.ndarray, core: np.ndarray, sensor: np.ndarray | None = None) -> np.ndarray:
    """(C,) float64 distance from each distinct core point of ``xyz: (N, 3)`` (``core: (N,)``
    bool) to the nearest other distinct point of ``xyz``, in no particular order; with
    ``sensor`` ((3,), same frame) over the point's range, for the points not at the sensor."""
    unique, inverse, _ = distinct_rows(xyz)  # in spatial order: the queries run twice as fast
    if len(unique) < 2:
        return np.empty(0)
    is_core = np.zeros(len(unique), bool)
    is_core[inverse[core]] = True
    dist, _ = cKDTree(unique).query(unique[is_core], k=2)
    d1 = np.asarray(dist[:, 1], np.float64)
    return d1 if sensor is None else spacing_over_range(d1, np.linalg.norm(unique[is_core] - sensor, axis=1))


def spacing_task(cfg: TaskConfig, angular: bool, spec: TaskSpec) -> tuple[np.ndarray, np.ndarray]:
    """Save this task's core nearest-neighbour distances (``angular``: over range, from
    ``cfg.sensor``); their histogram (bins, counts)."""
    _, points, origin, _ = load_task(cfg, spec)
    rows = eligible(points, cfg.classes)
    sensor = np.asarray(cfg.sensor, np.float64) - origin if angular and cfg.sensor is not None else None
    dist = nearest_distances(points.local[rows], points.core[rows], sensor)
    path = _file(cfg, spec, angular)
    path.parent.makedirs()
    path.save_array(dist)
    bins, counts = np.unique(_bins(dist), return_counts=True)
    return bins, counts


def reference_spacing(ex: TaskMapper, cfg: TaskConfig, tasks: Sequence[TaskSpec], key: str, *,
                      angular: bool = False) -> float | None:
    """The exact median nearest-neighbour distance of the dataset's distinct judged points
    (``angular``: over range, with ``cfg.sensor``; None when there is none to measure)."""
    merged: dict[int, int] = {}
    kind = "angular" if angular else "spacing"
    for _, (bins, counts) in ex.map(spacing_task, tasks, cfg, angular,
                                    keys=[f"{key}-{t.tile:06d}-{t.part:03d}-{kind}" for t in tasks]):
        for b, c in zip(bins.tolist(), counts.tolist()):
            merged[b] = merged.get(b, 0) + c
    total = sum(merged.values())
    if total == 0:
        return None
    ranks = sorted({(total - 1) // 2, total // 2})
    order = sorted(merged)
    cumulative = np.cumsum([merged[b] for b in order])
    wanted = {order[int(np.searchsorted(cumulative, r, side="right"))] for r in ranks}
    below = int(sum(merged[b] for b in order if b < min(wanted)))
    values = np.sort(np.concatenate([_in_bins(_file(cfg, t, angular).load_array(), wanted) for t in tasks]))
    return float(np.mean([values[r - below] for r in ranks]))


def _in_bins(dist: np.ndarray, wanted: set[int]) -> np.ndarray:
    return dist[np.isin(_bins(dist), sorted(wanted))]



def dataset_spacing(ex: TaskMapper, cfg: TaskConfig, tasks: Sequence[TaskSpec], key: str) -> TaskConfig:
    """``cfg`` with :func:`reference_spacing` as its spacing (``cfg.spacing``, the plan's
    sample, when there is nothing to measure) and, with a sensor, the angular spacing (None
    when there is nothing to measure), each measured once per tile store (kept in its attrs
    for resumes)."""
    group = zarr.open_group(Location(cfg.store).zarr_store(read_only=False), mode="r+")
    if "reference_spacing" not in group.attrs:
        group.attrs["reference_spacing"] = reference_spacing(ex, cfg, tasks, key) or cfg.spacing
    if cfg.sensor is not None and "angular_spacing" not in group.attrs:
        group.attrs["angular_spacing"] = reference_spacing(ex, cfg, tasks, key, angular=True)
    angular = group.attrs.get("angular_spacing") if cfg.sensor is not None else None
    return replace(cfg, spacing=float(group.attrs["reference_spacing"]),  # type: ignore[arg-type]
                   angular_spacing=None if angular is None else float(angular))  # type: ignore[arg-type]
