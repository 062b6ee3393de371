"""PU-Net ×4 (and ×16) quality on the PU-GAN test meshes, against naive and MLS upsampling.

Protocol (PU-GAN / Grad-PU): each of the 21 meshes in ``../shared/data/meshes/pugan-test``
normalised to the unit sphere (``synth.normalize_mesh``); ground truth = 8 192 Poisson-disk
points; input = 2 048 points, Poisson-disk (``poisson``) or uniform random (``random``);
output = 8 192 points. ``--ratio 16``: ground truth and output 32 768 points (written to
``upsample_quality_x16.json``; the published rows are ×4 only). Methods:

- ``input``: the 2 048 inputs, not upsampled (reference; CD/HD against the 8 192 GT);
- ``naive``: :func:`pcstream.upsampling.baselines.naive_interpolate` (segments to 6-NN);
- ``mls``: :func:`pcstream.upsampling.baselines.mls_upsample` (16-NN quadrics). PCL's
  ``pcl_mls_smoothing`` tool (Debian pcl-tools) has no upsampling option (only -radius,
  -sqr_gauss_param, -polynomial_order), so this small numpy MLS stands in;
- ``punet``: ``pcstream.upsample(xyz, target_count=8192)``, as shipped: voxel seeds, 256-NN
  patches, Voronoi merge, the 2 048 inputs kept plus 6 144 generated points, relaxed over
  the inputs' local MLS quadrics into the gaps between them (``spread``), then each pulled
  to within s/2 of its nearest input (s its local spacing, capped at 4 median spacings),
  kept inside the hull of that input's 32 nearest in its tangent plane, moved along the
  normal onto that input's MLS quadric (``refine``, the move clipped to s/2) and last
  settled onto a quadric fitted about the point itself (the move clipped to s/20);
- ``punet-even``: ``even=True``: 1.25 × as many of the model's points, thinned to the count by
  weighted sample elimination before and after spreading
  (:func:`pcstream.upsampling.surface.even_out`);
- ``punet-unspread``: the same without ``spread`` (and its settling): the model's
  tangential placement;
- ``punet-raw``: the same without ``refine``: the model's own points;
- ``punet-pugan``: the same weights through PU-GAN's own test pipeline (``pc_prediction``):
  3N/256 = 24 FPS seeds, 256-NN patches, all 24 × 1 024 outputs pooled, FPS down to 8 192.
  This is how the published PU-Net / PU-GAN rows were produced.

Metrics (``pcstream.metrics``, unit-sphere frame, per mesh): CD (mean squared NN distance
each way, summed), HD (symmetric Hausdorff, max of the two directions, unsquared), P2F mean
and p95 (exact point-to-triangle distance), NND-CV (std/mean of 1-NN spacing), V-NND
(variance of 1-NN spacing). Means over meshes per input mode and method.

Like-for-like with the published tables (notes-methods.md §2.1, from PU-GAN's and PU-GCN's
``evaluate.py``): **CD** there is also mean(d²) forward + mean(d²) backward (a sum of the two
directions, squared), but each cloud is first normalised by its *own* centroid and farthest
point; ``cd_pub`` does that. **HD** there is max(d²) forward + max(d²) backward (sum of the
squared maxima), not pcstream's unsquared max; ``hd_pub`` is that, from
``metrics.nn_distances`` on the same own-normalised clouds. **P2F** there is the mean over all
points of all shapes pooled, in the mesh's own units (the meshes are not re-normalised; their
unit-sphere scales are 0.76–1.11); ``p2f_pub`` is P2F × the mesh's scale (all outputs have
8 192 points, so the mean of per-mesh means is the pooled mean). Published, ×10⁻³, PU-GAN
set 4× with Poisson inputs: PU-Net CD 0.520, HD 3.952, P2F 4.633; PU-GAN 0.242 / 3.020 / 1.973.

Target: ``punet`` beats ``naive`` on CD, HD and NND-CV on every mesh (both input modes).

    python benchmarks/upsample_quality.py                       # all meshes, both modes
    python benchmarks/upsample_quality.py --weights runs/train_punet/checkpoint.pt --quick
    python benchmarks/upsample_quality.py --meshes camel,star --modes poisson --out /tmp/q.json
    python benchmarks/upsample_quality.py --ratio 16 --methods input,naive,mls,punet
"""
from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pcstream import metrics, synth
from pcstream.upsampling import upsample
from pcstream.upsampling.baselines import mls_upsample, naive_interpolate
from pcstream.upsampling.infer import default_weights, load_model
from pcstream.upsampling.patches import make_patches

ROOT = Path(__file__).resolve().parents[1]
MESHES = ROOT.parent / "shared" / "data" / "meshes" / "pugan-test"
RESULTS = ROOT / "benchmarks" / "results" / "upsample_quality.json"
N_INPUT = 2048
QUICK_MESHES = ("camel", "chair", "fandisk", "duck", "star")
PUBLISHED = {"PU-Net": {"cd_pub": 0.520, "hd_pub": 3.952, "p2f_pub": 4.633},
             "PU-GAN": {"cd_pub": 0.242, "hd_pub": 3.020, "p2f_pub": 1.973}}
TARGET_KEYS = ("cd", "hd", "nnd_cv")
COLUMNS = ("cd", "hd", "p2f_mean", "p2f_p95", "nnd_cv", "vnnd", "cd_pub", "hd_pub", "p2f_pub")
SCALE = {"cd": 1e3, "hd": 1e2, "p2f_mean": 1e3, "p2f_p95": 1e3, "nnd_cv": 1.0, "vnnd": 1e6,
         "cd_pub": 1e3, "hd_pub": 1e3, "p2f_pub": 1e3}

Method = Callable[[np.ndarray, int], np.ndarray]


def _own_unit(points: np.ndarray) -> np.ndarray:
    centred = points - points.mean(0)
    return centred / np.linalg.norm(centred, axis=1).max()


def pugan_pipeline(xyz: np.ndarray, net: torch.nn.Module, count: int) -> np.ndarray:
    """PU-GAN's ``pc_prediction``: FPS seeds (3N/256), 256-NN patches, pooled outputs, FPS to count."""
    seeds = metrics.fps(xyz, max(1, round(3 * len(xyz) / 256)), seed=0)
    patches = make_patches(xyz, seeds, k=min(256, len(xyz) - len(xyz) % 8))
    with torch.inference_mode():
        out = net(torch.from_numpy(patches.points)).numpy().astype(np.float64)
    pooled = (out * patches.scale[:, None, None] + patches.centre[:, None]).reshape(-1, 3)
    return pooled[metrics.fps(pooled, count, seed=0)]


def methods(weights: Path, threads: int, seed: int) -> dict[str, Method]:
    net = load_model(str(weights))
    return {"input": lambda xyz, count: xyz,
            "naive": lambda xyz, count: naive_interpolate(xyz, count, seed=seed),
            "mls": lambda xyz, count: mls_upsample(xyz, count, seed=seed),
            "punet": lambda xyz, count: upsample(xyz, target_count=count, weights=weights, threads=threads, seed=seed),
            "punet-even": lambda xyz, count: upsample(xyz, target_count=count, weights=weights, threads=threads,
                                                      seed=seed, even=True),
            "punet-unspread": lambda xyz, count: upsample(xyz, target_count=count, weights=weights, threads=threads,
                                                          seed=seed, spread=False),
            "punet-raw": lambda xyz, count: upsample(xyz, target_count=count, weights=weights, threads=threads,
                                                     seed=seed, refine=False),
            "punet-pugan": lambda xyz, count: pugan_pipeline(xyz, net, count)}


def score(out: np.ndarray, gt: np.ndarray, mesh: synth.Mesh, mesh_scale: float) -> dict[str, float]:
    """Every metric of one output, in the unit-sphere frame plus the published forms."""
    p2f = metrics.p2f(out, mesh)
    unit_out, unit_gt = _own_unit(out), _own_unit(gt)
    fwd, bwd = metrics.nn_distances(unit_out, unit_gt), metrics.nn_distances(unit_gt, unit_out)
    return {"cd": metrics.cd(out, gt), "hd": metrics.hd(out, gt), "p2f_mean": p2f.mean, "p2f_p95": p2f.p95,
            "nnd_cv": metrics.nnd_cv(out), "vnnd": metrics.vnnd(out), "cd_pub": metrics.cd(unit_out, unit_gt),
            "hd_pub": float(fwd.max() ** 2 + bwd.max() ** 2), "p2f_pub": p2f.mean * mesh_scale}


def evaluate(path: Path, modes: list[str], fns: dict[str, Method], seed: int, n_gt: int) -> list[dict[str, Any]]:
    normalized = synth.normalize_mesh(synth.load_mesh(path))
    mesh = normalized.mesh
    gt = synth.poisson_disk(mesh, n_gt, seed=seed)
    rows = []
    for mode in modes:
        xyz = synth.sample_input(mesh, N_INPUT, method=mode, seed=seed + 1)
        for name, fn in fns.items():
            tic = time.perf_counter()
            out = fn(xyz, n_gt)
            seconds = time.perf_counter() - tic
            if name != "input" and out.shape != (n_gt, 3):
                raise RuntimeError(f"{name}: {out.shape} points, expected ({n_gt}, 3)")
            rows.append({"mesh": path.stem, "mode": mode, "method": name, "seconds": seconds,
                         **score(out, gt, mesh, normalized.scale)})
    return rows


def summarise(rows: list[dict[str, Any]], *, published: bool = True) -> dict[str, Any]:
    """Means per (mode, method), the target check and (``published``: ×4) the gaps to the published rows."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for row in rows:
        groups[row["mode"], row["method"]].append(row)
    means = {f"{mode}/{name}": {key: float(np.mean([r[key] for r in rs])) for key in COLUMNS}
             for (mode, name), rs in groups.items()}
    target: dict[str, Any] = {}
    for mode in sorted({r["mode"] for r in rows}):
        by = {(r["mesh"], r["method"]): r for r in rows if r["mode"] == mode}
        meshes = sorted({m for m, _ in by})
        target[mode] = {key: {"wins": sum(by[m, "punet"][key] < by[m, "naive"][key] for m in meshes),
                              "meshes": len(meshes),
                              "losses": [m for m in meshes if not by[m, "punet"][key] < by[m, "naive"][key]]}
                        for key in TARGET_KEYS}
    gaps = {f"{mode}/{name} vs {paper}": {key: means[f"{mode}/{name}"][key] / ref * 1e3 for key, ref in values.items()}
            for paper, values in PUBLISHED.items() for mode in ("poisson",) if published
            for name in ("punet", "punet-unspread", "punet-raw", "punet-pugan") if f"{mode}/{name}" in means}
    return {"means": means, "target_punet_beats_naive": target, "ratio_to_published": gaps}


def print_tables(summary: dict[str, Any], *, published: bool = True) -> None:
    head = ["mode/method"] + [f"{c} ×{SCALE[c]:g}" for c in COLUMNS]
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for name, row in summary["means"].items():
        print("| " + " | ".join([name] + [f"{row[c] * SCALE[c]:.3f}" for c in COLUMNS]) + " |")
    for paper, values in PUBLISHED.items() if published else ():
        print(f"| {paper} (published, poisson) | " + " | ".join(
            f"{values[c]:.3f}" if c in values else "" for c in COLUMNS) + " |")
    for mode, checks in summary["target_punet_beats_naive"].items():
        print(mode, "punet beats naive:", ", ".join(f"{k} {v['wins']}/{v['meshes']}" for k, v in checks.items()))
    for name, ratios in summary["ratio_to_published"].items():
        print(name, ", ".join(f"{k} ×{v:.2f}" for k, v in ratios.items()))


def print_nnd_cv(rows: list[dict[str, Any]]) -> None:
    """NND-CV per mesh, a column per mode/method."""
    columns = sorted({(r["mode"], r["method"]) for r in rows if r["method"] != "input"})
    by = {(r["mesh"], r["mode"], r["method"]): r["nnd_cv"] for r in rows}
    print("\nNND-CV per mesh\n| mesh | " + " | ".join(f"{m}/{n}" for m, n in columns) + " |\n|"
          + "---|" * (len(columns) + 1))
    for mesh in sorted({r["mesh"] for r in rows}):
        print(f"| {mesh} | " + " | ".join(f"{by[mesh, m, n]:.3f}" for m, n in columns) + " |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", type=Path, default=None, help="state dict or training checkpoint")
    parser.add_argument("--meshes", default="", help="comma-separated stems (default: all 21)")
    parser.add_argument("--quick", action="store_true", help=f"only {', '.join(QUICK_MESHES)}")
    parser.add_argument("--modes", default="poisson,random")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--ratio", type=int, default=4, help="output points per input point (4 or 16)")
    parser.add_argument("--methods", default="", help="comma-separated methods (default: all)")
    parser.add_argument("--out", type=Path, default=None, help=f"default {RESULTS.name}, or *_x16.json at ratio 16")
    args = parser.parse_args()
    out_path = args.out or (RESULTS if args.ratio == 4 else RESULTS.with_name(f"{RESULTS.stem}_x{args.ratio}.json"))
    n_gt = N_INPUT * args.ratio
    torch.set_num_threads(args.threads)
    weights = args.weights or default_weights()
    stems = args.meshes.split(",") if args.meshes else list(QUICK_MESHES) if args.quick else None
    paths = sorted(MESHES.glob("*.off")) if stems is None else [MESHES / f"{s}.off" for s in stems]
    fns = methods(weights, args.threads, args.seed)
    if args.methods:
        fns = {name: fns[name] for name in args.methods.split(",")}
    rows = [row for path in paths for row in evaluate(path, args.modes.split(","), fns, args.seed, n_gt)]
    earlier = json.loads(out_path.read_text()) if out_path.exists() else None
    if earlier is not None and args.methods and not args.meshes and not args.quick and args.modes == "poisson,random":
        # a run of some methods over the whole protocol replaces their rows and keeps the others'
        fresh = {(r["mesh"], r["mode"], r["method"]) for r in rows}
        rows = [r for r in earlier["rows"] if (r["mesh"], r["mode"], r["method"]) not in fresh] + rows
    summary = summarise(rows, published=args.ratio == 4)
    print_tables(summary, published=args.ratio == 4)
    print_nnd_cv(rows)
    card = weights.with_suffix(".json")
    saved = torch.load(weights, map_location="cpu", weights_only=True)
    now = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    dates = earlier["meta"].get("method_dates", {}) if earlier else {}
    dates = {m: dates.get(m, earlier["meta"]["when"] if earlier else now) for m in sorted({r["method"] for r in rows})}
    meta = {"when": now, "method_dates": dates | {m: now for m in fns},
            "weights": str(weights),
            "weights_card": json.loads(card.read_text()) if card.exists() else None,
            "checkpoint": {k: saved[k] for k in ("step", "wall_s") if k in saved} if "model" in saved else None,
            "seed": args.seed,
            "n_input": N_INPUT, "n_gt": n_gt, "ratio": args.ratio, "units": "unit-sphere frame; *_pub: published forms (see docstring)"}
    out_path.parent.mkdir(parents=True, exist_ok=True)
    out_path.write_text(json.dumps({"meta": meta, "summary": summary, "rows": rows}, indent=1))
    print(f"written {out_path}")


if __name__ == "__main__":
    main()
