"""One tile task: load core + halo, shift to the tile origin, run the stages, keep the core.

The same :func:`apply_stages` serves every pass: a partial pass runs the stages before a
stage with a global statistic and returns that stage's partial; the final pass runs all
stages and writes the tile's core under a fresh attempt key, marker last.

Applying a :class:`StageResult` to the tile's points: points already noise (class 7/18) or
withheld, and points outside ``classes``, are not given to the stage and pass through
unchanged. ``moved`` gives the judged points new coordinates (they keep everything else).
``keep`` False drops a point, or classifies it (7, or 18 with ``high_noise``),
or sets its withheld flag, by ``noise_action``. Generated points take every attribute from
their nearest input point, get the ``synthetic`` flag, and belong to this tile when its
core owns their coordinates.
"""
from __future__ import annotations

import re
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial import cKDTree

from pcstream.engine.carry import drop_carries, input_digest, load_carry, save_carry
from pcstream.engine.plan import TaskSpec
from pcstream.errors import PcstreamError, ProcessingError
from pcstream.stages import Partial, Stage, StageContext, StageResult, get_stage
from pcstream.tiling.store import TileData, TileStore, mark_started, read_marker, write_result

__all__ = ["TaskConfig", "SCORE_DTYPE", "eligible", "load_task", "apply_stages", "run_task", "partial_task", "vm_hwm",
           "vm_rss", "reset_peak"]

NOISE_CLASSES = (7, 18)


@dataclass(frozen=True)
class TaskConfig:
    """What every task of a run needs (small and picklable)."""

    store: str
    stages: tuple[str, ...]
    stage_options: dict[str, dict[str, Any]]
    spacing: float
    threads: int = 1
    noise_action: str = "drop"
    high_noise: bool = False
    classes: tuple[int, ...] | None = None
    stats: tuple[Any, ...] = field(default=())  # merged global statistic per stage (None if none)
    scores: bool = False  # keep the first scoring stage's scores of the core input points
    sensor: tuple[float, float, float] | None = None  # a single sensor frame's origin (see engine.sensor)
    angular_spacing: float | None = None  # with ``sensor``: median nearest-neighbour distance over range
    # a generating stage's ratio is of the task's core before the stages ran (an exact count
    # after stages that remove points): scaled by the core points it gets over those
    ratio_of_input: bool = False
    run: str = ""  # this invocation's id: its task attempts are counted apart from a resumed run's

    def context(self, core: np.ndarray, origin: np.ndarray, stage: str, *, initial_core: int | None = None,
                **more: Any) -> StageContext:
        """What a stage is told on a tile whose local frame starts at ``origin`` ((3,) global);
        ``initial_core``: the task's core count before any stage ran (see ``ratio_of_input``)."""
        sensor = None if self.sensor is None else np.asarray(self.sensor, np.float64) - origin
        options = self.stage_options.get(stage, {})
        if self.ratio_of_input and initial_core is not None and "ratio" in options and core.any():
            options = {**options, "ratio": max(1.0, float(options["ratio"]) * initial_core / int(core.sum()))}
        return StageContext(core=core, spacing=self.spacing, options=options,
                            threads=self.threads, sensor=sensor, angular_spacing=self.angular_spacing, **more)

    def with_stat(self, index: int, stat: Any) -> "TaskConfig":
        stats = list(self.stats) + [None] * (len(self.stages) - len(self.stats))
        stats[index] = stat
        return replace(self, stats=tuple(stats))


@dataclass
class _Points:
    """The working set of a task: global and tile-local xyz, attributes, core and ids."""

    gxyz: np.ndarray
    local: np.ndarray
    attrs: dict[str, np.ndarray]
    core: np.ndarray
    source: np.ndarray
    index: np.ndarray

    def take(self, sel: np.ndarray) -> "_Points":
        return _Points(self.gxyz[sel], self.local[sel], {k: v[sel] for k, v in self.attrs.items()},
                       self.core[sel], self.source[sel], self.index[sel])

    def append(self, other: "_Points") -> "_Points":
        return _Points(np.concatenate([self.gxyz, other.gxyz]), np.concatenate([self.local, other.local]),
                       {k: np.concatenate([v, other.attrs[k]]) for k, v in self.attrs.items()},
                       np.concatenate([self.core, other.core]), np.concatenate([self.source, other.source]),
                       np.concatenate([self.index, other.index]))


def _status_bytes(field: str) -> int:
    """Field ``field`` (a size in kB) of this process's /proc status, in bytes; 0 where unavailable."""
    try:
        status = Path("/proc/self/status").read_text()
    except OSError:
        return 0
    match = re.search(rf"{field}:\s+(\d+) kB", status)
    return int(match.group(1)) * 1024 if match else 0


def vm_hwm() -> int:
    """Peak resident memory of this process in bytes (Linux VmHWM; 0 where unavailable)."""
    return _status_bytes("VmHWM")


def reset_peak() -> None:
    """Start this process's peak resident memory (VmHWM) afresh from what it holds now, so
    that a run's report counts the run alone, not what the calling program did before
    (Linux ``/proc/self/clear_refs``; elsewhere the peak stays the process's lifetime one)."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
    except OSError:
        pass


def vm_rss() -> int:
    """Resident memory of this process now, in bytes (Linux VmRSS; 0 where unavailable)."""
    return _status_bytes("VmRSS")


def eligible(points: _Points, classes: tuple[int, ...] | None) -> np.ndarray:
    """(N,) bool: points a stage may judge (not already noise or withheld, in ``classes``)."""
    ok = np.ones(len(points.gxyz), bool)
    cls = points.attrs.get("classification")
    if cls is not None:
        ok &= ~np.isin(cls, NOISE_CLASSES)
        if classes is not None:
            ok &= np.isin(cls, classes)
    withheld = points.attrs.get("withheld")
    if withheld is not None:
        ok &= withheld == 0
    return ok


def _mark_noise(points: _Points, noise: np.ndarray, cfg: TaskConfig) -> _Points:
    """Apply ``noise_action`` to the points where ``noise: (N,) bool``."""
    if cfg.noise_action == "drop":
        return points.take(~noise)
    name, value = ("classification", 18 if cfg.high_noise else 7) if cfg.noise_action == "classify" \
        else ("withheld", 1)
    points.attrs[name] = points.attrs[name].copy()
    points.attrs[name][noise] = value
    return points


def _moved(points: _Points, elig: np.ndarray, local: np.ndarray, origin: np.ndarray) -> tuple[_Points, int]:
    """``points`` with the ``elig`` rows at new tile-local coordinates ``local: (E, 3)``, and
    how many core points moved. Rows that did not move keep their global coordinates bit for
    bit (local + origin may round)."""
    rows = np.flatnonzero(elig)
    changed = (local != points.local[rows]).any(axis=1)
    rows, local = rows[changed], local[changed]
    moved = replace(points, local=points.local.copy(), gxyz=points.gxyz.copy())
    moved.local[rows] = local
    moved.gxyz[rows] = local + origin
    return moved, int(points.core[rows].sum())


def _generated(points: _Points, elig: np.ndarray, new: np.ndarray, origin: np.ndarray,
               owns: Any) -> _Points:
    """Points for ``new: (M, 3)`` tile-local generated coordinates, attributes from the nearest
    eligible input point; ``owns(global_xyz, nearest_is_core) -> (M,) bool`` decides the core."""
    rows = np.flatnonzero(elig)
    _, nearest = cKDTree(points.local[rows]).query(new, k=1)
    src = rows[np.asarray(nearest, dtype=np.int64)]
    attrs = {k: v[src].copy() for k, v in points.attrs.items()}
    if "synthetic" in attrs:
        attrs["synthetic"][:] = 1
    gxyz = new + origin
    return _Points(gxyz, new, attrs, owns(gxyz, points.core[src]), points.source[src], np.full(len(new), -1, np.int64))


def _guarded(name: str, where: str, fn: Any, *args: Any) -> Any:
    """``fn(*args)``; a failure that is not already a pcstream error names the stage and tile."""
    try:
        return fn(*args)
    except PcstreamError:
        raise
    except Exception as exc:
        raise ProcessingError(f"{name}: failed on {where}: {type(exc).__name__}: {exc}") from exc


def _call(stage: Stage, xyz: np.ndarray, attrs: dict[str, np.ndarray], ctx: StageContext, where: str) -> StageResult:
    """``stage.run`` with its result's shapes checked."""
    result: StageResult = _guarded(stage.name, where, stage.run, xyz, attrs, ctx)
    if result.keep is not None and np.shape(result.keep) != (len(xyz),):
        raise ProcessingError(f"{stage.name}: keep has shape {np.shape(result.keep)} for {len(xyz)} points ({where})")
    if result.moved is not None and np.shape(result.moved) != (len(xyz), 3):
        raise ProcessingError(f"{stage.name}: moved has shape {np.shape(result.moved)} for {len(xyz)} points ({where})")
    if result.generated is not None and (np.ndim(result.generated) != 2 or np.shape(result.generated)[1] != 3):
        raise ProcessingError(f"{stage.name}: generated has shape {np.shape(result.generated)}, "
                              f"expected (M, 3) ({where})")
    return result


SCORE_DTYPE = np.dtype([("source", "<u2"), ("index", "<i8"), ("score", "<f8")])


def _scored(points: _Points, elig: np.ndarray, scores: np.ndarray) -> np.ndarray:
    """(S,) SCORE_DTYPE records of the core input points among the ``elig`` ones, with their
    ``scores: (E,) float64`` (E eligible points)."""
    rows = np.flatnonzero(elig)
    mine = points.core[rows] & (points.index[rows] >= 0)
    out = np.empty(int(mine.sum()), SCORE_DTYPE)
    out["source"], out["index"] = points.source[rows[mine]], points.index[rows[mine]]
    out["score"] = np.asarray(scores, np.float64)[mine]
    return out


def _carried(cfg: TaskConfig, spec: TaskSpec, index: int, stage: Stage, xyz: np.ndarray, core: np.ndarray,
             attrs: dict[str, np.ndarray]) -> dict[str, np.ndarray] | None:
    """What stage ``index``'s partial pass left for this input, when it declares a carry."""
    if stage.global_stat is None or not stage.global_stat.carry_bytes:
        return None
    return load_carry(cfg.store, spec, index, input_digest(xyz, core, attrs))


def apply_stages(points: _Points, stages: list[Stage], cfg: TaskConfig, origin: np.ndarray, owns: Any,
                 log: list[dict[str, Any]], spec: TaskSpec, scored: list[np.ndarray] | None = None) -> _Points:
    """Run ``stages`` in order on ``points`` of task ``spec``; appends one record per stage to
    ``log`` and, when ``scored`` is given, the first scoring stage's :data:`SCORE_DTYPE` records
    to it. A stage with a merged statistic gets its partial pass's carry, when there is one."""
    where = str(spec)
    initial_core = int(points.core.sum())
    for i, stage in enumerate(stages):
        elig = eligible(points, cfg.classes)
        stat = cfg.stats[i] if i < len(cfg.stats) else None
        start = time.perf_counter()
        xyz, core, attrs = points.local[elig], points.core[elig], {k: v[elig] for k, v in points.attrs.items()}
        carry = None if stat is None else _carried(cfg, spec, i, stage, xyz, core, attrs)
        ctx = cfg.context(core, origin, stage.name, initial_core=initial_core if stage.generates else None,
                          stat=stat, carry=carry)
        result = _call(stage, xyz, attrs, ctx, where)
        entry = {"stage": stage.name, "input": int(ctx.core.sum()), "removed": 0, "generated": 0, "moved": 0}
        if scored is not None and not scored and result.scores is not None:
            scored.append(_scored(points, elig, result.scores))
        if result.moved is not None:
            points, entry["moved"] = _moved(points, elig, np.asarray(result.moved, np.float64), origin)
        gen = None
        if result.generated is not None and len(result.generated) and elig.any():
            gen = _generated(points, elig, np.asarray(result.generated, np.float64), origin, owns)
            entry["generated"] = int(gen.core.sum())
        if result.keep is not None:
            noise = np.zeros(len(points.gxyz), bool)
            noise[elig] = ~np.asarray(result.keep, bool)
            entry["removed"] = int((noise & points.core).sum())
            points = _mark_noise(points, noise, cfg)
        if gen is not None:
            points = points.append(gen)
        entry["seconds"] = time.perf_counter() - start
        log.append(entry)
    return points


def load_task(cfg: TaskConfig, spec: TaskSpec) -> tuple[TileStore, _Points, np.ndarray, Any]:
    """The tile's rows as a working set, its origin, and the core rule for generated points."""
    store = TileStore.open(cfg.store)
    data = store.load(spec.tile)
    core = ~data.halo
    if spec.parts > 1:
        rank = np.cumsum(core) - 1
        n = int(core.sum())
        core &= (rank >= spec.part * n // spec.parts) & (rank < (spec.part + 1) * n // spec.parts)
    origin = store.grid.core_box(spec.tile)[0]
    points = _Points(data.xyz, data.xyz - origin, data.attrs, core, data.source, data.source_index)

    def owns(gxyz: np.ndarray, nearest_is_core: np.ndarray) -> np.ndarray:
        # a tile split by index shares its box among parts: a part keeps what its own points made
        mine = store.grid.owner(gxyz) == spec.tile
        return mine & nearest_is_core if spec.parts > 1 else mine

    return store, points, origin, owns


def partial_task(cfg: TaskConfig, stage_index: int, spec: TaskSpec) -> tuple[Any, float]:
    """The partial global statistic of stage ``stage_index`` on this task's core points, and
    the seconds the stage spent on it (the stages before it, rerun here, not counted); a
    carry that comes with it is stored for the final pass."""
    _, points, origin, owns = load_task(cfg, spec)
    stages = [get_stage(name) for name in cfg.stages]
    points = apply_stages(points, stages[:stage_index], cfg, origin, owns, [], spec)
    elig = eligible(points, cfg.classes)
    stage = stages[stage_index]
    assert stage.global_stat is not None
    xyz, core, attrs = points.local[elig], points.core[elig], {k: v[elig] for k, v in points.attrs.items()}
    ctx = cfg.context(core, origin, stage.name)
    start = time.perf_counter()
    result = _guarded(stage.name, str(spec), stage.global_stat.partial, xyz, attrs, ctx)
    if not isinstance(result, Partial):
        return result, time.perf_counter() - start
    save_carry(cfg.store, spec, stage_index, input_digest(xyz, core, attrs), result.carry)
    return result.stat, time.perf_counter() - start


def run_task(cfg: TaskConfig, spec: TaskSpec) -> dict[str, Any]:
    """Process one task and write its result (skipped when its marker exists); its info."""
    done = read_marker(cfg.store, spec.tile, spec.part)
    if done is not None:
        return {**done, "skipped": True}
    mark_started(cfg.store, spec.tile, spec.part, cfg.run)
    store, points, origin, owns = load_task(cfg, spec)
    log: list[dict[str, Any]] = []
    scored: list[np.ndarray] | None = [] if cfg.scores else None
    n_core = int(points.core.sum())
    points = apply_stages(points, [get_stage(name) for name in cfg.stages], cfg, origin, owns, log, spec, scored)
    kept = points.take(points.core)
    out = TileData(kept.gxyz, kept.attrs, np.zeros(len(kept.gxyz), bool), kept.source, kept.index)
    info = {"tile": spec.tile, "part": spec.part, "input": n_core, "stages": log, "vmhwm": vm_hwm()}
    extra = {} if scored is None else {"scores": scored[0] if scored else np.empty(0, SCORE_DTYPE)}
    write_result(store.path, spec.tile, spec.part, out, info, extra=extra)
    drop_carries(cfg.store, spec)
    return {**info, "points": len(kept.gxyz), "skipped": False}
