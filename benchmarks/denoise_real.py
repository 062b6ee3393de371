"""TPDn on real data without ground truth: the residual on a known plane, and LiDAR classes.

* Scans (``../shared/data/scans``, read with ``pcstream.io.read(path, drop_nan=True)``):
  the stereo scan ``table_scene_mug_stereo_textured.pcd`` and the RGB-D frame
  ``frame_20121214T142255.814212.pcd``. The dominant plane (the table; the floor or wall
  in the frame) is found once on the input by Open3D's RANSAC ``segment_plane``
  (seeded, 1 000 iterations, inlier distance ``BAND``), and the RMS distance to it of the
  points within ``BAND`` is compared before and after TPDn (same plane, same band), as is
  a least-squares refit on the kept band points, and the removal per quartile of the distance
  from the sensor (the PCD viewpoint). TPDn judges each point's spacing against its range
  from the viewpoint, as the engine does for these organised frames; ``global_spacing``
  holds the same figures with one spacing for the whole frame (``--sensor-origin none``). A side view (in-plane axis against the
  signed distance) shows what TPDn removed: ``benchmarks/results/denoise_real_<scan>.png``,
  and TPDn's fitted histograms: ``denoise_real_<scan>_explain.png`` / ``.json``.
* LiDAR (``../shared/data/las``): ``file_with_both_wkt_and_geotiff_vlrs.las`` and
  ``las_with_several_extra_byte_bloc.laz``: the fraction removed per ASPRS class; the
  target is at most 3 % of ground (2) and building (6) points. Also the removal when TPDn
  is given only the ground and building points, as ``--classes 2,6`` runs it, and SOR's
  removal per class at the quality protocol's two settings.

Quality numbers do not depend on load, so this runs any time. JSON to
``benchmarks/results/denoise_real.json``.

    python benchmarks/denoise_real.py [--only scans|las]
    python benchmarks/denoise_real.py --only las --soft-centre-spreads 0   # ablation: the paper's threshold
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from _common import save_figure
from pcstream.denoising import tpdn as tpdn_module
from pcstream.denoising.explain import write_explanation
from pcstream.denoising.normals import knn
from pcstream.denoising.outliers import sor
from pcstream.denoising.tpdn import denoise
from pcstream.io import read

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
RESULTS = Path(__file__).resolve().parent / "results"
SCANS = ("table_scene_mug_stereo_textured.pcd", "frame_20121214T142255.814212.pcd")
LIDAR = ("file_with_both_wkt_and_geotiff_vlrs.las", "las_with_several_extra_byte_bloc.laz")
BAND = 0.02  # metres: 5-9 sigma of the scans' documented 2.3 mm / 4 mm plane noise
SOR_SETTINGS = ((20, 2.0), (50, 1.0))  # the quality protocol's SOR settings, per class for comparison
RESTRICTED = (2, 6)  # what --classes 2,6 gives TPDn: ground and building only
ASPRS = {1: "unclassified", 2: "ground", 3: "low vegetation", 4: "medium vegetation", 5: "high vegetation",
         6: "building", 7: "low point (noise)", 9: "water", 17: "bridge deck"}


def dominant_plane(xyz: np.ndarray) -> np.ndarray:
    """(4,) unit plane (a, b, c, d), a x + b y + c z + d = 0, by seeded Open3D RANSAC."""
    import open3d as o3d

    o3d.utility.random.seed(0)
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    plane, _ = cloud.segment_plane(distance_threshold=BAND / 2, ransac_n=3, num_iterations=1000)
    plane = np.asarray(plane, dtype=np.float64)
    return plane / np.linalg.norm(plane[:3])


def rms(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(values * values))) if len(values) else float("nan")


def refit_rms(points: np.ndarray) -> float:
    """RMS distance of ``points`` to their own least-squares plane."""
    centred = points - points.mean(axis=0)
    return float(np.linalg.svd(centred, full_matrices=False)[1][-1] / np.sqrt(len(points)))


def by_range(xyz: np.ndarray, viewpoint: np.ndarray, keep: np.ndarray) -> dict[str, Any]:
    """Removal per quartile of the distance from the sensor (the PCD viewpoint), with each
    quartile's median range (m) and median nearest-neighbour distance (mm): a depth frame
    samples far surfaces more sparsely."""
    distance = np.linalg.norm(xyz - viewpoint, axis=1)
    edges = np.quantile(distance, [0.0, 0.25, 0.5, 0.75, 1.0])
    quartile = np.clip(np.searchsorted(edges, distance, side="right") - 1, 0, 3)
    d1 = knn(xyz, k=1).dist[:, 0]
    return {"range_m": [float(np.median(distance[quartile == q])) for q in range(4)],
            "spacing_mm": [float(1000 * np.median(d1[quartile == q])) for q in range(4)],
            "removed": [float((~keep[quartile == q]).mean()) for q in range(4)]}


def scan(name: str) -> dict[str, Any]:
    """The plane figures with TPDn judging spacing per range from the viewpoint (what the
    engine does for an organised frame), and, under ``global_spacing``, with one spacing
    for the whole frame (``--sensor-origin none``)."""
    chunk, header = read(DATA / "scans" / name, drop_nan=True)
    xyz, viewpoint = chunk.xyz, np.asarray(header.meta["viewpoint"][:3], dtype=np.float64)
    plane = dominant_plane(xyz)
    signed = xyz @ plane[:3] + plane[3]
    band = np.abs(signed) < BAND

    def figures(keep: np.ndarray) -> dict[str, Any]:
        return {"removed": float((~keep).mean()), "band_removed": float((~keep[band]).mean()),
                "rms_after_m": rms(signed[band & keep]), "refit_rms_after_m": refit_rms(xyz[band & keep]),
                "removed_off_band": float((~keep[~band]).mean()), "by_range_quartile": by_range(xyz, viewpoint, keep)}

    res = denoise(xyz, sensor=viewpoint, threads=2)
    write_explanation(res.thresholds, RESULTS / f"denoise_real_{Path(name).stem}_explain", title=f"TPDn on {name}")
    picture(name, xyz, plane, signed, res.keep)
    return {"points": len(xyz), "sensor": viewpoint.tolist(), "plane": plane.tolist(), "band_m": BAND,
            "band_points": int(band.sum()), "rms_before_m": rms(signed[band]), "refit_rms_before_m": refit_rms(xyz[band]),
            **figures(res.keep), "global_spacing": figures(denoise(xyz, threads=2).keep)}


def picture(name: str, xyz: np.ndarray, plane: np.ndarray, signed: np.ndarray, keep: np.ndarray) -> Path:
    """Side views before / after: an in-plane axis against the signed distance (cm)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    centred = xyz - xyz.mean(axis=0)
    in_plane = centred - np.outer(centred @ plane[:3], plane[:3])
    axis = np.linalg.svd(in_plane[:: max(len(xyz) // 20_000, 1)], full_matrices=False)[2][0]
    along, dist_cm = in_plane @ axis, 100 * signed
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5), sharex=True, sharey=True)
    axes[0].scatter(along[keep], dist_cm[keep], s=0.2, c="0.3", label=f"kept ({keep.sum():,})", rasterized=True)
    axes[0].scatter(along[~keep], dist_cm[~keep], s=0.6, c="C3", label=f"removed ({(~keep).sum():,})",
                    rasterized=True)
    axes[0].set_title(f"before: all {len(xyz):,} points, TPDn's removals in red")
    axes[1].scatter(along[keep], dist_cm[keep], s=0.2, c="0.3", rasterized=True)
    axes[1].set_title("after TPDn")
    for ax in axes:
        ax.axhspan(-100 * BAND, 100 * BAND, color="C0", alpha=0.08, label=f"±{100 * BAND:g} cm band")
        ax.set_xlabel("position along the plane's main axis (m)")
        ax.set_ylim(*np.percentile(dist_cm, [0.5, 99.5]) + [-2, 2])
    axes[0].set_ylabel("signed distance to the RANSAC plane (cm)")
    axes[0].legend(loc="upper right", markerscale=12, fontsize=8)
    return save_figure(fig, name, f"denoise_real_{Path(name).stem}", dpi=110)


def lidar(name: str) -> dict[str, Any]:
    """Removal per class with every class judged together (the target), and with TPDn given
    only ground and building points, as ``--classes 2,6`` runs it (``restricted_2_6``)."""
    chunk, _ = read(DATA / "las" / name)
    res = denoise(chunk.xyz, threads=2)
    classes = np.asarray(chunk.attrs["classification"])
    per_class = {str(int(c)): {"name": ASPRS.get(int(c), "other"), "points": int((classes == c).sum()),
                               "removed": float((~res.keep[classes == c]).mean())} for c in np.unique(classes)}
    within = all(per_class[c]["removed"] <= 0.03 for c in ("2", "6") if c in per_class)
    chosen = np.isin(classes, RESTRICTED)
    restricted = denoise(chunk.xyz[chosen], threads=2).keep
    baselines = {f"sor{k}/{ratio}": sor(chunk.xyz, k=k, std_ratio=ratio) for k, ratio in SOR_SETTINGS}
    return {"points": len(chunk), "removed": float((~res.keep).mean()), "classes": per_class,
            "ground_and_building_within_3pct": within,
            "restricted_2_6": {str(c): float((~restricted[classes[chosen] == c]).mean())
                               for c in RESTRICTED if (classes == c).any()},
            "sor_removed_per_class": {name: {str(int(c)): float((~keep[classes == c]).mean()) for c in np.unique(classes)}
                                      for name, keep in baselines.items()}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=["scans", "las"])
    parser.add_argument("--soft-centre-spreads", type=float, default=tpdn_module.SOFT_CENTRE_SPREADS,
                        help="ablation: TPDn's soft threshold this many spreads past the inflection "
                             f"(package: {tpdn_module.SOFT_CENTRE_SPREADS:g}); with --only las, written to "
                             "denoise_real_centre<K>.json")
    args = parser.parse_args()
    ablation = args.soft_centre_spreads != tpdn_module.SOFT_CENTRE_SPREADS
    if ablation and args.only != "las":
        parser.error("--soft-centre-spreads: with --only las (the scans' pictures stay the package's)")
    tpdn_module.SOFT_CENTRE_SPREADS = args.soft_centre_spreads
    RESULTS.mkdir(exist_ok=True)
    result: dict[str, Any] = {}
    if args.only != "las":
        result["scans"] = {name: scan(name) for name in SCANS}
        for name, r in result["scans"].items():
            print(f"{name}: {r['points']:,} points, removed {100 * r['removed']:.2f} %; plane band ±{BAND} m: "
                  f"{r['band_points']:,} points, {100 * r['band_removed']:.2f} % removed, RMS "
                  f"{1000 * r['rms_before_m']:.3f} -> {1000 * r['rms_after_m']:.3f} mm (refit "
                  f"{1000 * r['refit_rms_before_m']:.3f} -> {1000 * r['refit_rms_after_m']:.3f} mm); "
                  f"off-band removed {100 * r['removed_off_band']:.2f} %")
            q = r["by_range_quartile"]
            print("   by range quartile: " + "; ".join(f"{m:.2f} m, spacing {d:.2f} mm: {100 * x:.1f} % removed"
                                                      for m, d, x in zip(q["range_m"], q["spacing_mm"], q["removed"])))
            g = r["global_spacing"]
            print(f"   one spacing for the frame: removed {100 * g['removed']:.2f} %, band {100 * g['band_removed']:.2f} %, "
                  f"RMS -> {1000 * g['rms_after_m']:.3f} mm; by range quartile: "
                  + ", ".join(f"{100 * x:.1f} %" for x in g["by_range_quartile"]["removed"]))
    if args.only != "scans":
        result["las"] = {name: lidar(name) for name in LIDAR}
        for name, r in result["las"].items():
            print(f"{name}: {r['points']:,} points, removed {100 * r['removed']:.2f} %")
            for c, v in r["classes"].items():
                print(f"   class {c:>3} {v['name']:18} {v['points']:8,} points  removed {100 * v['removed']:6.2f} %")
            print("   with --classes 2,6: " + ", ".join(f"class {c} removed {100 * v:.2f} %"
                                                     for c, v in r["restricted_2_6"].items()))
            for method, removed in r["sor_removed_per_class"].items():
                print(f"   {method}: " + ", ".join(f"class {c} {100 * v:.1f} %" for c, v in removed.items()))
    if ablation:
        result["soft_centre_spreads"] = args.soft_centre_spreads
        (RESULTS / f"denoise_real_centre{args.soft_centre_spreads:g}.json").write_text(json.dumps(result, indent=1))
    elif args.only is None:
        (RESULTS / "denoise_real.json").write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
