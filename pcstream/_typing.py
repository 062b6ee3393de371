"""Array aliases used in signatures. Letters: N points, M outputs, K neighbours, B batch."""
from __future__ import annotations

import math
from os import PathLike
from typing import Any, Union

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
BoolArray = npt.NDArray[np.bool_]
PathLikeStr = Union[str, "PathLike[str]"]


def as_points(name: str, value: object, *, allow_empty: bool = True) -> FloatArray:
    """Coerce ``value`` to ``(N, 3) float64`` or raise ``ValueError`` naming ``name``."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name}: expected an (N, 3) array of coordinates, got shape {arr.shape}")
    if not allow_empty and arr.shape[0] == 0:
        raise ValueError(f"{name}: expected at least one point, got 0")
    return arr


def count_nonfinite(xyz: FloatArray) -> int:
    """How many rows of (N, 3) ``xyz`` hold a NaN or infinite coordinate."""
    return int((~np.isfinite(xyz).all(axis=1)).sum())


def squares_overflow(lo: Any, hi: Any) -> bool:
    """Whether distances within the box ``lo``..``hi`` ((3,) corners) overflow float64 when
    squared (extents past ~1e154): no neighbourhood or metric can be computed there."""
    extent = np.subtract(np.asarray(hi, np.float64), np.asarray(lo, np.float64))
    with np.errstate(over="ignore", invalid="ignore"):
        return not bool(np.isfinite(np.square(extent).sum()))


def is_number(value: Any) -> bool:
    """A finite int or float (not a bool): a config or option value that means a number."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def is_whole(value: Any) -> bool:
    """An int (not a bool)."""
    return isinstance(value, int) and not isinstance(value, bool)
