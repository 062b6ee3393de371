"""The dataset's reference spacing, exactly as an untiled run would measure it.

Stages with spatial neighbourhoods get ``ctx.spacing``; TPDn normalises its patch-size
feature by it, so tiled decisions equal untiled ones only when every tile gets the untiled
value: the median, over the distinct points (those a stage may judge), of the distance to
the nearest other distinct point (``pcstream.denoise.tpdn.reference_spacing``).

Computed out of core in one pass over the tasks plus a client-side selection: each task
finds its core's distinct points' nearest-neighbour distances (the halo holds their
neighbours), saves them beside its results and returns a histogram over fine log2 bins;
the merged histogram names the bins holding the middle ranks, and the client reads only
those bins' values back, one task's file at a time, to pick the exact median.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
import numpy as np
import zarr
from scipy.spatial import cKDTree

from pcstream.engine.plan import TaskSpec
from pcstream.engine.schedule import Executor
from pcstream.engine.tasks import TaskConfig, eligible, load_task

__all__ = ["nearest_distances", "spacing_task", "reference_spacing", "dataset_spacing", "BINS_PER_OCTAVE"]

BINS_PER_OCTAVE = 4096  # a bin spans a ratio of 1.00017: the middle bins hold few values


def _file(cfg: TaskConfig, spec: TaskSpec) -> Path:
    return Path(cfg.store) / "spacing" / f"tile-{spec.tile:06d}-part-{spec.part:03d}.npy"


def _bins(dist: np.ndarray) -> np.ndarray:
    return np.floor(np.log2(dist) * BINS_PER_OCTAVE).astype(np.int64)


def nearest_distances(xyz: np.ndarray, core: np.ndarray) -> np.ndarray:
    """(C,) float64 distance from each distinct core point of ``xyz: (N, 3)`` (``core: (N,)``
    bool) to the nearest other distinct point of ``xyz``, in no particular order."""
    unique, inverse = np.unique(xyz, axis=0, return_inverse=True)
    if len(unique) < 2:
        return np.empty(0)
    is_core = np.zeros(len(unique), bool)
    is_core[inverse.reshape(-1)[core]] = True
    dist, _ = cKDTree(unique).query(unique[is_core], k=2)
    return np.asarray(dist[:, 1], np.float64)


def spacing_task(cfg: TaskConfig, spec: TaskSpec) -> tuple[np.ndarray, np.ndarray]:
    """Save this task's core nearest-neighbour distances; their histogram (bins, counts)."""
    points = load_task(cfg, spec)[1]
    rows = eligible(points, cfg.classes)
    dist = nearest_distances(points.local[rows], points.core[rows])
    path = _file(cfg, spec)
    path.parent.mkdir(exist_ok=True)
    np.save(path, dist)
    bins, counts = np.unique(_bins(dist), return_counts=True)
    return bins, counts


def reference_spacing(ex: Executor, cfg: TaskConfig, tasks: Sequence[TaskSpec], key: str) -> float | None:
    """The exact median nearest-neighbour distance of the dataset's distinct judged points
    (None when there are fewer than two)."""
    merged: dict[int, int] = {}
    for _, (bins, counts) in ex.map(spacing_task, tasks, cfg, keys=[f"{key}-{t.tile:06d}-{t.part:03d}-spacing"
                                                                    for t in tasks]):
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
    values = np.sort(np.concatenate([_in_bins(np.load(_file(cfg, t)), wanted) for t in tasks]))
    return float(np.mean([values[r - below] for r in ranks]))


def _in_bins(dist: np.ndarray, wanted: set[int]) -> np.ndarray:
    return dist[np.isin(_bins(dist), sorted(wanted))]



def dataset_spacing(ex: Executor, cfg: TaskConfig, tasks: Sequence[TaskSpec], key: str) -> float:
    """:func:`reference_spacing`, measured once per tile store (kept in its attrs for resumes);
    ``cfg.spacing`` (the plan's sample) when there is nothing to measure."""
    group = zarr.open_group(cfg.store, mode="r+")
    if "reference_spacing" not in group.attrs:
        group.attrs["reference_spacing"] = reference_spacing(ex, cfg, tasks, key) or cfg.spacing
    return float(group.attrs["reference_spacing"])  # type: ignore[arg-type]
