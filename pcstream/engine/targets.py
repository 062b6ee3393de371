"""What a run writes, checked before any work is done: the output, the side outputs, the tile store.

A run writes its output (a file, or a directory with ``split_by_source``), the scores file,
the report, the explanations (a directory) and the tile store. Each is refused up front,
naming the path, when it could not be written at the end: it is one of the inputs, an
existing directory where a file goes (or a file where a directory goes), under a
directory that does not exist, or in a directory this process cannot write. A tile store
at a URL is checked by writing, reading back and removing a probe object beside it.
"""
from __future__ import annotations

import os
import uuid
from collections.abc import Sequence
from pathlib import Path

from pcstream.engine.options import RunOptions
from pcstream.errors import InputError
from pcstream.files import check_output_file, check_parent, refuse_input
from pcstream.tiling.location import Location

__all__ = ["check_targets"]


def _directory_target(path: Path, what: str) -> None:
    if path.exists() and not path.is_dir():
        raise InputError(f"{path}: is a file; the {what} is a directory: name a new or existing directory")
    ancestor = next(p for p in (path, *path.parents) if p.exists())
    if not ancestor.is_dir():
        raise InputError(f"{path}: cannot make the {what} under {ancestor}, which is a file")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise InputError(f"{path}: cannot write the {what} in {ancestor} (permission denied)")


def _url_target(store: Location) -> None:
    """:class:`InputError` unless this process can write, read back and delete an object
    beside the tile store at a URL."""
    probe = store.parent / f".pcstream-probe-{uuid.uuid4().hex}"
    try:
        probe.write_bytes(b"pcstream")
        seen = probe.read_bytes() == b"pcstream"
        probe.remove()
    except ImportError as error:  # fsspec names the package its protocol needs
        raise InputError(f"{store}: the tile store's URL needs a filesystem package: {error}") from None
    except (OSError, ValueError) as error:
        raise InputError(f"{store}: cannot write the tile store there ({type(error).__name__}: {error}); "
                         "check the URL and its credentials (fsspec's configuration)") from None
    if not seen:
        raise InputError(f"{store}: an object written beside the tile store read back different")


def check_targets(opts: RunOptions, dst: Path, store: Location, inputs: Sequence[str]) -> None:
    """:class:`InputError` naming the first path the run could not write (see the module doc)."""
    if opts.split_by_source:
        _directory_target(dst, "output (--split-by-source)")
        for path in inputs:
            refuse_input(dst / Path(path).name, "output", inputs)
    else:
        check_output_file(dst, "output", inputs)
    for side, what in ((opts.scores, "scores file"), (opts.report, "report")):
        if side is not None:
            check_output_file(Path(side), what, inputs)
    if opts.explain is not None:
        _directory_target(Path(opts.explain), "explanations (--explain)")
    if store.local is None:
        _url_target(store)
        return
    refuse_input(store.local, "tile store", inputs)
    if store.local.exists() and not store.local.is_dir():
        raise InputError(f"{store}: is a file; the tile store is a directory: choose another (--tile-store)")
    check_parent(store.local, "tile store")
