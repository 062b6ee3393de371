"""The ``pcstream`` command: argument parsing, configuration and exit codes only.

Every command takes ``-o/--output``, ``-q``, ``-v``, ``--log-file``, ``--config FILE``
(TOML: top-level keys for every command, a ``[command]`` table for one, ``[run]`` also for
``denoise`` and ``upsample``; command-line options override it) and ``--print-config``.
Exit codes: 0 success, 2 bad input or usage, 1 a failure while processing, 128 + the signal
when stopped by one (130 SIGINT / Ctrl-C, 143 SIGTERM, 129 SIGHUP), 141 when the reader of
its standard output went away (``pcstream info x.las | head -3``).
"""
from __future__ import annotations

import _thread
import argparse
import functools
import json
import logging
import math
import os
import signal
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal, get_args

from pcstream import __version__
from pcstream.cli_engine import add_engine_options, run_options_from
from pcstream.errors import InputError, Interrupted, PcstreamError, describe_os_error
from pcstream.files import in_uninterruptible

__all__ = ["main"]

log = logging.getLogger("pcstream")
# ``denoise --method``: the stages each runs
DENOISERS: dict[str, tuple[str, ...]] = {"tpdn+smooth": ("tpdn", "smooth"), "tpdn": ("tpdn",), "smooth": ("smooth",),
                                         "sor": ("sor",), "radius": ("radius",)}

Handler = Callable[[dict[str, Any]], int]


class _Parser(argparse.ArgumentParser):
    """An ArgumentParser whose options are recorded with their defaults, for config merging."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs["argument_default"] = argparse.SUPPRESS
        super().__init__(*args, **kwargs)
        self.option_defaults: dict[str, Any] = {}

    def option(self, *flags: str, default: Any = None, **kwargs: Any) -> None:
        action = self.add_argument(*flags, **kwargs)
        self.option_defaults[action.dest] = default


def _common(parser: _Parser, *, output: bool = True) -> None:
    if output:
        parser.option("-o", "--output", help="output file (or directory for batch conversion)")
    parser.option("-q", "--quiet", action="store_true", default=False, help="no progress bars, warnings only")
    parser.option("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    parser.option("--log-file", help="also write the log to this file")
    parser.add_argument("--config", help="TOML file of options (command-line options override it)")
    parser.add_argument("--print-config", action="store_true", help="print the merged options and exit")


def _write_options(parser: _Parser) -> None:
    parser.option("--chunk-size", type=int, default=1_000_000, help="points per chunk (default 1 000 000)")
    parser.option("--float32", action="store_true", default=False,
                  help="store x/y/z as float32 (refused when it loses source precision, unless --offset auto)")
    parser.option("--offset", choices=["none", "auto"], default="none",
                  help="'auto' subtracts a recorded origin before storing float coordinates")
    parser.option("--drop-invalid", action="store_true", default=False,
                  help="drop NaN/inf points where the format cannot hold them (LAS) instead of refusing")
    parser.option("--las-version", choices=["1.2", "1.3", "1.4"], help="upgrade LAS output to this version")


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, _Parser]]:
    top = argparse.ArgumentParser(
        prog="pcstream", description="Clean, dense point clouds from large, noisy scans (LAS/LAZ, PLY, PCD, ...), "
                                     "out of core: TPDn denoising, smoothing and PU-Net upsampling.",
        epilog="'pcstream COMMAND --help' for a command's options. Exit codes: 0 success, 2 bad input or usage, "
               "1 a failure while processing, 130 interrupted.")
    top.add_argument("--version", action="version", version=f"pcstream {__version__}")
    sub = top.add_subparsers(dest="command", required=True, parser_class=_Parser)
    parsers: dict[str, _Parser] = {}

    info = sub.add_parser("info", help="describe point-cloud files from their headers")
    info.add_argument("files", nargs="+", help="files to describe")
    info.option("--json", action="store_true", default=False, help="one JSON object per file (a list)")
    _common(info, output=False)
    parsers["info"] = info

    convert = sub.add_parser("convert", help="convert files between formats, streamed",
                             description="convert IN OUT (or IN -o OUT) converts one file, its format chosen by "
                                         "OUT's extension; convert IN... --format laz -o DIR converts many.")
    convert.add_argument("inputs", nargs="+", metavar="IN [OUT]",
                         help="input file(s), globs or directories; without -o, the last is the output "
                              "(which must not exist yet)")
    convert.option("--format", help="output format for batch conversion into a directory (e.g. laz)")
    convert.option("--memory", default="2GiB", help="memory budget for a batch (default 2GiB)")
    convert.option("--overwrite", action="store_true", default=False, help="redo outputs already done")
    _write_options(convert)
    _common(convert)
    parsers["convert"] = convert

    run = sub.add_parser("run", help="denoise, smooth and upsample a scan out of core (default stages tpdn,smooth,punet)")
    run.add_argument("inputs", nargs="+", help="input file(s), globs or directories: one dataset")
    run.option("--target-count", type=int, default=None,
               help="exactly this many output points (kept inputs and generated ones; punet last)")
    add_engine_options(run)
    _common(run)
    parsers["run"] = run

    denoise = sub.add_parser("denoise", help="'run' without upsampling (TPDn, then smoothing, by default)")
    denoise.add_argument("inputs", nargs="+", help="input file(s), globs or directories: one dataset")
    denoise.option("--method", choices=list(DENOISERS), default="tpdn+smooth",
                   help="denoiser: TPDn's removal then smoothing onto the surface (default), one of them alone, "
                        "or an outlier filter")
    add_engine_options(denoise, fixed=frozenset({"stages"}))
    _common(denoise)
    parsers["denoise"] = denoise

    upsample = sub.add_parser("upsample", help="'run' with the PU-Net upsampling stage")
    upsample.add_argument("inputs", nargs="+", help="input file(s), globs or directories: one dataset")
    amount = upsample.add_mutually_exclusive_group()
    amount.add_argument("--ratio", type=float, help="output points per input point, any real >= 1 (default 4)")
    amount.add_argument("--target-count", type=int, help="exactly this many output points")
    upsample.option_defaults |= {"ratio": None, "target_count": None}
    upsample.option("--weights", help="model weights (default: the shipped PU-Net x4 checkpoint)")
    upsample.option("--device", choices=["auto", "cpu", "cuda"], default=None, help="where the model runs (default cpu)")
    add_engine_options(upsample, fixed=frozenset({"stages"}))
    _common(upsample)
    parsers["upsample"] = upsample

    evaluate = sub.add_parser("eval", help="score a point cloud against ground-truth points and/or a mesh")
    evaluate.add_argument("prediction", help="the predicted cloud (any readable format)")
    evaluate.option("--gt-mesh", help="ground-truth mesh (PLY/OFF/OBJ/STL) for point-to-face distances")
    evaluate.option("--gt-points", help="ground-truth points (any readable format) for CD/HD/EMD")
    evaluate.option("--json", action="store_true", default=False, help="print one JSON object")
    evaluate.option("--resample", type=int, help="reduce the prediction to N points by FPS first")
    evaluate.option("--per-point", help="write the prediction with each point's distance to the ground truth")
    evaluate.option("--drop-invalid", action="store_true", default=False,
                    help="leave out points with NaN/inf coordinates (an organised scan's empty pixels) instead of refusing")
    _common(evaluate, output=False)
    parsers["eval"] = evaluate

    mesh = sub.add_parser("mesh", help="a triangle mesh from a point cloud (Poisson reconstruction, in memory)")
    mesh.add_argument("input", help="the point cloud (any readable format)")
    mesh.option("--depth", type=int, default=9, help="Poisson octree depth, 4-12 (default 9)")
    mesh.option("--trim", type=float, default=0.02,
                help="fraction of lowest-density vertices removed, in [0, 1) (default 0.02)")
    mesh.option("--drop-invalid", action="store_true", default=False,
                help="leave out points with NaN/inf coordinates instead of refusing")
    _common(mesh)
    parsers["mesh"] = mesh

    stages = sub.add_parser("stages", help="list the stages 'run' can chain, with their options, units and defaults")
    stages.option("--json", action="store_true", default=False, help="print one JSON object")
    _common(stages, output=False)
    parsers["stages"] = stages

    train = sub.add_parser("train", help="train the PU-Net upsampler (resumable; see configs/train_punet.toml)")
    train.add_argument("--config", required=True, help="training configuration (TOML)")
    train.option("--export", action="store_true", default=False,
                 help="export the latest checkpoint as package weights and exit")
    train.option("-q", "--quiet", action="store_true", default=False, help="warnings only")
    train.option("-v", "--verbose", action="count", default=0, help="more log output")
    train.option("--log-file", help="also write the log to this file")
    parsers["train"] = train

    worker = sub.add_parser("worker", help="start a Dask worker with pcstream's settings (dask worker, tuned)",
                            description="Start 'dask worker SCHEDULER [OPTIONS]' in this environment with the "
                                        "settings of pcstream's own LocalCluster workers: no spilling or pausing "
                                        "(the tasks keep their data in the tile store), no statistical profiler, one "
                                        "malloc arena. Variables already set in the environment win.")
    worker.add_argument("scheduler", help="the scheduler's address, tcp://HOST:PORT")
    worker.add_argument("dask_options", nargs=argparse.REMAINDER,
                        help="options passed on to dask worker (--nthreads, --memory-limit, --resources GPU=1, ...)")
    worker.option("-q", "--quiet", action="store_true", default=False, help="no line before the worker starts")
    worker.option("-v", "--verbose", action="count", default=0, help=argparse.SUPPRESS)
    parsers["worker"] = worker
    return top, parsers


_RUN_LIKE = ("denoise", "upsample")  # 'run' with fixed stages: they read a [run] table too


def _load_config(path: str | None, command: str, parsers: dict[str, Any]) -> dict[str, Any]:
    """The options a TOML file gives ``command``: its top-level keys, then (``denoise``,
    ``upsample``) the ``[run]`` table's keys the command takes, then its own table's. A table
    that names no command, or a key or value the command's schema (:func:`_schema`) refuses,
    is an :class:`InputError` naming the file, the table and the key."""
    if path is None:
        return {}
    try:
        data = tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise InputError(f"{path}: no such config file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, not a config file") from None
    except PermissionError:
        raise InputError(f"{path}: cannot read the config file (permission denied)") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise InputError(f"{path}: not valid TOML: {error}") from None
    tables = sorted(k for k, v in data.items() if isinstance(v, dict) and k not in parsers)
    if tables:
        raise InputError(f"{path}: unknown table(s) {', '.join(f'[{t}]' for t in tables)}; a table names a command: "
                         f"{', '.join(parsers)}")
    known = parsers[command].option_defaults

    def keys(table: dict[str, Any]) -> dict[str, Any]:
        return {k.replace("-", "_"): v for k, v in table.items()}

    run_table = keys(data.get("run", {})) if command in _RUN_LIKE else {}
    run_table = {k: v for k, v in run_table.items() if k in known or k not in parsers["run"].option_defaults}
    layers = [("top level", keys({k: v for k, v in data.items() if not isinstance(v, dict)})),
              *([("[run]", run_table)] if command in _RUN_LIKE else []), (f"[{command}]", keys(data.get(command, {})))]
    schema = _schema(command, parsers[command])
    merged: dict[str, Any] = {}
    for where, table in layers:
        _validate(path, where, table, schema, command)
        merged |= table
    return merged


# engine options whose validity depends on another option (checked once all are merged)
_RELATED = {"stage_options", "explain"}


def _validate(path: str, where: str, table: dict[str, Any], schema: type[Any], command: str) -> None:
    """:class:`InputError` ``"FILE: TABLE: KEY: what is wrong"`` for the first key of ``table``
    whose type ``schema`` refuses, or whose value the engine's options refuse."""
    import msgspec

    from pcstream.engine.options import RunOptions, option_types, schema_message

    try:
        msgspec.convert(table, schema, strict=True)
    except msgspec.ValidationError as error:
        text = str(error)
        if text.startswith("Object contains unknown field"):
            key = text.split("`")[1]
            raise InputError(f"{path}: {where}: {key}: not an option of '{command}'") from None
        key = text.split(" - at `$.", 1)[1].split("`")[0].split("[")[0].split(".")[0] if " - at `$." in text else "?"
        message = schema_message(error)
        if text.startswith("Invalid enum value"):
            hint = next(f.type for f in msgspec.structs.fields(schema) if f.name == key)
            choices = [c for arg in get_args(hint) for c in get_args(arg)]
            message = f"expected one of {', '.join(map(str, choices))}"
        raise InputError(f"{path}: {where}: {key}: {message}, given {table.get(key)!r}") from None
    for key, value in table.items():
        if key in option_types() and key not in _RELATED:
            try:
                RunOptions(**{key: value})
            except InputError as error:
                raise InputError(f"{path}: {where}: {error}") from None


@functools.cache
def _schema(command: str, parser: "_Parser") -> type[Any]:
    """The msgspec schema of a ``[command]`` TOML table: every option the command takes, typed
    as the engine declares it (:class:`~pcstream.engine.options.RunOptions`) or as its flag
    parses (flags true/false, counts and ``type=int`` whole numbers, ``choices`` one of them);
    an unknown key is refused."""
    import msgspec

    from pcstream.engine.options import is_list_hint, option_types

    engine = option_types()
    fields: list[tuple[str, Any, Any]] = []
    for action in parser._actions:
        if action.dest not in parser.option_defaults:
            continue
        hint: Any
        if action.dest in engine:
            hint = engine[action.dest]
            hint = hint | str if is_list_hint(hint) else hint  # "2,6" as well as [2, 6]
        elif action.dest == "sensor_origin":
            hint = str | list[float]
        elif isinstance(action, argparse._StoreTrueAction):
            hint = bool
        elif isinstance(action, argparse._CountAction) or action.type is int:
            hint = int
        elif action.type is float:
            hint = float
        elif action.choices is not None:
            hint = Literal[tuple(action.choices)]
        else:
            hint = str
        fields.append((action.dest, hint | msgspec.UnsetType, msgspec.UNSET))
    return msgspec.defstruct(f"{command}_options", fields, kw_only=True, forbid_unknown_fields=True)


def _inputs_of(config: dict[str, Any]) -> list[Path]:
    """Every file the command reads (its inputs, ground truth, config)."""
    named: list[Any] = [*config.get("files", []), *config.get("inputs", []), config.get("prediction"),
                        config.get("input"), config.get("gt_points"), config.get("gt_mesh"), config.get("config"), config.get("weights")]
    return [Path(p) for p in named if isinstance(p, str)]


def _refuse_bad_output(config: dict[str, Any], key: str, what: str) -> None:
    """:class:`InputError` when the file the command writes under ``key`` is one it reads, or
    cannot be written (see :func:`pcstream.files.check_output_file`)."""
    from pcstream.files import check_output_file

    if config.get(key):
        check_output_file(Path(config[key]), what, _inputs_of(config))


def _configure_logging(config: dict[str, Any]) -> None:
    level = logging.WARNING if config["quiet"] else (logging.DEBUG if config["verbose"] > 1 else logging.INFO)
    log.setLevel(logging.DEBUG)
    log.handlers.clear()
    log.propagate = False
    console = logging.StreamHandler(sys.stderr)
    console.setLevel(level)
    console.setFormatter(logging.Formatter("pcstream: %(message)s"))
    log.addHandler(console)
    if config.get("log_file"):
        try:
            to_file = logging.FileHandler(config["log_file"])
        except PermissionError:
            raise InputError(f"{config['log_file']}: cannot write the log file (permission denied)") from None
        to_file.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        log.addHandler(to_file)


def _cmd_info(config: dict[str, Any]) -> int:
    from pcstream.info import describe, format_description

    described = [describe(path) for path in config["files"]]
    if config["json"]:
        print(json.dumps(described, indent=1))
    else:
        print("\n".join(format_description(d) for d in described))
    return 0


def _write_options_from(config: dict[str, Any]) -> Any:
    from pcstream.io import WriteOptions

    return WriteOptions(float32=config["float32"], offset_auto=config["offset"] == "auto",
                        drop_invalid=config["drop_invalid"], las_version=config["las_version"])


def _positional_output(config: dict[str, Any]) -> None:
    """``convert IN OUT``: without ``-o`` the last input names the output, which must not
    exist (so that a forgotten ``-o`` in ``convert a.las b.las`` never replaces ``b.las``)."""
    if config["output"] is not None:
        return
    if len(config["inputs"]) < 2:
        raise InputError("convert: name the output: convert IN OUT, or -o OUT")
    *config["inputs"], output = config["inputs"]
    if os.path.lexists(output) and not (Path(output).is_dir() and config["format"] is not None):
        raise InputError(f"{output}: exists; convert IN OUT never replaces a file: name it with -o to replace it")
    config["output"] = output


def _cmd_convert(config: dict[str, Any]) -> int:
    _positional_output(config)
    output = config["output"]
    options = _write_options_from(config)
    if config["format"] is None and len(config["inputs"]) == 1 and not Path(config["inputs"][0]).is_dir():
        from pcstream.convert import convert

        result = convert(config["inputs"][0], output, chunk_size=config["chunk_size"], options=options,
                         quiet=config["quiet"])
        dropped = f" ({result.dropped:,} invalid points dropped)" if result.dropped else ""
        log.info("%s: %s points written%s", result.output, f"{result.points:,}", dropped)
        return 0
    from pcstream.batch import MANIFEST_NAME, batch_convert, expand_inputs

    if config["format"] is None:
        if len(config["inputs"]) == 1:
            raise InputError(f"{config['inputs'][0]}: is a directory: converting the files in it needs --format "
                             "(e.g. --format laz) and -o DIR")
        raise InputError("convert: several inputs need --format (e.g. --format laz) and -o DIR")
    entries = batch_convert(expand_inputs(config["inputs"]), Path(output), fmt=config["format"].lstrip("."),
                            memory=config["memory"], chunk_size=config["chunk_size"],
                            overwrite=config["overwrite"], options=options, quiet=config["quiet"])
    failed = [e for e in entries if e.status == "failed"]
    for entry in failed:
        log.error("%s", entry.error)
    log.info("%d converted, %d skipped, %d failed; manifest: %s",
             sum(e.status == "ok" for e in entries), sum(e.status == "skipped" for e in entries),
             len(failed), Path(output) / MANIFEST_NAME)
    return 1 if failed else 0


def _engine_inputs(config: dict[str, Any]) -> list[Path]:
    from pcstream.batch import expand_inputs

    if config["output"] is None:
        raise InputError("-o/--output is required")
    return expand_inputs(config["inputs"])


def _engine(config: dict[str, Any], **fixed: Any) -> int:
    from pcstream.engine import run

    inputs: list[str | os.PathLike[str]] = list(_engine_inputs(config))
    report = run(inputs, config["output"], options=run_options_from(config, **fixed))
    if not report.get("dry_run"):
        from pcstream.engine import summary

        log.info("%s", summary(report))
    return 0


def _cmd_run(config: dict[str, Any]) -> int:
    if config["target_count"] is None:
        return _engine(config)
    return _engine(config, stage_options={"punet": {"target_count": config["target_count"]}})


def _cmd_denoise(config: dict[str, Any]) -> int:
    return _engine(config, stages=DENOISERS[config["method"]])


def _cmd_upsample(config: dict[str, Any]) -> int:
    options = {k: config[k] for k in ("ratio", "target_count", "weights", "device") if config[k] is not None}
    return _engine(config, stages=("punet",), stage_options={"punet": options})


def _cmd_eval(config: dict[str, Any]) -> int:
    from pcstream.evaluation import evaluate, format_table, per_point_distances

    if config["gt_mesh"] is None and config["gt_points"] is None:
        raise InputError("eval: give --gt-mesh and/or --gt-points")
    try:
        result = evaluate(config["prediction"], config["gt_points"], config["gt_mesh"], resample=config["resample"],
                          drop_invalid=config["drop_invalid"])
        if config["per_point"]:
            _write_per_point(config, per_point_distances(config["prediction"], config["gt_points"], config["gt_mesh"],
                                                         drop_invalid=config["drop_invalid"]))
    except ValueError as error:
        if isinstance(error, PcstreamError):
            raise
        raise InputError(f"eval: {error}") from None
    print(json.dumps(_json_numbers(result), allow_nan=False) if config["json"] else format_table(result))
    return 0


def _json_numbers(value: Any) -> Any:
    """``value`` with NaN and infinities as null: JSON has no such numbers."""
    if isinstance(value, dict):
        return {k: _json_numbers(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_numbers(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _write_per_point(config: dict[str, Any], distances: Any) -> None:
    """The prediction with a float64 ``gt_distance`` attribute, in the format of ``--per-point``."""
    import dataclasses

    import numpy as np

    from pcstream.io import read, write

    points, header = read(config["prediction"], drop_nan=config["drop_invalid"])
    points.attrs["gt_distance"] = np.asarray(distances, dtype=np.float64)
    like = dataclasses.replace(header, dims={**header.dims, "gt_distance": np.dtype(np.float64)},
                               meta={k: v for k, v in header.meta.items() if k != "pcstream_las"})
    write(config["per_point"], points, like=like)


def _cmd_mesh(config: dict[str, Any]) -> int:
    from pcstream.io import read_coordinates
    from pcstream.meshio import check_mesh_path, save_mesh
    from pcstream.reconstruct import poisson_mesh

    if config["output"] is None:
        raise InputError("-o/--output is required")
    output = check_mesh_path(config["output"])  # before the work, not after it
    _refuse_bad_output(config, "output", "mesh")
    xyz = read_coordinates(config["input"], drop_nan=config["drop_invalid"])
    result = poisson_mesh(xyz, depth=config["depth"], trim=config["trim"], name=str(config["input"]))
    save_mesh(output, result.mesh)
    log.info("%s: %s points → %s vertices, %s triangles (%s low-density vertices trimmed)", output,
             f"{len(xyz):,}", f"{len(result.mesh.vertices):,}", f"{len(result.mesh.faces):,}", f"{result.trimmed:,}")
    return 0


def _cmd_stages(config: dict[str, Any]) -> int:
    from pcstream.stages import get_stage, stage_names

    declared = [get_stage(name) for name in stage_names()]
    if config["json"]:
        print(json.dumps({s.name: {"summary": s.summary, "options": {k: o._asdict() for k, o in s.options.items()},
                                   "aliases": dict(s.aliases)} for s in declared}, indent=1))
        return 0
    for stage in declared:
        print(f"{stage.name}\n  {stage.summary}")
        if not stage.options:
            print("  (no options)")
        for key, option in stage.options.items():
            default = "unset" if option.default is None else json.dumps(option.default)
            aliases = [a for a, k in stage.aliases.items() if k == key]
            print(f"  {stage.name}.{key} (default {default}{', alias ' + ', '.join(aliases) if aliases else ''})"
                  f"\n      {option.help}")
    print("\nset one with --stage-option STAGE.KEY=VALUE, or in TOML as [run.stage_options.STAGE]")
    return 0


def _cmd_train(config: dict[str, Any]) -> int:
    from pcstream.extras import require

    require("torch", "pcstream train")
    from pcstream.upsampling.train import train_main

    train_main(config["config"], export_only=config["export"])
    return 0


def _cmd_worker(config: dict[str, Any]) -> int:
    from pcstream.engine.options import SCHEDULER_ADDRESS
    from pcstream.engine.schedule import worker_config_environ

    scheduler = config["scheduler"]
    if not SCHEDULER_ADDRESS.fullmatch(scheduler):
        raise InputError(f"scheduler: expected tcp://HOST:PORT, got {scheduler!r}")
    settings = worker_config_environ()
    log.info("dask worker %s with %s", scheduler, " ".join(f"{k}={v}" for k, v in settings.items() if k not in os.environ))
    command = [sys.executable, "-m", "distributed.cli.dask_worker", scheduler, *config.get("dask_options", [])]
    os.execve(sys.executable, command, {**settings, **os.environ})  # the user's own variables win


HANDLERS: dict[str, Handler] = {"eval": _cmd_eval, "mesh": _cmd_mesh, "train": _cmd_train, "info": _cmd_info,
                                "convert": _cmd_convert, "run": _cmd_run, "denoise": _cmd_denoise,
                                "upsample": _cmd_upsample, "stages": _cmd_stages, "worker": _cmd_worker}


_STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_received: list[int] = []  # the signal that stopped this run, once one has
_deferred: list[int] = []  # a signal waiting for native worker threads to finish


def _stop(signum: int, frame: Any) -> None:
    """Stop the run where it is (its cleanup then runs: temporaries removed, workers stopped);
    a second signal during that cleanup is ignored, so the cleanup finishes. While native
    worker threads write into arrays this thread owns, the stop waits for them (see
    :func:`_unsafe_to_interrupt`)."""
    if _received or _deferred:
        return
    if _unsafe_to_interrupt():
        _deferred.append(signum)
        threading.Thread(target=_redeliver, args=(signum,), name="pcstream-redeliver", daemon=True).start()
        return
    _received.append(signum)
    raise Interrupted(signum)


def _unsafe_to_interrupt() -> bool:
    """Whether this thread is in a :func:`pcstream.files.uninterruptible` section (taking or
    releasing a lock), or scipy's cKDTree is running queries in threads of its own
    (``workers > 1``): it joins them from this thread, and an exception raised in that join
    frees the arrays they are still writing into (a segmentation fault)."""
    return in_uninterruptible() or any(
        getattr(getattr(t, "_target", None), "__module__", None) == "scipy.spatial._ckdtree"
        for t in threading.enumerate())


def _redeliver(signum: int) -> None:
    while _unsafe_to_interrupt():
        time.sleep(0.005)
    _deferred.clear()
    _thread.interrupt_main(signal.Signals(signum))  # the handler runs again in the main thread, now safely


def _interrupted(error: BaseException) -> int:
    signum = _received[0] if _received else getattr(error, "signum", signal.SIGINT)
    note = getattr(error, "note", None) or "no output was written"
    print(f"pcstream: interrupted ({signal.Signals(signum).name}); {note}", file=sys.stderr)
    return 128 + signum


def _broken_pipe() -> int:
    """The reader of stdout has gone: say nothing more there (the interpreter's final flush too)."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, sys.stdout.fileno())
    return 128 + signal.SIGPIPE


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``pcstream`` command line; returns the exit code."""
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a file-size limit becomes an OSError, not a kill
    _received.clear()
    _deferred.clear()
    for signum in _STOP_SIGNALS:
        if signal.getsignal(signum) is not signal.SIG_IGN:  # nohup's and a background job's choice stands
            signal.signal(signum, _stop)
    top, parsers = build_parser()
    args = vars(top.parse_args(argv))
    command = args.pop("command")
    defaults = parsers[command].option_defaults
    try:
        config_file = args.get("config") if command == "train" else args.pop("config", None)
        config = defaults | _load_config(config_file if command != "train" else None, command, parsers) | args
        if config.pop("print_config", False):
            print(json.dumps(config, indent=1, default=str))
            return 0
        _refuse_bad_output(config, "log_file", "log file")
        _refuse_bad_output(config, "per_point", "--per-point output")
        _configure_logging(config)
        return HANDLERS[command](config)
    except KeyboardInterrupt as error:
        return _interrupted(error)
    except BrokenPipeError:
        return _broken_pipe()
    except BaseException as error:
        if _received:  # a library turned the interrupt into an error of its own (lazrs: an I/O error)
            return _interrupted(error)
        if isinstance(error, InputError):
            print(f"pcstream: error: {error}", file=sys.stderr)
            return 2
        if isinstance(error, PcstreamError):
            print(f"pcstream: failed: {error}", file=sys.stderr)
            return 1
        if isinstance(error, OSError):
            where = f"{error.filename}: " if getattr(error, "filename", None) else ""
            print(f"pcstream: failed: {where}{describe_os_error(error, os.path.dirname(error.filename or '.') or '.')}",
                  file=sys.stderr)
            return 1
        if not isinstance(error, Exception):
            raise
        log.debug("internal error", exc_info=True)  # a bug: one line by default, the traceback with -vv
        print(f"pcstream: internal error: {type(error).__name__}: {error} (rerun with -vv for details)",
              file=sys.stderr)
        return 1
    finally:
        for signum in _STOP_SIGNALS:
            if signal.getsignal(signum) is _stop:
                signal.signal(signum, signal.SIG_DFL if signum != signal.SIGINT else signal.default_int_handler)


if __name__ == "__main__":
    sys.exit(main())
