"""Denoise one depth-camera frame with TPDn, judging spacing per range from its sensor.

A depth camera samples at a fixed angular step, so a far surface is sparser than a near
one. TPDn takes the sensor from the PCD's VIEWPOINT and expects each point's spacing to
grow with its range. This prints what it removes per quartile of the range, next to one
spacing for the whole frame, and writes the kept points.

    python examples/denoise_depth_frame.py ../shared/data/scans/table_scene_mug_stereo_textured.pcd clean.pcd
"""
from __future__ import annotations

import argparse

import numpy as np

import pcstream
from pcstream.denoising import denoise


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("frame", help="a PCD depth frame (its VIEWPOINT is the sensor)")
    parser.add_argument("output", help="where to write the kept points (any format pcstream writes)")
    args = parser.parse_args()
    points, header = pcstream.read(args.frame, drop_nan=True)  # an organised frame's empty pixels are NaN
    sensor = np.asarray(header.meta["viewpoint"][:3], dtype=np.float64)
    ranges = np.linalg.norm(points.xyz - sensor, axis=1)
    quartile = np.searchsorted(np.quantile(ranges, [0.25, 0.5, 0.75]), ranges)
    per_range = denoise(points.xyz, sensor=sensor, threads=2)  # the keep mask and scores
    one_spacing = denoise(points.xyz, threads=2)
    print(f"{args.frame}: {len(points.xyz):,} finite points, sensor at {sensor.tolist()}")
    print(f"{'range quartile':>16} {'median range (m)':>17} {'removed per range':>18} {'one spacing':>12}")
    for q in range(4):
        rows = quartile == q
        print(f"{q + 1:>16} {np.median(ranges[rows]):>17.2f} {(~per_range.keep[rows]).mean():>18.1%} "
              f"{(~one_spacing.keep[rows]).mean():>12.1%}")
    print(f"{'all':>16} {'':>17} {(~per_range.keep).mean():>18.1%} {(~one_spacing.keep).mean():>12.1%}")
    kept = pcstream.PointChunk(points.xyz[per_range.keep], {k: v[per_range.keep] for k, v in points.attrs.items()})
    pcstream.write(args.output, kept, like=header)
    print(f"wrote {args.output}: {int(per_range.keep.sum()):,} points")


if __name__ == "__main__":
    main()
