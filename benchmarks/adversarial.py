"""The adversarial sweep as a table: every bad input kind × every command that reads it.

Runs each case (at most CASE_LIMIT_S seconds: past that it counts as a hang) of ``tests/adversarial/kinds.py`` as the test does (the CLI in this process,
stderr captured) and records, per case, the exit code, whether the contract held (the test's
checks: exit code, one error line naming the file, no traceback, nothing left, inputs
untouched) and the error line. Prints the Markdown table (kind × command → exit code, ✗ for a
broken contract) and writes ``benchmarks/results/adversarial.json``.

    python benchmarks/adversarial.py [--only SUBSTRING]
"""
from __future__ import annotations

import argparse
import contextlib
import io
import os
import runpy
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from _common import save  # noqa: E402


CASE_LIMIT_S = 120


class Hang(BaseException):
    """A case ran past CASE_LIMIT_S (a BaseException: the CLI's handlers must not catch it)."""


def _expire(signum: int, frame: Any) -> None:
    raise Hang()


def run_case(kinds: Any, case: Any) -> dict[str, Any]:
    from pcstream.cli import main

    with tempfile.TemporaryDirectory() as tmp:
        inputs, out = Path(tmp) / "in", Path(tmp) / "out"
        inputs.mkdir()
        out.mkdir()
        bad, good = kinds.prepare(inputs, case.kind)
        before = kinds.snapshot(inputs)
        err = io.StringIO()
        cwd = os.getcwd()
        os.chdir(inputs)
        start = time.perf_counter()
        previous = signal.signal(signal.SIGALRM, _expire)
        signal.alarm(CASE_LIMIT_S)
        try:
            with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
                code = main(kinds.argv_for(case, bad, good, out))
        except Hang:
            code = -1
            err.write(f"\nno answer within {CASE_LIMIT_S} s (a hang)\n")
        finally:
            signal.alarm(0)
            signal.signal(signal.SIGALRM, previous)
            os.chdir(cwd)
        seconds = time.perf_counter() - start
        lines = [line for line in err.getvalue().splitlines() if line.strip()]
        problems = kinds.contract_problems(case, code, err.getvalue(), bad, before, kinds.snapshot(inputs),
                                           sorted(p.name for p in out.iterdir()))
    return {"kind": case.kind.name, "command": case.command, "expected": case.expected, "exit": code,
            "held": not problems, "problems": problems, "seconds": round(seconds, 3),
            "message": lines[-1] if code and lines else ""}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--only", default="", help="run the cases whose id contains this")
    args = parser.parse_args()
    kinds = runpy.run_path(str(HERE.parent / "tests" / "adversarial" / "conftest.py"))["kinds"]  # the tests' table
    rows = [run_case(kinds, case) for case in kinds.cases() if args.only in case.id]
    commands = list(dict.fromkeys(r["command"] for r in rows))
    by_kind: dict[str, dict[str, str]] = {}
    for r in rows:
        by_kind.setdefault(r["kind"], {})[r["command"]] = f"{r['exit']}" + ("" if r["held"] else " ✗")
    print("| kind | " + " | ".join(commands) + " |\n|---|" + "---|" * len(commands))
    for kind, cells in by_kind.items():
        print(f"| {kind} | " + " | ".join(cells.get(c, "") for c in commands) + " |")
    broken = [r for r in rows if not r["held"]]
    print(f"\n{len(by_kind)} kinds, {len(rows)} cases, {len(broken)} contract breaks")
    for r in broken:
        print(f"  ✗ {r['kind']} | {r['command']}: {'; '.join(r['problems'])}")
    if not args.only:
        path = save("adversarial", rows, os.getloadavg()[0],
                    {"kinds": len(by_kind), "cases": len(rows), "contract_breaks": len(broken)})
        print(f"wrote {path}")


if __name__ == "__main__":
    main()
