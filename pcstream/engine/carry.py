"""Per-tile arrays a stage's partial pass leaves for its final pass (:class:`pcstream.stages.Partial`).

One ``.npz`` per (task, stage) under ``<store>/carry/``, written atomically, with a digest
of the stage's input (coordinates, core mask, attributes): the final pass reuses a carry
only for byte-identical input, so a carry can never change a result, only save its cost.
A task deletes its carries once its result is written.
"""
from __future__ import annotations

import hashlib
import io
import os
import zipfile
from collections.abc import Mapping
from typing import Any

import numpy as np

from pcstream.engine.plan import TaskSpec
from pcstream.tiling.location import Location, as_location

__all__ = ["input_digest", "save_carry", "load_carry", "drop_carries"]

_DIGEST = "__input_digest__"


def input_digest(xyz: np.ndarray, core: np.ndarray, attrs: Mapping[str, np.ndarray]) -> str:
    """A content hash of a stage's input: (N, 3) xyz, (N,) core mask and the attributes."""
    digest = hashlib.blake2b(digest_size=16)
    for name, values in [("xyz", xyz), ("core", core), *sorted(attrs.items())]:
        arr = np.ascontiguousarray(values)
        digest.update(f"{name}:{arr.dtype.str}:{arr.shape}".encode())
        digest.update(arr.reshape(-1).view(np.uint8).data)  # also for no rows (a tile without eligible points)
    return digest.hexdigest()


def _path(store: str | os.PathLike[str], spec: TaskSpec, stage_index: int) -> Location:
    return as_location(store) / "carry" / f"tile-{spec.tile:06d}-part-{spec.part:03d}-stage-{stage_index}.npz"


def save_carry(store: str | os.PathLike[str], spec: TaskSpec, stage_index: int, digest: str,
               carry: Mapping[str, np.ndarray]) -> None:
    """Store ``carry`` (name → array) of stage ``stage_index`` for task ``spec``."""
    arrays: dict[str, Any] = {_DIGEST: np.array(digest), **carry}
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    path = _path(store, spec, stage_index)
    path.parent.makedirs()
    path.write_bytes(buffer.getvalue())


def load_carry(store: str | os.PathLike[str], spec: TaskSpec, stage_index: int,
               digest: str) -> dict[str, np.ndarray] | None:
    """The stored carry of that stage and task when it was made from input ``digest``, else None."""
    try:
        with _path(store, spec, stage_index).open("rb") as fh, np.load(fh, allow_pickle=False) as data:
            if str(data[_DIGEST]) != digest:
                return None
            return {name: data[name] for name in data.files if name != _DIGEST}
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):  # absent or unreadable: recompute
        return None


def drop_carries(store: str | os.PathLike[str], spec: TaskSpec) -> None:
    """Delete every stage's carry of task ``spec``."""
    for path in (as_location(store) / "carry").glob(f"tile-{spec.tile:06d}-part-{spec.part:03d}-stage-*.npz"):
        path.remove()
