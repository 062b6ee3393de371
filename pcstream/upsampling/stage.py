"""The engine's ``punet`` stage: PU-Net ×4 on a tile, returning only generated points.

Options (``ctx.options``): ratio (float ≥ 1, default 4), target_count (exact output count,
met by the engine: see ``pcstream.engine``; never reaches a tile), weights (path or training
checkpoint, default the shipped ``punet_x4.pt``), device ("cpu"), memory_mb (activations of
the inference batches in flight, default 512), seed (0), model (a registered upsampler name,
"punet"), refine (true: new points moved onto the input's local MLS surface, each within
two dataset spacings of an input point, see :func:`pcstream.upsampling.generate`; false: the
model's raw points), spread (true: with refine, the new points are first relaxed over that
surface into the gaps between the inputs, and last settled onto quadrics fitted about
each; false: the model's placement on its anchor's quadric), even (false; true, with spread:
1.25 × as many candidates, topped up where the model left too few, thinned to the count
by weighted sample elimination: a more even spacing, see
:func:`pcstream.upsampling.surface.even_out`). The tile's thread
share is the number of inference workers. torch is imported only when a tile actually runs.
Only the patches serving the core run (``region=ctx.core``): PU-Net's work follows the core,
not core + halo.

Halo: a core point's generated neighbours come from the patch of a seed within about one
Voronoi-cell radius of it (a cell holds ~256/3 points: radius √(85/π)·s ≈ 5.2·s on a
surface of spacing s), and that patch spans its 256 nearest points (radius √(256/π)·s ≈
9·s). 5.2 + 9 ≈ 14·s, rounded up to 16·s; a core point's second-nearest seed (whose patch
also runs) lies about one cell radius further out, its outputs in the core are few.
"""
from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from pcstream._typing import FloatArray, is_number, is_whole
from pcstream.errors import InputError
from pcstream.stages import Stage, StageContext, StageResult, declare_options, require
from pcstream.upsampling.infer import BATCH_PATCHES, BYTES_PER_PATCH_POINT
from pcstream.upsampling.registry import get_upsampler
from pcstream.upsampling.surface import BLOCK_BYTES

__all__ = ["PUNET", "HALO_SPACINGS", "BYTES_PER_POINT", "THREAD_BYTES"]

log = logging.getLogger(__name__)
DEVICES = ("auto", "cpu", "cuda")
# The stage's options and their defaults (target_count: met by the engine, never read here).
DEFAULTS: dict[str, Any] = {"ratio": 4.0, "target_count": None, "weights": None, "device": "cpu", "memory_mb": 512.0,
                            "seed": 0, "model": "punet", "refine": True,
                            "spread": True, "even": False}

HALO_SPACINGS = 16.0
# Per tile point: ~3 patch copies (float32), 12 outputs as float32 and as float64 world
# coordinates, owner indices and masks, the k-d trees: ≈ 0.7 kB; then spreading the 3 new
# points over the surface (each one's anchor frame and quadric, neighbour rows, the tree
# of inputs and new points, the fits of the inputs): ≈ 0.95 kB (peak RSS of 100 000 points
# ×4: 610 → 674 MiB). Rounded up. With even, the thinning's neighbour rows and weights
# (~0.6 kB a point) come and go between the model's outputs and spreading, which then runs on
# 1.05 × the new points. The model's activations are bounded separately by memory_mb.
BYTES_PER_POINT = 2048.0
# Each compute thread runs one inference batch at a time, whatever the tile: its activations
# (~33 MB), or after inference the projection onto the MLS surface (refine) in ~29 MB blocks.
THREAD_BYTES = float(max(BATCH_PATCHES * get_upsampler("punet").patch_size * BYTES_PER_PATCH_POINT, BLOCK_BYTES))


def _check(options: Mapping[str, Any]) -> None:
    o = {**DEFAULTS, **options}
    require(is_number(o["ratio"]) and o["ratio"] >= 1, "punet", "ratio", "a real number ≥ 1", o["ratio"])
    target = o["target_count"]
    require(target is None or is_whole(target), "punet", "target_count", "a whole number of points", target)
    if target is not None and "ratio" in options:
        raise InputError("punet: give ratio or target_count, not both")
    require(isinstance(o["refine"], bool), "punet", "refine", "true or false", o["refine"])
    require(isinstance(o["spread"], bool), "punet", "spread", "true or false", o["spread"])
    require(isinstance(o["even"], bool), "punet", "even", "true or false", o["even"])
    require(is_whole(o["seed"]), "punet", "seed", "a whole number", o["seed"])
    device = o["device"]
    require(device in DEVICES or (isinstance(device, str) and device.startswith("cuda:")), "punet", "device",
            "auto, cpu, cuda or cuda:N", device)
    require(is_number(o["memory_mb"]) and o["memory_mb"] > 0, "punet", "memory_mb", "a positive number of MiB",
            o["memory_mb"])
    weights = o["weights"]
    require(weights is None or Path(str(weights)).is_file(), "punet", "weights", "a state dict file", weights)
    get_upsampler(str(o["model"]))  # InputError naming the registered ones
    if weights is not None:  # a bad file is refused here, before any tile is made (loads torch)
        from pcstream.upsampling.infer import load_model

        load_model(str(weights), name=str(o["model"]))


def _run(xyz: FloatArray, attrs: dict[str, np.ndarray], ctx: StageContext) -> StageResult:
    from pcstream.upsampling.infer import generate

    o = {**DEFAULTS, **ctx.options}
    up = get_upsampler(str(o["model"]))
    if len(xyz) < up.min_points:  # an isolated cluster, a tiny input: pass it through, not fail the run
        log.warning("punet: a tile of %d points with its halo, fewer than the %d %s needs: no points generated there",
                    len(xyz), up.min_points, up.name)
        return StageResult(generated=np.empty((0, 3), dtype=np.float64))
    new = generate(xyz, float(o["ratio"]), region=ctx.core, device=str(o["device"]), weights=o["weights"],
                   threads=ctx.threads, seed=int(o["seed"]), memory_mb=float(o["memory_mb"]), model=up.name,
                   refine=o["refine"], spread=o["spread"], even=o["even"], spacing=ctx.expected_spacing(xyz))
    return StageResult(generated=new)


PUNET = Stage(
    name="punet",
    summary="PU-Net x4 upsampling: new points generated on the surface (input points kept)",
    run=_run,
    halo=lambda spacing: HALO_SPACINGS * spacing,
    bytes_per_point=BYTES_PER_POINT,
    thread_bytes=THREAD_BYTES,
    imports=("torch",),
    generates=True,
    uses_spacing=True,
    options=declare_options(DEFAULTS, {
        "ratio": "output points per input point, any real ≥ 1",
        "target_count": "exactly this many output points in all (instead of ratio; met by the engine)",
        "weights": "a model weights file (default: the shipped PU-Net ×4 checkpoint)",
        "device": "where the model runs: auto, cpu, cuda or cuda:N",
        "memory_mb": "memory for the inference batches in flight, MiB per task",
        "seed": "seed of the patch sampling (a whole number)",
        "model": "the registered upsampler to use",
        "refine": "move the new points onto the input's local surface (true/false)",
        "spread": "with refine: even the new points out over that surface first (true/false)",
        "even": "with spread: thin 1.25 × as many candidates to an even spacing (true/false)"}),
    check=_check,
    device=lambda options: str({**DEFAULTS, **options}["device"]),
)
