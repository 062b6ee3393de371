"""pcstream: out-of-core denoising and upsampling of large point clouds.

The public API: ``open``, ``read``, ``write`` (I/O), ``run`` (the engine), ``denoise``,
``smooth``, ``upsample`` and ``evaluate``. The heavy parts (torch, open3d, dask) load on first use.
"""
from __future__ import annotations

import importlib
from typing import Any

from pcstream.errors import FormatError, InputError, PcstreamError, ProcessingError
from pcstream.io import CloudHeader, PointChunk, WriteOptions
from pcstream.io import open_reader as open
from pcstream.io import read, write

__version__ = "0.1.0"

# name → "module:attribute" (or a callable package), imported on first access
_LAZY = {
    "run": "pcstream.engine:run",
    "denoise": "pcstream.denoising",
    "smooth": "pcstream.denoising.smooth:smooth",
    "upsample": "pcstream.upsampling",
    "evaluate": "pcstream.evaluation:evaluate",
}

__all__ = ["open", "read", "write", *_LAZY, "CloudHeader", "PointChunk", "WriteOptions",
           "PcstreamError", "InputError", "FormatError", "ProcessingError", "__version__"]


def __getattr__(name: str) -> Any:
    if name not in _LAZY:
        raise AttributeError(f"module 'pcstream' has no attribute {name!r}")
    module, _, attribute = _LAZY[name].partition(":")
    loaded = importlib.import_module(module)
    return getattr(loaded, attribute) if attribute else loaded
