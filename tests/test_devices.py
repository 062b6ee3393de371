"""The GPU path on a machine without one: CUDA devices are checked before any work, tasks of
one process take turns on an accelerator, and cluster tasks hold a declared GPU resource."""
from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from pcstream.engine import RunOptions
from pcstream.engine.plan import make_plan, survey
from pcstream.engine.schedule import GPU_RESOURCE, Executor, task_resources
from pcstream.errors import InputError
from pcstream.extras import cuda_problem
from pcstream.stages import cuda_devices, get_stage

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "data" / "part_scan.laz"
torch = pytest.importorskip("torch")
no_cuda = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")


def test_the_cuda_devices_a_run_asks_for_come_from_the_stage_options() -> None:
    stages = [get_stage("tpdn"), get_stage("punet")]
    assert cuda_devices(stages, {}) == [] == cuda_devices(stages, {"punet": {"device": "auto"}})
    assert cuda_devices(stages, {"punet": {"device": "cuda:1"}}) == ["cuda:1"]
    assert get_stage("tpdn").device is None  # a CPU-only stage


@no_cuda
def test_a_cuda_device_that_is_not_there_is_refused_before_any_work(tmp_path: Path) -> None:
    out = tmp_path / "dense.laz"
    done = subprocess.run([sys.executable, "-m", "pcstream", "upsample", str(EXAMPLE), "-o", str(out), "--device",
                           "cuda", "-q"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "device cuda: asked for, but here: torch sees no CUDA device" in lines[0]
    assert list(tmp_path.iterdir()) == []
    assert cuda_problem("cuda:0") is not None


@no_cuda
def test_the_api_refuses_a_missing_cuda_device_by_name() -> None:
    import pcstream

    xyz = np.random.default_rng(0).random((600, 3))
    with pytest.raises(InputError, match=r"device cuda:0: torch sees no CUDA device"):
        pcstream.upsample(xyz, device="cuda:0")


def test_a_run_on_a_cuda_device_plans_one_process_for_it() -> None:
    sv = survey([str(EXAMPLE)])
    stages = [get_stage("tpdn"), get_stage("punet")]
    for memory in ("1GiB", "3GiB"):
        plan = make_plan(sv, stages, RunOptions(memory=memory, stage_options={"punet": {"device": "cuda"}}), cores=4)
        assert plan.workers <= 1 and (plan.workers == 0 or plan.threaded)


def test_tasks_of_one_process_take_turns_on_an_accelerator() -> None:
    from pcstream.upsampling.infer import device_turn

    assert device_turn("cuda:3") is device_turn("cuda:3") is not device_turn("cuda:4")
    with device_turn("cpu"), device_turn("cpu"):  # nothing held on the CPU
        pass
    inside, most = [0], [0]

    def batch() -> None:
        with device_turn("cuda:3"):
            inside[0] += 1
            most[0] = max(most[0], inside[0])
            time.sleep(0.05)
            inside[0] -= 1

    threads = [threading.Thread(target=batch) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert most[0] == 1


class _Counter:
    """How many tasks of this process are inside :meth:`hold` at once, at most."""

    def __init__(self) -> None:
        self.lock, self.inside, self.most = threading.Lock(), 0, 0

    def hold(self, n: int) -> int:
        with self.lock:
            self.inside += 1
            self.most = max(self.most, self.inside)
        time.sleep(0.2)
        with self.lock:
            self.inside -= 1
        return n


_COUNTER = _Counter()  # the in-process cluster's tasks reach it by the function's module


def _hold(n: int) -> int:
    return _COUNTER.hold(n)


_BARRIER = threading.Barrier(2, timeout=30)


def _meet(n: int) -> int:
    _BARRIER.wait()  # returns only once another task waits too: they run at once
    return n


def test_cluster_tasks_hold_one_declared_gpu_each() -> None:
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False, resources={GPU_RESOURCE: 1},
                      dashboard_address=None) as cluster, Client(cluster, set_as_default=False) as client:
        assert task_resources(client, []) is None and task_resources(None, ["cuda"]) is None
        resources = task_resources(client, ["cuda"])
        assert resources == {GPU_RESOURCE: 1}
        done = dict(Executor(client).map(_hold, [0, 1, 2, 3], keys=list("abcd"), resources=resources))
        assert sorted(done) == [0, 1, 2, 3] and _COUNTER.most == 1  # the worker's two threads take turns
        assert sorted(dict(Executor(client).map(_meet, [0, 1], keys=["e", "f"]))) == [0, 1]  # without: both at once
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster, set_as_default=False) as client:
        assert task_resources(client, ["cuda"]) is None  # no worker declares a GPU


@no_cuda
def test_a_cluster_whose_workers_lack_the_cuda_device_is_refused_naming_them() -> None:
    from distributed import Client, LocalCluster

    from pcstream.engine.schedule import check_devices

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster, \
            Client(cluster, set_as_default=False) as client:
        check_devices([], client)  # nothing asked for: nothing to check
        address = next(iter(client.scheduler_info()["workers"]))
        with pytest.raises(InputError, match=rf"device cuda: asked for, but {address}: torch sees no CUDA device"):
            check_devices(["cuda"], client)
