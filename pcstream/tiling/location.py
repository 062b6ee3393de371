"""Where a tile store lives: a local directory, or a prefix at an fsspec URL.

``Location("/data/.out.laz.tiles")`` and ``Location("s3://bucket/run-1/tiles")`` offer the
same few operations on the files of a store (read, write, list, remove), through fsspec's
filesystem for the URL's protocol (its local filesystem for a path). A URL's filesystem is
configured the way fsspec configures it, not by pcstream: credentials and endpoints from
the environment (``AWS_*``, ``FSSPEC_S3_ENDPOINT_URL`` ...) or fsspec's config files, on the
client and on every worker alike.

A write that must appear whole or not at all (a completion marker, a carry) is atomic on
both: a temporary file renamed over the target on a local disk, one PUT of the whole object
on an object store. Listings are never cached: other processes write the store meanwhile.
"""
from __future__ import annotations

import fnmatch
import functools
import os
import re
import shutil
import uuid
from pathlib import Path
from typing import IO, Any

import numpy as np

__all__ = ["Location", "as_location", "is_url"]

_URL = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")


def is_url(text: str) -> bool:
    """Whether ``text`` names a place by an fsspec URL (``protocol://...``), not a local path."""
    return bool(_URL.match(text)) and not text.startswith("file://")


class Location:
    """A file or directory of a tile store: a local path (made absolute) or an fsspec URL."""

    def __init__(self, where: str | os.PathLike[str]) -> None:
        text = os.fspath(where)
        if text.startswith("file://"):
            text = text[len("file://"):]
        self.url = text.rstrip("/") if is_url(text) else str(Path(text).absolute())

    def __repr__(self) -> str:
        return f"Location({self.url!r})"

    def __str__(self) -> str:
        return self.url

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Location) and other.url == self.url

    def __hash__(self) -> int:
        return hash(self.url)

    def __reduce__(self) -> tuple[Any, ...]:  # a worker builds its own filesystem from the URL
        return Location, (self.url,)

    def __truediv__(self, name: str) -> "Location":
        return Location(f"{self.url}/{name}")

    @property
    def local(self) -> Path | None:
        """The local path, or None for a URL."""
        return None if is_url(self.url) else Path(self.url)

    @property
    def name(self) -> str:
        return self.url.rsplit("/", 1)[-1]

    @property
    def parent(self) -> "Location":
        """The directory holding this one (a bucket, the root of its URL, is its own)."""
        if self.local is not None:
            return Location(self.local.parent)
        protocol, rest = self.url.split("://", 1)
        return Location(f"{protocol}://{rest.rsplit('/', 1)[0]}") if "/" in rest else self

    @functools.cached_property
    def _fs_path(self) -> tuple[Any, str]:
        from fsspec.core import url_to_fs

        return url_to_fs(self.url, **({} if self.local else {"use_listings_cache": False}))

    @property
    def fs(self) -> Any:
        """The fsspec filesystem holding this location."""
        return self._fs_path[0]

    @property
    def path(self) -> str:
        """This location's path within :attr:`fs`."""
        return str(self._fs_path[1])

    def exists(self) -> bool:
        return bool(self.fs.exists(self.path))

    def is_file(self) -> bool:
        return bool(self.fs.isfile(self.path))

    def open(self, mode: str) -> IO[Any]:
        """The file, opened (``"rb"``, ``"wb"``, ...); its directory must exist (:meth:`makedirs`)."""
        if self.local is not None:  # a real file: numpy reads and writes it without a copy
            return open(self.local, mode)
        return self.fs.open(self.path, mode)  # type: ignore[no-any-return]

    def read_bytes(self) -> bytes:
        return bytes(self.fs.cat_file(self.path))

    def write_bytes(self, data: bytes) -> None:
        """Write ``data`` as the whole file, atomically: readers see the old file or the new one."""
        if self.local is None:
            self.fs.pipe_file(self.path, data)  # one PUT: the object appears whole
            return
        tmp = self.local.with_name(f".{self.name}.{uuid.uuid4().hex[:12]}.tmp")
        tmp.write_bytes(data)
        os.replace(tmp, self.local)

    def save_array(self, values: np.ndarray) -> None:
        """Write ``values`` as this ``.npy`` file (complete once the call returns)."""
        with self.open("wb") as fh:
            np.save(fh, values)

    def load_array(self) -> np.ndarray:
        """The array of this ``.npy`` file (no pickled objects)."""
        with self.open("rb") as fh:
            return np.load(fh, allow_pickle=False)  # type: ignore[no-any-return]

    def touch(self) -> None:
        """Create an empty file."""
        self.fs.touch(self.path)

    def makedirs(self) -> None:
        """Make this directory and its parents (on an object store, where directories are
        only prefixes, nothing)."""
        if self.local is not None:
            self.local.mkdir(parents=True, exist_ok=True)

    def names(self) -> list[str]:
        """The names of the entries directly under this directory (none when it is absent)."""
        try:
            entries = self.fs.ls(self.path, detail=False)
        except FileNotFoundError:
            return []
        return sorted({str(e).rstrip("/").rsplit("/", 1)[-1] for e in entries} - {""})

    def glob(self, pattern: str) -> list["Location"]:
        """The files under this directory whose path below it matches ``pattern`` (fnmatch
        style, sorted); this directory's own name is never read as a pattern."""
        if self.local is not None:
            return [Location(p) for p in sorted(self.local.glob(pattern))]
        root = self.path.rstrip("/")
        try:
            below = sorted(str(p)[len(root) + 1:] for p in self.fs.find(root))
        except FileNotFoundError:
            return []
        return [self / name for name in below if fnmatch.fnmatchcase(name, pattern)]

    def remove(self) -> None:
        """Delete this file, or this directory and everything under it; nothing when absent.
        A symbolic link is removed, never followed."""
        if self.local is None:
            if self.exists():
                self.fs.rm(self.path, recursive=True)
        elif self.local.is_dir() and not self.local.is_symlink():
            shutil.rmtree(self.local)
        else:
            self.local.unlink(missing_ok=True)

    def size(self) -> int:
        """Bytes of the files under this directory."""
        return sum(int(info.get("size") or 0) for info in self.fs.find(self.path, detail=True).values())

    def zarr_store(self, *, read_only: bool) -> Any:
        """What ``zarr.open_group`` takes for the group at this directory."""
        if self.local is not None:
            return str(self.local)
        from zarr.storage import FsspecStore

        return FsspecStore.from_url(self.url, storage_options={"use_listings_cache": False}, read_only=read_only)


def as_location(where: "Location | str | os.PathLike[str]") -> Location:
    """``where`` as a :class:`Location` (a path or URL is wrapped; a Location is itself)."""
    return where if isinstance(where, Location) else Location(where)
