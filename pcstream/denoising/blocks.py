"""Row blocks on a thread pool: how TPDn's per-point array passes use both cores.

numpy releases the GIL inside its loops (gathers included), so blocks of rows run in
parallel on threads; a block's temporaries also stay in cache where whole-array
expressions would stream (N, K, 3) intermediates through memory. Every row's result is
the same bits whatever the block size or thread count.
"""
from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import TypeVar

__all__ = ["BLOCK", "map_blocks"]

#: rows per block: a (BLOCK, 16, 3) float64 block is 6 MiB
BLOCK = 16_384

T = TypeVar("T")


def map_blocks(fn: Callable[[slice], T], n: int, *, threads: int = 1, block: int = BLOCK) -> list[T]:
    """``[fn(rows) for rows in slices of range(n)]`` in order, on ``threads`` threads."""
    slices = [slice(start, min(start + block, n)) for start in range(0, n, block)]
    if threads <= 1 or len(slices) <= 1:
        return [fn(rows) for rows in slices]
    with ThreadPoolExecutor(max_workers=threads) as pool:
        return list(pool.map(fn, slices))
