"""Where tasks run: in-process (``sync``), a LocalCluster, or a running Dask scheduler.

The LocalCluster runs ``plan.workers`` worker processes (each with a nanny, which lives in
this process: the nanny enforces ``memory_limit`` and restarts a worker that exceeds it),
``plan.threads`` threads each, the scheduler in-process and no dashboard. Workers neither
spill nor pause: a task's results go to the tile store, not to worker memory, so the only
memory action left is the nanny's kill at ``TERMINATE_FRACTION`` of the limit (a paused
worker whose allocator keeps its freed pages would wait for ever). Workers run with one
malloc arena instead of distributed's malloc trim threshold (see :func:`worker_environ`) and
without distributed's statistical profiler (it holds the GIL every 10 ms). A remote
scheduler must serve workers running the same pcstream version that can see the tile
store's path; both are checked before any work is submitted.
"""
from __future__ import annotations

import _thread
import logging
import os
import queue
import signal
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, Protocol

from pcstream import __version__
from pcstream._children import stop_resource_tracker
from pcstream.errors import InputError, ProcessingError
from pcstream.extras import cuda_problem
from pcstream.engine.plan import CLIENT_MIB, MIB, SAFETY, TERMINATE_FRACTION, ClusterShape
from pcstream.engine.tasks import vm_hwm, vm_rss
from pcstream.tiling.location import Location, as_location

log = logging.getLogger("pcstream")

__all__ = ["Executor", "TaskMapper", "NoWorkers", "executor", "remote_shape", "worker_environ", "worker_config",
           "worker_config_environ", "CONNECT_TIMEOUT_S",
           "check_devices", "task_resources", "in_process_limit", "GPU_RESOURCE"]

CONNECT_TIMEOUT_S = 5


def _version() -> str:
    import pcstream

    return pcstream.__version__


def _write_probe(directory: str, token: str) -> str:
    """On a worker: write ``token`` to a new file in ``directory`` (a path or URL); its
    location, or why not."""
    probe = Location(directory) / f".pcstream-probe-{token}-{uuid.uuid4().hex[:12]}"  # one per worker
    try:
        probe.write_bytes(token.encode())
    except (OSError, ImportError, ValueError) as error:  # ImportError: no fsspec driver for the URL there
        return f"error: {getattr(error, 'strerror', None) or error}"
    return probe.url


def _probe_store(client: Any, address: str, store: Location) -> None:
    """:class:`InputError` unless every worker can write a file in the tile store's directory
    that this process then reads back: the same filesystem (or object store), seen at the
    same path."""
    token = uuid.uuid4().hex
    written = client.run(_write_probe, store.parent.url, token)
    problems = {}
    for worker, path in written.items():
        if path.startswith("error: "):
            problems[worker] = f"cannot write in {store.parent} ({path[7:]})"
            continue
        try:
            probe = Location(path)
            seen = probe.read_bytes() == token.encode()
            probe.remove()
        except OSError:
            seen = False
        if not seen:
            problems[worker] = f"writes {store.parent} on a filesystem this process does not see"
    if problems:
        listed = "; ".join(f"{w}: {why}" for w, why in sorted(problems.items()))
        raise InputError(f"scheduler: the workers at {address} must share the tile store's directory with this "
                         f"process (a shared filesystem, the same path): {listed}")


class TaskMapper(Protocol):
    """What a pass over the tasks needs of an :class:`Executor`: ``map``."""

    def map(self, fn: Callable[..., Any], items: Sequence[Any], *args: Any, keys: Sequence[str],
            resources: dict[str, float] | None = None) -> Iterator[tuple[Any, Any]]: ...


GPU_RESOURCE = "GPU"  # the Dask worker resource a GPU task holds: dask worker --resources GPU=1


def check_devices(devices: Sequence[str], client: Any = None) -> None:
    """:class:`InputError` unless every CUDA device of ``devices`` can be used where the tasks
    run: in this process, or on every worker of ``client``'s cluster."""
    for device in devices:
        if client is None:
            problem = cuda_problem(device)
            problems = {} if problem is None else {"here": problem}
        else:
            problems = {w: p for w, p in client.run(cuda_problem, device).items() if p is not None}
        if problems:
            listed = "; ".join(f"{where}: {why}" for where, why in sorted(problems.items()))
            raise InputError(f"device {device}: asked for, but {listed}; run the stage on the CPU (device cpu) or "
                             "let it choose (device auto)")


def task_resources(client: Any, devices: Sequence[str]) -> dict[str, float] | None:
    """The Dask resources each task asks for on ``client``'s cluster: one ``GPU`` when the run
    uses a CUDA device and the workers declare GPUs (so that tasks take turns on each, not
    one per thread), else None."""
    if client is None or not devices:
        return None
    workers = client.scheduler_info(n_workers=-1)["workers"].values()
    return {GPU_RESOURCE: 1} if any(GPU_RESOURCE in (w.get("resources") or {}) for w in workers) else None


class NoWorkers(ProcessingError):
    """The cluster had no worker for ``worker_timeout`` seconds (its tasks were cancelled)."""


class Executor:
    """Runs one function over many items; yields (item, result) as tasks complete.

    memory_limit: the workers' limit in bytes (0: unknown), for the message when a task's
    worker keeps dying. worker_timeout: seconds the cluster may have no worker before
    :class:`NoWorkers` is raised. Leaving a map early (an error, Ctrl-C) cancels its tasks
    that have not finished, on the scheduler too. Without a client the items run here:
    one at a time in this thread, or with ``threads`` > 1 that many at once on threads of
    this process (see :func:`_map_on_threads`); past ``TERMINATE_FRACTION`` of
    ``memory_limit`` (when set) a watchdog stops the run as the nanny would stop a worker:
    this process's resident memory is polled every ``WATCH_S`` seconds.
    """

    def __init__(self, client: Any = None, retries: int = 0, memory_limit: int = 0,
                 worker_timeout: float = 60.0, threads: int = 1) -> None:
        self.client = client
        self.retries = retries
        self.memory_limit = memory_limit
        self.worker_timeout = worker_timeout
        self.threads = threads
        self._seen: set[str] = set()  # every worker address seen while tasks ran

    def map(self, fn: Callable[..., Any], items: Sequence[Any], *args: Any, keys: Sequence[str],
            resources: dict[str, float] | None = None) -> Iterator[tuple[Any, Any]]:
        """``resources``: what each task holds of its worker's Dask resources while it runs
        (e.g. ``{"GPU": 1}``; on a cluster only)."""
        if self.client is None and self.threads > 1 and len(items) > 1:
            yield from _map_on_threads(fn, items, args, self.threads, self.memory_limit)
            return
        if self.client is None:
            for item in items:
                try:
                    with _watchdog(int(self.memory_limit * TERMINATE_FRACTION)):
                        result = fn(*args, item)
                except _OverMemory as over:
                    raise ProcessingError(_over_message(item, over.rss, self.memory_limit)) from None
                yield item, result
            return
        from distributed import CancelledError, KilledWorker, as_completed

        futures = {self.client.submit(fn, *args, item, key=key, retries=self.retries, pure=False,
                                      resources=resources): item
                   for item, key in zip(items, keys)}
        watch = _WorkerWatch(self.client, list(futures), self.worker_timeout, self._seen)
        def no_workers() -> NoWorkers:
            return NoWorkers(f"scheduler: no worker for {self.worker_timeout:g} s (--worker-timeout); "
                             f"{sum(not f.done() or f.cancelled() for f in futures):,} of {len(futures):,} "
                             "tasks cancelled")

        try:
            for future in as_completed(futures, loop=self.client.loop):
                if watch.lost:
                    raise no_workers()
                if future.status == "error":
                    exc = future.exception()
                    if isinstance(exc, KilledWorker):
                        raise ProcessingError(_killed_message(futures[future], self.memory_limit)) from exc
                    raise exc
                try:
                    result = future.result()
                except CancelledError:
                    if watch.lost:  # cancelled by the watch between the check above and here
                        raise no_workers() from None
                    raise
                yield futures[future], result
                future.release()
        finally:
            watch.stop()
            unfinished = [f for f in futures if not f.done()]
            if unfinished:  # an error or Ctrl-C: nothing of this job keeps running on the cluster
                self.client.cancel(unfinished)

    def workers_lost(self) -> int:
        """Workers seen while tasks ran that have left the cluster since (a nanny's restart
        gives the worker a new address: the old one counts as lost)."""
        if self.client is None:
            return 0
        return len(self._seen - set(self.client.scheduler_info(n_workers=-1)["workers"]))

    def peaks(self) -> dict[str, int]:
        """Peak RSS (VmHWM, bytes) of this process and of every worker process."""
        peaks = {f"client (pid {os.getpid()})": vm_hwm()}
        if self.client is not None:
            for address, value in self.client.run(vm_hwm).items():
                peaks[f"worker {address}"] = value
        return peaks


WATCH_S = 0.05
WORKER_POLL_S = 1.0


def _map_on_threads(fn: Callable[..., Any], items: Sequence[Any], args: tuple[Any, ...], threads: int,
                    memory_limit: int) -> Iterator[tuple[Any, Any]]:
    """(item, ``fn(*args, item)``) as they complete, ``threads`` items at a time on daemon
    threads of this process (as a worker process runs its tasks on its threads).

    Leaving early: the threads take no new item. After an error (a task's, or this
    process's memory past ``TERMINATE_FRACTION`` of ``memory_limit``) the items in flight
    are waited for, so that nothing writes into a tile store that is then removed; after
    Ctrl-C they are not (the store is kept, and a task's result is written atomically).
    """
    todo: queue.SimpleQueue[Any] = queue.SimpleQueue()
    for item in items:
        todo.put(item)
    done: queue.SimpleQueue[tuple[Any, Any, BaseException | None]] = queue.SimpleQueue()
    stop = threading.Event()
    running: dict[int, Any] = {}  # thread id → its item in flight

    def work() -> None:
        while not stop.is_set():
            try:
                item = todo.get_nowait()
            except queue.Empty:
                return
            running[threading.get_ident()] = item
            try:
                done.put((item, fn(*args, item), None))
            except BaseException as error:  # noqa: BLE001 - handed to the consuming thread
                done.put((item, None, error))
            running.pop(threading.get_ident(), None)

    pool = [threading.Thread(target=work, name=f"pcstream-task-{i}", daemon=True)
            for i in range(min(threads, len(items)))]
    for thread in pool:
        thread.start()
    limit = int(memory_limit * TERMINATE_FRACTION)
    interrupted = False
    try:
        for _ in range(len(items)):
            while True:  # this thread is the watchdog while it waits
                try:
                    item, result, error = done.get(timeout=WATCH_S)
                    break
                except queue.Empty:
                    rss = vm_rss() if limit > 0 else 0
                    if rss > limit:
                        flight = " and ".join(str(i) for i in list(running.values())) or "a task"
                        raise ProcessingError(_over_message(flight, rss, memory_limit)) from None
            if error is not None:
                raise error
            yield item, result
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        stop.set()
        if not interrupted:
            for thread in pool:
                thread.join()


class _WorkerWatch:
    """A thread that cancels ``futures`` once ``client``'s cluster has had no worker for
    ``timeout`` seconds; ``lost`` says it did. Every worker address it sees joins ``seen``."""

    def __init__(self, client: Any, futures: list[Any], timeout: float, seen: set[str]) -> None:
        self.lost = False
        self._seen = seen
        self._seen.update(client.scheduler_info(n_workers=-1)["workers"])
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._watch, args=(client, futures, timeout), daemon=True,
                                        name="pcstream-worker-watch")
        self._thread.start()

    def _watch(self, client: Any, futures: list[Any], timeout: float) -> None:
        since: float | None = None
        while not self._done.wait(WORKER_POLL_S):
            try:
                addresses = client.scheduler_info(n_workers=-1)["workers"]
            except Exception:  # noqa: BLE001 - the scheduler itself gone: as good as no worker
                addresses = {}
            self._seen.update(addresses)
            workers = len(addresses)
            if workers:
                since = None
                continue
            since = since if since is not None else time.monotonic()
            if time.monotonic() - since >= timeout:
                self.lost = True
                client.cancel([f for f in futures if not f.done()])  # a finished one keeps its result
                return

    def stop(self) -> None:
        self._done.set()
        self._thread.join(timeout=5)


class _OverMemory(Exception):
    def __init__(self, rss: int) -> None:
        super().__init__(rss)
        self.rss = rss


@contextmanager
def _watchdog(limit: int) -> Iterator[None]:
    """While the block runs, raise :class:`_OverMemory` in it (through a SIGUSR1 handler) once
    this process's resident memory passes ``limit`` bytes (0: no watch). Only from the main
    thread, which alone receives signals."""
    if limit <= 0 or not vm_rss() or threading.current_thread() is not threading.main_thread():
        yield
        return
    done = threading.Event()
    seen: list[int] = []

    def raise_over(signum: int, frame: Any) -> None:
        raise _OverMemory(seen[0])

    def watch() -> None:
        while not done.wait(WATCH_S):
            rss = vm_rss()
            if rss > limit:
                seen.append(rss)
                _thread.interrupt_main(signal.SIGUSR1)
                return

    previous = signal.signal(signal.SIGUSR1, raise_over)
    watcher = threading.Thread(target=watch, name="pcstream-memory-watchdog", daemon=True)
    watcher.start()
    try:
        yield
    finally:
        try:  # the handler may fire in here too: the old one is put back whatever happens
            done.set()
            watcher.join()
        finally:
            signal.signal(signal.SIGUSR1, previous)


def _over_message(item: Any, rss: int, memory_limit: int) -> str:
    return (f"{item}: this process reached {rss / MIB:,.0f} MiB running it, past {TERMINATE_FRACTION:.0%} of its "
            f"{memory_limit / MIB:,.0f} MiB memory limit; rerun with a larger --memory, or a smaller "
            f"--tile-points so each task holds fewer points")


def _killed_message(item: Any, memory_limit: int) -> str:
    limit = (f"past {TERMINATE_FRACTION:.0%} of its {memory_limit / MIB:,.0f} MiB memory limit"
             if memory_limit else "past its memory limit")
    return (f"{item}: the worker running it died every time it was tried (killed {limit}, or it "
            f"crashed); rerun with a larger --memory, or a smaller --tile-points so each task holds fewer points")


def _connect(address: str) -> Any:
    from distributed import Client

    try:
        return Client(address, timeout=f"{CONNECT_TIMEOUT_S}s", set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise InputError(f"scheduler: cannot reach {address} within {CONNECT_TIMEOUT_S} s ({exc})") from exc


def user_client(client: Any, opts: Any, *, explicit: bool) -> tuple[Any, Any]:
    """The client a run uses and its options: ``client`` itself (refused when closed), else,
    for scheduler 'local' not chosen ``explicit``-ly, the process's default client, or
    scheduler 'sync' inside a Dask task (a worker must not start a cluster of its own)."""
    if client is not None:
        if not hasattr(client, "scheduler_info") or not hasattr(client, "status"):
            raise InputError(f"client: expected a distributed.Client, got {type(client).__name__}")
        if client.status != "running":
            raise InputError(f"client: the distributed.Client is {client.status}, not running")
        return client, opts
    if opts.scheduler != "local" or explicit or "distributed" not in sys.modules:
        return None, opts  # without distributed imported there is no default client
    import distributed

    try:
        distributed.get_worker()
    except ValueError:
        pass
    else:
        log.info("running inside a Dask task: the tiles run in this task's process (scheduler 'sync')")
        return None, opts.with_overrides(scheduler="sync")
    try:
        default = distributed.default_client()
    except ValueError:
        return None, opts
    return (default, opts) if default.status == "running" else (None, opts)


def remote_shape(address: str, store: Location, client: Any = None,
                 devices: Sequence[str] = ()) -> ClusterShape:
    """The shape of the cluster at ``address`` (or of ``client``'s, left open), after
    checking it can run us (and use the CUDA ``devices``): the smallest worker's figures,
    which every task must fit."""
    if client is not None:
        return _check_remote(client, str(client.scheduler.address), store, devices)
    client = _connect(address)
    try:
        return _check_remote(client, address, store, devices)
    finally:
        client.close()


def _memory_stop() -> float:
    """On a worker: the fraction of its memory limit where it stops running tasks, the
    lower of its pause (when enabled) and its nanny's kill."""
    import dask

    fractions = [dask.config.get(f"distributed.worker.memory.{key}") for key in ("pause", "terminate")]
    return min([float(f) for f in fractions if f] or [1.0])


def _check_remote(client: Any, address: str, store: Location, devices: Sequence[str] = ()) -> ClusterShape:
    workers = client.scheduler_info(n_workers=-1)["workers"]
    if not workers:
        raise InputError(f"scheduler: {address} has no workers")
    versions = client.run(_version)
    wrong = {w: v for w, v in versions.items() if v != __version__}
    if wrong:
        raise InputError(f"scheduler: workers at {address} run another pcstream version than {__version__}: {wrong}")
    _probe_store(client, address, store)
    check_devices(devices, client)
    threads = min(int(w["nthreads"]) for w in workers.values())
    limits = [int(w.get("memory_limit") or 0) for w in workers.values()]
    # the same margin below a worker's stop as below the nanny's kill of our own workers:
    # plain `dask worker`s pause at 80 % of their limit, and a paused worker may wait for ever
    stop = min(client.run(_memory_stop).values())
    fill = min(SAFETY, stop - (TERMINATE_FRACTION - SAFETY))
    return ClusterShape(len(workers), threads, min(limits) if all(limits) else 0, fill)


def worker_environ() -> dict[str, Any]:
    """The environment the nannies give pcstream's workers: distributed's default with
    ``MALLOC_ARENA_MAX=1`` in place of ``MALLOC_TRIM_THRESHOLD_`` (None: unset).

    Setting any glibc malloc threshold turns off its adaptive mmap threshold, so every large
    temporary (PU-Net's activations, TPDn's neighbour arrays) is mmapped and page-faulted
    afresh; without it, each thread's arena keeps its freed memory and a worker's RSS creeps
    up task after task. One arena does neither: on a 40 000-point tile, TPDn then PU-Net three
    times, peak RSS 603 MiB and 53.8 s, against 588 MiB and 71.0 s with distributed's trim
    threshold and 888 MiB and 54 s with glibc's defaults. The BLAS/OpenMP thread counts stay
    at 1: a task's compute threads are the plan's.
    """
    import dask

    environ = dict(dask.config.get("distributed.nanny.pre-spawn-environ", default={}) or {})
    return {**environ, "MALLOC_TRIM_THRESHOLD_": None, "MALLOC_ARENA_MAX": 1}


def worker_config() -> dict[str, Any]:
    """The Dask settings of pcstream's workers (a LocalCluster's, and ``pcstream worker``'s).

    No spill, target or pause: a task's results go to the tile store, so there is nothing to
    spill, and a paused worker would wait for memory that fragmentation never gives back; the
    nanny's kill at ``TERMINATE_FRACTION`` of the limit is the one memory action. The
    nannies' environment of :func:`worker_environ`. No statistical profiler: it samples every
    thread's stack every 10 ms holding the GIL, and PU-Net's inference threads wait on it
    (extra-byte file, 250 k points, 4 tasks of 2 threads: PU-Net 176 task-s with it, 88 without).
    """
    return {"distributed.worker.memory.target": False, "distributed.worker.memory.spill": False,
            "distributed.worker.memory.pause": False, "distributed.worker.memory.terminate": TERMINATE_FRACTION,
            "distributed.nanny.pre-spawn-environ": worker_environ(), "distributed.worker.profile.enabled": False}


def worker_config_environ() -> dict[str, str]:
    """:func:`worker_config` as the ``DASK_...`` environment variables that set it in a
    ``dask worker`` process (and its nanny's worker)."""
    return {"DASK_" + key.upper().replace(".", "__").replace("-", "_"): repr(value)
            for key, value in worker_config().items()}


@contextmanager
def _workers_deaf_to_ctrl_c() -> Iterator[None]:
    """Ignore SIGINT in this process while the cluster starts its workers, which inherit that
    (an ignored signal stays ignored across exec, and Python then installs no KeyboardInterrupt
    handler): the SIGINT a terminal's Ctrl-C sends the whole process group then reaches this
    process alone, which stops the workers as it leaves :func:`executor`, instead of each
    worker printing a traceback. A Ctrl-C during those seconds of start-up is not seen; a
    worker the nanny restarts later ignores it through
    :class:`pcstream.engine.worker_plugin.WorkerSetup`."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


def in_process_limit(memory_limit: int, held_before: int) -> int:
    """The memory limit of a run whose tasks run in this process: the plan's ``memory_limit``
    plus what the process held before the run (``held_before`` bytes of RSS) beyond the
    interpreter and libraries the plan counts (``CLIENT_MIB``): a caller's own data is not
    the run's."""
    return memory_limit + max(0, held_before - CLIENT_MIB * MIB) if memory_limit else 0


@contextmanager
def executor(scheduler: str, *, workers: int, threads: int, memory_limit: int, retries: int,
             store: Location | str | os.PathLike[str], client: Any = None, worker_timeout: float = 60.0,
             held_before: int = 0) -> Iterator[Executor]:
    """An :class:`Executor` for ``scheduler`` ('sync': in this process, one task at a time;
    'threads': in this process, ``threads`` tasks at a time; 'local' or tcp://HOST:PORT),
    or on the caller's ``client``, which stays open. ``held_before``: this process's RSS
    before the run (see :func:`in_process_limit`).

    Leaving the block (also by KeyboardInterrupt) closes the client and stops every worker
    process this call started.
    """
    store = as_location(store)
    if client is not None:  # checked by remote_shape when the run was planned
        yield Executor(client, retries, worker_timeout=worker_timeout)
        return
    if scheduler in ("sync", "threads"):
        yield Executor(memory_limit=in_process_limit(memory_limit, held_before),
                       threads=threads if scheduler == "threads" else 1)
        return
    if scheduler != "local":
        client = _connect(scheduler)
        try:
            _check_remote(client, scheduler, store)
            yield Executor(client, retries, worker_timeout=worker_timeout)
        finally:
            client.close()
        return
    import dask
    from distributed import Client, LocalCluster

    from pcstream.engine.worker_plugin import WorkerSetup

    with dask.config.set(worker_config()):
        # the workers' scratch space lives in a local tile store, so it goes when the store does
        # (beside a store at a URL: Dask's own temporary directory). No
        # dashboard; the scheduler's HTTP routes (health, metrics) on a free loopback port, not
        # 8787: a second run or a user's own cluster holds that one
        with _workers_deaf_to_ctrl_c():
            cluster = LocalCluster(n_workers=workers, threads_per_worker=threads, processes=True,
                                   memory_limit=memory_limit, dashboard_address=None, silence_logs=logging.CRITICAL,
                                   scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"},
                                   local_directory=str(store.local / "dask-worker-space") if store.local else None)
        try:
            with Client(cluster, set_as_default=False) as client:
                client.register_plugin(WorkerSetup())
                yield Executor(client, retries, memory_limit, worker_timeout)
        finally:
            cluster.close(timeout=10)
            stop_resource_tracker()
