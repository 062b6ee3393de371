"""Resume: a killed or interrupted run leaves a resumable store and no output; the rerun's
output is byte-identical to an uninterrupted run; a changed option is refused."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pcstream.engine import run
from pcstream.errors import InputError
from pcstream.testing import default_sigint

# A run of a slow identity stage in a child process (so it can be killed), printing its report.
SCRIPT = """
import json, sys, time, types
from pcstream.stages import STAGE_MODULES, Stage, StageResult

def slow(xyz, attrs, ctx):
    time.sleep(0.1)
    return StageResult()

module = types.ModuleType("slow_stage")
module.SLOW = Stage("t_slow", "sleeps, then keeps everything", slow, lambda s: 0.0, 0.0)
sys.modules["slow_stage"] = module
STAGE_MODULES["t_slow"] = "slow_stage:SLOW"
from pcstream.engine import run
src, dst, store, scheduler = sys.argv[1:5]
report = run(src, dst, stages=("t_slow",), scheduler=scheduler, tile_points=100, tile_store=store, quiet=True,
             memory="1GiB")
print(json.dumps(report["tiles"]))
"""


def _start(tmp_path: Path, src: Path, dst: Path, store: Path, scheduler: str = "sync") -> subprocess.Popen:
    script = tmp_path / "run_slow.py"
    script.write_text(SCRIPT)
    return subprocess.Popen([sys.executable, str(script), str(src), str(dst), str(store), scheduler],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=default_sigint)


def _wait_for_markers(store: Path, n: int, proc: subprocess.Popen, timeout: float = 60) -> None:
    deadline = time.monotonic() + timeout
    while len(list(store.glob("results/tile-*/*.done.json"))) < n:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the run made no progress"
        time.sleep(0.05)


def _finish(tmp_path: Path, src: Path, dst: Path, store: Path) -> dict:
    proc = _start(tmp_path, src, dst, store)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    return json.loads(out.strip().splitlines()[-1])


def test_sigkill_then_rerun_gives_the_uninterrupted_bytes(tmp_path: Path, shared) -> None:
    src = shared("las", "simple.las")
    out, store = tmp_path / "out" / "a.las", tmp_path / "store"
    out.parent.mkdir()
    proc = _start(tmp_path, src, out, store)
    _wait_for_markers(store, 4, proc)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate()
    assert [p.name for p in out.parent.iterdir()] == [".a.las.lock"]  # no output, no partial file; a stale lock
    tiles = _finish(tmp_path, src, out, store)
    assert tiles["resumed"] >= 4 and tiles["tasks"] >= 8
    assert not store.exists() and [p.name for p in out.parent.iterdir()] == ["a.las"]  # the stale lock taken over
    clean = tmp_path / "clean.las"
    run(src, clean, stages=("none",), scheduler="sync", tile_points=100, quiet=True, memory="1GiB")
    assert out.read_bytes() == clean.read_bytes()  # the slow stage keeps every point, as "none" does


def test_ctrl_c_stops_leaves_no_output_and_a_resumable_store(tmp_path: Path, shared) -> None:
    src = shared("las", "simple.las")
    out, store = tmp_path / "out" / "a.las", tmp_path / "store"
    out.parent.mkdir()
    proc = _start(tmp_path, src, out, store)
    _wait_for_markers(store, 2, proc)
    start = time.monotonic()
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert time.monotonic() - start < 5 and proc.returncode != 0 and "KeyboardInterrupt" in err
    assert list(out.parent.iterdir()) == []
    assert _finish(tmp_path, src, out, store)["resumed"] >= 2


def test_a_changed_option_is_refused_by_the_fingerprint(tmp_path: Path, shared) -> None:
    src = shared("las", "simple.las")
    store = tmp_path / "store"
    common = dict(stages=("none",), scheduler="sync", quiet=True, tile_store=str(store), keep_tiles=True)
    run(src, tmp_path / "a.las", tile_points=100, **common)
    with pytest.raises(InputError, match=r"changed: options\.tile_points: 100 -> 200.*restart"):
        run(src, tmp_path / "b.las", tile_points=200, **common)
    assert not (tmp_path / "b.las").exists()
    report = run(src, tmp_path / "b.las", tile_points=200, restart=True, **common)
    assert report["tiles"]["resumed"] == 0
    again = run(src, tmp_path / "c.las", tile_points=200, **common)
    assert again["tiles"]["resumed"] == again["tiles"]["tasks"]
    assert (tmp_path / "b.las").read_bytes() == (tmp_path / "c.las").read_bytes()


def test_a_directory_that_is_not_a_store_is_refused(tmp_path: Path, shared) -> None:
    (tmp_path / "store").mkdir()
    (tmp_path / "store" / "precious.txt").write_text("keep me")
    with pytest.raises(InputError, match="not a pcstream tile store"):
        run(shared("las", "simple.las"), tmp_path / "a.las", stages=("none",), scheduler="sync", quiet=True,
            tile_store=str(tmp_path / "store"))
    assert (tmp_path / "store" / "precious.txt").exists()


def test_a_changed_input_is_refused_naming_it(tmp_path: Path, shared) -> None:
    src = tmp_path / "in.las"
    src.write_bytes(shared("las", "simple.las").read_bytes())
    common = dict(stages=("none",), scheduler="sync", quiet=True, tile_store=str(tmp_path / "store"),
                  keep_tiles=True, tile_points=100)
    run(src, tmp_path / "a.las", **common)
    os.utime(src, ns=(src.stat().st_atime_ns, src.stat().st_mtime_ns + 10**9))
    with pytest.raises(InputError, match=r"inputs\[0\]\.mtime_ns"):
        run(src, tmp_path / "b.las", **common)


def test_a_resumed_runs_figures_are_its_own() -> None:
    from pcstream.engine.report import stage_totals

    earlier = {"skipped": True, "vmhwm": 2**31, "stages": [{"stage": "tpdn", "seconds": 391.1, "input": 100, "removed": 5}]}
    now = {"skipped": False, "vmhwm": 2**28, "stages": [{"stage": "tpdn", "seconds": 2.5, "input": 50, "removed": 1}]}
    totals = stage_totals([earlier, now])["tpdn"]
    assert totals["seconds"] == 2.5  # this run's work only
    assert totals["input"] == 150 and totals["removed"] == 6  # what the output holds: every task
