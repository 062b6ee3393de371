"""pcstream: out-of-core denoising and upsampling of large point clouds."""
from __future__ import annotations

from pcstream.errors import FormatError, InputError, PcstreamError, ProcessingError
from pcstream.io import CloudHeader, PointChunk, WriteOptions
from pcstream.io import open_reader as open
from pcstream.io import read, write

__version__ = "0.1.0"

__all__ = ["open", "read", "write", "CloudHeader", "PointChunk", "WriteOptions",
           "PcstreamError", "InputError", "FormatError", "ProcessingError", "__version__"]
