"""Memory: the job's summed peak RSS stays under --memory and flat in the input size; a budget
that cannot hold one minimal tile is refused before any work; the plan counts per-thread
working memory; a worker the nanny keeps killing ends the run with an actionable error
instead of distributed's KilledWorker; a small budget runs the tasks in this process, whose
watchdog stops the run past the budget with the same kind of error."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace
from functools import partial
from pathlib import Path

import dask
import numpy as np
import pytest

from pcstream.engine import RunOptions, run
from pcstream.engine.plan import CLIENT_MIB, MIB, SAFETY, TERMINATE_FRACTION, make_plan, survey
from pcstream.engine.schedule import executor, in_process_limit
from pcstream.engine.tasks import vm_rss
from pcstream.errors import InputError, ProcessingError
from pcstream.stages import get_stage
from pcstream.testing import replicate
from pcstream.upsampling.infer import BATCH_PATCHES, BYTES_PER_PATCH_POINT
from pcstream.upsampling.registry import get_upsampler
from pcstream.upsampling.surface import BLOCK_BYTES

# each run in a fresh interpreter: VmHWM counts from the process start, so pytest's own memory stays out
RUN = """
import json, sys
from pcstream.engine import run
if __name__ == "__main__":
    report = run(sys.argv[1], sys.argv[2], stages=("none",), memory="512MiB", quiet=True)
    print(json.dumps({"points": report["output_points"], "peaks": report["peak_rss_bytes"]}))
"""


def _summed_peak(src: Path, dst: Path) -> tuple[int, dict[str, int], int]:
    """(points written, peak RSS per process, their sum) of a LocalCluster identity run."""
    out = subprocess.run([sys.executable, "-c", RUN, str(src), str(dst)], check=True, capture_output=True, text=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    return result["points"], result["peaks"]["processes"], result["peaks"]["total"]


@pytest.mark.slow
def test_summed_peak_rss_stays_under_budget_and_flat_in_input_size(tmp_path: Path, shared) -> None:
    src = shared("las", "autzen_trim.laz")  # 110,000 points
    peaks = {}
    for copies in (46, 184):  # 5.06 M and 4 x that, 20.24 M points
        path = tmp_path / f"x{copies}.las"
        replicate(src, path, copies)
        points, processes, total = _summed_peak(path, tmp_path / "out.las")
        assert points == copies * 110_000
        assert len(processes) >= 2  # the client and at least one worker process
        assert total < 512 * MIB, processes
        peaks[copies] = total
        path.unlink()
    assert abs(peaks[184] / peaks[46] - 1) <= 0.15, peaks


def test_a_budget_below_one_minimal_tile_is_refused_naming_what_it_needs(shared) -> None:
    sv = survey([str(shared("las", "autzen_trim.laz"))])
    stages = [get_stage("none")]
    with pytest.raises(InputError, match=r"memory: 200MiB is too small for one minimal tile of 2,048 points") as info:
        make_plan(sv, stages, RunOptions(stages=("none",), memory="200MiB"), cores=2)
    need = int(re.search(r"needs at least ([\d,]+) MiB", str(info.value)).group(1).replace(",", ""))
    assert 200 < need < 1024
    plan = make_plan(sv, stages, RunOptions(stages=("none",), memory=f"{need + 1}MiB"), cores=2)
    assert plan.est_total <= plan.budget and len(plan.tasks) >= 1
    assert plan.workers == 0  # that little fits only with the tasks in this process
    with pytest.raises(InputError, match=r"too small"):  # a worker process costs more
        make_plan(sv, stages, RunOptions(stages=("none",), memory=f"{need + 1}MiB", workers=1, threads=1), cores=2)


EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "data" / "part_scan.laz"


@pytest.mark.parametrize("memory", ["1GiB", "2GiB"])
def test_punet_plans_count_each_compute_threads_inference_batch(memory: str) -> None:
    options = RunOptions(memory=memory, stages=("tpdn", "punet"))
    stages = [get_stage(s) for s in options.stages]
    plan = make_plan(survey([str(EXAMPLE)]), stages, options, cores=2)
    punet = get_stage("punet")
    batch = BATCH_PATCHES * get_upsampler("punet").patch_size * BYTES_PER_PATCH_POINT
    assert punet.thread_bytes >= max(batch, BLOCK_BYTES) >= 25 * MIB  # an inference batch or a projection block
    rows = plan.est_rows
    per_stage = [s.bytes_per_point * rows + s.thread_bytes * plan.task_threads for s in stages]
    assert plan.task_bytes(rows) >= max(per_stage)  # the stages' working sets, one at a time
    assert plan.est_worker == plan.worker_fixed + plan.threads * plan.task_bytes(rows)
    assert plan.est_total <= plan.budget * SAFETY
    kill = plan.memory_limit * TERMINATE_FRACTION
    if plan.threaded:  # the one worker's threads are this process's: stopped past the whole budget
        assert plan.est_total < kill <= plan.budget + 1
    else:  # the nanny kills past each worker's share of the budget, above the estimate
        assert plan.est_worker < kill and plan.client_bytes + plan.workers * kill <= plan.budget + plan.workers


def test_stages_working_sets_are_not_added_and_thread_memory_shrinks_tasks() -> None:
    options = RunOptions(memory="1GiB", stages=("tpdn", "punet"), workers=1, threads=1)
    sv = survey([str(EXAMPLE)])
    tpdn, punet = get_stage("tpdn"), get_stage("punet")
    plan = make_plan(sv, [tpdn, punet], options, cores=2)
    lighter = make_plan(sv, [tpdn, replace(punet, thread_bytes=0.0)], options, cores=2)
    summed = make_plan(sv, [replace(tpdn, bytes_per_point=tpdn.bytes_per_point + punet.bytes_per_point,
                                    thread_bytes=max(tpdn.thread_bytes, punet.thread_bytes),
                                    imports=punet.imports)], options, cores=2)
    assert plan.task_threads == 2
    assert plan.task_bytes(10_000) - lighter.task_bytes(10_000) <= 2 * punet.thread_bytes
    assert summed.task_bytes(10_000) > plan.task_bytes(10_000)
    assert summed.est_rows <= plan.est_rows <= lighter.est_rows


def test_a_memory_too_small_for_the_inference_batches_is_refused_up_front() -> None:
    options = RunOptions(memory="400MiB", stages=("punet",))
    with pytest.raises(InputError, match=r"too small .* needs at least"):
        make_plan(survey([str(EXAMPLE)]), [get_stage("punet")], options, cores=2)


def test_a_task_over_the_memory_limit_fails_with_an_actionable_error(tmp_path: Path) -> None:
    limit = 300 * MIB
    with executor("local", workers=1, threads=1, memory_limit=limit, retries=0, store=tmp_path) as ex:
        # workers keep glibc's adaptive mmap threshold (no trim threshold), one arena, one BLAS thread
        # (os.getenv travels by reference: the installed-package CI run cannot import tests/)
        environ = {name: list(ex.client.run(partial(os.getenv, name)).values())
                   for name in ("MALLOC_TRIM_THRESHOLD_", "MALLOC_ARENA_MAX", "OMP_NUM_THREADS")}
        assert environ == {"MALLOC_TRIM_THRESHOLD_": [None], "MALLOC_ARENA_MAX": ["1"], "OMP_NUM_THREADS": ["1"]}
        # and no statistical profiler stealing the GIL from the compute threads
        profiling = ex.client.run(partial(dask.config.get, "distributed.worker.profile.enabled"))
        assert list(profiling.values()) == [False]
        small = dict(ex.map(np.ones, [1_000], keys=["small"]))
        assert small[1_000].shape == (1_000,)
        with pytest.raises(ProcessingError, match=r"died every time .* 300 MiB memory limit.* larger --memory"):
            list(ex.map(np.ones, [80_000_000], keys=["hog"]))  # 610 MiB of float64


def test_a_plan_whose_halo_dominates_says_so() -> None:
    sv = survey([str(EXAMPLE)])
    stages = [get_stage("tpdn"), get_stage("punet")]
    roomy = make_plan(sv, stages, RunOptions(memory="4GiB"), cores=2)
    assert roomy.advice is None and "note:" not in roomy.describe()
    cramped = make_plan(sv, stages, RunOptions(memory="4GiB", tile_points=3_000), cores=2)
    assert cramped.halo_fraction > 2.0
    assert cramped.advice is not None and "larger --memory" in cramped.advice
    assert cramped.describe().endswith(f"note: {cramped.advice}")


def test_a_cloud_of_one_repeated_point_plans_and_runs(tmp_path: Path) -> None:
    # no extent: the halo estimate blew the minimal tile up past any budget ("needs 10,067 MiB")
    src, out = tmp_path / "same.xyz", tmp_path / "out.xyz"
    np.savetxt(src, np.tile([5000.0, 7000.0, 100.0], (500, 1)), fmt="%.3f")
    report = run(src, out, stages=("tpdn", "punet"), scheduler="sync", memory="4GiB", quiet=True)
    assert report["input_points"] == 500 and report["output_points"] == 2000  # TPDn keeps all, PU-Net ×4


def test_the_disk_estimate_counts_what_the_tpdn_partial_pass_carries() -> None:
    options = RunOptions(memory="2GiB", stages=("tpdn",))
    sv = survey([str(EXAMPLE)])
    tpdn = get_stage("tpdn")
    plan = make_plan(sv, [tpdn], options, cores=2)
    bare = make_plan(sv, [replace(tpdn, global_stat=replace(tpdn.global_stat, carry_bytes=0.0))], options, cores=2)
    assert np.array_equal(plan.rows, bare.rows) and tpdn.global_stat.carry_bytes == 32.0
    assert abs(plan.est_disk - bare.est_disk - 32.0 * plan.rows.sum()) <= 1
    assert f"temporary disk: up to {plan.est_disk / MIB:,.0f} MiB" in plan.describe()


def test_a_small_budget_runs_the_tasks_in_this_process_for_bigger_tiles(shared) -> None:
    """Without --workers / --threads the plan may run the tasks here: no worker process's fixed
    cost, so bigger tiles and less halo when the budget is what limits the tiles."""
    sv = survey([str(shared("las", "lone-star.laz"))])
    stages = [get_stage("tpdn"), get_stage("punet")]
    small = make_plan(sv, stages, RunOptions(memory="1GiB"), cores=2)
    forced = make_plan(sv, stages, RunOptions(memory="1GiB", workers=1, threads=1), cores=2)
    assert small.workers == 0 and forced.workers == 1
    assert small.est_rows > forced.est_rows and small.halo_fraction < forced.halo_fraction
    assert small.client_bytes == small.est_total <= small.budget * SAFETY
    assert small.memory_limit * TERMINATE_FRACTION == pytest.approx(small.budget, abs=1)  # the watchdog's line
    assert "the tasks run in this process" in small.describe()
    roomy = make_plan(sv, stages, RunOptions(memory="1.6GiB"), cores=2)
    assert roomy.workers >= 1 and roomy.workers * roomy.threads == 2  # two tasks at a time beat one


def test_an_in_process_run_past_its_memory_limit_stops_with_an_actionable_error() -> None:
    limit = vm_rss() + 300 * MIB  # above what this test process already holds
    with executor("sync", workers=0, threads=1, memory_limit=int(limit / TERMINATE_FRACTION), retries=0,
                  store=Path(".")) as ex:
        assert dict(ex.map(np.ones, [1_000], keys=["small"]))[1_000].shape == (1_000,)
        with pytest.raises(ProcessingError, match=r"80000000: this process reached [\d,]+ MiB running it, past 95% "
                                                  r"of its [\d,]+ MiB memory limit; rerun with a larger --memory"):
            list(ex.map(_hold, [80_000_000], keys=["hog"]))  # 610 MiB of float64
        assert list(ex.map(_hold, [1_000], keys=["after"])) == [(1_000, 1_000.0)]  # the watch is over
    assert signal.getsignal(signal.SIGUSR1) is signal.SIG_DFL


def _hold(n: int) -> float:
    values = np.ones(n)
    time.sleep(0.5)  # longer than the watchdog's poll
    return float(values.sum())


def test_a_local_run_whose_budget_fits_no_worker_runs_in_this_process(tmp_path: Path, shared) -> None:
    src = shared("las", "autzen_trim.laz")
    sv = survey([str(src)])
    with pytest.raises(InputError, match=r"needs at least ([\d,]+) MiB") as info:
        make_plan(sv, [get_stage("none")], RunOptions(stages=("none",), memory="200MiB"), cores=2)
    need = int(re.search(r"needs at least ([\d,]+) MiB", str(info.value)).group(1).replace(",", ""))
    report = run(src, tmp_path / "out.laz", stages=("none",), memory=f"{need + 16}MiB", quiet=True)
    assert "the tasks run in this process" in report["plan"]
    assert report["output_points"] == 110_000
    assert list(report["peak_rss_bytes"]["processes"]) == [next(iter(report["peak_rss_bytes"]["processes"]))]


def test_the_reported_client_peak_is_the_runs_not_the_callers(tmp_path: Path, shared) -> None:
    """A program that held 800 MB before calling run(): the report's client peak does not
    count it (the process's peak is started afresh at the run's start). In a process of its
    own, so that what this test session holds does not count either."""
    src = shared("las", "simple.las")
    code = (f"import json, numpy as np\nfrom pcstream.engine import run\nballast = np.ones(100_000_000)\ndel ballast\n"
            f"report = run({str(src)!r}, {str(tmp_path / 'out.las')!r}, stages=('none',), scheduler='sync', quiet=True)\n"
            "print(json.dumps(report['peak_rss_bytes']['processes']))")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    peaks = json.loads(done.stdout.strip().splitlines()[-1])
    client = next(v for k, v in peaks.items() if k.startswith("client"))
    assert client < 600 * 2**20


def _meet(barrier: threading.Barrier, n: int) -> tuple[int, str]:
    barrier.wait()  # returns only once another task waits too: they run at once
    return n, threading.current_thread().name


def test_a_threaded_executor_runs_its_tasks_at_once_on_threads_of_this_process() -> None:
    barrier = threading.Barrier(2, timeout=30)
    with executor("threads", workers=1, threads=2, memory_limit=0, retries=0, store=Path(".")) as ex:
        assert ex.client is None
        results = dict(ex.map(_meet, list(range(4)), barrier, keys=[str(i) for i in range(4)]))
    assert sorted(results) == [0, 1, 2, 3] and all(results[n][0] == n for n in results)
    assert {name for _, name in results.values()} == {"pcstream-task-0", "pcstream-task-1"}


def _fail_one(n: int) -> int:
    time.sleep(0.05 if n == 0 else 0.5)
    if n == 0:
        raise ValueError("task 0 failed")
    return n


def test_a_threaded_task_error_reaches_the_caller_once_the_tasks_in_flight_end() -> None:
    # the other task's writes must be over before the caller removes the tile store
    with executor("threads", workers=1, threads=2, memory_limit=0, retries=0, store=Path(".")) as ex:
        with pytest.raises(ValueError, match="task 0 failed"):
            list(ex.map(_fail_one, [0, 1, 2, 3], keys=list("0123")))
    assert not [t for t in threading.enumerate() if t.name.startswith("pcstream-task-")]


def test_a_threaded_run_past_its_memory_limit_stops_naming_the_tasks_in_flight() -> None:
    limit = vm_rss() + 300 * MIB
    with executor("threads", workers=1, threads=2, memory_limit=int(limit / TERMINATE_FRACTION), retries=0,
                  store=Path(".")) as ex:
        with pytest.raises(ProcessingError, match=r"(80000000 and 1000|1000 and 80000000|80000000): this process "
                                                  r"reached [\d,]+ MiB running it, past 95% of its"):
            list(ex.map(_hold, [80_000_000, 1_000], keys=["hog", "small"]))


def test_an_in_process_limit_leaves_aside_what_the_caller_held_before_the_run() -> None:
    assert in_process_limit(2**30, 0) == in_process_limit(2**30, CLIENT_MIB * MIB) == 2**30
    assert in_process_limit(2**30, CLIENT_MIB * MIB + 5 * 2**30) == 6 * 2**30  # a notebook's own 5 GiB
    assert in_process_limit(0, 8 * 2**30) == 0  # no limit stays no limit


def test_a_local_plan_of_one_worker_runs_on_threads_here_with_the_bytes_of_sync(tmp_path: Path, shared) -> None:
    src = shared("las", "autzen_trim.laz")
    options = dict(stages=("sor",), memory="1GiB", quiet=True)
    threaded = run(src, tmp_path / "threads.laz", **options)
    assert "on threads of its own" in threaded["plan"] and threaded["tiles"]["tasks"] > 1
    assert len(threaded["peak_rss_bytes"]["processes"]) == 1  # no worker process
    run(src, tmp_path / "sync.laz", scheduler="sync", **options)
    assert (tmp_path / "threads.laz").read_bytes() == (tmp_path / "sync.laz").read_bytes()
    forced = run(src, tmp_path / "worker.laz", workers=1, **options)  # asked for: a worker process
    assert any(k.startswith("worker") for k in forced["peak_rss_bytes"]["processes"])
    assert (tmp_path / "worker.laz").read_bytes() == (tmp_path / "sync.laz").read_bytes()
