"""The out-of-core engine: ``run(src, dst)`` processes a scan of any size under a memory budget.

survey (headers, spacing) → plan (memory model, tile grid from a counting pass) → tile store
(one streaming pass) → per-tile tasks on Dask (the exact reference spacing and the global
statistics first, then the stages) → stitcher (+ scores file, explanations) → report. A rerun with the same tile store resumes: done tiles are skipped.
"""
from __future__ import annotations

import logging
import os
import time
import uuid
from collections.abc import Iterator, Sequence
from contextlib import contextmanager, nullcontext
from pathlib import Path
from typing import Any

import numpy as np

from pcstream.engine.options import RunOptions
from pcstream.engine.outputs import explain, write_scores
from pcstream.engine.plan import MIB, Plan, Survey, make_plan, survey
from pcstream.engine.report import build_report, summary, write_report
from pcstream.engine.resume import default_store, fingerprint, fingerprint_key, open_for_resume
from pcstream.engine.spacing import dataset_spacing
from pcstream.engine.schedule import (Executor, NoWorkers, check_devices, executor, remote_shape, task_resources,
                                      user_client)
from pcstream.engine.stitch import StitchCounts, stitch
from pcstream.engine.tasks import TaskConfig, partial_task, reset_peak, run_task, vm_hwm, vm_rss
from pcstream.engine.targets import check_targets
from pcstream.errors import InputError, ProcessingError, describe_os_error, is_disk_full
from pcstream.extras import require
from pcstream.files import Lock
from pcstream.io.base import WriteOptions
from pcstream.io.formats import format_of
from pcstream.io.points import CloudHeader
from pcstream.progress import progress_bar
from pcstream.stages import Stage, cuda_devices, get_stage
from pcstream.tiling.location import Location
from pcstream.tiling.store import (TileStore, count_started, create_store, is_store, is_tiled, las_packing,
                                   read_marker, remove_store, stored_bytes, write_points)

log = logging.getLogger("pcstream")

__all__ = ["run", "RunOptions", "Plan", "summary"]

LAS_LEGACY_MAX = 2**32 - 1
GENERATED_RATIO = 4  # output points per input point assumed for a generating stage (PU-Net x4)
# An exact count is met by generating more and thinning at the stitch: 2 % more (tiles' own
# counts round, seam duplicates drop out), and at least 64 a task.
TARGET_SURPLUS = 0.02
TARGET_SURPLUS_POINTS = 64


def _refuse_geographic(sv: Survey, stages: list[Stage], assume_metric: bool) -> None:
    """Stages with spatial neighbourhoods need metric coordinates, not degrees.

    Refused: coordinates within ±180 / ±90 whose CRS is geographic, or absent from a LAS/LAZ
    file (the format declares its CRS; georeferenced data without one is most likely in
    degrees). PCD, PLY and the text formats have no standard CRS field (pcstream's own CRS
    comment aside) and by convention hold a sensor's or a local frame's metres: without a
    CRS they go through. A geographic CRS over coordinates far outside that range
    (lone-star.laz: EPSG 4326 on UTM metres) is a mislabelled file and goes through; the LAS
    reader warns about it. ``assume_metric`` (the user's word that they are metres) skips the check.
    """
    spatial = [s.name for s in stages if s.halo(1.0) > 0]
    in_degrees = abs(sv.lo[0]) <= 180 and abs(sv.hi[0]) <= 180 and abs(sv.lo[1]) <= 90 and abs(sv.hi[1]) <= 90
    if not spatial or not in_degrees or assume_metric:
        return
    import pyproj

    header = sv.headers[0]
    wkt = header.crs_wkt
    if (wkt is None and header.format in ("las", "laz")) or (wkt is not None and pyproj.CRS.from_wkt(wkt).is_geographic):
        raise InputError(f"{sv.paths[0]}: coordinates look geographic (degrees), which stage(s) "
                         f"{', '.join(spatial)} cannot measure distances in; reproject to a projected CRS "
                         "(e.g. UTM) first, or pass --assume-metric if they are metres in a local frame")


def _check_request(sv: Survey, stages: list[Stage], opts: RunOptions, dst: Path) -> None:
    """Refuse, before any work, a request the inputs or the output format cannot meet."""
    _refuse_geographic(sv, stages, opts.assume_metric)
    names = ", ".join(s.name for s in stages)
    if opts.scores is not None and not any(s.scores for s in stages):
        raise InputError(f"scores: no stage of this run ({names}) gives per-point scores (tpdn and sor do)")
    if opts.explain is not None and not any(s.global_stat and s.global_stat.explain for s in stages):
        raise InputError(f"explain: no stage of this run ({names}) has fitted thresholds to explain (tpdn has)")
    dims = sv.dims
    needs = {"classify": "classification", "withhold": "withheld"}.get(opts.noise_action)
    if needs and needs not in dims:
        raise InputError(f"{sv.paths[0]}: noise_action={opts.noise_action!r} needs a {needs!r} attribute")
    if opts.classes is not None and "classification" not in dims:
        raise InputError(f"{sv.paths[0]}: classes given but the input has no 'classification' attribute")
    point_format = sv.headers[0].meta.get("point_format")
    if opts.high_noise and (point_format is None or int(getattr(point_format, "id", point_format)) < 6):
        raise InputError(f"{sv.paths[0]}: high_noise (class 18) needs LAS point format 6-10")
    if not opts.split_by_source:
        format_of(dst)
    elif len({Path(p).name for p in sv.paths}) < len(sv.paths):
        raise InputError(f"{dst}: split_by_source writes each input under its own name, but two inputs share a name")
    expected = sv.count * GENERATED_RATIO ** sum(s.generates for s in stages)
    version = opts.las_version or str(sv.headers[0].meta.get("version", "1.4"))
    if sv.headers[0].format in ("las", "laz") and expected > LAS_LEGACY_MAX and version < "1.4":
        raise InputError(f"{dst}: about {expected:,} output points exceed LAS {version}'s limit of "
                         f"{LAS_LEGACY_MAX:,}; use las_version='1.4' (--las-version 1.4)")


def _header_attrs(header: CloudHeader) -> dict[str, Any]:
    """The JSON-able part of ``header`` (the LAS header travels as its ``pcstream_las`` string)."""
    def plain(v: Any) -> Any:
        return np.asarray(v).tolist() if isinstance(v, (np.ndarray, tuple)) else v

    meta = {k: v for k, v in header.meta.items() if isinstance(v, (str, int, float, bool, list))}
    return {"format": header.format, "count": header.count, "dims": {k: str(np.dtype(v)) for k, v in header.dims.items()},
            "bounds": None if header.bounds is None else [plain(b) for b in header.bounds],
            "scale": plain(header.scale), "offset": plain(header.offset), "crs_wkt": header.crs_wkt, "meta": meta}


def _tile(store: Location, plan: Plan, fp: dict[str, Any], opts: RunOptions, dst: Path) -> None:
    sv = plan.survey
    packing = las_packing(sv.headers, sv.dims)
    create_store(store, grid=plan.grid, dims=sv.dims,
                 attrs={"fingerprint": fp, "sources": list(sv.paths), "spacing": plan.spacing,
                        "headers": [_header_attrs(h) for h in sv.headers]},
                 packing=packing)

    def sources() -> Any:  # each reader stays open while its chunks are consumed
        for number, path in enumerate(sv.paths):
            with sv.open(path) as reader:
                yield number, reader.chunks(plan.chunk_points, packed=packing is not None)

    # a local store holds its spill; a store at a URL spills beside the output
    spill = None if store.local else dst.parent / f".{dst.name}.spill-{uuid.uuid4().hex[:12]}"
    with progress_bar("tiling", sv.count, quiet=opts.quiet) as bar:
        owned = write_points(store, sources(), spill=spill, on_points=bar.advance)
    if (owned != plan.counts).any():
        raise ProcessingError(f"{sv.paths[0]}: tiling owned {int(owned.sum()):,} points, the counting pass "
                              f"{int(plan.counts.sum()):,}: did an input change during the run?")


class Phases:
    """Wall seconds of a run's phases, in order, and this process's peak RSS (VmHWM, bytes)
    at the end of each: which phase set the client's peak. A phase named twice adds up."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.client_peak: dict[str, int] = {}
        self._last = time.perf_counter()

    def done(self, name: str) -> None:
        now = time.perf_counter()
        self.seconds[name] = self.seconds.get(name, 0.0) + now - self._last
        self.client_peak[name], self._last = vm_hwm(), now


def _process(ex: Executor, cfg: TaskConfig, plan: Plan, key: str, opts: RunOptions,
             phases: Phases) -> tuple[list[dict], dict[str, float], int, TaskConfig]:
    """Global-statistic passes (threshold_scope 'global'; skipped when every task is done and
    nothing is to be explained) then the final pass over the tasks not yet done; task infos,
    each stage's task-seconds in its partial pass, the number resumed and the config with
    the merged statistics. Each pass is a phase of ``phases``."""
    stages = [get_stage(name) for name in cfg.stages]
    tasks = list(plan.tasks)
    keys = [f"{key}-{t.tile:06d}-{t.part:03d}" for t in tasks]
    pending = [t for t in tasks if not _done(cfg, t)]
    if any(stage.uses_spacing for stage in stages):
        cfg = dataset_spacing(_Tracked(ex, "spacing", plan, opts.quiet), cfg, tasks, key)
        phases.done("spacing")
    partial_seconds: dict[str, float] = {}
    for index, stage in enumerate(stages):
        if stage.global_stat is None or opts.threshold_scope == "tile" or not (pending or opts.explain):
            continue
        statistic = _Tracked(ex, f"{stage.name} statistic", plan, opts.quiet)
        partials = dict(statistic.map(partial_task, tasks, cfg, index, keys=[f"{k}-stat{index}" for k in keys]))
        merged = partials[tasks[0]][0]
        for task in tasks[1:]:
            merged = stage.global_stat.merge(merged, partials[task][0])
        partial_seconds[stage.name] = partial_seconds.get(stage.name, 0.0) + sum(s for _, s in partials.values())
        cfg = cfg.with_stat(index, merged)
        phases.done(f"{stage.name} statistic")
    resources = task_resources(ex.client, cuda_devices(stages, cfg.stage_options))
    infos = [info for _, info in _Tracked(ex, "tiles", plan, opts.quiet).map(run_task, tasks, cfg, keys=keys,
                                                                            resources=resources)]
    phases.done("tiles")
    return infos, partial_seconds, len(tasks) - len(pending), cfg


class _Tracked:
    """``ex`` whose ``map`` shows a bar of the points its tasks hold (core and halo rows, as
    planned), so that rates and times left compare work of tiles of any size."""

    def __init__(self, ex: Executor, label: str, plan: Plan, quiet: bool) -> None:
        self.ex, self.label, self.plan, self.quiet = ex, label, plan, quiet

    def map(self, fn: Any, items: Sequence[Any], *args: Any, keys: Sequence[str],
            resources: dict[str, float] | None = None) -> Iterator[tuple[Any, Any]]:
        def points(task: Any) -> float:
            return float(self.plan.rows[task.tile]) / task.parts

        with progress_bar(self.label, sum(points(t) for t in items), quiet=self.quiet) as bar:
            for item, result in self.ex.map(fn, items, *args, keys=keys, resources=resources):
                bar.advance(points(item))
                yield item, result


def _done(cfg: TaskConfig, task: Any) -> bool:
    return read_marker(cfg.store, task.tile, task.part) is not None


def run(src: str | os.PathLike[str] | Sequence[str | os.PathLike[str]], dst: str | os.PathLike[str], *,
        client: Any = None, options: RunOptions | None = None, **overrides: Any) -> dict[str, Any]:
    """Process ``src`` (one file or several forming one dataset) into ``dst``; the report.

    ``options`` (default :class:`RunOptions()`) with ``overrides`` applied by name.
    ``client``: a ``distributed.Client`` to run the tasks on (left open); by default, with
    scheduler 'local', the process's current default client when it has one, and this
    process (scheduler 'sync') when called inside a Dask task.
    """
    opts = (options or RunOptions()).with_overrides(**overrides)
    client, opts = user_client(client, opts, explicit="scheduler" in overrides)
    paths = [str(src)] if isinstance(src, (str, os.PathLike)) else [str(p) for p in src]
    if not paths:
        raise InputError("src: expected at least one input file")
    dst = Path(dst)
    stages = [get_stage(name) for name in opts.stages]
    for stage in stages:
        for module in stage.imports:
            require(module, f"the {stage.name} stage")
    # a local path made absolute: a worker of a user's cluster runs in a directory of its own
    store = Location(opts.tile_store or default_store(dst))
    check_targets(opts, dst, store, paths)
    if opts.dry_run:
        plan = _plan(paths, stages, opts, dst, store, client)[0]
        print(plan.describe())
        return {"dry_run": True, "plan": plan.describe(), "config": opts.as_dict()}
    # one run at a time on each (an object store has no lock: see docs/cluster.md)
    with Lock(dst, "output"), Lock(store.local, "tile store") if store.local else nullcontext():
        return _run(paths, stages, opts, dst, store, client)


def _plan(paths: list[str], stages: list[Stage], opts: RunOptions, dst: Path,
          store: Location, client: Any = None, phases: Phases | None = None) -> tuple[Plan, Survey]:
    phases = phases or Phases()
    remote = client is not None or opts.scheduler.startswith("tcp://")
    devices = cuda_devices(stages, opts.stage_options)
    cluster = remote_shape(opts.scheduler, store, client, devices) if remote else None
    if not remote:
        check_devices(devices)
    sv = survey(paths, drop_invalid=opts.drop_invalid)
    _check_request(sv, stages, opts, dst)
    phases.done("survey")
    plan = make_plan(sv, stages, opts, cluster=cluster)
    phases.done("planning")
    return plan, sv


def _run(paths: list[str], stages: list[Stage], opts: RunOptions, dst: Path, store: Location,
         client: Any = None) -> dict[str, Any]:
    reset_peak()  # the report's client peak is this run's, not the caller's history
    held_before = vm_rss()  # a caller's own memory, which in-process tasks' limit leaves aside
    phases = Phases()
    plan, sv = _plan(paths, stages, opts, dst, store, client, phases)
    stage_options, target, whole = _exact_count(opts, plan)
    if plan.advice:
        log.warning("%s", plan.advice)
    fp = {**fingerprint(paths, opts), "grid": plan.grid.as_dict()}
    resuming = open_for_resume(store, fp, restart=opts.restart)
    with _store_lifetime(store, plan, opts, dst):
        if not resuming:
            _tile(store, plan, fp, opts, dst)
        phases.done("tiling")
        cfg = TaskConfig(str(store), opts.stages, stage_options, plan.spacing,
                         plan.task_threads, opts.noise_action, opts.high_noise, opts.classes,
                         scores=opts.scores is not None, sensor=plan.sensor, ratio_of_input=whole,
                         run=uuid.uuid4().hex[:12])
        # a plan with no worker processes runs its tasks here (a small budget's best use; see
        # make_plan), and a plan of one worker process on threads of this one
        scheduler = "sync" if plan.workers == 0 else "threads" if plan.threaded else opts.scheduler
        with executor(scheduler, workers=plan.workers, threads=plan.threads,
                      memory_limit=plan.memory_limit, retries=opts.retries, store=store, client=client,
                      worker_timeout=opts.worker_timeout, held_before=held_before) as ex:
            if ex.client is not None:
                phases.done("cluster start")
            infos, partial_seconds, resumed, cfg = _process(ex, cfg, plan, f"pcstream-{fingerprint_key(fp)}", opts,
                                                            phases)
            peaks, workers_lost, on_cluster = ex.peaks(), ex.workers_lost(), ex.client is not None
        if on_cluster:
            phases.done("cluster stop")
        generated_total = target - _kept_inputs(infos) if whole and target is not None else target
        counts = _stitch(store, plan, infos, dst, opts, generated_total)
        phases.done("stitching")
        side = _side_outputs(store, plan, cfg, opts)
        if side:
            phases.done("side outputs")
        peaks.update(Executor().peaks())  # the client's peak again, now that stitching is done
        ran = sum(not info.get("skipped") for info in infos)  # tasks this run did (not resumed)
        retries = count_started(store, cfg.run) - ran  # attempts past one: retried, or lost with a worker
        report = build_report(inputs=paths, outputs=counts.written, input_count=int(plan.counts.sum()),
                              dropped_invalid=sv.dropped_invalid, infos=infos, partial_seconds=partial_seconds,
                              peaks=peaks, plan_text=plan.describe(), spacing=cfg.spacing, halo=plan.halo,
                              tasks=len(plan.tasks), resumed=resumed, retries=retries, workers_lost=workers_lost,
                              deduplicated=counts.deduplicated, surplus=counts.surplus,
                              seconds=phases.seconds, client_peak_by_phase=phases.client_peak,
                              config=opts.as_dict(), sensor=plan.sensor, angular_spacing=cfg.angular_spacing)
        report.update(side)
        _warn_unjudged(report, opts, dst)
        if opts.report:
            write_report(opts.report, report)
    return report


@contextmanager
def _store_lifetime(store: Location, plan: Plan, opts: RunOptions, dst: Path) -> Iterator[None]:
    """The tile store outlives the block only where a rerun can use it: after an interrupt
    once tiled (the rerun resumes), or with ``keep_tiles``. A failure removes it too (a full
    disk becomes a :class:`ProcessingError` saying what the store needed)."""
    try:
        yield
    except (KeyboardInterrupt, NoWorkers) as stopped:
        if is_store(store) and is_tiled(store):
            how = "interrupted" if isinstance(stopped, KeyboardInterrupt) else "stopped"
            remove = f"rm -r '{store}'" if store.local else f"delete everything under {store}"
            log.warning("%s: the tile store %s (%s MiB) is kept: rerun the same command to resume, or remove it "
                        "with %s (or rerun with --restart)", how, store, f"{stored_bytes(store) / MIB:,.0f}", remove)
        elif is_store(store):
            _remove(store)
        raise
    except BaseException as error:
        disk = store.local.parent if store.local else dst.parent  # where the store, or the spill, was written
        full = is_disk_full(error, disk)
        if is_store(store) and not opts.keep_tiles:
            _remove(store)
        if full:
            raise ProcessingError(f"{store}: disk full while the run wrote its tile store, results or output "
                                  f"({describe_os_error(error, disk)}); the run needs up to "
                                  f"{plan.est_disk / MIB:,.0f} MiB of temporary disk beside its output: free space, "
                                  "or put the tile store on a larger disk with --tile-store"
                                  + ("" if opts.keep_tiles else "; the tile store was removed")) from None
        raise
    if not opts.keep_tiles:
        _remove(store)


def _remove(store: Location) -> None:
    kept = remove_store(store)
    if kept:
        log.warning("%s: files that are not the tile store's were left there: %s", store, ", ".join(kept))


def _warn_unjudged(report: dict[str, Any], opts: RunOptions, dst: Path) -> None:
    """Warnings for a run whose classes selected no point, or whose output holds none."""
    first = next(iter(report["stages"].values()), None)
    if opts.classes is not None and report["input_points"] and first is not None and not first["input"]:
        log.warning("none of the %s input points is in classes %s (or every one is noise or withheld already): "
                    "no stage judged any point; all passed through", f"{report['input_points']:,}",
                    ",".join(map(str, opts.classes)))
    if report["input_points"] and not report["output_points"]:  # a valid, empty file: say so loudly
        removed = ", ".join(f"{name} {int(t['removed']):,}" for name, t in report["stages"].items() if t["removed"])
        log.warning("every one of the %s input points was judged noise (%s): %s holds no points",
                    f"{report['input_points']:,}", removed, dst)


def _side_outputs(store: Location, plan: Plan, cfg: TaskConfig, opts: RunOptions) -> dict[str, Any]:
    """The scores file and the explanations, when asked for; their paths for the report."""
    out: dict[str, Any] = {}
    if opts.scores:
        rows = write_scores(TileStore.open(store), plan.tasks, opts.scores)
        out["scores"] = {"path": opts.scores, "rows": rows}
    if opts.explain:
        out["explain"] = [str(p) for p in explain(opts.explain, cfg.stages, cfg.stats, cfg.stage_options)]
    return out


def _exact_count(opts: RunOptions, plan: Plan) -> tuple[dict[str, dict[str, Any]], int | None, bool]:
    """The stages' options for the tasks, the output count asked for (None: any), and
    whether it counts the whole output (True) or the generated points alone (False).

    ``punet.target_count`` N becomes a ratio that generates TARGET_SURPLUS more than the
    N − n missing points (n inputs; at least TARGET_SURPLUS_POINTS more a task) for the
    stitcher to thin back to exactly N (seam duplicates come out of the surplus). After
    stages that remove points, the ratio is of each task's own input (the tasks scale it by
    what the earlier stages kept, see :class:`TaskConfig`), and the stitcher writes N less
    the input points kept."""
    options = {k: dict(v) for k, v in opts.stage_options.items()}
    punet = options.get("punet", {})
    if "target_count" not in punet:
        return options, None, False
    target, inputs = punet.pop("target_count"), int(plan.counts.sum())
    if opts.stages[-1] != "punet":
        raise InputError(f"punet.target_count: punet must be the last stage to meet an exact count, not "
                         f"{', '.join(opts.stages)}")
    if target < inputs:  # its type, and ratio not given with it: checked with the options (punet's check)
        raise InputError(f"punet.target_count: expected at least the {inputs:,} input points, got {target:,}")
    missing = target - inputs
    surplus = max(missing * TARGET_SURPLUS, TARGET_SURPLUS_POINTS * len(plan.tasks)) if missing else 0
    punet["ratio"] = 1.0 + (missing + surplus) / max(inputs, 1)
    whole = len(opts.stages) > 1
    return options, target if whole else missing, whole


def _kept_inputs(infos: list[dict[str, Any]]) -> int:
    """Input points the tasks kept: their points less those the stages generated."""
    return sum(info["points"] - sum(int(s["generated"]) for s in info["stages"]) for info in infos)


def _stitch(store: Location, plan: Plan, infos: list[dict[str, Any]], dst: Path, opts: RunOptions,
            generated_total: int | None) -> StitchCounts:
    """Stream the tasks' results into the output; seam tolerance from the output spacing."""
    out_count = sum(info["points"] for info in infos)
    tolerance = opts.dedup_tolerance * plan.spacing * (plan.survey.count / max(out_count, 1)) ** 0.5
    with progress_bar("stitching", len(plan.tasks), quiet=opts.quiet, unit="tiles") as bar:
        return stitch(TileStore.open(store), plan.tasks, dst, plan.survey.headers, sources=plan.survey.paths,
                      split_by_source=opts.split_by_source, options=WriteOptions(las_version=opts.las_version),
                      tolerance=tolerance, generated_total=generated_total, on_task=lambda n: bar.advance(1))
