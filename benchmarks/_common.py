"""Shared by the benchmark scripts: quiet-machine guard, peak RSS of a child, result files."""
from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results"


def busy_cores(seconds: float = 3.0) -> float:
    """Cores busy (user + system + nice time, from /proc/stat) over the next ``seconds``."""
    def sample() -> tuple[int, int]:
        with open("/proc/stat") as fh:
            fields = [int(v) for v in fh.readline().split()[1:]]
        return sum(fields[:3]), sum(fields)

    busy0, total0 = sample()
    time.sleep(seconds)
    busy1, total1 = sample()
    return (busy1 - busy0) / max(total1 - total0, 1) * (os.cpu_count() or 1)


def require_quiet_machine(force: bool, limit: float = 0.5) -> float:
    """Refuse to record timings while another job runs: the 1-minute load average above
    ``limit`` and, since that average lags a just-finished benchmark by minutes, the cores
    measured busy over 3 s above ``limit / 5`` too. Returns the load average."""
    load = os.getloadavg()[0]
    if load > limit and not force:
        busy = busy_cores()
        if busy > limit / 5:
            sys.exit(f"load average {load:.2f} > {limit} and {busy:.2f} cores busy now: another job is running "
                     "(training?); stop it or pass --force to record anyway (the results will say so)")
    return load


def run_measured(code: str) -> dict[str, Any]:
    """Run Python ``code`` in a child; returns its JSON stdout plus ``peak_rss_mib`` (VmHWM)."""
    wrapper = (code + "\nimport json, sys\n"
               "hwm = [l for l in open('/proc/self/status') if l.startswith('VmHWM')][0].split()[1]\n"
               "RESULT['peak_rss_mib'] = int(hwm) / 1024\nprint(json.dumps(RESULT))\n")
    out = subprocess.run([sys.executable, "-c", wrapper], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def run_process(command: list[str], cwd: Path | None = None) -> dict[str, float]:
    """Run ``command`` as a whole process, as a user would: its wall ``seconds`` and
    ``peak_mib``, the largest peak RSS of it and the children it waited for (wait4's
    ru_maxrss: the process tree's largest, not their sum). Fails on a non-zero exit."""
    start = time.perf_counter()
    child = subprocess.Popen(command, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    assert child.stderr is not None
    err = child.stderr.read()
    _, status, usage = os.wait4(child.pid, 0)
    seconds = time.perf_counter() - start
    child.returncode = os.waitstatus_to_exitcode(status)
    if child.returncode:
        raise RuntimeError(f"{' '.join(command)}: exit {child.returncode}: {err.decode(errors='replace')[-2000:]}")
    return {"seconds": seconds, "peak_mib": usage.ru_maxrss / 1024}


def comma_choices(text: str, allowed: Any, flag: str) -> list[str]:
    """The comma-separated names of ``text``, each one of ``allowed``; exits naming the others."""
    names = [n for n in text.split(",") if n]
    if unknown := set(names) - set(allowed):
        sys.exit(f"{flag}: unknown {', '.join(sorted(unknown))}; expected some of {', '.join(allowed)}")
    return names


def stamp() -> dict[str, Any]:
    """When a row of a record was measured, and the load then."""
    return {"when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "load_average_at_start": os.getloadavg()[0]}


def with_earlier_rows(name: str, rows: list[dict[str, Any]], key: Any) -> list[dict[str, Any]]:
    """``rows`` after the rows of the record ``results/<name>.json`` whose ``key(row)`` none of
    ``rows`` has: a benchmark run for some rows replaces those and keeps the others."""
    path = RESULTS / f"{name}.json"
    earlier = json.loads(path.read_text())["rows"] if path.exists() else []
    fresh = {key(r) for r in rows}
    return [r for r in earlier if key(r) not in fresh] + rows


def save(name: str, rows: list[dict[str, Any]], load: float, extra: dict[str, Any] | None = None) -> Path:
    RESULTS.mkdir(exist_ok=True)
    path = RESULTS / f"{name}.json"
    meta = {"when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "machine": platform.processor() or platform.machine(),
            "cores": os.cpu_count(), "load_average_at_start": load, "python": platform.python_version()}
    path.write_text(json.dumps({"meta": meta | (extra or {}), "rows": rows}, indent=1))
    return path


def save_figure(fig: Any, title: str, name: str, dpi: int = 100) -> Path:
    """A matplotlib figure titled ``title``, laid out and written as ``results/<name>.png``, then closed."""
    from matplotlib import pyplot as plt

    fig.suptitle(title)
    fig.tight_layout()
    path = RESULTS / f"{name}.png"
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def table(rows: list[dict[str, Any]], columns: list[str]) -> str:
    """A Markdown table of ``rows`` with ``columns``."""
    def cell(value: Any) -> str:
        return f"{value:,.2f}" if isinstance(value, float) else str(value)
    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(row.get(c, "")) for c in columns) + " |" for row in rows]
    return "\n".join(lines)
