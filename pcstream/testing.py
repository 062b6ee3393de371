"""Helpers for tests and benchmarks: large inputs built from real files."""
from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

from pcstream.io import DEFAULT_CHUNK_POINTS, open_reader, open_writer

__all__ = ["replicate"]


def replicate(src: str | os.PathLike[str], dst: str | os.PathLike[str], copies: int, *,
              chunk_size: int = DEFAULT_CHUNK_POINTS) -> int:
    """Write ``copies`` side-by-side copies of ``src`` into ``dst`` (a square grid in XY).

    Each copy is shifted by a whole multiple of the source's XY extent (rounded up to the
    LAS scale, so raw integers stay integers); attributes are copied unchanged. Streamed:
    memory stays at one chunk. Returns the number of points written.
    """
    if copies < 1:
        raise ValueError(f"copies: expected at least 1, got {copies}")
    with open_reader(src) as reader:
        header = reader.header
        if header.bounds is None:
            raise ValueError(f"{src}: replicate needs a source with header bounds (LAS/LAZ)")
        step = np.ceil((header.bounds[1][:2] - header.bounds[0][:2]) * 1.01 + 1.0)
        side = math.ceil(math.sqrt(copies))
        with open_writer(dst, header) as writer:
            for k in range(copies):
                shift = np.array([k % side * step[0], k // side * step[1], 0.0])
                for chunk in reader.chunks(chunk_size):
                    chunk.xyz += shift
                    writer.write(chunk)
    return writer.count
