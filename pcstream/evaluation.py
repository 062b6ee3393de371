"""Score a prediction against ground-truth points and/or a mesh: the one evaluation protocol.

Clouds may be ``(N, 3)`` arrays or point files (any format :func:`pcstream.io.read`
knows); meshes may be a :class:`~pcstream.meshio.Mesh` or a PLY/OFF/OBJ/STL file. Nothing is
normalised here: metrics are in the inputs' units (the synthetic benchmark is already in
the unit sphere; the literature's tables are in units of 10^-3 of it).
"""
from __future__ import annotations

import os
from typing import Any

import numpy as np

from pcstream._typing import FloatArray, PathLikeStr, as_points, count_nonfinite, squares_overflow
from pcstream.io import read_coordinates
from pcstream.meshio import Mesh, as_mesh, load_mesh
from pcstream.metrics import cd, cd_l1, emd, fps, hd, nn_distances, nnd_cv, p2f, p2f_distances, vnnd

__all__ = ["METRIC_KEYS", "evaluate", "per_point_distances", "format_table"]

METRIC_KEYS = ("cd", "cd_l1", "hd", "emd", "p2f_mean", "p2f_p95", "vnnd", "nnd_cv", "n_pred", "n_gt")

_DESCRIPTIONS = {
    "cd": "Chamfer: mean squared NN distance, both ways, summed",
    "cd_l1": "Chamfer L1: mean NN distance, both ways, summed",
    "hd": "Hausdorff: largest NN distance, either way",
    "emd": "EMD: mean distance of the optimal bijection (<= 2048 pts)",
    "p2f_mean": "point-to-face distance to the mesh, mean",
    "p2f_p95": "point-to-face distance to the mesh, 95th percentile",
    "vnnd": "variance of the prediction's 1-NN distances",
    "nnd_cv": "std / mean of the prediction's 1-NN distances",
    "n_pred": "points in the prediction",
    "n_gt": "points in the ground truth",
}


def _points(name: str, value: FloatArray | PathLikeStr, drop_invalid: bool = False) -> FloatArray:
    """(N, 3) finite points of an array or a file (``drop_invalid``: a file's NaN/inf points
    left out; otherwise they are a ValueError naming the file and their count)."""
    label, hint = name, ""
    if isinstance(value, (str, os.PathLike)):
        label, hint = str(value), "; pass --drop-invalid to leave them out"
        value = read_coordinates(value, drop_nan=drop_invalid)
    points = as_points(name, value, allow_empty=False)
    bad = count_nonfinite(points)
    if bad:
        raise ValueError(f"{label}: {bad:,} of {len(points):,} points have NaN or infinite coordinates, which no "
                         f"distance is defined for{hint}")
    if squares_overflow(points.min(axis=0), points.max(axis=0)):
        raise ValueError(f"{label}: the coordinates span {np.ptp(points, axis=0).max():.3g}, too far for squared "
                         "distances to stay finite")
    return points


def _mesh(value: Mesh | PathLikeStr) -> Mesh:
    if isinstance(value, (str, os.PathLike)):
        return load_mesh(value)
    return as_mesh("gt_mesh", value)


def evaluate(pred: FloatArray | PathLikeStr, gt_points: FloatArray | PathLikeStr | None = None,
             gt_mesh: Mesh | PathLikeStr | None = None, *, resample: int | None = None,
             drop_invalid: bool = False) -> dict[str, Any]:
    """Every metric of ``pred: (N, 3)`` that the given ground truth allows.

    Returns exactly :data:`METRIC_KEYS`: ``cd, cd_l1, hd, emd`` need ``gt_points``,
    ``p2f_mean, p2f_p95`` need ``gt_mesh``; a metric whose input is absent is ``None``.
    ``resample=M`` first reduces the prediction to ``M`` points by farthest point sampling
    (seed 0), as the PU-GAN protocol does before scoring. Points with NaN/inf coordinates
    are a ValueError, unless ``drop_invalid`` leaves them out of files read here.
    """
    points = _points("pred", pred, drop_invalid)
    if resample is not None:
        if not 1 <= resample <= len(points):
            raise ValueError(f"resample: expected 1 <= resample <= {len(points)} (the prediction's size), got {resample}")
        points = points[fps(points, resample)]
    result: dict[str, Any] = dict.fromkeys(METRIC_KEYS)
    result["n_pred"] = len(points)
    if len(points) >= 2:
        result["vnnd"], result["nnd_cv"] = vnnd(points), nnd_cv(points)
    if gt_points is not None:
        gt = _points("gt_points", gt_points, drop_invalid)
        result.update(cd=cd(points, gt), cd_l1=cd_l1(points, gt), hd=hd(points, gt), emd=emd(points, gt).value,
                      n_gt=len(gt))
    if gt_mesh is not None:
        face = p2f(points, _mesh(gt_mesh))
        result.update(p2f_mean=face.mean, p2f_p95=face.p95)
    return result


def per_point_distances(pred: FloatArray | PathLikeStr, gt_points: FloatArray | PathLikeStr | None = None,
                        gt_mesh: Mesh | PathLikeStr | None = None, *, drop_invalid: bool = False) -> FloatArray:
    """``(N,) float64``: each predicted point's distance to ``gt_mesh`` if given, else to
    ``gt_points`` (``drop_invalid`` as in :func:`evaluate`)."""
    points = _points("pred", pred, drop_invalid)
    if gt_mesh is not None:
        return p2f_distances(points, _mesh(gt_mesh))
    if gt_points is not None:
        return nn_distances(points, _points("gt_points", gt_points, drop_invalid))
    raise ValueError("gt_points: give gt_points or gt_mesh to measure distances against")


def format_table(result: dict[str, Any]) -> str:
    """The metrics of :func:`evaluate` as an aligned text table.

    Distances are also shown x 10^3, the unit of the published PU-GAN / PU1K tables.
    """
    missing = [k for k in METRIC_KEYS if k not in result]
    if missing:
        raise ValueError(f"result: missing keys {missing}; expected the dict evaluate() returns")
    rows = [("metric", "value", "x 1e-3", "definition")]
    for key in METRIC_KEYS:
        value = result[key]
        if value is None:
            rows.append((key, "n/a", "", _DESCRIPTIONS[key]))
        elif key.startswith("n_"):
            rows.append((key, f"{value:d}", "", _DESCRIPTIONS[key]))
        elif key == "nnd_cv":
            rows.append((key, f"{value:.4f}", "", _DESCRIPTIONS[key]))
        else:
            rows.append((key, f"{value:.4e}", f"{value * 1e3:.4f}", _DESCRIPTIONS[key]))
    widths = [max(len(row[i]) for row in rows) for i in range(3)]
    return "\n".join(f"{r[0]:<{widths[0]}}  {r[1]:>{widths[1]}}  {r[2]:>{widths[2]}}  {r[3]}" for r in rows)
