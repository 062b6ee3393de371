"""The README's before/after picture of ``make demo``: a 6 cm slab across the bundled scan.

    .venv/bin/python examples/demo_slab.py [examples/data/part_scan.laz] [out/part_scan_dense.laz] \
        [out/demo_part_scan_slab.png]

(after ``make demo``; needs the ``plots`` extra, matplotlib).

The slab is |y − median(y)| < 3 cm of the input; x is shown relative to the input's
minimum. Generated points are the output's points with the LAS ``synthetic`` flag set.
"""
from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

import pcstream  # noqa: E402
from pcstream.io import PointChunk  # noqa: E402

HALF_SLAB = 0.03  # metres


def load(path: str) -> PointChunk:
    with pcstream.open(path) as reader:
        return PointChunk.concat(reader.chunks(), reader.header.dims)


def main(source: str, result: str, picture: str) -> None:
    before, after = load(source), load(result)
    centre, x0 = float(np.median(before.xyz[:, 1])), float(before.xyz[:, 0].min())
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6), sharex=True, sharey=True)  # one scale for both
    for ax, cloud, title in ((axes[0], before, "input"), (axes[1], after, "output")):
        inside = np.abs(cloud.xyz[:, 1] - centre) < HALF_SLAB
        generated = np.asarray(cloud.attrs["synthetic"], dtype=bool) & inside
        for mask, colour in ((generated, "#c01020"), (inside & ~generated, "#3050c0")):  # kept points on top
            ax.scatter(cloud.xyz[mask, 0] - x0, cloud.xyz[mask, 2], s=0.5, c=colour, linewidths=0)
        ax.set_title(f"{title}: {2 * HALF_SLAB * 100:.0f} cm slab, n={int(inside.sum())} (red = generated)")
        ax.set_aspect("equal")
    fig.tight_layout()
    Path(picture).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(picture, dpi=80)
    print(f"written {picture}")


if __name__ == "__main__":
    defaults = ["examples/data/part_scan.laz", "out/part_scan_dense.laz", "out/demo_part_scan_slab.png"]
    args = sys.argv[1:] + defaults[len(sys.argv) - 1:]
    main(*args[:3])
