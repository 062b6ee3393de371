"""Denoising quality and speed: TPDn against SOR and radius outlier removal.

Protocol (``pcstream.synth.make_case``, unit-sphere frame): the 21 PU-GAN test meshes in
``../shared/data/meshes/pugan-test``, 2 048 and 10 000 input points, levels σ = 0.5 %,
1 %, 2 % of the diagonal, σ = 1 % + 5 % outliers, σ = 0.05 (absolute) + 5 % outliers,
seeds 0-2. Methods: the noisy input, SOR with Open3D's tutorial (20, 2.0) and PCL's
tutorial (50, 1.0) settings, radius outlier removal (radius 5 × the median
nearest-neighbour distance, 8 points: the stage default), TPDn, TPDn's ranking at SOR
(50, 1.0)'s removal (``tpdn@sor50/1.0``: as many points as SOR drops, those of highest TPDn
score; is TPDn's choice of points better than SOR's at equal count?), and oracles that drop the
points truly farthest from the mesh: as many as TPDn drops, as many as SOR (50, 1.0) drops,
and 3 % (what the retention target allows at σ = 1 %): the best P2F any subset of that
size reaches, so a method's gap to its oracle is its selection's fault and the 3 % oracle
bounds every method that keeps 97 % of the points. Per level and size, means
over meshes and seeds: fraction removed, outlier recall (all injected outliers, and the
far ones: > 4 σ from the surface, the only ones any denoiser can tell from noisy surface
points), inlier retention, CD, P2F mean and p95. JSON to
``benchmarks/results/denoise_quality.json`` and a printed table.

    python benchmarks/denoise_quality.py --quick          # 1 seed, 5 meshes
    python benchmarks/denoise_quality.py --jobs 2         # the full protocol: 21 meshes, 3 seeds
    python benchmarks/denoise_quality.py --all-meshes --seeds 1 --levels 'sigma1%+out5%' \
        --out benchmarks/results/denoise_quality_target.json
    python benchmarks/denoise_quality.py --table1 --quick   # degree 4/5/6 sensitivity (Table 1)
    python benchmarks/denoise_quality.py --all-meshes --seeds 1 --jobs 2 --soft-centre-spreads 0 \
        --out benchmarks/results/denoise_quality_centre0.json   # ablation: the paper's threshold at T
    python benchmarks/denoise_quality.py --real             # benchmarks/denoise_real.py
    python benchmarks/denoise_quality.py --speed 1000000    # benchmarks/denoise_speed.py

Table 1 (``--table1``): the same meshes at n = the largest ``--sizes`` (10 000), absolute
σ = 0.01-0.05 in the unit-sphere frame without outliers, TPDn with the degree of the
threshold polynomials forced to 4, 5, 6 and chosen by AIC; CD and P2F mean per degree
and their spread two ways: ``spread_vs_mean``, the largest deviation of degrees 4-6 from
their mean, and ``plus_minus``, the half-range about the midrange ((max − min) / (max +
min): the smallest x with every degree within ±x of one centre, the paper's "within ±4 %").
The paper averages over three seeds, as the default ``--seeds`` does. JSON to
``benchmarks/results/denoise_table1.json``.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import numpy as np

from pcstream import metrics, synth
from pcstream.denoising import tpdn as tpdn_module
from pcstream.denoising.outliers import radius_outlier, sor
from pcstream.denoising.tpdn import denoise, reference_spacing

ROOT = Path(__file__).resolve().parents[1]
MESHES = ROOT.parent / "shared" / "data" / "meshes" / "pugan-test"
RESULTS = ROOT / "benchmarks" / "results" / "denoise_quality.json"
LEVELS = {"sigma0.5%": (0.005, "diagonal", 0.0), "sigma1%": (0.01, "diagonal", 0.0),
          "sigma2%": (0.02, "diagonal", 0.0), "sigma1%+out5%": (0.01, "diagonal", 0.05),
          "sigma0.05abs+out5%": (0.05, "absolute", 0.05)}
QUICK_MESHES = ("camel", "chair", "fandisk", "duck", "star")
DEGREE_CHOICES = (None, 4, 5, 6)  # None: chosen by AIC
TABLE1 = ROOT / "benchmarks" / "results" / "denoise_table1.json"
R = TypeVar("R")


def drop_largest(values: np.ndarray, count: int) -> np.ndarray:
    """(N,) keep mask without the ``count`` points of largest ``values`` ((N,); ties: the later go first)."""
    keep = np.ones(len(values), dtype=bool)
    keep[np.argsort(values, kind="stable")[len(values) - count:]] = False
    return keep


def methods(xyz: np.ndarray) -> dict[str, np.ndarray]:
    """Keep masks of every method on one input; ``tpdn@sor50/1.0`` drops as many points as
    SOR (50, 1.0), those of highest TPDn score: TPDn's ranking at SOR's removal."""
    spacing = reference_spacing(xyz)
    sor50 = sor(xyz, k=50, std_ratio=1.0)
    tpdn = denoise(xyz)
    return {"input": np.ones(len(xyz), dtype=bool),
            "sor20/2.0": sor(xyz, k=20, std_ratio=2.0),
            "sor50/1.0": sor50,
            "radius5s/8": radius_outlier(xyz, radius=5 * spacing, min_points=8),
            "tpdn": tpdn.keep,
            "tpdn@sor50/1.0": drop_largest(tpdn.scores, int((~sor50).sum()))}


def oracles(case: synth.SynthCase, masks: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Keep masks that no denoiser can beat on P2F at their removal: each drops the points
    truly farthest from the mesh, as many as TPDn (``oracle@tpdn``) and SOR (50, 1.0)
    (``oracle@sor50/1.0``) drop, and 3 % of the input (``oracle@3%``: the most any method may
    drop of σ = 1 % points and keep the retention target)."""
    distance = metrics.p2f_distances(case.input_points, case.mesh)
    counts = {"oracle@tpdn": int((~masks["tpdn"]).sum()), "oracle@sor50/1.0": int((~masks["sor50/1.0"]).sum()),
              "oracle@3%": int(np.ceil(0.03 * len(distance)))}
    return {name: drop_largest(distance, drop) for name, drop in counts.items()}


def score(case: synth.SynthCase, keep: np.ndarray) -> dict[str, float]:
    removed = ~keep
    kept = case.input_points[keep]
    p2f = metrics.p2f(kept, case.mesh)
    return {"removed": float(removed.mean()),
            "recall": metrics.outlier_recall(removed, case.is_outlier),
            "recall_far": metrics.outlier_recall(removed, case.is_far_outlier),
            "retention": metrics.inlier_retention(removed, case.is_outlier),
            "cd": metrics.cd(kept, case.gt_points), "p2f_mean": p2f.mean, "p2f_p95": p2f.p95}


def _per_mesh(fn: Callable[..., R], work: list[tuple[Any, ...]], jobs: int) -> list[R]:
    """``[fn(*args) for args in work]`` in order, on ``jobs`` spawned processes when jobs > 1."""
    if jobs <= 1:
        return [fn(*args) for args in work]
    with multiprocessing.get_context("spawn").Pool(jobs) as pool:
        return pool.starmap(fn, work, chunksize=1)


def _mesh_rows(name: str, sizes: list[int], seeds: list[int], levels: list[str],
               soft_centre_spreads: float) -> tuple[dict[tuple[str, int, str], list[dict[str, float]]], dict[int, float]]:
    """Scores of every method on one mesh's cases, and the seconds each seed took; TPDn's soft
    threshold centred ``soft_centre_spreads`` spreads past the inflection (set in this process)."""
    tpdn_module.SOFT_CENTRE_SPREADS = soft_centre_spreads
    rows: dict[tuple[str, int, str], list[dict[str, float]]] = defaultdict(list)
    seconds = dict.fromkeys(seeds, 0.0)
    mesh = synth.load_mesh(MESHES / f"{name}.off")
    for size in sizes:
        for level in levels:
            sigma, mode, outliers = LEVELS[level]
            for seed in seeds:
                start = time.perf_counter()
                case = synth.make_case(mesh, n_input=size, sigma=sigma, sigma_mode=mode,
                                       outlier_fraction=outliers, seed=seed, n_gt=8192)
                masks = methods(case.input_points)
                for method, keep in (masks | oracles(case, masks)).items():
                    rows[(level, size, method)].append(score(case, keep))
                seconds[seed] += time.perf_counter() - start
    print(f"{name}: done in {sum(seconds.values()):.0f} s", flush=True)
    return rows, seconds


def quality(mesh_names: list[str], sizes: list[int], seeds: list[int], levels: list[str],
            jobs: int = 1, soft_centre_spreads: float = tpdn_module.SOFT_CENTRE_SPREADS) -> dict[str, Any]:
    """Means per level, size and method; ``seconds_per_seed``: the CPU time each seed took
    over all meshes, sizes, levels and methods (so a full run's time can be planned);
    ``jobs`` processes share the meshes; ``soft_centre_spreads``: TPDn's soft-threshold centre
    (an ablation: the default is the package's)."""
    parts = _per_mesh(_mesh_rows, [(name, sizes, seeds, levels, soft_centre_spreads) for name in mesh_names], jobs)
    rows: dict[tuple[str, int, str], list[dict[str, float]]] = defaultdict(list)
    seconds = dict.fromkeys(seeds, 0.0)
    for mesh_rows, mesh_seconds in parts:
        for key, values in mesh_rows.items():
            rows[key] += values
        for seed, spent in mesh_seconds.items():
            seconds[seed] += spent
    summary: dict[str, Any] = {}
    for (level, size, method), values in rows.items():
        summary.setdefault(f"{level} n={size}", {})[method] = {
            key: float(np.nanmean([v[key] for v in values])) if not all(np.isnan([v[key] for v in values]))
            else None for key in values[0]}
    return {"meshes": mesh_names, "sizes": sizes, "seeds": seeds, "levels": levels,
            "soft_centre_spreads": soft_centre_spreads, "results": summary,
            "seconds_per_seed": [seconds[seed] for seed in seeds], "cases_per_mean": len(mesh_names) * len(seeds)}


def print_table(summary: dict[str, Any]) -> None:
    keys = ("removed", "recall", "recall_far", "retention", "cd", "p2f_mean", "p2f_p95")
    print(f"{'level':28} {'method':16} " + " ".join(f"{k:>10}" for k in keys))
    for level, by_method in summary.items():
        for method, vals in by_method.items():
            cells = " ".join(f"{'-':>10}" if vals[k] is None else f"{vals[k]:10.5f}" for k in keys)
            print(f"{level:28} {method:16} {cells}")


def _table1_rows(name: str, size: int, seeds: list[int],
                 sigmas: list[float]) -> dict[tuple[float, str], list[dict[str, float]]]:
    """Scores of TPDn at every forced degree on one mesh's Table 1 cases."""
    rows: dict[tuple[float, str], list[dict[str, float]]] = defaultdict(list)
    mesh = synth.load_mesh(MESHES / f"{name}.off")
    for sigma in sigmas:
        for seed in seeds:
            case = synth.make_case(mesh, n_input=size, sigma=sigma, sigma_mode="absolute", seed=seed, n_gt=8192)
            for degree in DEGREE_CHOICES:
                rows[(sigma, str(degree))].append(score(case, denoise(case.input_points, degree=degree).keep))
    print(f"{name}: done", flush=True)
    return rows


def table1(mesh_names: list[str], size: int, seeds: list[int], sigmas: list[float], jobs: int = 1) -> dict[str, Any]:
    """The paper's Table 1: CD and P2F of TPDn with the threshold polynomials' degree forced
    to 4, 5 and 6 (and chosen by AIC), at absolute σ (unit-sphere frame), no outliers;
    means over meshes and seeds, and per σ the spread of the degrees 4-6 around their mean;
    ``jobs`` processes share the meshes."""
    parts = _per_mesh(_table1_rows, [(name, size, seeds, sigmas) for name in mesh_names], jobs)
    rows: dict[tuple[float, str], list[dict[str, float]]] = defaultdict(list)
    for part in parts:
        for key, values in part.items():
            rows[key] += values
    summary: dict[str, Any] = {}
    for sigma in sigmas:
        by_degree = {d: {k: float(np.mean([v[k] for v in rows[(sigma, d)]])) for k in ("removed", "cd", "p2f_mean")}
                     for d in map(str, DEGREE_CHOICES)}
        spread, half_range = {}, {}
        for key in ("cd", "p2f_mean"):
            values = np.array([by_degree[str(d)][key] for d in DEGREE_CHOICES if d is not None])
            spread[key] = float(np.abs(values - values.mean()).max() / values.mean())
            half_range[key] = float((values.max() - values.min()) / (values.max() + values.min()))
        summary[f"sigma={sigma:g}"] = {"by_degree": by_degree, "spread_vs_mean": spread, "plus_minus": half_range}
    return {"meshes": mesh_names, "size": size, "seeds": seeds, "sigmas": sigmas, "results": summary}


def print_table1(summary: dict[str, Any]) -> None:
    print(f"{'sigma':10} " + " ".join(f"{'CD d=' + str(d):>11}" for d in DEGREE_CHOICES) + " "
          + " ".join(f"{'P2F d=' + str(d):>11}" for d in DEGREE_CHOICES)
          + f" {'CD dev':>7} {'P2F dev':>7} {'CD ±':>7} {'P2F ±':>7}")
    for level, res in summary.items():
        cells = [res["by_degree"][str(d)][key] for key in ("cd", "p2f_mean") for d in DEGREE_CHOICES]
        print(f"{level:10} " + " ".join(f"{c:11.6f}" for c in cells)
              + "".join(f" {100 * res[kind][key]:6.2f}%" for kind in ("spread_vs_mean", "plus_minus")
                        for key in ("cd", "p2f_mean")))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="1 seed and 5 meshes")
    parser.add_argument("--sizes", type=int, nargs="+", default=[2048, 10_000])
    parser.add_argument("--levels", nargs="+", choices=list(LEVELS), default=list(LEVELS))
    parser.add_argument("--seeds", type=int, help="number of seeds (default 3, or 1 with --quick)")
    parser.add_argument("--all-meshes", action="store_true", help="all 21 meshes even with --quick")
    parser.add_argument("--out", type=Path, help="JSON result path (default per section)")
    parser.add_argument("--jobs", type=int, default=1, help="processes sharing the meshes")
    parser.add_argument("--soft-centre-spreads", type=float, default=tpdn_module.SOFT_CENTRE_SPREADS,
                        help="ablation: TPDn's soft threshold this many spreads past the inflection "
                             f"(package: {tpdn_module.SOFT_CENTRE_SPREADS:g}; the paper's: 0); needs --out")
    section = parser.add_mutually_exclusive_group()
    section.add_argument("--table1", action="store_true", help="the degree sensitivity study (paper Table 1)")
    section.add_argument("--real", action="store_true", help="real scans and LiDAR (benchmarks/denoise_real.py)")
    section.add_argument("--speed", type=int, metavar="N", help="speed on N points (benchmarks/denoise_speed.py)")
    args, rest = parser.parse_known_args()
    ablation = args.soft_centre_spreads != tpdn_module.SOFT_CENTRE_SPREADS
    if ablation and (args.out is None or args.table1 or args.speed or args.real):
        parser.error("--soft-centre-spreads: only for the quality protocol, with --out (the record stays the package's)")
    if args.speed or args.real:
        import subprocess
        import sys

        script = "denoise_speed.py" if args.speed else "denoise_real.py"
        extra = ["--points", str(args.speed)] if args.speed else []
        raise SystemExit(subprocess.call([sys.executable, str(Path(__file__).with_name(script)), *extra, *rest]))
    if rest:
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    quick_names = args.quick and not args.all_meshes
    names = list(QUICK_MESHES) if quick_names else sorted(p.stem for p in MESHES.glob("*.off"))
    seeds = list(range(args.seeds if args.seeds else (1 if args.quick else 3)))
    if args.table1:
        result = table1(names, max(args.sizes), seeds, [0.01, 0.02, 0.03, 0.04, 0.05], args.jobs)
        print_table1(result["results"])
        out = args.out or TABLE1
    else:
        result = quality(names, args.sizes, seeds, args.levels, args.jobs, args.soft_centre_spreads) | {
            "quick": args.quick}
        print_table(result["results"])
        print("seconds per seed: " + ", ".join(f"{s:.0f}" for s in result["seconds_per_seed"]))
        out = args.out or RESULTS
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
