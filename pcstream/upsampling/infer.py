"""The ``upsample`` API: PU-Net ×4 on clouds of any size, via patches and a Voronoi merge.

``generate`` returns only NEW points (what the engine's ``punet`` stage adds to the
original points); ``upsample`` returns the input followed by the generated points,
``ratio·N`` (or ``target_count``) in all. PU-Net itself outputs r·N points that replace
its input; keeping the measured input points and adding generated ones never moves a
real point. Ratios above 4 reapply the model to the ×4 cloud.

With ``region`` (a tile's core rows) only the patches whose Voronoi cells serve region
points run (:func:`patches.region_cells`): seeds and patch neighbours still come from all
N points, so a kept cell gets the same patch as without ``region``, and the count is
(ratio − 1) × the points in the kept cells, the density it would have without ``region``.
"""
from __future__ import annotations

import math
import threading
from concurrent.futures import ThreadPoolExecutor
from contextlib import AbstractContextManager, nullcontext
from functools import lru_cache, partial
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from scipy.spatial import cKDTree

from pcstream._typing import BoolArray, FloatArray, PathLikeStr, as_points
from pcstream.errors import InputError, ProcessingError
from pcstream.extras import cuda_problem
from pcstream.upsampling.checkpoint import load_state_dict
from pcstream.upsampling.patches import SEEDS_PER_POINT, Merged, make_patches, merge, pick, region_cells, voxel_seeds
from pcstream.upsampling.registry import Upsampler, build_model, get_upsampler
from pcstream.upsampling.surface import EVEN_OVERSAMPLE, even_out, fill_sparse, project_to_surface

if TYPE_CHECKING:
    from torch import nn

__all__ = ["upsample", "generate", "load_model", "default_weights", "device_turn", "BYTES_PER_PATCH_POINT", "BATCH_PATCHES",
           "batch_size"]

# Peak inference memory per patch input point (the activations of one forward): the
# max-RSS growth of a fresh process over one forward at batch 32 or 64 × 256 points was
# 9.5–11.8 kB per point (19–21 kB before the set abstractions ran on each ball's distinct
# members only); rounded up for the allocator's slack.
BYTES_PER_PATCH_POINT = 16_000
# Patches per forward. One thread, CPU time per patch (2026-12-17 VM, three interleaved
# rounds): 19.6–20.1 / 18.2–22.4 / 17.5–23.0 / 17.6–22.5 ms at 8 / 16 / 32 / 64 patches,
# within this VM's noise (before the ball queries lost their padding, 2 and 4 patches were
# 28 and 21 % slower than 8: the ~700 small ops of FPS per forward); 8 keeps each thread's
# activations small while two threads share the memory. Two
# threads then work on separate batches with single-threaded ops instead of splitting
# every op, which avoids a barrier per op (the forward has ~2 000, most of them small): on
# a loaded 2-core machine that was 2.2× faster in wall time, with bitwise-equal outputs.
BATCH_PATCHES = 8


def default_weights(name: str = "punet") -> Path:
    """The shipped weights file of upsampler ``name`` (inside the installed package)."""
    file = get_upsampler(name).weights
    path = Path(str(resources.files("pcstream.upsampling") / "weights" / str(file))) if file else None
    if path is None or not path.exists():
        raise ProcessingError(f"punet: no shipped weights for {name!r} ({path}); train them with "
                              "python -m pcstream.upsampling.train --config configs/train_punet.toml")
    return path


@lru_cache(maxsize=4)
def load_model(weights: str, *, name: str = "punet", device: str = "cpu") -> nn.Module:
    """The model ``name`` with the float32 state dict at ``weights``, in eval mode (cached).

    ``weights`` is a state dict file or a training checkpoint holding one under ``"model"``.
    """
    model = build_model(name)
    state = load_state_dict(weights, device=device)
    try:
        model.load_state_dict(state)
    except (RuntimeError, KeyError, TypeError, AttributeError) as err:
        first = str(err).strip().splitlines()[0]
        raise InputError(f"{weights}: not a {name} state dict ({first})") from None
    return model.to(device).eval()


def _check(xyz: object, ratio: float, target_count: int | None, threads: int | None,
           memory_mb: float, region: object, up: Upsampler) -> tuple[FloatArray, int, BoolArray | None]:
    xyz = as_points("xyz", xyz)
    if region is not None:
        region = np.asarray(region)
        if region.dtype != np.bool_ or region.shape != (len(xyz),):
            raise ValueError(f"region: expected ({len(xyz)},) bool, got {region.shape} {region.dtype}")
        if target_count is not None:
            raise ValueError("target_count: cannot be combined with region (the count follows the region)")
    if not np.isfinite(xyz).all():
        raise ValueError("xyz: coordinates must be finite")
    if len(xyz) < up.min_points:
        raise ValueError(f"xyz: {up.name} needs at least {up.min_points} points, got {len(xyz)}")
    if not memory_mb > 0:
        raise ValueError(f"memory_mb: expected > 0, got {memory_mb}")
    if not ratio >= 1.0:
        raise ValueError(f"ratio: expected a real number ≥ 1, got {ratio}")
    total = round(ratio * len(xyz)) if target_count is None else int(target_count)
    if total < len(xyz):
        raise ValueError(f"target_count: expected ≥ the {len(xyz)} input points, got {total}")
    if threads is not None and threads < 1:
        raise ValueError(f"threads: expected ≥ 1, got {threads}")
    return xyz, total, region


def batch_size(k: int, *, workers: int, memory_mb: float, device: str) -> int:
    """Patches of ``k`` points per forward: the memory budget split over the workers, on the
    CPU at most ``BATCH_PATCHES``."""
    budget = max(1, int(memory_mb * 2**20 // (BYTES_PER_PATCH_POINT * k * workers)))
    return min(BATCH_PATCHES, budget) if device == "cpu" else budget


_TURNS: dict[str, threading.Lock] = {}  # one per accelerator: this process's tasks take turns on it
_TURNS_GUARD = threading.Lock()


def device_turn(device: str) -> AbstractContextManager[Any]:
    """Held while a batch runs on ``device``: tasks on threads of one process take turns on an
    accelerator (each batch already fills its memory budget); nothing to hold on the CPU."""
    if device == "cpu":
        return nullcontext()
    with _TURNS_GUARD:
        return _TURNS.setdefault(device, threading.Lock())


def _forward(model: nn.Module, device: str, chunk: np.ndarray) -> np.ndarray:
    import torch

    with device_turn(device), torch.inference_mode():  # inference mode is thread-local: entered in this thread
        return model(torch.from_numpy(chunk).to(device)).cpu().numpy()


def _model_pass(xyz: FloatArray, region: BoolArray | None, *, model: nn.Module, device: str, memory_mb: float,
                patch_size: int) -> tuple[Merged, BoolArray]:
    """One ×r pass: the merged outputs of the patches of the cells serving ``region`` (all
    cells when None; see :func:`patches.merge`), and (N,) bool, the points in those cells.

    On the CPU, the torch thread count becomes that many worker threads, each running
    batches of at most ``BATCH_PATCHES`` patches with single-threaded ops (see there); the
    k-d tree queries use as many threads.
    """
    import torch

    k = min(patch_size, len(xyz) - len(xyz) % 8)
    seeds = voxel_seeds(xyz, max(1, math.ceil(SEEDS_PER_POINT * len(xyz))))
    threads = torch.get_num_threads()
    workers = threads if device == "cpu" else 1
    if region is None:
        kept, served = np.arange(len(seeds)), np.ones(len(xyz), dtype=bool)
    else:
        cells = region_cells(xyz, seeds, region, workers=threads)
        kept, served = cells.kept, cells.served
    patches = make_patches(xyz, seeds[kept], k=k, tree=cKDTree(xyz), workers=threads)
    batch = batch_size(k, workers=workers, memory_mb=memory_mb, device=device)
    chunks = [patches.points[start:start + batch] for start in range(0, len(kept), batch)]
    if workers == 1:
        outputs = [_forward(model, device, chunk) for chunk in chunks]
    else:
        torch.set_num_threads(1)
        try:
            with ThreadPoolExecutor(workers) as pool:
                outputs = list(pool.map(partial(_forward, model, device), chunks))
        finally:
            torch.set_num_threads(threads)
    return merge(np.concatenate(outputs), patches, xyz[seeds], cells=kept, workers=threads), served


def generate(xyz: FloatArray, ratio: float = 4.0, *, region: BoolArray | None = None,
             target_count: int | None = None, device: str = "cpu", weights: PathLikeStr | None = None,
             threads: int | None = None, seed: int = 0, memory_mb: float = 512.0, model: str = "punet",
             refine: bool = True, spread: bool = True, even: bool = False,
             spacing: float | FloatArray | None = None) -> FloatArray:
    """xyz: (N, 3) float64, any units → (target_count − N, 3) float64 NEW points, same units.

    target_count defaults to round(ratio·N). region: (N,) bool, the points whose
    surroundings are wanted (a tile's core): only the cells serving them are upsampled, to
    round((ratio − 1)·R) points per pass, R the points in those cells; refused with
    target_count. Deterministic for fixed inputs and threads.
    memory_mb bounds the activations of the inference batches in flight; threads sets
    ``torch.set_num_threads`` (default: leave torch's setting), which on the CPU is the
    number of inference worker threads. device "auto": CUDA when available, else the CPU.
    refine: move the new points along the normal onto the input's local MLS surface
    (:func:`pcstream.upsampling.surface.project_to_surface`), each within ``REACH·GAP`` = 2
    expected spacings of an input point; False gives the model's raw points. spread (with
    refine): first relax the new points over that surface into the gaps between the inputs
    (:func:`pcstream.upsampling.surface.spread`) and last settle each onto a quadric fitted
    about itself; False keeps the model's tangential placement and the anchors' quadrics.
    even (with refine and spread): take ``EVEN_OVERSAMPLE`` × as many of the model's points
    from the first pass, add interpolated ones where the model left fewer than that per
    input point (:func:`pcstream.upsampling.surface.fill_sparse`), and thin them to the
    count by weighted sample elimination, before and after spreading
    (:func:`pcstream.upsampling.surface.even_out`): a more even spacing (NND-CV).
    spacing: the spacing the inputs may expect (a number, or (N,) per point), default the
    median nearest-neighbour distance of their distinct points.
    """
    up = get_upsampler(model)
    xyz, total, region = _check(xyz, ratio, target_count, threads, memory_mb, region, up)
    if total == len(xyz) or (region is not None and not region.any()):
        return np.empty((0, 3), dtype=np.float64)
    import torch

    if threads is not None:
        torch.set_num_threads(threads)
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    elif device.startswith("cuda") and (problem := cuda_problem(device)) is not None:
        raise InputError(f"device {device}: {problem}; use device cpu, or auto")
    net = load_model(str(weights if weights is not None else default_weights(model)), name=model, device=device)
    merged, in_cells = _model_pass(xyz, region, model=net, device=device, memory_mb=memory_mb,
                                   patch_size=up.patch_size)
    served = int(in_cells.sum())
    want = total - len(xyz) if region is None else round((ratio - 1) * served)
    even = even and refine and spread
    wanted, share = (round(EVEN_OVERSAMPLE * want), EVEN_OVERSAMPLE) if even else (want, 1.0)
    # fewer outputs than (ratio - 1) per served point when a cell outgrows its patch (e.g. a
    # cloud of one repeated point: one seed, one 256-point patch): the next pass tops up
    new = pick(merged, min(wanted, round(share * (up.ratio - 1) * served), len(merged.own) + len(merged.spare)),
               seed=seed)
    del merged  # all the model's outputs: their memory goes before the next pass or the refinement
    if len(new) < wanted:
        grown = np.concatenate([xyz, new])
        again = partial(generate, device=device, weights=weights, seed=seed + 1, memory_mb=memory_mb, model=model,
                        refine=False)
        if region is None:
            rest = again(grown, target_count=len(xyz) + wanted)
        else:  # a new point is in the region when its nearest input point is
            _, nearest = cKDTree(xyz).query(new)
            # even: the top-up serves every cell of this pass, whose candidates are thinned together
            covered = in_cells if even else region
            top = served + wanted if even else ratio * served
            rest = again(grown, max(1.0, top / (served + len(new))), region=np.concatenate([covered, covered[nearest]]))
        new = np.concatenate([new, rest])
    if not refine:
        return new
    if even:
        keep = want
        if region is not None:  # the top-up's cells reach past this pass's: only this pass's cells are thinned
            _, nearest = cKDTree(xyz).query(new)
            new = new[in_cells[nearest]]
            keep = min(len(new), round(len(new) * want / max(wanted, 1)))
        new = fill_sparse(xyz, new, len(new) / served, served=in_cells, seed=seed)
        return even_out(xyz, new, keep, spacing=spacing, workers=torch.get_num_threads())
    return project_to_surface(xyz, new, spacing=spacing, spread=spread, workers=torch.get_num_threads())


def upsample(xyz: FloatArray, ratio: float = 4.0, *, target_count: int | None = None, device: str = "cpu",
             weights: PathLikeStr | None = None, threads: int | None = None, seed: int = 0,
             memory_mb: float = 512.0, model: str = "punet", refine: bool = True, spread: bool = True,
             even: bool = False, spacing: float | FloatArray | None = None) -> FloatArray:
    """xyz: (N, 3) float64, any units → (M, 3) float64: the N inputs, then M − N generated.

    M = target_count, or round(ratio·N) for a real ratio ≥ 1 (ratio 1: the input itself).
    See :func:`generate` for the options.
    """
    new = generate(xyz, ratio, target_count=target_count, device=device, weights=weights, threads=threads,
                   seed=seed, memory_mb=memory_mb, model=model, refine=refine, spread=spread, even=even,
                   spacing=spacing)
    return np.concatenate([as_points("xyz", xyz), new])
