"""Where tasks run: in-process (``sync``), a LocalCluster, or a running Dask scheduler.

The LocalCluster runs ``plan.workers`` worker processes (each with a nanny, which lives in
this process: the nanny enforces ``memory_limit`` and restarts a worker that exceeds it),
``plan.threads`` threads each, the scheduler in-process and no dashboard. A remote
scheduler must serve workers running the same pcstream version that can see the tile
store's path; both are checked before any work is submitted.
"""
from __future__ import annotations

import logging
import os
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from pcstream import __version__
from pcstream.errors import InputError
from pcstream.engine.tasks import vm_hwm

__all__ = ["Executor", "executor", "remote_shape", "CONNECT_TIMEOUT_S"]

CONNECT_TIMEOUT_S = 5


def _version() -> str:
    import pcstream

    return pcstream.__version__


def _isdir(path: str) -> bool:
    return os.path.isdir(path)


class Executor:
    """Runs one function over many items; yields (item, result) as tasks complete."""

    def __init__(self, client: Any = None, retries: int = 0) -> None:
        self.client = client
        self.retries = retries

    def map(self, fn: Callable[..., Any], items: Sequence[Any], *args: Any, keys: Sequence[str]) -> Iterator[tuple[Any, Any]]:
        if self.client is None:
            for item in items:
                yield item, fn(*args, item)
            return
        from distributed import as_completed

        futures = {self.client.submit(fn, *args, item, key=key, retries=self.retries, pure=False): item
                   for item, key in zip(items, keys)}
        for future in as_completed(futures, loop=self.client.loop):
            if future.status == "error":
                exc = future.exception()
                for other in futures:
                    other.cancel()
                raise exc
            yield futures[future], future.result()
            future.release()

    def peaks(self) -> dict[str, int]:
        """Peak RSS (VmHWM, bytes) of this process and of every worker process."""
        peaks = {f"client (pid {os.getpid()})": vm_hwm()}
        if self.client is not None:
            for address, value in self.client.run(vm_hwm).items():
                peaks[f"worker {address}"] = value
        return peaks


def _connect(address: str) -> Any:
    from distributed import Client

    try:
        return Client(address, timeout=f"{CONNECT_TIMEOUT_S}s", set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise InputError(f"scheduler: cannot reach {address} within {CONNECT_TIMEOUT_S} s ({exc})") from exc


def remote_shape(address: str, store: Path) -> tuple[int, int]:
    """(workers, threads per worker) of the cluster at ``address``, after checking it can run us."""
    client = _connect(address)
    try:
        return _check_remote(client, address, store)
    finally:
        client.close()


def _check_remote(client: Any, address: str, store: Path) -> tuple[int, int]:
    workers = client.scheduler_info(n_workers=-1)["workers"]
    if not workers:
        raise InputError(f"scheduler: {address} has no workers")
    versions = client.run(_version)
    wrong = {w: v for w, v in versions.items() if v != __version__}
    if wrong:
        raise InputError(f"scheduler: workers at {address} run another pcstream version than {__version__}: {wrong}")
    blind = [w for w, ok in client.run(_isdir, str(store.parent)).items() if not ok]
    if blind:
        raise InputError(f"scheduler: workers {blind} cannot see the tile store's directory {store.parent}")
    threads = min(int(w["nthreads"]) for w in workers.values())
    return len(workers), threads


@contextmanager
def executor(scheduler: str, *, workers: int, threads: int, memory_limit: int, retries: int,
             store: Path) -> Iterator[Executor]:
    """An :class:`Executor` for ``scheduler`` ('sync', 'local' or tcp://HOST:PORT).

    Leaving the block (also by KeyboardInterrupt) closes the client and stops every worker
    process this call started.
    """
    if scheduler == "sync":
        yield Executor()
        return
    if scheduler != "local":
        client = _connect(scheduler)
        try:
            _check_remote(client, scheduler, store)
            yield Executor(client, retries)
        finally:
            client.close()
        return
    from distributed import Client, LocalCluster

    # the workers' scratch space lives in the tile store, so it goes when the store does
    cluster = LocalCluster(n_workers=workers, threads_per_worker=threads, processes=True,
                           memory_limit=memory_limit, dashboard_address=None, silence_logs=logging.CRITICAL,
                           local_directory=str(store / "dask-worker-space"))
    try:
        with Client(cluster, set_as_default=False) as client:
            yield Executor(client, retries)
    finally:
        cluster.close(timeout=10)
