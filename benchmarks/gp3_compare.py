"""Our local GP3-style triangulation next to PCL's ``pcl_gp3_surface``, on the same points
and the same normals (from ``pcl_normal_estimation -k 16``), mu and radius.

Clouds: the real scan ``scans/bun0.pcd`` (397 points, radius 0.025 as in PCL's tutorial)
and 10 000 Poisson-disk samples of ``meshes/misc/bunny.ply``. Prints a table and writes
``benchmarks/results/gp3_compare.json``.

    python benchmarks/gp3_compare.py [--only bun0]
"""
from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from pcstream.denoising.normals import knn
from pcstream.denoising.triangulate import corner_cosines, count_edge_uses, triangulate

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
RESULTS = ROOT / "benchmarks" / "results" / "gp3_compare.json"
MU = 2.5
CLOUDS = {"bun0": 0.025, "bunny10k": 0.025}  # name -> GP3 search radius (metres)


def write_pcd_ascii(path: Path, xyz: np.ndarray) -> None:
    """A minimal ASCII PCD with x y z (the PCL tools' input)."""
    header = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
              f"WIDTH {len(xyz)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {len(xyz)}\nDATA ascii\n")
    with open(path, "w") as f:
        f.write(header)
        np.savetxt(f, xyz, fmt="%.9g")


def read_pcd_ascii(path: Path) -> tuple[list[str], np.ndarray]:
    """Field names and (N, F) float64 values of an ASCII PCD."""
    lines = path.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("DATA")) + 1
    fields = next(line.split()[1:] for line in lines if line.startswith("FIELDS"))
    return fields, np.loadtxt(lines[start:], dtype=np.float64, ndmin=2)


def read_vtk_polygons(path: Path) -> np.ndarray:
    """(T, 3) int64 triangles of the ASCII VTK POLYDATA ``pcl_gp3_surface`` writes."""
    lines = path.read_text().splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("POLYGONS"))
    count = int(lines[start].split()[1])
    poly = np.array([line.split() for line in lines[start + 1:start + 1 + count]], dtype=np.int64)
    return poly[:, 1:4]


def mesh_stats(xyz: np.ndarray, triangles: np.ndarray) -> dict[str, float]:
    """Counts, the median distinct-edge length, and the triangles' shape: mean area, the
    median of each triangle's smallest corner angle (degrees), the share with a corner
    above 120° and the 90th percentile of edge length over the shorter endpoint's d1."""
    uses = count_edge_uses(triangles)
    t = np.sort(triangles, axis=1)
    edges = np.unique(np.concatenate([t[:, [0, 1]], t[:, [0, 2]], t[:, [1, 2]]]), axis=0)
    length = np.linalg.norm(xyz[edges[:, 0]] - xyz[edges[:, 1]], axis=1)
    d1 = knn(xyz, k=1).dist[:, 0]
    corners = np.degrees(np.arccos(np.clip(corner_cosines(xyz, triangles), -1.0, 1.0)))
    area = 0.5 * np.linalg.norm(np.cross(xyz[triangles[:, 1]] - xyz[triangles[:, 0]],
                                         xyz[triangles[:, 2]] - xyz[triangles[:, 0]]), axis=1)
    used = np.unique(triangles)
    return {"triangles": int(len(triangles)), "median_edge": float(np.median(length)),
            "non_manifold_edges": int((uses > 2).sum()), "boundary_edges": int((uses == 1).sum()),
            "vertices_used": int(len(used)), "mean_area": float(area.mean()),
            "median_min_angle": float(np.median(corners.min(axis=1))),
            "share_above_120": float((corners.max(axis=1) > 120.0).mean()),
            "edge_over_d1_p90": float(np.percentile(length / np.minimum(d1[edges[:, 0]], d1[edges[:, 1]]), 90))}


def load_cloud(name: str) -> np.ndarray:
    if name == "bun0":
        fields, values = read_pcd_ascii(DATA / "scans" / "bun0.pcd")
        return values[:, [fields.index(c) for c in "xyz"]]
    import open3d as o3d

    o3d.utility.random.seed(0)
    mesh = o3d.io.read_triangle_mesh(str(DATA / "meshes" / "misc" / "bunny.ply"))
    return np.asarray(mesh.sample_points_poisson_disk(10_000).points, dtype=np.float64)


def compare(name: str, radius: float, workdir: Path) -> dict[str, object]:
    xyz = load_cloud(name).astype(np.float32).astype(np.float64)
    raw, with_normals, vtk = workdir / f"{name}.pcd", workdir / f"{name}_n.pcd", workdir / f"{name}.vtk"
    write_pcd_ascii(raw, xyz)
    subprocess.run(["pcl_normal_estimation", str(raw), str(with_normals), "-k", "16"], check=True,
                   capture_output=True)
    subprocess.run(["pcl_convert_pcd_ascii_binary", str(with_normals), str(with_normals), "0"],
                   check=True, capture_output=True)
    fields, values = read_pcd_ascii(with_normals)
    xyz = values[:, [fields.index(c) for c in "xyz"]]
    normals = values[:, [fields.index(c) for c in ("normal_x", "normal_y", "normal_z")]]
    start = time.perf_counter()
    subprocess.run(["pcl_gp3_surface", str(with_normals), str(vtk), "-radius", str(radius), "-mu", str(MU)],
                   check=True, capture_output=True)
    pcl_s = time.perf_counter() - start
    pcl = mesh_stats(xyz, read_vtk_polygons(vtk)) | {"seconds_incl_io": pcl_s}
    ours: dict[str, dict[str, float]] = {}
    for votes in (1, 2):
        start = time.perf_counter()
        tri = triangulate(xyz, normals, mu=MU, radius=radius, min_votes=votes)
        ours[f"votes>={votes}"] = mesh_stats(xyz, tri.triangles) | {"seconds": time.perf_counter() - start}
    return {"points": len(xyz), "radius": radius, "mu": MU, "pcl": pcl, **ours}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", choices=sorted(CLOUDS), help="run one cloud")
    args = parser.parse_args()
    if shutil.which("pcl_gp3_surface") is None:
        raise SystemExit("pcl_gp3_surface not installed")
    names = [args.only] if args.only else list(CLOUDS)
    with tempfile.TemporaryDirectory() as tmp:
        results = {name: compare(name, CLOUDS[name], Path(tmp)) for name in names}
    print(f"{'cloud':10} {'method':10} {'tris':>7} {'ratio':>6} {'med edge':>9} {'ratio':>6} "
          f"{'non-manif':>9} {'boundary':>8} {'area e-6':>8} {'min ang':>7} {'>120°':>6} {'L/d1 p90':>8} "
          f"{'seconds':>8}")
    for name, res in results.items():
        pcl = res["pcl"]
        for method in ("pcl", "votes>=1", "votes>=2"):
            s = res[method]
            print(f"{name:10} {method:10} {s['triangles']:7d} {s['triangles'] / pcl['triangles']:6.3f} "
                  f"{s['median_edge']:9.5f} {s['median_edge'] / pcl['median_edge']:6.3f} "
                  f"{s['non_manifold_edges']:9d} {s['boundary_edges']:8d} {s['mean_area'] * 1e6:8.3f} "
                  f"{s['median_min_angle']:7.1f} {s['share_above_120']:6.3f} {s['edge_over_d1_p90']:8.2f} "
                  f"{s.get('seconds', s.get('seconds_incl_io', 0.0)):8.3f}")
    if args.only is None:
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        RESULTS.write_text(json.dumps(results, indent=2))
    return None


if __name__ == "__main__":
    main()
