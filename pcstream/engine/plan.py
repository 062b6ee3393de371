"""User input → a frozen, printable :class:`Plan`: tile grid, tasks, workers, memory.

The memory model, for a budget B covering the whole job (summed peak RSS)::

    B * SAFETY >= client + client work + W * (worker + T * task)

client: the interpreter with distributed/zarr/scipy plus the in-process scheduler,
nannies and the forkserver; worker: a worker process with the stages' imports (torch,
open3d); client work: the largest of one read chunk with its halo copies (tiling), the
sort pass's slab and one tile output (stitching); task: the rows of one tile (core + halo)
times the bytes one row costs in a task (its stored columns and their copies, plus the
running stage's ``bytes_per_point``) plus that stage's ``thread_bytes`` for each of the
task's compute threads, for the stage where this is largest (stages run one after the
other, so their working sets do not add up). The fixed costs were measured on this
project's machine (VmHWM):
interpreter + numpy/scipy/zarr/pcstream 75 MiB, + distributed 95 MiB; a LocalCluster
worker with pcstream imported 97 MiB; the client after starting two workers 60 MiB
(+ 13 MiB forkserver); importing torch adds 178 MiB, open3d 62 MiB (kept with margin).
benchmarks/engine_scaling.py checks the estimate against the summed VmHWM: at 3.5 M points
and 1 GiB the first model said 526 MiB where 748 MiB were measured, so the per-row costs
below were measured phase by phase and the fixed costs raised to 150 / 120 MiB.
"""
from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass, field, replace
from typing import Any, NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from pcstream._typing import count_nonfinite, squares_overflow
from pcstream.engine.sensor import Sensor, range_reach, resolve_sensor
from pcstream.errors import InputError
from pcstream.io.base import FiniteReader, Reader
from pcstream.io.formats import open_reader
from pcstream.io.points import CloudHeader
from pcstream.stages import Stage, cuda_devices
from pcstream.engine.tilesize import (Candidate, box_candidates, candidate, candidates, choose, compute_threads,
                                      prefix_sums, task_slots)
from pcstream.tiling.boxes import Tiling
from pcstream.tiling.grid import TileGrid, cubic_grid, grid_for, halo_widths, tile_counts
from pcstream.tiling.store import SLAB_BYTES, prefetched

log = logging.getLogger("pcstream")

__all__ = ["Survey", "Plan", "TaskSpec", "ClusterShape", "survey", "make_plan", "MIB"]

MIB = 2**20
HALO_ADVICE = 2.0  # past this many halo rows per owned point, the plan says that memory is short
SAFETY = 0.85
CLIENT_MIB = 150  # interpreter + distributed + pcstream, scheduler and nannies in-process, forkserver
WORKER_MIB = 120  # one worker process with pcstream imported
IMPORT_MIB = {"torch": 200, "open3d": 80}
MIN_TILE_POINTS = 2_048
BOX_WAVES = 4  # adaptive candidates go down to tiles this many task waves deep
SPACING_SAMPLE = 10_000
SPACING_BLOCK = 200_000
HIST_CELLS = 2**18  # cells of the counting pass's histogram (its counts and prefix sums: 4 MiB)
READ_OVERHEAD_BYTES = 64  # the reader's own buffers per chunk point (laspy raw records, decoding)
# Client bytes per row, measured (VmHWM) on replicated autzen_trim (63-byte rows): a read chunk
# while tiling costs ~7 rows per point with decoded columns (the chunk being decoded ahead, the
# decoded arrays, grid frame and cells, packed and sorted records, the previous chunk's sorted
# records still being written; 16 M points at 1 GiB: 290 MiB of 294 estimated), less with
# packed LAS records (232 MiB); a tile's output while stitching 3.
# A task holds ~4 (its rows as read, Zarr's read buffer, the kept core, the result records).
CHUNK_ROWS, STITCH_ROWS, TASK_ROWS = 7, 3, 4
SORT_BYTES = 2 * SLAB_BYTES  # the sort pass: its slab and Zarr's copy of the chunks being written
# distributed's nanny kills a worker whose RSS passes this fraction of its memory_limit
# (distributed.worker.memory.terminate, which the scheduler module sets to this value).
TERMINATE_FRACTION = 0.95


@dataclass(frozen=True)
class Survey:
    """What the inputs' headers (and first block) tell: count, bounds, a first spacing guess.

    ``spacing`` here comes from the first file's first block, so it depends on how the
    dataset is cut into files; the plan replaces it by a sample that does not (see
    :func:`make_plan`) and uses this one only to size tiles.
    """

    paths: tuple[str, ...]
    headers: tuple[CloudHeader, ...]
    count: int
    lo: tuple[float, ...]
    hi: tuple[float, ...]
    spacing: float
    drop_invalid: bool = False  # the inputs are read without their NaN/inf points
    dropped_invalid: int = 0  # how many points that leaves out

    def open(self, path: str) -> Reader:
        """A reader of one input as the run sees it (without NaN/inf points under ``drop_invalid``,
        counted once by the survey)."""
        return open_input(path, self.drop_invalid, self.headers[self.paths.index(path)].count)

    @property
    def dims(self) -> dict[str, np.dtype]:
        return self.headers[0].dims

    @property
    def row_bytes(self) -> int:
        """Bytes of one stored row: xyz, every attribute, halo flag, source, index."""
        return 24 + sum(np.dtype(dt).itemsize for dt in self.dims.values()) + 11


class ClusterShape(NamedTuple):
    """What the planner needs of a running cluster's workers: the smallest worker's threads,
    memory limit (bytes, 0: none) and ``fill``, the fraction of that limit its tasks may fill
    (:data:`SAFETY`, less where the workers pause before the nanny's kill)."""

    workers: int
    threads: int
    memory_limit: int
    fill: float = SAFETY


class TaskSpec(NamedTuple):
    """One task: ``tile``, split by index into ``parts`` tasks (usually 1), of which this is ``part``."""

    tile: int
    part: int
    parts: int

    def __str__(self) -> str:
        return f"tile {self.tile}" + (f" part {self.part + 1}/{self.parts}" if self.parts > 1 else "")


@dataclass(frozen=True)
class Plan:
    """Everything the scheduler executes; ``describe()`` is the ``--dry-run`` text."""

    survey: Survey
    grid: Tiling
    counts: np.ndarray = field(repr=False)  # (T,) int64 owned points per tile
    rows: np.ndarray = field(repr=False)  # (T,) int64 upper estimate of each tile's rows (core + halo)
    tasks: tuple[TaskSpec, ...]
    spacing: float
    halo: float
    workers: int
    threads: int
    task_threads: int
    chunk_points: int
    # per stage: (bytes per row, bytes per compute thread) of a task while that stage runs
    task_costs: tuple[tuple[float, float], ...]
    worker_fixed: int
    client_bytes: int
    memory_limit: int  # per worker process, bytes
    budget: int
    carry_bytes: float = 0.0  # per row: what global-statistic passes leave on disk for the final pass
    sensor: Sensor | None = None  # a single sensor frame's origin (see engine.sensor)
    reach: float = 1.0  # the halo's spacing over ``spacing``: the farthest point's, with a sensor
    # the planned worker process runs as threads of this process instead (a local run whose
    # plan chose one worker: the same tasks at once, without a worker's start-up)
    threaded: bool = False

    @property
    def est_rows(self) -> int:
        """Upper estimate of rows (core + halo copies) of the largest task."""
        return int(self.rows.max(initial=0))

    @property
    def halo_fraction(self) -> float:
        """Halo copies per owned point, over the whole dataset (estimated)."""
        return float(self.rows.sum() / max(int(self.counts.sum()), 1) - 1)

    @property
    def est_worker(self) -> int:
        """Estimated peak of one worker process: fixed cost + its threads' largest tasks."""
        return int(self.worker_fixed + self.threads * self.task_bytes(self.est_rows))

    def task_bytes(self, rows: int) -> int:
        """Estimated peak of one task holding ``rows`` rows: its most demanding stage."""
        return int(_task_bytes(self.task_costs, rows, self.task_threads))

    @property
    def est_total(self) -> int:
        return self.client_bytes + self.workers * self.est_worker

    @property
    def est_disk(self) -> int:
        """Temporary disk: the spill runs, the store (uncompressed upper bound) and the carries."""
        rows = self.survey.count * (1 + self.halo_fraction)
        return int(rows * (2 * self.survey.row_bytes + self.carry_bytes))

    @property
    def advice(self) -> str | None:
        """A warning when the budget forces tiles so small that the halo dominates, else None."""
        if self.halo_fraction <= HALO_ADVICE:
            return None
        return (f"memory: under {self.budget / MIB:,.0f} MiB the tiles are small for their halo: halo copies add "
                f"{self.halo_fraction:.0%} rows, so the stages repeat that much work; a larger --memory gives "
                f"larger tiles and a faster run")

    def describe(self) -> str:
        """The plan as text (what ``--dry-run`` prints)."""
        nonempty = self.counts[self.counts > 0]
        lines = [
            f"inputs: {len(self.survey.paths)} file(s), {self.survey.count:,} points",
            f"spacing (mean 1-NN of a sample): {self.spacing:.6g}; halo: {self.halo:.6g}",
        ] + ([
            f"sensor at ({', '.join(f'{c:.6g}' for c in self.sensor)}): spacing judged per range; the halo "
            f"allows for {self.reach:.3g}x the sample's spacing at the farthest point",
        ] if self.sensor is not None else []) + [
            f"tiles: {self.grid.describe()}, {len(nonempty)} non-empty, "
            f"{len(self.tasks)} tasks",
            f"points per tile: min {int(nonempty.min()) if len(nonempty) else 0:,}, "
            f"median {int(np.median(nonempty)) if len(nonempty) else 0:,}, max {int(self.counts.max()):,} "
            f"(+{self.halo_fraction:.0%} halo; largest task {self.est_rows:,} rows with its halo)",
        ] + ([
            f"workers: none, the tasks run in this process one at a time, {self.task_threads} compute "
            f"thread(s) each (that saves a worker process's {WORKER_MIB} MiB for bigger tiles)"
            if self.workers == 0 else
            f"workers: none, the tasks run in this process, {self.threads} at a time on threads of its own, "
            f"{self.task_threads} compute thread(s) each",
            # est_total: the client's bytes (with its tasks) when no worker is planned
            f"memory of this process: estimated {self.est_total / MIB:,.0f} MiB with its tasks, stopped past "
            f"{self.memory_limit * TERMINATE_FRACTION / MIB:,.0f} MiB",
        ] if self.workers == 0 or self.threaded else [
            f"workers: {self.workers} process(es) x {self.threads} thread(s), {self.task_threads} "
            f"compute thread(s) per task",
            f"memory per worker: estimated {self.est_worker / MIB:,.0f} MiB (fixed {self.worker_fixed / MIB:,.0f}"
            f" MiB), limit {self.memory_limit / MIB:,.0f} MiB; client: {self.client_bytes / MIB:,.0f} MiB",
        ]) + [
            f"memory total: estimated {self.est_total / MIB:,.0f} MiB of a {self.budget / MIB:,.0f} MiB budget",
            f"temporary disk: up to {self.est_disk / MIB:,.0f} MiB",
        ] + ([f"note: {self.advice}"] if self.advice else [])
        return "\n".join(lines)


def open_input(path: str, drop_invalid: bool, kept: int | None = None) -> Reader:
    """A reader of ``path``; with ``drop_invalid``, one that leaves out NaN/inf points (``kept``:
    their count when already known, which saves the counting pass)."""
    reader = open_reader(path)
    return FiniteReader(reader, kept=kept) if drop_invalid else reader


def survey(paths: list[str], *, drop_invalid: bool = False) -> Survey:
    """Open ``paths`` (one dataset), check they can be tiled together, find bounds and spacing.

    Bounds come from the headers, or from a counting pass when a format has none; a point
    with a NaN or infinite coordinate is an :class:`InputError` naming the file and the count
    unless ``drop_invalid`` leaves such points out (counted in ``dropped_invalid``).
    """
    headers, dropped = [], 0
    for path in paths:
        with open_input(path, drop_invalid) as reader:
            headers.append(reader.header)
            dropped += reader.dropped if isinstance(reader, FiniteReader) else 0
    first = headers[0]
    for path, header in zip(paths[1:], headers[1:]):
        _check_compatible(paths[0], first, path, header)
    sv = Survey(tuple(paths), tuple(headers), sum(h.count for h in headers), (), (), 0.0, drop_invalid, dropped)
    lo, hi = _bounds(sv)
    return replace(sv, lo=lo, hi=hi, spacing=_spacing(sv, lo, hi))


def check_finite(path: str, xyz: np.ndarray) -> None:
    """:class:`InputError` naming ``path`` if a row of ``xyz`` ((N, 3)) is not finite."""
    bad = count_nonfinite(xyz)
    if bad:
        raise InputError(f"{path}: at least {bad:,} points have NaN or infinite coordinates (an organised scan's "
                         "empty pixels?), which no stage can place; rerun with --drop-invalid to leave them out")


def _check_compatible(path0: str, h0: CloudHeader, path: str, h: CloudHeader) -> None:
    same_scale = (h0.scale is None and h.scale is None) or (
        h0.scale is not None and h.scale is not None and np.array_equal(h0.scale, h.scale))
    problems = [what for what, ok in (("format", h0.format.replace("laz", "las") == h.format.replace("laz", "las")),
                                      ("CRS", h0.crs_wkt == h.crs_wkt), ("scale", same_scale),
                                      ("attributes", dict(h0.dims) == dict(h.dims))) if not ok]
    if problems:
        raise InputError(f"{path}: cannot be tiled with {path0} as one dataset: different {', '.join(problems)}")


def _bounds(sv: Survey) -> tuple[tuple[float, ...], tuple[float, ...]]:
    los, his = [], []
    for path, header in zip(sv.paths, sv.headers):
        if header.bounds is not None:
            los.append(np.asarray(header.bounds[0]))
            his.append(np.asarray(header.bounds[1]))
            continue
        with sv.open(path) as reader:
            for xyz in reader.coordinates(SPACING_BLOCK):
                check_finite(path, xyz)
                if len(xyz):
                    los.append(xyz.min(axis=0))
                    his.append(xyz.max(axis=0))
    if not los:
        raise InputError(f"{sv.paths[0]}: the input holds no points")
    lo, hi = np.min(los, axis=0), np.max(his, axis=0)
    if squares_overflow(lo, hi):
        raise InputError(f"{sv.paths[0]}: the coordinates span {np.subtract(hi, lo).max():.3g}, too far for squared "
                         "distances to stay finite; shift and scale them to a smaller range first")
    return tuple(lo.tolist()), tuple(hi.tolist())


def _spacing(sv: Survey, lo: tuple[float, ...], hi: tuple[float, ...]) -> float:
    """Mean distance to the nearest other point, for a seeded sample of the first block."""
    path, count = sv.paths[0], sv.count
    with sv.open(path) as reader:
        block = next(reader.coordinates(SPACING_BLOCK), None)
    if block is not None:
        check_finite(path, block)
    if block is None or len(block) < 2:
        extent = np.maximum(np.subtract(hi, lo)[:2], 1e-12)
        return float(math.sqrt(np.prod(extent) / max(count, 1)))
    rng = np.random.default_rng(0)
    sample = block[rng.choice(len(block), min(SPACING_SAMPLE, len(block)), replace=False)]
    dist, _ = cKDTree(block).query(sample, k=2)
    spacing = float(dist[:, 1].mean())
    return spacing if spacing > 0 else float(np.subtract(hi, lo).max() / max(count, 1) or 1.0)


def _halo_fraction(points: float, halo: float, density: float) -> float:
    """Halo rows per core row of a square 2-D tile of ``points`` at ``density`` per unit area."""
    side = math.sqrt(max(points, 1.0) / density)
    return ((side + 2 * halo) / side) ** 2 - 1


def _core_points(rows: float, halo: float, density: float) -> float:
    """The core size whose core + halo rows are ``rows`` (fixed-point iteration)."""
    core = rows
    for _ in range(30):
        core = rows / (1 + _halo_fraction(core, halo, density))
    return core


def _configs(cores: int, workers: int | None, threads: int | None) -> list[tuple[int, int]]:
    """(processes, threads) candidates, most concurrent first, fewer processes on ties."""
    out = []
    for w in ([workers] if workers else range(1, cores + 1)):
        for t in ([threads] if threads else range(1, cores + 1)):
            if workers or threads or w * t <= cores:
                out.append((w, t))
    return sorted(out, key=lambda wt: (-wt[0] * wt[1], wt[0]))


def make_plan(sv: Survey, stages: list[Stage], options: Any, *, cores: int | None = None,
              cluster: ClusterShape | None = None) -> Plan:
    """Plan a run of ``stages`` over the surveyed inputs under ``options.memory``.

    The counting pass fills a fine histogram (a ``HIST_CELLS`` cubic grid, or with
    ``tile_points`` that target refined 4 times) and measures the spacing on a centre sample
    (independent of how the data is cut in files), which sets the halo. The tiling (a
    regular grid or adaptive boxes; with ``tile_points``, a regular grid) and the (workers,
    threads) are then chosen together by :func:`pcstream.engine.tilesize.choose`: the least
    estimated makespan whose largest tile, halo rows included, fits a task's memory.

    cluster: the shape of a remote cluster: its processes are not ours to size, but each
    task must fit its worker's limit (the part of it ``cluster.fill`` says) as well as the budget (a warning when the workers' limits add up to more than the budget).
    Reads the inputs once to count points per fine grid cell. Raises :class:`InputError`
    when the budget cannot hold one minimal tile.
    """
    cores = cores or os.cpu_count() or 1
    h0 = sv.headers[0]
    budget = options.memory_bytes
    physical = _physical_memory()
    if cluster is None and physical and budget > physical:
        log.warning("memory: the budget %s is more than this machine's %.1f GiB of memory: the run plans as if it "
                    "had it and may be killed by the system before it stops itself; give at most --memory %dMiB",
                    options.memory, physical / 2**30, physical // MIB)
    halo = float(sum(stage.halo(sv.spacing) for stage in stages))  # a first guess, for sizing tiles
    area = max(float(np.prod(np.subtract(sv.hi, sv.lo)[:2])), sv.spacing**2)
    density = max(sv.count, 1) / area
    imports = sum(IMPORT_MIB.get(m, 0) for m in {m for s in stages for m in s.imports}) * MIB
    costs = tuple((TASK_ROWS * sv.row_bytes + s.bytes_per_point, s.thread_bytes) for s in stages) or (
        (float(TASK_ROWS * sv.row_bytes), 0.0),)
    sync = options.scheduler == "sync"
    worker_fixed = WORKER_MIB * MIB + imports
    client_fixed = CLIENT_MIB * MIB
    chunk_cost = CHUNK_ROWS * sv.row_bytes * (1 + _halo_fraction(MIN_TILE_POINTS, halo, density)) + READ_OVERHEAD_BYTES
    free = budget * SAFETY - client_fixed
    chunk_points = int(min(options.chunk_points, max(sv.count, 1), max(free * 0.2 / chunk_cost, 1)))
    client_work = max(int(chunk_points * chunk_cost), SORT_BYTES)
    # (worker processes, threads each); 0 processes: the tasks run in this process, one at a time.
    # The tiling is chosen for this machine's default configs whatever runs the tasks (sync,
    # a LocalCluster of --workers and --threads, a remote cluster), so that every scheduler
    # writes the same bytes; the config that runs them must then fit its largest task (else
    # the tiles are re-chosen).
    worker_limit, fill = (cluster.memory_limit, cluster.fill) if cluster else (0, SAFETY)
    default_configs = _configs(cores, None, None)
    if cuda_devices(stages, options.stage_options):
        # one process holds the GPU, its tasks taking turns on it (not a model per worker process)
        default_configs = [(w, t) for w, t in default_configs if w <= 1]
    default_configs.append((0, 1))  # saves a worker process's fixed cost: bigger tiles on a small budget
    local_configs = (default_configs if options.workers is None and options.threads is None
                     else _configs(cores, options.workers, options.threads))
    if cluster:
        configs = [(cluster.workers, cluster.threads)]
        if worker_limit and cluster.workers * worker_limit > budget:
            log.warning("memory: the cluster's %d workers may use %s MiB each, %s MiB in all, more than --memory %s: "
                        "tasks are sized to the budget, which the workers' own limits do not enforce", cluster.workers,
                        f"{worker_limit // MIB:,}", f"{cluster.workers * worker_limit // MIB:,}", options.memory)
    elif sync:
        configs = [(0, 1)]
    else:
        configs = local_configs
    # a task never holds more rows than the inputs have points (all identical points: no
    # extent, a fallback spacing, a halo that the area estimate blows up)
    min_rows = min(MIN_TILE_POINTS * (1 + _halo_fraction(MIN_TILE_POINTS, halo, density)), max(sv.count, 1))

    def task_threads(w: int, t: int) -> int:
        return compute_threads(w, t, cores)

    def fixed(w: int, remote: bool) -> float:
        """What the config's processes cost before any task: this process imports the stages'
        libraries when it runs the tasks; a remote cluster's workers are not ours."""
        return imports if w == 0 else 0 if remote else w * worker_fixed

    def fitting(candidates: list[tuple[int, int]], remote: bool) -> list[tuple[int, int, float]]:
        """(workers, threads, rows a task may hold) of the ``candidates`` that hold a minimal tile."""
        out = []
        for w, t in candidates:
            per_task = (free - client_work - fixed(w, remote)) / task_slots(w, t)
            if remote and worker_limit:  # a remote worker's own limit holds its tasks and its fixed cost
                per_task = min(per_task, (worker_limit * fill - worker_fixed) / t)
            rows_fit = min((per_task - per_thread * task_threads(w, t)) / per_row for per_row, per_thread in costs)
            if rows_fit >= min_rows:
                out.append((w, t, rows_fit))
        return out

    fits = fitting(configs, remote=bool(cluster))
    if not fits:
        need = min(client_fixed + client_work + fixed(w, bool(cluster))
                   + task_slots(w, t) * _task_bytes(costs, min_rows, task_threads(w, t)) for w, t in configs) / SAFETY
        if worker_limit:
            raise InputError(f"scheduler: the cluster's workers (memory limit {worker_limit / MIB:,.0f} MiB, "
                             f"{configs[0][1]} thread(s) each) are too small for one minimal tile of "
                             f"{MIN_TILE_POINTS:,} points (+ halo) with stages {', '.join(s.name for s in stages)} "
                             "under --memory " + str(options.memory) + "; give the workers more memory or fewer threads")
        raise InputError(f"memory: {options.memory} is too small for one minimal tile of {MIN_TILE_POINTS:,} "
                         f"points (+ halo) with stages {', '.join(s.name for s in stages)}; "
                         f"needs at least {math.ceil(need / MIB):,} MiB")
    canonical = fits if configs is default_configs else (fitting(default_configs, remote=False) or fits)
    if options.tile_points is not None:
        workers, threads, rows_max = fits[0]
        core_max = _core_points(rows_max, halo, density)
        if options.tile_points > core_max:
            raise InputError(f"tile_points: {options.tile_points:,} points per tile do not fit --memory "
                             f"{options.memory} (at most {int(core_max):,} here)")
        fine = grid_for(np.asarray(sv.lo), np.asarray(sv.hi), count=sv.count, tile_points=options.tile_points,
                        halo=0.0, scale=h0.scale, offset=h0.offset, refine=4)
    else:
        fine = cubic_grid(np.asarray(sv.lo), np.asarray(sv.hi), cells=HIST_CELLS, scale=h0.scale, offset=h0.offset)
    fine_counts, sample = _count(sv, fine, chunk_points)
    spacing = sample.spacing() or sv.spacing
    sensor = resolve_sensor(options.sensor_origin, sv.paths, sv.headers)
    reach = range_reach(sensor, sample.points, sv.lo, sv.hi)
    halo = float(sum(stage.halo(spacing * reach) for stage in stages))
    widths = halo_widths(halo, h0.scale)
    if options.tile_points is not None:
        chosen = _coarsest_fitting(fine, fine_counts, widths, canonical[0][2])  # as a local run would
        if chosen.rows.max(initial=0) > rows_max:  # this scheduler's tasks hold less than a local run's
            chosen = _coarsest_fitting(fine, fine_counts, widths, rows_max)
    else:
        tilings = candidates(fine, fine_counts, widths) + box_candidates(
            fine, fine_counts, widths, sorted({rows for _, _, rows in canonical}),
            least=sv.count / (BOX_WAVES * max(task_slots(w, t) for w, t, _ in canonical)))
        chosen, workers, threads, rows_max = choose(tilings, canonical, cores)
        if canonical is not fits:  # run on this scheduler's config, if it holds the largest tile
            runs = [f for f in fits if chosen.rows.max(initial=0) <= f[2]]
            if runs:
                workers, threads, rows_max = choose([chosen], runs, cores)[1:]
            else:
                log.info("tiles: this scheduler's tasks hold fewer rows than a local run's; tiles re-chosen to fit, "
                         "so the output may differ from a local run's")
                chosen, workers, threads, rows_max = choose(tilings, fits, cores)
    grid, counts, rows = chosen
    tasks = _tasks(counts, rows, rows_max)
    out_rows = int(rows.max(initial=0))
    client_work = max(client_work, SORT_BYTES, out_rows * STITCH_ROWS * sv.row_bytes)
    largest_task = _task_bytes(costs, out_rows, task_threads(workers, threads))
    in_process = workers == 0
    # one planned worker process of a local run: its threads are this process's (the memory
    # model keeps the worker's own fixed cost, as a margin; the tiles are those of the plan)
    threaded = workers == 1 and not cluster and not sync and options.workers is None
    # in-process tasks run in the client too (freed memory is not always returned: add, not max)
    client_bytes = int(client_fixed + client_work + (imports + largest_task if in_process else 0))
    # in-process, the watchdog stops the run past the whole budget (see schedule.Executor)
    memory_limit = (_memory_limit(budget, 0, 1) if in_process or threaded
                    else _memory_limit(budget, client_bytes, workers))
    memory_limit = worker_limit or memory_limit  # a remote cluster's workers keep their own
    return Plan(sv, grid, counts, rows, tasks, spacing, halo,
                workers, threads, task_threads(workers, threads), chunk_points, costs, worker_fixed,
                client_bytes, memory_limit, budget,
                sum(s.global_stat.carry_bytes for s in stages if s.global_stat is not None), sensor, reach, threaded)


def _physical_memory() -> int:
    """This machine's memory in bytes (0 when the system does not say)."""
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError):
        return 0


def _task_bytes(costs: tuple[tuple[float, float], ...], rows: float, task_threads: int) -> float:
    """Peak of one task of ``rows`` rows on ``task_threads`` compute threads: the largest of
    its stages' (bytes per row, bytes per thread) ``costs``."""
    return max(per_row * rows + per_thread * task_threads for per_row, per_thread in costs)


def _memory_limit(budget: int, client_bytes: int, workers: int) -> int:
    """Each worker's ``memory_limit``: the nanny kills it only past its share of the whole
    budget (the plan keeps the estimate under SAFETY of it, so the difference is the margin
    for a task whose memory the model underestimates)."""
    return int((budget - client_bytes) / workers / TERMINATE_FRACTION)


def _count(sv: Survey, fine: TileGrid, chunk_points: int) -> tuple[np.ndarray, "_CentreSample"]:
    """Owned points per cell of ``fine`` and the centre sample that measures the dataset's
    spacing, from one pass over the inputs."""
    counts = np.zeros(fine.count, np.int64)
    sample = _CentreSample(sv)
    for path in sv.paths:
        with sv.open(path) as reader:
            for xyz in prefetched(reader.coordinates(chunk_points)):
                check_finite(path, xyz)  # formats whose header gave the bounds are first read here
                counts += tile_counts(fine, fine.owner(xyz))
                sample.add(xyz)
    return counts, sample


def _coarsest_fitting(fine: TileGrid, counts: np.ndarray, widths: tuple[float, float, float],
                      rows_max: float) -> Candidate:
    """The coarsest of ``fine`` coarsened 4, 2 or 1 times whose largest tile fits ``rows_max``;
    when none does, the one whose largest tile is smallest (finer tiles only add halo)."""
    prefix = prefix_sums(fine, counts)
    options = [candidate(fine, prefix, (f, f, f if fine.dims == 3 else 1), widths) for f in (4, 2, 1)]
    fitting = [c for c in options if c.rows.max(initial=0) <= rows_max]
    return fitting[0] if fitting else min(options, key=lambda c: int(c.rows.max(initial=0)))


class _CentreSample:
    """The points in a box at the centre of the bounds holding about SPACING_BLOCK points.

    Which points fall in the box does not depend on how the dataset is cut into files or
    ordered, so neither does the spacing measured on them.
    """

    def __init__(self, sv: Survey) -> None:
        lo, hi = np.asarray(sv.lo), np.asarray(sv.hi)
        self.centre = (lo + hi) / 2
        area = max(float(np.prod(hi[:2] - lo[:2])), 1e-300)
        self.half = 0.5 * math.sqrt(area * min(1.0, SPACING_BLOCK / max(sv.count, 1)))
        self.points = np.empty((0, 3))

    def _inside(self, xyz: np.ndarray, half: float) -> np.ndarray:
        return (np.abs(xyz[:, 0] - self.centre[0]) <= half) & (np.abs(xyz[:, 1] - self.centre[1]) <= half)

    def add(self, xyz: np.ndarray) -> None:
        self.points = np.concatenate([self.points, xyz[self._inside(xyz, self.half)]])
        while len(self.points) > 4 * SPACING_BLOCK:  # a dense centre: shrink the box
            self.half /= 2
            self.points = self.points[self._inside(self.points, self.half)]

    def spacing(self) -> float | None:
        """Mean distance to the nearest other point of a seeded sample of the box's inner half."""
        pts = self.points[np.lexsort(self.points.T[::-1])]
        queries = pts[self._inside(pts, self.half / 2)]
        if len(pts) < 2 or len(queries) == 0:
            return None
        queries = queries[np.random.default_rng(0).permutation(len(queries))[:SPACING_SAMPLE]]
        dist, _ = cKDTree(pts).query(queries, k=2)
        spacing = float(dist[:, 1].mean())
        return spacing if spacing > 0 else None


def _tasks(counts: np.ndarray, rows: np.ndarray, rows_max: float) -> tuple[TaskSpec, ...]:
    """One task per non-empty tile; a tile still too dense is split by index into parts."""
    out: list[TaskSpec] = []
    for tile in np.flatnonzero(counts):
        parts = max(1, math.ceil(rows[tile] / rows_max))
        out.extend(TaskSpec(int(tile), p, parts) for p in range(parts))
    return tuple(out)
