"""The run's side outputs: the per-point scores file and the explanation of global thresholds.

Scores (``--scores FILE``): one row per input point the first scoring stage judged (TPDn's
noise probability in [0, 1]; points of other classes, withheld or already noise are not
judged and have no row), columns ``source`` (uint16 input file number, in the order given),
``index`` (int64 point index in that file) and ``score`` (float64), in tile order (sort by
``(source, index)`` to align with the input). ``.npy``: a structured array; ``.parquet``:
one row group per task. Streamed from the tasks' results, one task at a time.

Explanations (``--explain DIR``): for each stage whose global statistic declares
``explain``, the fit of the merged statistic written as ``DIR/<stage>.json`` and ``.png``.
"""
from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np

from pcstream.engine.plan import TaskSpec
from pcstream.engine.tasks import SCORE_DTYPE
from pcstream.extras import require
from pcstream.files import replacing
from pcstream.stages import get_stage
from pcstream.tiling.store import TileStore, read_extra

__all__ = ["write_scores", "explain"]


def _npy(fh: IO[bytes], parts: Sequence[np.ndarray] | Any, total: int) -> None:
    np.lib.format.write_array_header_1_0(fh, {"descr": np.lib.format.dtype_to_descr(SCORE_DTYPE),
                                             "fortran_order": False, "shape": (total,)})
    for records in parts:
        fh.write(np.ascontiguousarray(records, SCORE_DTYPE).tobytes())


def _parquet(fh: IO[bytes], parts: Sequence[np.ndarray] | Any) -> None:
    require("pyarrow", "a .parquet scores file")
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = pa.schema([("source", pa.uint16()), ("index", pa.int64()), ("score", pa.float64())])
    with pq.ParquetWriter(fh, schema) as writer:
        for records in parts:
            writer.write_table(pa.table({name: records[name] for name in ("source", "index", "score")},
                                        schema=schema))


def write_scores(store: TileStore, tasks: Sequence[TaskSpec], dst: str | os.PathLike[str]) -> int:
    """Stream every task's scores into ``dst`` (.npy or .parquet, atomic); the rows written."""
    dst = Path(dst)
    total = sum(len(read_extra(store, t.tile, t.part, "scores")) for t in tasks)
    parts = (read_extra(store, t.tile, t.part, "scores") for t in tasks)
    with replacing(dst) as fh:
        _npy(fh, parts, total) if dst.suffix == ".npy" else _parquet(fh, parts)
    return total


def explain(directory: str | os.PathLike[str], stages: Sequence[str], stats: Sequence[Any],
            options: dict[str, dict[str, Any]]) -> list[Path]:
    """Write the explanation of each merged statistic in ``stats`` (one per stage, None where
    a stage has none) whose statistic declares ``explain``; the files written."""
    out: list[Path] = []
    for name, stat in zip(stages, stats):
        declared = get_stage(name).global_stat
        if stat is not None and declared is not None and declared.explain is not None:
            out += declared.explain(stat, options.get(name, {}), Path(directory) / name)
    return out
