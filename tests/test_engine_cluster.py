"""Real Dask schedulers: a LocalCluster under a memory budget, a `dask scheduler` with two
`dask worker` processes on 127.0.0.1, a dead address, Ctrl-C leaving no worker behind."""
from __future__ import annotations

import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import psutil
import pytest

from pcstream.engine import run
from pcstream.errors import InputError
from pcstream.testing import dask_cluster as start_cluster
from pcstream.testing import default_sigint, free_port

COMMON = dict(stages=("none",), tile_points=11_000, quiet=True)


def _sync_output(src: Path, out: Path) -> bytes:
    run(src, out, scheduler="sync", memory="1GiB", **COMMON)
    return out.read_bytes()


def _hold_port(port: int) -> socket.socket | None:
    """A listening socket on ``port`` (None when something else holds it already)."""
    s = socket.socket()
    try:
        s.bind(("0.0.0.0", port))
    except OSError:
        s.close()
        return None
    s.listen()
    return s


def test_local_cluster_stays_under_the_budget_and_matches_sync(tmp_path: Path, shared) -> None:
    src = shared("las", "autzen_trim.laz")
    held = _hold_port(8787)  # another cluster's dashboard: the run neither fails nor warns
    try:  # a process of its own, as a user runs it: the client's memory is the run's, not this test session's
        done = subprocess.run([sys.executable, "-W", "error", "-m", "pcstream", "run", str(src), "-o",
                               str(tmp_path / "local.laz"), "--memory", "1GiB", "--report", str(tmp_path / "report.json"),
                               "--stages", "none", "--tile-points", str(COMMON["tile_points"]), "--workers", "1",
                               "-q"],
                              capture_output=True, text=True, timeout=600)
    finally:
        if held is not None:
            held.close()
    assert done.returncode == 0 and not done.stderr.strip(), done.stderr
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["tiles"]["tasks"] >= 8
    assert any(k.startswith("worker") for k in report["peak_rss_bytes"]["processes"])
    assert 0 < report["peak_rss_bytes"]["total"] < 2**30
    assert report["config"]["memory"] == "1GiB" and (tmp_path / "report.json").exists()
    assert (tmp_path / "local.laz").read_bytes() == _sync_output(src, tmp_path / "sync.laz")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["local.laz", "report.json", "sync.laz"]


@pytest.fixture
def dask_cluster(tmp_path: Path) -> Iterator[str]:
    """A `dask scheduler` and two one-thread `dask worker` processes; their address."""
    with start_cluster(tmp_path) as (address, _):
        yield address


@pytest.mark.slow
def test_remote_scheduler_with_two_workers_matches_sync(tmp_path: Path, shared, dask_cluster: str) -> None:
    src = shared("las", "autzen_trim.laz")
    report = run(src, tmp_path / "remote.laz", scheduler=dask_cluster, memory="1GiB", **COMMON)
    assert sum(k.startswith("worker") for k in report["peak_rss_bytes"]["processes"]) == 2
    assert (tmp_path / "remote.laz").read_bytes() == _sync_output(src, tmp_path / "sync.laz")


def test_a_dead_scheduler_address_fails_within_10_s(tmp_path: Path, shared) -> None:
    start = time.monotonic()
    with pytest.raises(InputError, match="cannot reach tcp://127.0.0.1"):
        run(shared("las", "simple.las"), tmp_path / "o.las", scheduler=f"tcp://127.0.0.1:{free_port()}", **COMMON)
    assert time.monotonic() - start < 10
    assert list(tmp_path.iterdir()) == []


SCRIPT = """
import sys
from pcstream.engine import run
if __name__ == "__main__":
    run(sys.argv[1], sys.argv[2], stages=("none",), tile_points=200, memory="1GiB", quiet=True)
"""


@pytest.mark.slow
def test_ctrl_c_stops_the_local_cluster_and_its_workers(tmp_path: Path, shared) -> None:
    src = shared("las", "simple.las")
    script = tmp_path / "run_local.py"
    script.write_text(SCRIPT)
    proc = subprocess.Popen([sys.executable, str(script), str(src), str(tmp_path / "o.las")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=default_sigint)
    parent = psutil.Process(proc.pid)
    deadline = time.monotonic() + 60
    while not [c for c in parent.children(recursive=True) if "spawn" in " ".join(c.cmdline())]:
        assert time.monotonic() < deadline and proc.poll() is None, proc.communicate()
        time.sleep(0.1)
    workers = parent.children(recursive=True)
    start = time.monotonic()
    os.kill(proc.pid, signal.SIGINT)
    proc.communicate(timeout=30)
    assert time.monotonic() - start < 15 and proc.returncode != 0
    time.sleep(0.5)
    assert not [w for w in workers if w.is_running() and w.status() != psutil.STATUS_ZOMBIE]
    assert not (tmp_path / "o.las").exists()


SLOW_STAGE = """
import time
import pcstream.stages as stages


def _slow(xyz, attrs, ctx):
    time.sleep(0.4)
    return stages.StageResult()


stages.SLOW = stages.Stage(name="slow", summary="identity, 0.4 s per tile (resilience test)", run=_slow,
                           halo=lambda spacing: 0.0, bytes_per_point=0.0)
stages.STAGE_MODULES["slow"] = "pcstream.stages:SLOW"
"""


def test_a_worker_killed_mid_run_does_not_fail_the_job(tmp_path: Path, shared,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    import pcstream.stages

    preload = tmp_path / "slow_stage.py"
    preload.write_text(SLOW_STAGE)
    exec(compile(SLOW_STAGE, str(preload), "exec"), {})  # the same stage in this (client) process
    monkeypatch.setattr(pcstream.stages, "STAGE_MODULES", dict(pcstream.stages.STAGE_MODULES))
    pcstream.stages.STAGE_MODULES["slow"] = "pcstream.stages:SLOW"
    src = shared("las", "autzen_trim.laz")
    options = dict(stages=("slow",), tile_points=5_000, quiet=True, memory="1GiB")
    with start_cluster(tmp_path, "--preload", str(preload)) as (address, procs):
        from distributed import Client

        with Client(address, timeout="20s", set_as_default=False) as client:
            victim = sorted(client.run(os.getpid).values())[0]
        store = tmp_path / "store"
        outcome: dict[str, object] = {}
        worker = threading.Thread(target=lambda: outcome.update(report=run(
            src, tmp_path / "remote.laz", scheduler=address, tile_store=str(store), **options)))
        worker.start()
        deadline = time.monotonic() + 60
        while len(list(store.glob("results/tile-*/*.done.json"))) < 3:
            assert time.monotonic() < deadline and worker.is_alive()
            time.sleep(0.05)
        os.kill(victim, signal.SIGKILL)
        done_at_kill = len(list(store.glob("results/tile-*/*.done.json")))
        worker.join(timeout=120)
        assert not worker.is_alive() and "report" in outcome
    report = outcome["report"]
    assert isinstance(report, dict) and report["tiles"]["tasks"] >= 16
    assert done_at_kill < report["tiles"]["tasks"]  # killed mid-run, with tasks left to do
    assert report["tiles"]["workers_lost"] == 1  # the nanny's restarted worker has a new address
    assert report["tiles"]["retries"] >= 1  # the task it was running, run again elsewhere
    assert not psutil.pid_exists(victim) or psutil.Process(victim).status() == psutil.STATUS_ZOMBIE
    # in this test session's process, whose resident memory is the whole session's: room for it
    local = run(src, tmp_path / "local.laz", scheduler="sync", **{**options, "memory": "8GiB"})
    assert report["output_points"] == local["output_points"] == 110_000
    assert (tmp_path / "remote.laz").read_bytes() == (tmp_path / "local.laz").read_bytes()


@pytest.fixture
def threaded_client() -> Iterator[object]:
    """A distributed.Client on an in-process LocalCluster of two one-thread workers."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster, set_as_default=False) as client:
        yield client


def _scheduler_transitions(client: object) -> int:
    return int(client.run_on_scheduler(lambda dask_scheduler: len(dask_scheduler.transition_log)))  # type: ignore[attr-defined]


def test_run_on_a_users_client_matches_sync_and_leaves_it_open(tmp_path: Path, shared, threaded_client) -> None:
    import pcstream

    src = shared("las", "autzen_trim.laz")
    before = _scheduler_transitions(threaded_client)
    pcstream.run(src, tmp_path / "client.laz", client=threaded_client, memory="1GiB", **COMMON)
    assert _scheduler_transitions(threaded_client) > before  # the tiles ran there
    assert threaded_client.status == "running"  # type: ignore[attr-defined]
    assert (tmp_path / "client.laz").read_bytes() == _sync_output(src, tmp_path / "sync.laz")


def test_run_uses_the_current_default_client(tmp_path: Path, shared, threaded_client) -> None:
    import pcstream

    src = shared("las", "autzen_trim.laz")
    threaded_client.as_current()  # type: ignore[attr-defined]
    from distributed import Client

    with Client(threaded_client.scheduler.address, set_as_default=True) as default:  # type: ignore[attr-defined]
        before = _scheduler_transitions(default)
        pcstream.run(src, tmp_path / "default.laz", memory="1GiB", **COMMON)
        assert _scheduler_transitions(default) > before


def test_run_inside_a_dask_task_runs_in_that_task(tmp_path: Path, shared, threaded_client) -> None:
    import pcstream

    src = shared("las", "autzen_trim.laz")

    def job(dst: str) -> int:
        return int(pcstream.run(src, dst, memory="1GiB", **COMMON)["output_points"])

    written = threaded_client.submit(job, str(tmp_path / "task.laz")).result(timeout=300)  # type: ignore[attr-defined]
    assert written > 0
    assert (tmp_path / "task.laz").read_bytes() == _sync_output(src, tmp_path / "sync.laz")


def test_a_closed_client_is_refused_before_any_work(tmp_path: Path, shared) -> None:
    from distributed import Client, LocalCluster

    import pcstream

    with LocalCluster(n_workers=1, processes=False, dashboard_address=None) as cluster:
        client = Client(cluster, set_as_default=False)
        client.close()
    with pytest.raises(InputError, match="client: the distributed.Client is closed"):
        pcstream.run(shared("las", "simple.las"), tmp_path / "out.las", client=client)
    with pytest.raises(InputError, match="client: expected a distributed.Client, got str"):
        pcstream.run(shared("las", "simple.las"), tmp_path / "out.las", client="tcp://127.0.0.1:1")
    assert list(tmp_path.iterdir()) == []


def test_relative_paths_work_on_workers_running_elsewhere(tmp_path: Path, shared) -> None:
    here, elsewhere = tmp_path / "here", tmp_path / "elsewhere"
    here.mkdir()
    elsewhere.mkdir()
    (here / "in.laz").write_bytes(shared("las", "autzen_trim.laz").read_bytes())
    with start_cluster(tmp_path, cwd=elsewhere) as (address, procs):
        done = subprocess.run([sys.executable, "-m", "pcstream", "run", "in.laz", "-o", "out.laz", "--scheduler", address,
                               "--memory", "1GiB", "--stages", "none", "--tile-points", str(COMMON["tile_points"]), "-q"],
                              cwd=here, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert (here / "out.laz").read_bytes() == _sync_output(here / "in.laz", tmp_path / "sync.laz")
    assert sorted(p.name for p in here.iterdir()) == ["in.laz", "out.laz"]  # no store, no probe left
    assert list(elsewhere.iterdir()) == []


class _FakeClient:
    """A client whose workers write the probe where this process cannot read it."""

    def __init__(self, answer: str) -> None:
        self.answer = answer

    def run(self, function: object, directory: str, token: str) -> dict[str, str]:
        return {"tcp://10.0.0.9:4000": self.answer}


@pytest.mark.parametrize("answer, needle", [
    ("/nonexistent/.pcstream-probe-x", "on a filesystem this process does not see"),
    ("error: Permission denied", "cannot write in"),
])
def test_the_store_probe_names_workers_that_do_not_share_it(tmp_path: Path, answer: str, needle: str) -> None:
    from pcstream.engine.schedule import _probe_store
    from pcstream.tiling.location import Location

    with pytest.raises(InputError, match=needle) as caught:
        _probe_store(_FakeClient(answer), "tcp://10.0.0.1:8786", Location(tmp_path / ".out.laz.tiles"))
    assert "tcp://10.0.0.9:4000" in str(caught.value) and str(tmp_path) in str(caught.value)


def _cluster_client(memory_limit: str) -> Iterator[object]:
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None,
                      memory_limit=memory_limit) as cluster, Client(cluster, set_as_default=False) as client:
        yield client


def test_workers_too_small_for_one_tile_are_refused_in_one_line(tmp_path: Path, shared) -> None:
    import pcstream

    src = shared("las", "autzen_trim.laz")
    for client in _cluster_client("40MiB"):
        with pytest.raises(InputError, match=r"scheduler: the cluster's workers \(memory limit 40 MiB, 1 thread"):
            pcstream.run(src, tmp_path / "out.laz", client=client,
                         stages=("tpdn", "smooth"), memory="2GiB", quiet=True, dry_run=True)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("pause, fill", [(0.8, 0.70), (0.5, 0.40), (False, 0.85)])
def test_tasks_are_sized_below_the_workers_pause_threshold(tmp_path: Path, pause: object, fill: float) -> None:
    import dask

    from pcstream.engine.schedule import remote_shape
    from pcstream.tiling.location import Location

    with dask.config.set({"distributed.worker.memory.pause": pause}):  # the in-process workers' config
        for client in _cluster_client("1GiB"):
            shape = remote_shape("", Location(tmp_path / "store"), client)
    assert (shape.workers, shape.threads, shape.memory_limit) == (2, 1, 2**30)
    assert shape.fill == pytest.approx(fill)  # 10 % below the pause, as below the nanny's kill at 95 %


def test_worker_limits_above_the_budget_are_warned_and_shown_in_the_plan(tmp_path: Path, shared) -> None:
    import logging

    import pcstream

    src = shared("las", "autzen_trim.laz")
    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append  # type: ignore[method-assign]
    logger = logging.getLogger("pcstream")
    logger.addHandler(handler)
    try:
        for client in _cluster_client("3GiB"):
            report = pcstream.run(src, tmp_path / "out.laz", client=client,
                                  stages=("tpdn",), memory="1GiB", quiet=True, dry_run=True)
    finally:
        logger.removeHandler(handler)
    assert any("6,144 MiB in all, more than --memory 1GiB" in r.getMessage() for r in records)
    assert "limit 3,072 MiB" in report["plan"]


def test_a_cluster_without_workers_stops_in_one_line_and_keeps_the_store(tmp_path: Path, shared) -> None:
    src = shared("las", "autzen_trim.laz")  # before any process starts: a skip leaves none behind
    with start_cluster(tmp_path, "--no-nanny") as (address, procs):
        out = tmp_path / "out.laz"
        store = tmp_path / ".out.laz.tiles"
        run = subprocess.Popen([sys.executable, "-m", "pcstream", "run", str(src), "-o",
                                str(out), "--scheduler", address, "--stages", "tpdn", "--memory", "2GiB",
                                "--tile-points", "20000", "--worker-timeout", "3", "-q"],
                               stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 120
        while not store.exists() and time.monotonic() < deadline and run.poll() is None:
            time.sleep(0.2)
        time.sleep(1.0)
        for worker in procs[1:]:
            worker.kill()
            worker.wait()
        started = time.monotonic()
        _, err = run.communicate(timeout=120)
        waited = time.monotonic() - started
    assert run.returncode == 1, err
    assert "no worker for 3 s (--worker-timeout)" in err and "tasks cancelled" in err
    assert f"rm -r '{store}'" in err and "rerun the same command to resume" in err
    assert store.is_dir() and not out.exists()
    assert waited < 30


def test_ctrl_c_on_the_client_cancels_its_tasks_on_a_remote_cluster(tmp_path: Path, shared) -> None:
    from distributed import Client

    src = shared("las", "autzen_trim.laz")  # before any process starts: a skip leaves none behind
    with start_cluster(tmp_path) as (address, procs):
        out = tmp_path / "out.laz"
        store = tmp_path / ".out.laz.tiles"
        run = subprocess.Popen([sys.executable, "-m", "pcstream", "run", str(src),
                                "-o", str(out), "--scheduler", address, "--stages", "tpdn", "--memory", "2GiB",
                                "--tile-points", "20000", "-q"], stderr=subprocess.PIPE, text=True,
                               preexec_fn=default_sigint)
        deadline = time.monotonic() + 120
        with Client(address, timeout="20s", set_as_default=False) as watcher:
            while time.monotonic() < deadline and run.poll() is None and not any(watcher.processing().values()):
                time.sleep(0.2)
            run.send_signal(signal.SIGINT)
            _, err = run.communicate(timeout=60)
            busy = deadline
            for _ in range(50):  # the scheduler forgets the job's tasks within seconds, not at their end
                if not any(watcher.processing().values()) and not watcher.run_on_scheduler(
                        lambda dask_scheduler: [k for k in dask_scheduler.tasks if "pcstream-" in str(k)]):
                    busy = time.monotonic()
                    break
                time.sleep(0.2)
    assert run.returncode == 130, err
    assert busy < deadline, "tasks still on the scheduler 10 s after Ctrl-C"
    assert f"rm -r '{store}'" in err and "MiB) is kept" in err


def test_workers_and_threads_choose_who_runs_the_tasks_not_the_tiles(tmp_path: Path, shared) -> None:
    src = shared("las", "autzen_trim.laz")
    outputs = {}
    for shape in ({}, {"workers": 2}, {"workers": 2, "threads": 1}, {"threads": 2}):
        out = tmp_path / f"{len(outputs)}.laz"
        report = run(src, out, stages=("tpdn", "smooth"), memory="4GiB", quiet=True, **shape)
        outputs[str(shape)] = (out.read_bytes(), report["tiles"]["tasks"])
    assert len({data for data, _ in outputs.values()}) == 1
    assert len({tasks for _, tasks in outputs.values()}) == 1


def _worker_settings() -> dict[str, object]:
    import dask

    return {"pause": dask.config.get("distributed.worker.memory.pause"),
            "spill": dask.config.get("distributed.worker.memory.spill"),
            "profiler": dask.config.get("distributed.worker.profile.enabled"),
            "arenas": os.environ.get("MALLOC_ARENA_MAX"), "trim": os.environ.get("MALLOC_TRIM_THRESHOLD_")}


def test_pcstream_worker_starts_a_dask_worker_with_the_local_clusters_settings(tmp_path: Path, shared) -> None:
    from distributed import Client

    src = shared("las", "autzen_trim.laz")
    with start_cluster(tmp_path, "--memory-limit", "1GiB", tuned=True) as (address, _):
        with Client(address, timeout="20s", set_as_default=False) as client:
            settings = client.run(_worker_settings)
            limits = {w["memory_limit"] for w in client.scheduler_info(n_workers=-1)["workers"].values()}
        report = run(src, tmp_path / "remote.laz", scheduler=address, memory="2GiB", **COMMON)
    assert len(settings) == 2 and limits == {2**30}  # the dask worker options passed on
    assert all(s == {"pause": False, "spill": False, "profiler": False, "arenas": "1", "trim": None}
               for s in settings.values()), settings
    assert report["tiles"]["tasks"] >= 8
    assert (tmp_path / "remote.laz").read_bytes() == _sync_output(src, tmp_path / "sync.laz")


def test_denoise_writes_the_same_bytes_on_sync_a_local_cluster_and_a_remote_one(tmp_path: Path, shared,
                                                                                 dask_cluster: str) -> None:
    src = shared("las", "autzen_trim.laz")
    outputs = {}
    for scheduler in ("sync", "local", dask_cluster):  # the tiling does not depend on who runs the tasks
        out = tmp_path / f"{len(outputs)}.laz"
        report = run(src, out, scheduler=scheduler, stages=("tpdn", "smooth"), memory="2GiB", quiet=True)
        outputs[scheduler] = (out.read_bytes(), report["tiles"]["tasks"])
    assert len({data for data, _ in outputs.values()}) == 1
    assert min(tasks for _, tasks in outputs.values()) >= 2  # tiled, not one task


@pytest.mark.slow
def test_run_writes_the_same_bytes_on_sync_a_local_cluster_and_a_remote_one(tmp_path: Path, shared,
                                                                             dask_cluster: str) -> None:
    src = shared("las", "autzen_trim.laz")
    hashes = set()
    for number, scheduler in enumerate(("sync", "local", dask_cluster)):  # TPDn, smoothing and PU-Net
        out = tmp_path / f"{number}.laz"
        run(src, out, scheduler=scheduler, memory="2GiB", quiet=True)
        hashes.add(hashlib.sha256(out.read_bytes()).hexdigest())
    assert len(hashes) == 1
