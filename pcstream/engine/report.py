"""The run report: counts, per-stage time and effect, peak memory, tiles, retries, config."""
from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from pcstream.files import replacing

__all__ = ["build_report", "write_report", "stage_totals", "summary"]


def stage_totals(infos: Iterable[dict[str, Any]],
                 partial_seconds: Mapping[str, float] | None = None) -> dict[str, dict[str, float]]:
    """Per-stage sums over task infos: seconds (the final pass's, plus ``partial_seconds``,
    a stage's task-seconds in its global-statistic pass, also reported alone; a task done
    by an earlier, resumed run adds none: the figures are this run's work), input points,
    removed, generated, moved (of every task: what the output holds)."""
    totals: dict[str, dict[str, float]] = {}
    for info in infos:
        for entry in info.get("stages", []):
            t = totals.setdefault(entry["stage"], {"seconds": 0.0, "input": 0, "removed": 0, "generated": 0,
                                                   "moved": 0})
            for key in t:
                t[key] += 0 if key == "seconds" and info.get("skipped") else entry.get(key, 0)
    for name, seconds in (partial_seconds or {}).items():
        if name in totals:
            totals[name]["seconds"] += seconds
            totals[name]["partial_seconds"] = seconds
    return totals


def build_report(*, inputs: list[str], outputs: dict[str, int], input_count: int, dropped_invalid: int,
                 infos: list[dict[str, Any]], partial_seconds: Mapping[str, float],
                 peaks: dict[str, int], plan_text: str, spacing: float, halo: float, tasks: int, resumed: int, retries: int,
                 workers_lost: int,
                 deduplicated: int, surplus: int, seconds: dict[str, float], client_peak_by_phase: dict[str, int],
                 config: dict[str, Any], sensor: Sequence[float] | None = None,
                 angular_spacing: float | None = None) -> dict[str, Any]:
    """The report as a JSON-able dict (see :func:`write_report`)."""
    task_peaks = [info.get("vmhwm", 0) for info in infos if not info.get("skipped")]  # this run's tasks
    return {
        "inputs": inputs,
        "input_points": input_count,  # as the stages saw them: without the dropped_invalid ones
        "dropped_invalid": dropped_invalid,  # input points with NaN/inf coordinates left out (--drop-invalid)
        "outputs": outputs,
        "output_points": sum(outputs.values()),
        "stages": stage_totals(infos, partial_seconds),
        "deduplicated_generated": deduplicated,
        "surplus_generated": surplus,  # generated points thinned to meet an exact target count
        # retries: task attempts past the first in this run (a failure retried, or a task lost
        # with its worker and run again); workers_lost: workers that left the cluster during the run
        "tiles": {"tasks": tasks, "resumed": resumed, "retries": retries, "workers_lost": workers_lost},
        "spacing": spacing,
        "halo": halo,
        "sensor": None if sensor is None else [float(c) for c in sensor],  # spacing judged per range from it
        "angular_spacing": angular_spacing,  # with a sensor: median 1-NN distance over range (radians)
        "seconds": seconds,
        "peak_rss_bytes": {"processes": peaks, "total": sum(peaks.values()),
                           "max_task_process": max(task_peaks, default=0),
                           "client_by_phase": client_peak_by_phase},
        "plan": plan_text,
        "config": config,
    }


def write_report(path: str | Path, report: dict[str, Any]) -> None:
    """Write ``report`` as indented JSON to ``path``."""
    with replacing(Path(path), "w") as fh:
        fh.write(json.dumps(report, indent=2, sort_keys=True) + "\n")


def summary(report: dict[str, Any]) -> str:
    """A few lines of text for people: points in and out, each stage's effect, tiles, time, memory."""
    invalid = (f" ({report['dropped_invalid']:,} with NaN/inf coordinates left out)"
               if report.get("dropped_invalid") else "")
    lines = [f"{report['input_points']:,} points in{invalid}, {report['output_points']:,} out "
             f"({', '.join(f'{path}: {n:,}' for path, n in report['outputs'].items())})"]
    if report.get("sensor") is not None and report.get("angular_spacing") is not None:
        lines.append(f"  spacing judged per range from the sensor at ({', '.join(f'{c:.6g}' for c in report['sensor'])}): "
                     f"{report['angular_spacing'] * 1000:.3g} mm per metre")
    for name, t in report["stages"].items():
        effect = (f"{int(t['moved']):,} moved onto the surface" if t.get("moved")
                  else f"{int(t['removed']):,} noise, {int(t['generated']):,} generated")
        lines.append(f"  {name}: {effect}, {t['seconds']:.1f} task-seconds")
    tiles = report["tiles"]
    surplus = f", {report['surplus_generated']:,} surplus generated points thinned" if report["surplus_generated"] else ""
    lost = f" ({tiles['workers_lost']} worker(s) lost)" if tiles.get("workers_lost") else ""
    lines.append(f"tiles: {tiles['tasks']} tasks, {tiles['resumed']} resumed, {tiles['retries']} retried{lost}; "
                 f"{report['deduplicated_generated']:,} seam duplicates dropped{surplus}")
    lines.append("wall seconds: " + ", ".join(f"{phase} {sec:.1f}" for phase, sec in report["seconds"].items())
                 + " (a stage's task-seconds are summed over its tasks, which run in parallel)")
    lines.append(f"peak memory: {report['peak_rss_bytes']['total'] / 2**20:,.0f} MiB summed over "
                 f"{len(report['peak_rss_bytes']['processes'])} process(es)")
    return "\n".join(lines)
