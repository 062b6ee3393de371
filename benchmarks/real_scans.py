"""Smoothing on real scans without ground truth: a known plane's residual, and LiDAR surfaces.

* Scans (``../shared/data/scans``): the stereo scan ``table_scene_mug_stereo_textured.pcd``
  and the RGB-D frame ``frame_20121214T142255.814212.pcd``. The dominant plane (the table;
  the floor in the frame) is found once on the input by Open3D's seeded RANSAC (as in
  ``denoise_real.py``); per method, the RMS distance to it of the output points within
  ``BAND`` of it, and the output's NND-CV. A side view per method (an in-plane axis
  against the signed distance, the table's edge and the mug's rim are where the points
  leave the band): ``benchmarks/results/real_scans_<scan>.png``.
* LiDAR (``../shared/data/las``): ``autzen_trim.laz`` and ``lone-star.laz`` (a 200 000-point
  block of it): the RMS distance (the file's units: autzen feet, lone-star metres) of
  all points, of ground (class 2) and of building (class 6) points, where there are any,
  to their own class's local plane (the least-squares plane of each
  point's 16 nearest points of the same class).

Methods: the input; PCL's ``pcl_mls_smoothing`` (radius f × the median spacing, f as
``smooth_tune.py`` chose it; where installed); TPDn; smooth; TPDn + smooth (``pcstream
denoise``'s default). The stages' own functions, as the engine runs them per tile (the
frames' sensor-range spacing for TPDn: the PCD viewpoint). JSON to
``benchmarks/results/real_scans.json``.

    python benchmarks/real_scans.py [--only scans|las]
"""
from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from _common import save, save_figure, table
from _peers import available, median_spacing, pcl_factor, pcl_mls
from denoise_real import BAND, dominant_plane, rms
from pcstream import metrics
from pcstream.denoising.smooth import smooth
from pcstream.denoising.tpdn import denoise
from pcstream.io import read

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
SCANS = ("table_scene_mug_stereo_textured.pcd", "frame_20121214T142255.814212.pcd")
LIDAR = ("autzen_trim.laz", "lone-star.laz")
LIDAR_POINTS = 200_000


def methods(xyz: np.ndarray, labels: np.ndarray | None, sensor: np.ndarray | None) -> dict[str, Callable[[], Any]]:
    """name → thunk giving (points, labels of those points or None)."""
    def tpdn() -> tuple[np.ndarray, np.ndarray | None]:
        keep = denoise(xyz, sensor=sensor, threads=2).keep if sensor is not None else denoise(xyz, threads=2).keep
        return xyz[keep], None if labels is None else labels[keep]

    def tpdn_smooth() -> tuple[np.ndarray, np.ndarray | None]:
        kept, kept_labels = tpdn()
        return smooth(kept, labels=kept_labels, threads=2).xyz, kept_labels

    rows: dict[str, Callable[[], Any]] = {"input": lambda: (xyz, labels)}
    if available() and labels is None:  # PCL's program drops no class: compared on the scans
        rows["PCL MLS"] = lambda: (pcl_mls(xyz, pcl_factor() * median_spacing(xyz)), None)
    rows["TPDn"] = tpdn
    rows["smooth"] = lambda: (smooth(xyz, labels=labels, threads=2).xyz, labels)
    rows["TPDn + smooth"] = tpdn_smooth
    return rows


def scan(name: str) -> list[dict[str, Any]]:
    chunk, header = read(DATA / "scans" / name, drop_nan=True)
    xyz, viewpoint = chunk.xyz, np.asarray(header.meta["viewpoint"][:3], dtype=np.float64)
    plane = dominant_plane(xyz)
    rows, views = [], {}
    for method, thunk in methods(xyz, None, viewpoint).items():
        out, _ = thunk()
        signed = out @ plane[:3] + plane[3]
        band = np.abs(signed) < BAND
        rows.append({"scan": name, "method": method, "points": len(out), "band_points": int(band.sum()),
                     "plane_rms_mm": 1000 * rms(signed[band]), "nnd_cv": metrics.nnd_cv(out)})
        views[method] = (out, signed)
    picture(name, plane, views)
    return rows


def picture(name: str, plane: np.ndarray, views: dict[str, tuple[np.ndarray, np.ndarray]]) -> Path:
    """One side view per method: an in-plane axis against the signed distance (cm)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    first = next(iter(views.values()))[0]
    centre = first.mean(axis=0)
    in_plane = (first - centre) - np.outer((first - centre) @ plane[:3], plane[:3])
    axis = np.linalg.svd(in_plane[:: max(len(first) // 20_000, 1)], full_matrices=False)[2][0]
    fig, axes = plt.subplots(len(views), 1, figsize=(12, 2.6 * len(views)), sharex=True, sharey=True)
    limits = np.percentile(100 * next(iter(views.values()))[1], [0.5, 99.5]) + [-1, 1]
    for ax, (method, (out, signed)) in zip(axes, views.items()):
        ax.scatter((out - centre) @ axis, 100 * signed, s=0.15, c="0.25", rasterized=True)
        ax.axhspan(-100 * BAND, 100 * BAND, color="C0", alpha=0.08)
        ax.set_title(f"{method}: {len(out):,} points", fontsize=9)
        ax.set_ylim(*limits)
        ax.set_ylabel("to plane (cm)")
    axes[-1].set_xlabel("position along the plane's main axis (m)")
    return save_figure(fig, name, f"real_scans_{Path(name).stem}")


def local_plane_rms(xyz: np.ndarray, labels: np.ndarray, cls: int) -> float:
    """RMS distance of the class-``cls`` points to the least-squares plane of their 16
    nearest points of the same class."""
    pts = xyz[labels == cls]
    if len(pts) < 17:
        return float("nan")
    _, idx = cKDTree(pts).query(pts, k=16)
    nbr = pts[idx] - pts[idx].mean(axis=1)[:, None]
    normal = np.linalg.eigh(np.einsum("nki,nkj->nij", nbr, nbr))[1][:, :, 0]
    offset = np.einsum("nd,nd->n", pts - pts[idx].mean(axis=1), normal)
    return float(np.sqrt(np.mean(offset * offset)))


def lidar(name: str) -> list[dict[str, Any]]:
    chunk, _ = read(DATA / "las" / name)
    xyz, labels = chunk.xyz, np.asarray(chunk.attrs["classification"])
    if len(xyz) > LIDAR_POINTS:  # a compact block: the points nearest the cloud's median
        _, rows = cKDTree(xyz[:, :2]).query(np.median(xyz[:, :2], axis=0), k=LIDAR_POINTS)
        rows = np.sort(rows)
        xyz, labels = xyz[rows], labels[rows]
    out_rows = []
    for method, thunk in methods(xyz, labels, None).items():
        out, out_labels = thunk()
        out_rows.append({"scan": name, "method": method, "points": len(out),
                         "all_rms": local_plane_rms(out, np.zeros(len(out), np.uint8), 0),
                         "ground_rms": local_plane_rms(out, out_labels, 2),
                         "building_rms": local_plane_rms(out, out_labels, 6)})
    return out_rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--only", choices=["scans", "las"])
    args = parser.parse_args()
    rows: list[dict[str, Any]] = []
    if args.only != "las":
        for name in SCANS:
            rows += scan(name)
    if args.only != "scans":
        for name in LIDAR:
            rows += lidar(name)
    path = save("real_scans", rows, os.getloadavg()[0], {"band_m": BAND, "pcl_factor": pcl_factor()})
    shown = [{k: (f"{v:.4g}" if isinstance(v, float) else v) for k, v in r.items()} for r in rows]
    print(table(shown, ["scan", "method", "points", "band_points", "plane_rms_mm", "nnd_cv", "all_rms",
                        "ground_rms", "building_rms"]))
    print(f"results: {path}")


if __name__ == "__main__":
    main()
