"""The stage contract: what the engine may know about a per-tile algorithm.

A stage is a pure function on numpy arrays plus a declaration. It never imports dask or
zarr and knows nothing of tiles beyond what :class:`StageContext` tells it. The engine
composes stages like ``dask.array.map_overlap``: it loads a tile's core and halo in
tile-local coordinates, runs the stages in order, and keeps what falls in the core.

Stage declarations are registered by name with the module path that defines them, so the
engine can plan a run (halo, memory) for ``punet`` without importing torch until a task
actually runs it.
"""
from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Generic, NamedTuple, TypeVar

import numpy as np

from pcstream._typing import BoolArray, FloatArray
from pcstream.errors import InputError

__all__ = ["Stage", "StageOption", "GlobalStat", "Partial", "StageContext", "StageResult", "STAGE_MODULES",
           "cuda_devices",
           "get_stage", "stage_names", "require", "declare_options"]

S = TypeVar("S")


def require(ok: bool, stage: str, name: str, what: str, value: Any) -> None:
    """:class:`InputError` ``"stage.name: expected what, got value"`` unless ``ok``."""
    if not ok:
        raise InputError(f"{stage}.{name}: expected {what}, got {value!r}")


class StageOption(NamedTuple):
    """One option of a stage: its default and what it means, with its unit (what
    ``pcstream stages`` prints)."""

    default: Any
    help: str


def declare_options(defaults: Mapping[str, Any], help: Mapping[str, str]) -> dict[str, StageOption]:
    """A stage's ``options`` from its ``defaults`` and one ``help`` text per option."""
    if set(defaults) != set(help):
        raise ValueError(f"options without help or default: {sorted(set(defaults) ^ set(help))}")
    return {name: StageOption(default, help[name]) for name, default in defaults.items()}


def _no_check(options: Mapping[str, Any]) -> None:
    return None


class StageResult(NamedTuple):
    """What a stage returns for a tile of N input points.

    keep: (N,) bool, False for points the stage judges noise, or None (keep all).
    scores: (N,) float64 per-point score (e.g. TPDn saliency), or None.
    generated: (M, 3) float64 new points in the same tile-local frame, or None.
    moved: (N, 3) float64 new tile-local coordinates of the N input points (a smoothing
    stage), or None (none moves). A moved point keeps its attributes and identity.
    """

    keep: BoolArray | None = None
    scores: FloatArray | None = None
    generated: FloatArray | None = None
    moved: FloatArray | None = None


@dataclass(frozen=True)
class StageContext:
    """What the engine tells a stage about the tile it runs on.

    core: (N,) bool, True for points owned by this tile (False: halo copies).
    spacing: typical nearest-neighbour spacing of the whole dataset, in coordinate units.
    sensor: (3,) float64 the sensor's position in the tile's frame for a single sensor
    frame (see :mod:`pcstream.engine.sensor`), or None; with it ``angular_spacing`` is the
    dataset's median nearest-neighbour distance over range (radians), the spacing a stage
    may expect at a point being that times its range.
    stat: the merged global statistic (see :class:`GlobalStat`), or None.
    options: the stage's options (already validated), by name.
    threads: CPU threads the stage may use (torch.set_num_threads, etc.).
    carry: what this stage's own partial pass left for exactly these input rows (see
    :class:`Partial`), or None: the stage must then compute without it.
    """

    core: BoolArray
    spacing: float
    stat: Any = None
    options: Mapping[str, Any] = field(default_factory=dict)
    threads: int = 1
    carry: Mapping[str, np.ndarray] | None = None
    sensor: FloatArray | None = None
    angular_spacing: float | None = None

    def expected_spacing(self, xyz: FloatArray) -> float | FloatArray:
        """The spacing each of the tile's points (``xyz``: (N, 3)) may expect: the angular
        spacing times its range in a sensor frame ((N,) float64), else the dataset's."""
        if self.sensor is not None and self.angular_spacing is not None:
            return self.angular_spacing * np.linalg.norm(xyz - self.sensor, axis=1)
        return self.spacing


class Partial(NamedTuple, Generic[S]):
    """A partial statistic with per-row arrays the stage's ``run`` can reuse on the same tile.

    stat: the partial statistic S. carry: name → (N,) arrays over the tile's N input rows
    (e.g. TPDn's features, whose computation is most of the stage). The engine stores the
    carry beside the tile store and hands it to ``run`` as ``ctx.carry`` only when that
    pass sees byte-identical input coordinates; it is deleted once the tile is done.
    """

    stat: S
    carry: dict[str, np.ndarray]


@dataclass(frozen=True)
class GlobalStat(Generic[S]):
    """A statistic merged over all tiles before the stage runs (two passes).

    partial(xyz, attrs, ctx) -> S, or a :class:`Partial` of S and a carry, from one tile
    (the stage restricts itself to ctx.core); merge(a, b) -> S associative, applied in tile
    order; the result reaches the stage's ``run`` as ``ctx.stat``. explain(merged, options,
    prefix) -> files, optional: writes a human-readable account of the merged statistic
    (``--explain``) at path ``prefix`` + suffixes. carry_bytes: bytes per input row of the
    carry, if any (for the plan's temporary disk estimate).
    """

    partial: Callable[[FloatArray, dict[str, np.ndarray], StageContext], S | Partial[S]]
    merge: Callable[[S, S], S]
    explain: Callable[[S, Mapping[str, Any], Path], list[Path]] | None = None
    carry_bytes: float = 0.0


@dataclass(frozen=True)
class Stage:
    """A per-tile algorithm and what the engine must know to schedule it.

    run(xyz: (N, 3) float64 tile-local, attrs: name → (N,) arrays, ctx) -> StageResult.
    halo(spacing) -> the neighbourhood radius (coordinate units) the stage needs around a
    core point for its answer there to equal the untiled answer.
    bytes_per_point: peak working memory per input point (for the memory plan).
    thread_bytes: peak working memory per compute thread, whatever the tile's size (e.g.
    PU-Net's inference batch in flight on each thread).
    imports: heavy modules a worker must import to run it (for the fixed cost per process).
    uses_spacing: the stage reads ``ctx.spacing``, so the engine measures the dataset's exact
    median spacing before running it (an extra pass over the tiles; a second one for
    ``ctx.angular_spacing`` when the run has a sensor origin).
    options: the options it reads from ``ctx.options``, by name (see :class:`StageOption`);
    any other is refused before the run (a misspelt option would otherwise be ignored).
    aliases: other names a user may reach for (PDAL's or Open3D's), each → its option's name.
    check(options): raises :class:`InputError` for a bad option value, before the run (not
    in a tile task, after the tiling pass).
    scores: its results carry per-point scores (what ``--scores`` writes).
    device(options) -> the device its options ask it to run on ('cpu', 'auto', 'cuda' or
    'cuda:N'), or None: a CPU-only stage. A CUDA device is checked before the run where the
    tasks will run, and tasks of one process take turns on it.
    """

    name: str
    summary: str
    run: Callable[[FloatArray, dict[str, np.ndarray], StageContext], StageResult]
    halo: Callable[[float], float]
    bytes_per_point: float
    thread_bytes: float = 0.0
    imports: tuple[str, ...] = ()
    global_stat: GlobalStat[Any] | None = None
    generates: bool = False
    uses_spacing: bool = False
    options: Mapping[str, StageOption] = field(default_factory=dict)
    aliases: Mapping[str, str] = field(default_factory=dict)
    check: Callable[[Mapping[str, Any]], None] = _no_check
    scores: bool = False
    device: Callable[[Mapping[str, Any]], str] | None = None


def _identity(xyz: FloatArray, attrs: dict[str, np.ndarray], ctx: StageContext) -> StageResult:
    return StageResult()


IDENTITY = Stage(
    name="none",
    summary="identity: every point passes unchanged (engine correctness tests)",
    run=_identity,
    halo=lambda spacing: 0.0,
    bytes_per_point=0.0,
)

# name → "module:attribute" of its Stage declaration (imported only when asked for).
STAGE_MODULES: dict[str, str] = {
    "none": "pcstream.stages:IDENTITY",
    "tpdn": "pcstream.denoising.stage:TPDN",
    "sor": "pcstream.denoising.stage:SOR",
    "radius": "pcstream.denoising.stage:RADIUS",
    "smooth": "pcstream.denoising.stage:SMOOTH",
    "punet": "pcstream.upsampling.stage:PUNET",
}


def cuda_devices(stages: Sequence[Stage], options: Mapping[str, Mapping[str, Any]]) -> list[str]:
    """The CUDA devices ('cuda', 'cuda:N') that ``stages`` ask for under their ``options``
    (stage name → options), in stage order, once each."""
    asked = [stage.device(options.get(stage.name, {})) for stage in stages if stage.device is not None]
    return list(dict.fromkeys(d for d in asked if d.startswith("cuda")))


def stage_names() -> list[str]:
    return list(STAGE_MODULES)


def get_stage(name: str) -> Stage:
    """The declaration of stage ``name``, or :class:`InputError` listing the known names."""
    if name not in STAGE_MODULES:
        raise InputError(f"unknown stage {name!r}; known stages: {', '.join(STAGE_MODULES)}")
    module, attribute = STAGE_MODULES[name].split(":")
    stage: Stage = getattr(importlib.import_module(module), attribute)
    return stage
