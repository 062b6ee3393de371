"""Score a denoiser the way the benchmarks do: a PU-GAN test mesh, the noise protocol, metrics.

    python examples/evaluate_denoiser.py ../shared/data/meshes/pugan-test/camel.off
"""
from __future__ import annotations

import argparse

import numpy as np

import pcstream
from pcstream.denoising import denoise, sor
from pcstream.evaluation import format_table
from pcstream.meshio import load_mesh
from pcstream.metrics import inlier_retention, outlier_recall
from pcstream.synth import make_case


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("mesh", help="a triangle mesh (PLY/OFF/OBJ/STL)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    case = make_case(load_mesh(args.mesh), n_input=2048, sigma=0.01, outlier_fraction=0.05,
                     input_method="random", seed=args.seed)
    for name, keep in (("noisy input", np.ones(len(case.input_points), bool)),
                       ("SOR 20/2.0", sor(case.input_points, k=20, std_ratio=2.0)),
                       ("TPDn", denoise(case.input_points).keep)):
        removed = ~keep
        print(f"\n== {name}: removed {removed.mean():.1%}, far-outlier recall "
              f"{outlier_recall(removed, case.is_far_outlier):.3f}, "
              f"inlier retention {inlier_retention(removed, case.is_outlier):.3f}")
        print(format_table(pcstream.evaluate(case.input_points[keep], case.gt_points, case.mesh)))


if __name__ == "__main__":
    main()
