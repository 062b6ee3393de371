"""pcstream: out-of-core denoising and upsampling of large point clouds.

The public API: ``read``, ``write`` and ``open`` (I/O), ``run`` (the out-of-core engine),
``denoise``, ``smooth``, ``upsample`` and ``evaluate`` (on points in memory: an ``(N, 3)``
array, a laspy ``LasData``, an Open3D ``PointCloud`` or a path). The heavy parts (torch,
open3d, dask) load on first use.
"""
from __future__ import annotations

import importlib
from types import ModuleType
from typing import TYPE_CHECKING

from pcstream.api import denoise, evaluate, run, smooth, upsample, write
from pcstream.errors import FormatError, InputError, PcstreamError, ProcessingError
from pcstream.io import CloudHeader, PointChunk, WriteOptions
from pcstream.io import open_reader as open  # noqa: A001 - pcstream.open(path), like laspy.open; not in __all__
from pcstream.io import read

if TYPE_CHECKING:
    from pcstream import denoising, upsampling

__version__ = "0.1.0"
_SUBPACKAGES = ("denoising", "upsampling")  # the array-level algorithms, imported on first use

__all__ = ["read", "write", "run", "denoise", "smooth", "upsample", "evaluate", "CloudHeader", "PointChunk",
           "WriteOptions", "PcstreamError", "InputError", "FormatError", "ProcessingError", "__version__"]


def __getattr__(name: str) -> ModuleType:
    if name in _SUBPACKAGES:
        return importlib.import_module(f"pcstream.{name}")
    raise AttributeError(f"module 'pcstream' has no attribute {name!r}")
