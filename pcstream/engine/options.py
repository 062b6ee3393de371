"""Every option of ``pcstream run``, declared once.

Each field's metadata holds its help text, its CLI flag and whether it enters the resume
fingerprint (options that change the tiles or the results do; where the output goes,
progress and reporting do not; ``"presence"``: only whether it is set enters, as for the
scores file, which the tasks must collect but may be written anywhere). The CLI and TOML keys are generated from this declaration.
"""
from __future__ import annotations

import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from functools import cache
from typing import Any, get_args, get_origin, get_type_hints

import msgspec

from dask.utils import parse_bytes

from pcstream._typing import is_whole
from pcstream.engine.sensor import parse_sensor_origin
from pcstream.errors import InputError
from pcstream.stages import get_stage, stage_names

__all__ = ["RunOptions", "NOISE_ACTIONS", "THRESHOLD_SCOPES", "option_fields", "option_types", "conform",
           "schema_message", "is_list_hint", "SCHEDULER_ADDRESS"]

NOISE_ACTIONS = ("drop", "classify", "withhold")
SCHEDULER_ADDRESS = re.compile(r"tcp://[^:/]+:\d+")  # a running Dask scheduler
THRESHOLD_SCOPES = ("global", "tile")


def _opt(default: Any, help: str, flag: str, *, fingerprint: bool | str, factory: bool = False,
         choices: tuple[str, ...] | None = None) -> Any:
    meta = {"help": help, "flag": flag, "fingerprint": fingerprint, "choices": choices}
    if factory:
        return field(default_factory=default, metadata=meta)
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class RunOptions:
    """Options of one engine run (see each field's ``metadata["help"]``)."""

    stages: tuple[str, ...] = _opt(("tpdn", "smooth", "punet"), "stages to run in order, e.g. tpdn,smooth,punet "
                                   "(the paper's pipeline: tpdn,punet)", "--stages",
                                   fingerprint=True)
    stage_options: Mapping[str, Mapping[str, Any]] = _opt(
        dict, "per-stage options: {stage: {option: value}} (TOML table [run.stage_options.<stage>])",
        "--stage-option", fingerprint=True, factory=True)  # CLI: STAGE.KEY=VALUE, see pcstream stages
    memory: str | int = _opt("4GiB", "memory budget for the whole job (client, scheduler and workers), "
                             "bytes or e.g. 4GiB", "--memory", fingerprint=True)
    workers: int | None = _opt(None, "worker processes (default: planned from --memory and the cores; a plan of one "
                                     "runs its tasks on threads of this process)",
                               "--workers", fingerprint=False)
    threads: int | None = _opt(None, "threads per worker (default: planned)", "--threads", fingerprint=False)
    tile_points: int | None = _opt(None, "target points per tile (default: planned from --memory)",
                                   "--tile-points", fingerprint=True)
    # 2**18: tiling runs as fast as with 1 M-point chunks (16 M LAS points: 2.9-3.2 s either
    # way) and the client's peak stops growing with the input sooner
    chunk_points: int = _opt(2**18, "points per read chunk while tiling (at most: fewer when --memory is small)",
                             "--chunk-points", fingerprint=False)
    scheduler: str = _opt("local", "'local' (a LocalCluster, or this process when the plan finds that "
                          "faster), 'sync' (always this process, one task at a time) "
                          "or tcp://HOST:PORT of a running Dask scheduler", "--scheduler", fingerprint=False)
    tile_store: str | None = _opt(None, "tile store directory, or an fsspec URL such as s3://bucket/prefix "
                                  "(default: .<output>.tiles beside the output, removed on success)", "--tile-store",
                                  fingerprint=False)
    keep_tiles: bool = _opt(False, "keep the tile store after a successful run", "--keep-tiles",
                            fingerprint=False)
    restart: bool = _opt(False, "discard an existing tile store instead of resuming it", "--restart",
                         fingerprint=False)
    noise_action: str = _opt("drop", "what to do with noise: drop, classify (ASPRS class 7) or "
                             "withhold (set the withheld flag)", "--noise-action", fingerprint=True,
                             choices=NOISE_ACTIONS)
    high_noise: bool = _opt(False, "classify noise as class 18 (high noise; LAS point formats 6-10)",
                            "--high-noise", fingerprint=True)
    assume_metric: bool = _opt(False, "take coordinates as metres even where they look like degrees (within "
                               "+-180/+-90 with no projected CRS: a local frame in a LAS file)", "--assume-metric",
                               fingerprint=False)
    drop_invalid: bool = _opt(False, "leave out input points with NaN/inf coordinates (an organised scan's empty "
                              "pixels) instead of refusing the input", "--drop-invalid", fingerprint=True)
    sensor_origin: str = _opt("auto", "where a single sensor frame was taken from, for stages that judge spacing "
                              "by range (TPDn): auto (the VIEWPOINT of a PCD that is one sensor image), none (one spacing for the "
                              "whole dataset) or X,Y,Z in the inputs' coordinates", "--sensor-origin",
                              fingerprint=True)
    classes: tuple[int, ...] | None = _opt(None, "process only points of these classes (others pass through)",
                                           "--classes", fingerprint=True)
    split_by_source: bool = _opt(False, "write one output per input (OUT is a directory)",
                                 "--split-by-source", fingerprint=False)
    las_version: str | None = _opt(None, "LAS version of the output, e.g. 1.4", "--las-version",
                                   fingerprint=False)
    dedup_tolerance: float = _opt(0.25, "generated points closer than this fraction of the output spacing "
                                  "across a tile seam are merged", "--dedup-tolerance", fingerprint=True)
    threshold_scope: str = _opt("global", "global: tiles share the merged statistic of a stage that has one "
                                "(TPDn's thresholds, SOR's mean distance); tile: each tile fits its own",
                                "--threshold-scope", fingerprint=True, choices=THRESHOLD_SCOPES)
    scores: str | None = _opt(None, "write the per-point scores of the first scoring stage (TPDn's noise "
                              "probability) to this .npy or .parquet file: columns source (input file number), "
                              "index (point index in that file), score, one row per scored input point in tile order",
                              "--scores", fingerprint="presence")
    explain: str | None = _opt(None, "write each global statistic's fitted thresholds to this directory "
                               "(TPDn: tpdn.json and tpdn.png)", "--explain", fingerprint=False)
    retries: int = _opt(1, "times a failed tile task is retried", "--retries", fingerprint=False)
    worker_timeout: float = _opt(60.0, "seconds a cluster may have no worker at all before the run stops (the tile "
                                 "store is kept: rerun to resume)", "--worker-timeout", fingerprint=False)
    report: str | None = _opt(None, "write a JSON report to this path", "--report", fingerprint=False)
    quiet: bool = _opt(False, "no progress bars", "--quiet", fingerprint=False)
    dry_run: bool = _opt(False, "print the plan and exit without processing", "--dry-run", fingerprint=False)

    def __post_init__(self) -> None:
        for name, hint in option_types().items():  # TOML and Python callers give any type: check each
            object.__setattr__(self, name, conform(name, getattr(self, name), hint))
        object.__setattr__(self, "stage_options", _canonical(self.stage_options))
        sensor = parse_sensor_origin(self.sensor_origin)  # a TOML list becomes "X,Y,Z"
        object.__setattr__(self, "sensor_origin", sensor if isinstance(sensor, str) else ",".join(map(repr, sensor)))
        self.validate()

    @property
    def memory_bytes(self) -> int:
        return parse_bytes(self.memory) if isinstance(self.memory, str) else int(self.memory)

    def validate(self) -> None:
        """Raise :class:`InputError` naming the first bad option."""
        if not self.stages:
            raise InputError("stages: expected at least one stage name")
        unknown_stages = [name for name in self.stages if name not in stage_names()]
        if unknown_stages:
            raise InputError(f"stages: unknown {unknown_stages}; known stages: {', '.join(stage_names())}")
        unknown = set(self.stage_options) - set(self.stages)
        if unknown:
            raise InputError(f"stage_options: options given for stages not run: {sorted(unknown)}")
        for name, given in self.stage_options.items():
            stage = get_stage(name)
            if set(given) - set(stage.options):
                raise InputError(f"stage_options: {name} has no option {', '.join(sorted(set(given) - set(stage.options)))}; "
                                 f"its options: {', '.join(stage.options) or 'none'}")
            stage.check(given)
        try:
            budget = self.memory_bytes
        except ValueError as exc:
            raise InputError(f"memory: expected bytes or e.g. '4GiB', got {self.memory!r}") from exc
        if budget <= 0:
            raise InputError(f"memory: expected a positive budget, got {self.memory!r}")
        for name in ("workers", "threads", "tile_points"):
            value = getattr(self, name)
            if value is not None and (not is_whole(value) or value < 1):
                raise InputError(f"{name}: expected a positive integer, got {value!r}")
        if not is_whole(self.chunk_points) or self.chunk_points < 1:
            raise InputError(f"chunk_points: expected a positive integer, got {self.chunk_points!r}")
        if self.scheduler not in ("local", "sync") and not SCHEDULER_ADDRESS.fullmatch(self.scheduler):
            raise InputError(f"scheduler: expected 'local', 'sync' or tcp://HOST:PORT, got {self.scheduler!r}")
        if self.noise_action not in NOISE_ACTIONS:
            raise InputError(f"noise_action: expected one of {', '.join(NOISE_ACTIONS)}, got {self.noise_action!r}")
        if self.classes is not None and any(not 0 <= c <= 255 for c in self.classes):
            raise InputError(f"classes: expected ASPRS class numbers 0-255, got {self.classes}")
        if not 0 <= self.dedup_tolerance < 1:
            raise InputError(f"dedup_tolerance: expected a fraction in [0, 1), got {self.dedup_tolerance}")
        if self.threshold_scope not in THRESHOLD_SCOPES:
            raise InputError(f"threshold_scope: expected one of {', '.join(THRESHOLD_SCOPES)}, "
                             f"got {self.threshold_scope!r}")
        if self.scores is not None and not self.scores.endswith((".npy", ".parquet")):
            raise InputError(f"scores: expected a .npy or .parquet path, got {self.scores!r}")
        if self.explain is not None and self.threshold_scope != "global":
            raise InputError("explain: the thresholds are fitted per tile with threshold_scope='tile'; "
                             "explain needs threshold_scope='global'")
        if not self.worker_timeout > 0:
            raise InputError(f"worker_timeout: expected a positive number of seconds, got {self.worker_timeout!r}")
        if not is_whole(self.retries) or self.retries < 0:
            raise InputError(f"retries: expected a non-negative integer, got {self.retries!r}")

    def with_overrides(self, **overrides: Any) -> "RunOptions":
        """A copy with ``overrides`` applied; unknown names are an :class:`InputError`."""
        known = {f.name for f in fields(self)}
        bad = sorted(set(overrides) - known)
        if bad:
            raise InputError(f"unknown run option(s): {', '.join(bad)}; known: {', '.join(sorted(known))}")
        return replace(self, **overrides)

    def fingerprinted(self) -> dict[str, Any]:
        """The options that enter the resume fingerprint, as JSON-able values."""
        out: dict[str, Any] = {}
        for f in fields(self):
            if f.metadata["fingerprint"] == "presence":
                out[f.name] = getattr(self, f.name) is not None
            elif f.metadata["fingerprint"]:
                out[f.name] = _jsonable(getattr(self, f.name))
        out["cpu_count"] = os.cpu_count()  # the plan depends on the cores when workers are not given
        return out

    def as_dict(self) -> dict[str, Any]:
        return {f.name: _jsonable(getattr(self, f.name)) for f in fields(self)}


def _canonical(stage_options: Mapping[str, Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """``stage_options`` with each stage's aliases (PDAL's and Open3D's names) under the
    stage's own names; an option given under two names is an :class:`InputError`."""
    out: dict[str, dict[str, Any]] = {}
    for name, given in stage_options.items():
        aliases = get_stage(name).aliases if name in stage_names() and isinstance(given, Mapping) else {}
        if not isinstance(given, Mapping):
            raise InputError(f"stage_options: {name}: expected a table of options, got {given!r}")
        options: dict[str, Any] = {}
        for key, value in given.items():
            canonical = aliases.get(key, key)
            if canonical in options:
                raise InputError(f"stage_options: {name}.{canonical} is given twice (also as {key})")
            options[canonical] = value
        out[name] = options
    return out


def _jsonable(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in sorted(value.items())}
    if isinstance(value, (tuple, list)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)


@cache
def option_types() -> dict[str, Any]:
    """Field name → its resolved type annotation (``tuple[int, ...] | None``, ...)."""
    hints = get_type_hints(RunOptions)
    return {f.name: hints[f.name] for f in fields(RunOptions) if f.name != "sensor_origin"}  # parsed on its own


def is_list_hint(hint: Any) -> bool:
    """Whether an option of type ``hint`` holds a list (``tuple[...]``, maybe ``| None``)."""
    return get_origin(hint) is tuple or any(get_origin(a) is tuple for a in get_args(hint))


def conform(name: str, value: Any, hint: Any) -> Any:
    """``value`` as option ``name`` of type ``hint`` holds it (checked by msgspec, strictly:
    no text for a number, no number for a flag; a list or comma-separated text becomes a
    tuple, an int a float where a float is declared), or :class:`InputError` naming the
    option, the type it takes and what it got."""
    given, lax = value, False
    if isinstance(value, str) and is_list_hint(hint):
        value, lax = [v.strip() for v in value.split(",") if v.strip()], True  # comma-separated text
    try:
        return msgspec.convert(value, hint, strict=not lax)
    except msgspec.ValidationError as error:
        raise InputError(f"{name}: {schema_message(error)}, given {given!r}") from None


def schema_message(error: Exception) -> str:
    """msgspec's "Expected `int | null`, got `str` - at `$.workers`" as "expected int or
    none, got text" (where it points inside a value, that place: "at [1]")."""
    text, _, where = str(error).partition(" - at `$")
    words = {"`": "", "null": "none", "str": "text", "array": "a list", "object": "a table", " | ": " or ",
             "Expected": "expected"}
    for old, new in words.items():
        text = text.replace(old, new)
    where = where.rstrip("`")
    return f"{text} at {where}" if where and not where.startswith(".") else text


def option_fields() -> list[Any]:
    """The dataclass fields of :class:`RunOptions` (name, default, metadata), for the CLI."""
    return list(fields(RunOptions))
