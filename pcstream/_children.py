"""The helper process Python's multiprocessing leaves running once pcstream's own children are gone."""
from __future__ import annotations

__all__ = ["stop_resource_tracker"]


def stop_resource_tracker() -> None:
    """Stop multiprocessing's resource tracker (started with the first worker process) and wait
    for it, so that no process of this run outlives it; the next worker process starts a new one."""
    from multiprocessing import resource_tracker

    stop = getattr(resource_tracker._resource_tracker, "_stop", None)  # CPython 3.11.5+, private
    if stop is not None:
        stop()
