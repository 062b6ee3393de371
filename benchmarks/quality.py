"""Clean and dense: the paper's Tables 6 and 7 on our data, with PCL's MLS as a peer.

Protocol (``pcstream.synth.make_case``, unit-sphere frame): the PU-GAN test meshes in
``../shared/data/meshes/pugan-test``, 2 048 input points (random surface samples, and
Poisson-disk with ``--inputs poisson random``), ground truth 8 192 Poisson-disk points.
Levels: clean, σ = 0.5 % and 1 % of the bounding-box diagonal, σ = 1 % + 5 % outliers, and
the paper's high-noise case σ = 0.05 (absolute) + 5 % outliers.

Rows, each the stages' own functions on the case's points (what the engine composes per
tile; an untiled run gives the same points):

- denoising only (their own point counts): the noisy input, Open3D's SOR (20, 2.0), TPDn,
  the smoothing stage, TPDn + smoothing, PCL's ``pcl_mls_smoothing`` (2nd order, radius
  f × the median spacing, f chosen on training shapes by ``smooth_tune.py``);
- dense, every output exactly 8 192 points: PU-Net alone, SOR + PU-Net, TPDn + PU-Net
  (the paper's pipeline), TPDn + smoothing + PU-Net (pcstream's default), SOR + naive
  interpolation, and SOR + PCL MLS + naive interpolation.

Poisson meshes (the paper's section 5.2, ``--meshing``): the dense outputs of PU-Net alone,
SOR + PCL MLS + naive and the default pipeline meshed by ``pcstream mesh``'s reconstruction
(depth 8), scored both ways against the ground-truth mesh with 100 000 samples of each:
``mesh_to_gt`` (the reconstruction's samples to the true surface) and ``gt_to_mesh`` (the
true surface's samples to the reconstruction), mean distances.

Metrics (against the ground truth, the mesh for P2F): CD, HD, P2F mean and p95, V-NND,
NND-CV, and ``edge``: the mean distance from the ground-truth points within 2 spacings of a
sharp mesh edge (dihedral > 30°) to the output (how well a method keeps creases). Means
and standard deviations over meshes, inputs and seeds; the paper's Table 6 ratio (PU-Net alone
over TPDn + PU-Net) beside ours. JSON and Markdown to ``benchmarks/results/quality.{json,md}``.

    python benchmarks/quality.py --quick        # 6 meshes (every 4th), random inputs, 1 seed
    python benchmarks/quality.py                # 21 meshes, random + Poisson inputs, 3 seeds
    python benchmarks/quality.py --quick --meshing --levels sigma1% --out quality_meshes
"""
from __future__ import annotations

import argparse
import os
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from _common import RESULTS, save
from _peers import available, median_spacing, pcl_factor, pcl_mls
from pcstream import metrics, synth
from pcstream.denoising.outliers import sor
from pcstream.denoising.smooth import smooth
from pcstream.denoising.tpdn import denoise
from pcstream.meshio import Mesh, load_mesh
from pcstream.reconstruct import poisson_mesh
from pcstream.upsampling import upsample
from pcstream.upsampling.baselines import naive_interpolate

ROOT = Path(__file__).resolve().parents[1]
MESHES = ROOT.parent / "shared" / "data" / "meshes" / "pugan-test"
LEVELS = {"clean": (0.0, "diagonal", 0.0), "sigma0.5%": (0.005, "diagonal", 0.0),
          "sigma1%": (0.01, "diagonal", 0.0), "sigma1%+out5%": (0.01, "diagonal", 0.05),
          "sigma0.05+out5%": (0.05, "absolute", 0.05)}
OUTPUT = 8192
# The paper's Table 6 (low noise, its own data), as its section 5.1 quotes it: PU-Net alone
# CD 0.0041, P2F mean 0.038; TPDn + PU-Net CD 0.0018, P2F 0.012. Its other rows pair other
# upsamplers (3D-CNN) or learned denoisers (PCNet) that are not reproduced here.
PAPER_RATIOS = {"PU-Net": {"cd": round(0.0041 / 0.0018, 2), "p2f": round(0.038 / 0.012, 2)}}


def sharp_edge_points(mesh: Mesh, gt: np.ndarray, *, angle: float = 30.0) -> np.ndarray:
    """(E,) rows of ``gt`` within 2 ground-truth spacings of a mesh edge whose faces meet
    at a dihedral angle above ``angle`` degrees."""
    v, f = mesh.vertices, mesh.faces
    normal = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    normal /= np.maximum(np.linalg.norm(normal, axis=1), 1e-300)[:, None]
    edges = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    face = np.tile(np.arange(len(f)), 3)
    order = np.lexsort((edges[:, 1], edges[:, 0]))
    edges, face = edges[order], face[order]
    pair = (edges[1:] == edges[:-1]).all(axis=1)
    a, b = face[:-1][pair], face[1:][pair]
    sharp = edges[:-1][pair][np.einsum("ij,ij->i", normal[a], normal[b]) < np.cos(np.radians(angle))]
    if not len(sharp):
        return np.empty(0, np.int64)
    gap = median_spacing(gt)
    step = gap / 4
    start, end = v[sharp[:, 0]], v[sharp[:, 1]]
    count = np.maximum(1, np.ceil(np.linalg.norm(end - start, axis=1) / step).astype(int))
    t = np.concatenate([np.linspace(0, 1, c + 1) for c in count])
    seg = np.repeat(np.arange(len(sharp)), count + 1)
    samples = start[seg] + t[:, None] * (end[seg] - start[seg])
    dist, _ = cKDTree(samples).query(gt)
    return np.flatnonzero(dist <= 2 * gap)


def scores(out: np.ndarray, case: synth.SynthCase, edge_rows: np.ndarray) -> dict[str, float]:
    p2f = metrics.p2f(out, case.mesh)
    row = {"points": float(len(out)), "cd": metrics.cd(out, case.gt_points), "hd": metrics.hd(out, case.gt_points),
           "p2f_mean": p2f.mean, "p2f_p95": p2f.p95, "vnnd": metrics.vnnd(out), "nnd_cv": metrics.nnd_cv(out)}
    row["edge"] = float(cKDTree(out).query(case.gt_points[edge_rows])[0].mean()) if len(edge_rows) else float("nan")
    return row


MESHED = ("PU-Net", "SOR + PCL MLS + naive", "TPDn + smooth + PU-Net (default)")
MESH_SAMPLES = 100_000


def mesh_scores(out: np.ndarray, case: synth.SynthCase, seed: int) -> dict[str, float]:
    """Both-way mean distances between ``out``'s Poisson mesh and the ground-truth mesh."""
    recon = poisson_mesh(out, depth=8).mesh
    return {"mesh_to_gt": float(metrics.p2f_distances(synth.random_surface(recon, MESH_SAMPLES, seed=seed),
                                                      case.mesh).mean()),
            "gt_to_mesh": float(metrics.p2f_distances(synth.random_surface(case.mesh, MESH_SAMPLES, seed=seed),
                                                      recon).mean())}


def methods(xyz: np.ndarray, factor: float, seed: int) -> dict[str, Callable[[], np.ndarray]]:
    """The rows, each a thunk (the shared steps computed once)."""
    cache: dict[str, np.ndarray] = {}

    def once(name: str, fn: Callable[[], np.ndarray]) -> np.ndarray:
        if name not in cache:
            cache[name] = fn()
        return cache[name]

    sor_kept = lambda: once("sor", lambda: xyz[sor(xyz, k=20, std_ratio=2.0)])  # noqa: E731
    tpdn_kept = lambda: once("tpdn", lambda: xyz[denoise(xyz, threads=2).keep])  # noqa: E731
    cleaned = lambda: once("tpdn+smooth", lambda: smooth(tpdn_kept(), threads=2).xyz)  # noqa: E731

    def dense(points: np.ndarray) -> np.ndarray:
        return upsample(points, target_count=OUTPUT, threads=2, seed=seed)

    rows: dict[str, Callable[[], np.ndarray]] = {
        "noisy input": lambda: xyz,
        "SOR": sor_kept,
        "TPDn": tpdn_kept,
        "smooth": lambda: smooth(xyz, threads=2).xyz,
        "TPDn + smooth": cleaned,
        "PU-Net": lambda: dense(xyz),
        "SOR + PU-Net": lambda: dense(sor_kept()),
        "TPDn + PU-Net (paper)": lambda: dense(tpdn_kept()),
        "TPDn + smooth + PU-Net (default)": lambda: dense(cleaned()),
        "SOR + naive": lambda: naive_interpolate(sor_kept(), OUTPUT, seed=seed),
    }
    if available():
        rows["PCL MLS"] = lambda: pcl_mls(xyz, factor * median_spacing(xyz))
        rows["SOR + PCL MLS + naive"] = lambda: naive_interpolate(
            pcl_mls(sor_kept(), factor * median_spacing(sor_kept())), OUTPUT, seed=seed)
    return rows


def run_cases(names: list[str], levels: list[str], inputs: list[str], seeds: list[int],
              meshing: bool = False) -> list[dict[str, Any]]:
    factor = pcl_factor()
    records = []
    for name in names:
        mesh = load_mesh(MESHES / f"{name}.off")
        for level in levels:
            sigma, mode, outliers = LEVELS[level]
            for method in inputs:
                for seed in seeds:
                    case = synth.make_case(mesh, sigma=sigma, sigma_mode=mode, outlier_fraction=outliers,
                                           input_method=method, seed=seed, n_gt=OUTPUT)
                    edge_rows = sharp_edge_points(case.mesh, case.gt_points)
                    for row, thunk in methods(case.input_points, factor, seed).items():
                        start = time.perf_counter()
                        out = thunk()
                        record = {"mesh": name, "level": level, "input": method, "seed": seed, "method": row,
                                  "seconds": time.perf_counter() - start, **scores(out, case, edge_rows)}
                        if meshing and row in MESHED:
                            record.update(mesh_scores(out, case, seed))
                        records.append(record)
                print(f"{name} {level} done", flush=True)
    return records


METRICS = ("cd", "hd", "p2f_mean", "p2f_p95", "vnnd", "nnd_cv", "edge", "points")
MESH_METRICS = ("mesh_to_gt", "gt_to_mesh")


def summarise(records: list[dict[str, Any]]) -> dict[str, dict[str, dict[str, list[float]]]]:
    """level → method → metric → [mean, std] over meshes, inputs and seeds."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        groups[(r["level"], r["method"])].append(r)
    out: dict[str, dict[str, dict[str, list[float]]]] = defaultdict(dict)
    for (level, method), rows in groups.items():
        out[level][method] = {m: [float(np.nanmean([r[m] for r in rows])), float(np.nanstd([r[m] for r in rows]))]
                              for m in METRICS + MESH_METRICS if m in rows[0]}
    return dict(out)


def markdown(summary: dict[str, dict[str, dict[str, list[float]]]], meta: dict[str, Any]) -> str:
    scale = {"cd": 1e3, "hd": 1e2, "p2f_mean": 1e3, "p2f_p95": 1e3, "vnnd": 1e3, "nnd_cv": 1.0, "edge": 1e3,
             "points": 1.0}
    heads = ["CD ×1e-3", "HD ×1e-2", "P2F mean ×1e-3", "P2F p95 ×1e-3", "V-NND ×1e-3", "NND-CV", "edge ×1e-3",
             "points"]
    lines = [f"# Quality: denoising and upsampling ({meta['when']})", "",
             f"{meta['meshes']} PU-GAN test meshes, inputs {', '.join(meta['inputs'])}, seeds {meta['seeds']}; "
             f"mean ± std. PCL MLS radius {meta['pcl_factor']:g} × the median spacing.", ""]
    for level, rows in summary.items():
        lines += [f"## {level}", "", "| method | " + " | ".join(heads) + " |", "|---" * (len(heads) + 1) + "|"]
        for method, values in rows.items():
            cells = [f"{values[m][0] * scale[m]:.3g} ± {values[m][1] * scale[m]:.2g}" if m != "points"
                     else f"{values[m][0]:,.0f}" for m in METRICS]
            lines.append(f"| {method} | " + " | ".join(cells) + " |")
        meshed = {m: v for m, v in rows.items() if "mesh_to_gt" in v}
        if meshed:
            lines += ["", "Poisson meshes (depth 8), mean distances ×1e-3: reconstruction → true surface, "
                      "true surface → reconstruction", ""]
            lines += [f"- {m}: {v['mesh_to_gt'][0] * 1e3:.3g}, {v['gt_to_mesh'][0] * 1e3:.3g}" for m, v in meshed.items()]
        base = rows.get("TPDn + PU-Net (paper)")
        if base:
            ratios = [f"{m}: {rows[m]['cd'][0] / base['cd'][0]:.2f} (paper {PAPER_RATIOS[m]['cd']}) CD, "
                      f"{rows[m]['p2f_mean'][0] / base['p2f_mean'][0]:.2f} (paper {PAPER_RATIOS[m]['p2f']}) P2F"
                      for m in PAPER_RATIOS if m in rows]
            lines += ["", "Over TPDn + PU-Net: " + "; ".join(ratios)]
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="6 meshes (every 4th by name), random inputs, 1 seed")
    parser.add_argument("--levels", nargs="+", choices=list(LEVELS), default=list(LEVELS))
    parser.add_argument("--inputs", nargs="+", choices=["random", "poisson"], default=None)
    parser.add_argument("--seeds", type=int, default=None, help="seeds 0..N-1 (default 3, --quick 1)")
    parser.add_argument("--meshes", nargs="+", default=None, help="mesh names (default all, --quick every 4th)")
    parser.add_argument("--meshing", action="store_true", help="also mesh three dense rows and score the meshes")
    parser.add_argument("--out", default="quality", help="result name under benchmarks/results/")
    args = parser.parse_args()
    if not MESHES.exists():
        raise SystemExit(f"shared test meshes missing: {MESHES}")
    names = sorted(p.stem for p in MESHES.glob("*.off"))
    names = args.meshes or (names[::4] if args.quick else names)
    inputs = args.inputs or (["random"] if args.quick else ["random", "poisson"])
    seeds = list(range(args.seeds if args.seeds is not None else (1 if args.quick else 3)))
    load = os.getloadavg()[0]
    start = time.perf_counter()
    records = run_cases(names, args.levels, inputs, seeds, meshing=args.meshing)
    summary = summarise(records)
    meta = {"when": time.strftime("%Y-%m-%d", time.gmtime()), "meshes": len(names), "inputs": inputs,
            "seeds": len(seeds), "pcl_factor": pcl_factor(), "levels": args.levels,
            "wall_seconds": time.perf_counter() - start, "pcl": available()}
    path = save(args.out, records, load, {**meta, "summary": summary})
    (RESULTS / f"{args.out}.md").write_text(markdown(summary, meta))
    print(markdown(summary, meta))
    print(f"results: {path}")


if __name__ == "__main__":
    main()
