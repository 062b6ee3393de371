"""How the smoothing stage's constants, and PCL MLS's radius, were chosen: on training shapes.

Never on the PU-GAN test meshes: the upsampler's training meshes (``../shared/data/meshes/misc``:
bunny, rabbit, truck) and 5 parts of :func:`pcstream.parts.procedural_parts` (seed 7;
sharp creases, flat faces, fillets, curved patches), 2 048 random surface points in the
unit sphere, Gaussian noise σ = 0, 0.5 %, 1 % and 2 % of the diagonal, one seed.
Scored by the mean point-to-surface distance (P2F) to the part's mesh and the Chamfer
distance to 8 192 Poisson-disk points.

- ``smooth``: neighbours K × iterations, and the Gaussian's width, at ``NOISE_CAP`` 4; among the settings whose
  clean-input Chamfer distance is within 1 % of the unsmoothed input's, the cheapest
  (fewest K × iterations fits) whose mean P2F over the noisy levels is within 1 % of the
  lowest.
- ``NOISE_CAP`` (the largest move in noise levels) at the chosen setting, 2–8: the lowest
  mean P2F over the noisy levels among the caps that never raise the Chamfer distance more
  than 1 % above the input's, within 1 % of the best, the tightest.
- PCL's ``pcl_mls_smoothing``: radius = f × the median nearest-neighbour distance,
  f ∈ {2, 3, 4, 5, 6, 8}, Gaussian parameter radius² (PCL's advice); the f of the lowest
  mean P2F over the noisy levels is what ``benchmarks/quality.py`` gives it.

    python benchmarks/smooth_tune.py            # results/smooth_tune.json and a table
"""
from __future__ import annotations

import argparse
import itertools
import os
from pathlib import Path
from typing import Any

import numpy as np

from _common import save, table
from _peers import available, median_spacing, pcl_mls
from pcstream import metrics, synth
import pcstream.denoising.smooth as smoothing
from pcstream.meshio import load_mesh
from pcstream.parts import procedural_parts

SIGMAS = (0.0, 0.005, 0.01, 0.02)
MISC = Path(__file__).resolve().parents[2] / "shared" / "data" / "meshes" / "misc"
CAPS = (2.0, 3.0, 4.0, 6.0, 8.0)
GRID_CAP = 4.0  # NOISE_CAP while the grid runs
GRID = {"K": (24, 32, 48), "ITERATIONS": (1, 2, 3), "WIDTH": (0.6, 0.8)}
PCL_FACTORS = (2.0, 3.0, 4.0, 5.0, 6.0, 8.0)


def _cases(parts: int) -> dict[float, list[synth.SynthCase]]:
    meshes = [load_mesh(path) for path in sorted(MISC.glob("*")) if path.suffix in (".ply", ".obj", ".off")]
    meshes += procedural_parts(parts, seed=7)
    return {s: [synth.make_case(m, sigma=s, input_method="random", seed=1) for m in meshes] for s in SIGMAS}


def _score(cases: dict[float, list[synth.SynthCase]], method: Any) -> dict[str, float]:
    row: dict[str, float] = {}
    for sigma, group in cases.items():
        outs = [method(c.input_points) for c in group]
        row[f"cd_ratio_{sigma:g}"] = float(np.mean([metrics.cd(o, c.gt_points) / metrics.cd(c.input_points, c.gt_points)
                                                    for o, c in zip(outs, group)]))
        row[f"p2f_{sigma:g}"] = float(np.mean([metrics.p2f_mean(o, c.mesh) for o, c in zip(outs, group)])) * 1e3
        row[f"cd_{sigma:g}"] = float(np.mean([metrics.cd(o, c.gt_points) for o, c in zip(outs, group)])) * 1e3
    row["p2f_noisy"] = float(np.mean([row[f"p2f_{s:g}"] for s in SIGMAS if s > 0]))
    return row


def _smooth_with(settings: dict[str, float]) -> Any:
    def method(xyz: np.ndarray) -> np.ndarray:
        saved = {name: getattr(smoothing, name) for name in settings}
        try:
            for name, value in settings.items():
                setattr(smoothing, name, value)
            return smoothing.smooth(xyz, iterations=int(settings["ITERATIONS"])).xyz
        finally:
            for name, value in saved.items():
                setattr(smoothing, name, value)
    return method


def _pcl(factor: float) -> Any:
    def method(xyz: np.ndarray) -> np.ndarray:
        return pcl_mls(xyz, factor * median_spacing(xyz))
    return method


def choose(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The smoothing row the rule of the module docstring picks."""
    base_cd = rows[0]["cd_0"]
    safe = [r for r in rows if "K" in r and r["cd_0"] <= 1.01 * base_cd]
    lowest = min(r["p2f_noisy"] for r in safe)
    return min((r for r in safe if r["p2f_noisy"] <= 1.01 * lowest),
               key=lambda r: (r["K"] * r["ITERATIONS"], r["p2f_noisy"]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--parts", type=int, default=5)
    args = parser.parse_args()
    cases = _cases(args.parts)
    rows = [{"method": "noisy input", **_score(cases, lambda x: x)}]
    for values in itertools.product(*GRID.values()):
        settings = dict(zip(GRID, values))
        rows.append({"method": "smooth " + " ".join(f"{k}={v:g}" for k, v in settings.items()),
                     **settings, **_score(cases, _smooth_with({**settings, "NOISE_CAP": GRID_CAP}))})
        print(rows[-1]["method"], f"{rows[-1]['p2f_noisy']:.3f}", flush=True)
    if available():
        for factor in PCL_FACTORS:
            rows.append({"method": f"pcl_mls radius {factor:g}s", "factor": factor, **_score(cases, _pcl(factor))})
    best = choose(rows)
    chosen = {name: best[name] for name in GRID}
    caps = []
    for cap in CAPS:
        settings = {**chosen, "NOISE_CAP": cap}
        caps.append({"method": f"smooth NOISE_CAP={cap:g}", **settings, **_score(cases, _smooth_with(settings))})
    rows += caps
    fair = [r for r in caps if all(r[f"cd_ratio_{s:g}"] <= 1.01 for s in SIGMAS)] or caps
    lowest = min(r["p2f_noisy"] for r in fair)
    cap = min((r for r in fair if r["p2f_noisy"] <= 1.01 * lowest), key=lambda r: r["NOISE_CAP"])
    pcl_rows = [r for r in rows if "factor" in r]
    best_pcl = min(pcl_rows, key=lambda r: r["p2f_noisy"]) if pcl_rows else None
    extra = {"parts": args.parts, "sigmas": SIGMAS, "chosen": best["method"], "noise_cap": cap["NOISE_CAP"],
             "pcl_factor": None if best_pcl is None else best_pcl["factor"]}
    path = save("smooth_tune", rows, os.getloadavg()[0], extra)
    cols = ["method"] + [f"p2f_{s:g}" for s in SIGMAS] + ["cd_0", "p2f_noisy"]
    print(table(rows, cols))
    print(f"chosen: {best['method']}, NOISE_CAP {cap['NOISE_CAP']:g}; PCL MLS radius factor {extra['pcl_factor']}; "
          f"{path}")


if __name__ == "__main__":
    main()
