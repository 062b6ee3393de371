"""Safe file handling: exclusive temporaries beside their target, and locks on what a run writes.

Temporaries (:func:`create_temporary`, :func:`replacing`): created with ``O_EXCL`` under an
unpredictable name in the target's own directory (``.NAME.<random>.partial``; a hidden NAME
keeps its one dot), so a planted
file or symlink is never opened and the final ``os.replace`` stays on one filesystem.

Locks (:class:`Lock`): ``.NAME.lock`` beside the output (or tile store) it guards, held with
``flock`` for the whole run and naming its holder (pid, host, start time). A second run is
refused naming the holder; the kernel drops the lock of a killed run, so its file is taken
over at once. The holder removes what killed runs left of the target's temporaries.
"""
from __future__ import annotations

import errno
import fcntl
import json
import logging
import os
import re
import socket
import tempfile
import time
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any

from pcstream.errors import InputError, ProcessingError, describe_os_error

__all__ = ["create_temporary", "replacing", "temporaries", "Lock", "same_file", "refuse_input", "check_output_file",
           "check_parent",
           "TEMP_SUFFIX", "LOCK_SUFFIX", "uninterruptible", "in_uninterruptible"]

_uninterruptible = [0]  # how many uninterruptible sections the main thread is in


@contextmanager
def uninterruptible() -> Iterator[None]:
    """A section a stop signal must not cut in two (a lock file made but not yet held, held
    but not yet recorded): the CLI defers a signal that arrives inside it until it ends."""
    _uninterruptible[0] += 1
    try:
        yield
    finally:
        _uninterruptible[0] -= 1


def in_uninterruptible() -> bool:
    """Whether the main thread is inside :func:`uninterruptible`."""
    return _uninterruptible[0] > 0


log = logging.getLogger("pcstream")

TEMP_SUFFIX = ".partial"
LOCK_SUFFIX = ".lock"


def same_file(a: Path, b: Path) -> bool:
    """True when ``a`` and ``b`` name the same file (also through links)."""
    if os.path.realpath(a) == os.path.realpath(b):  # Path.resolve raises on a symlink loop
        return True
    return a.exists() and b.exists() and os.path.samefile(a, b)


def refuse_input(path: Path, what: str, inputs: Iterable[str | os.PathLike[str]]) -> None:
    """:class:`InputError` when ``path``, where the ``what`` goes, is one of ``inputs``."""
    if any(same_file(path, Path(p)) for p in inputs):
        raise InputError(f"{path}: is one of the inputs, which writing the {what} would overwrite; write elsewhere")


def check_output_file(path: Path, what: str, inputs: Iterable[str | os.PathLike[str]]) -> None:
    """:class:`InputError` naming ``path`` when the ``what`` (a file) cannot be written there:
    it is one of ``inputs``, a directory, or under a directory that does not exist or that this
    process cannot write."""
    refuse_input(path, what, inputs)
    if path.is_dir():
        raise InputError(f"{path}: is a directory; the {what} is a file: name one")
    check_parent(path, what)


def check_parent(path: Path, what: str) -> None:
    """:class:`InputError` unless ``path``'s directory exists and this process can write in it."""
    if not path.parent.is_dir():
        raise InputError(f"{path}: the {what}'s directory {path.parent} does not exist")
    if not os.access(path.parent, os.W_OK | os.X_OK):
        raise InputError(f"{path}: cannot write the {what} in {path.parent} (permission denied)")


def _hidden(name: str) -> str:
    """``name`` as a hidden file's name (``.name``; a hidden name stays as it is)."""
    return name if name.startswith(".") else f".{name}"


def create_temporary(target: Path, suffix: str = TEMP_SUFFIX) -> tuple[int, Path]:
    """A new, empty file beside ``target`` (``O_EXCL``, the permissions ``open`` would give it)
    named ``.NAME.<random><suffix>``: its open descriptor and path. ``InputError`` when the
    directory does not exist or cannot be written."""
    if not target.parent.is_dir():
        raise InputError(f"{target}: the output directory {target.parent} does not exist")
    try:
        fd, name = tempfile.mkstemp(prefix=f"{_hidden(target.name)}.", suffix=suffix, dir=target.parent)
    except PermissionError:
        raise InputError(f"{target}: cannot write in {target.parent} (permission denied)") from None
    umask = os.umask(0)
    os.umask(umask)
    os.fchmod(fd, 0o666 & ~umask)  # what a plain open() would have given the output
    return fd, Path(name)


def temporaries(target: Path) -> list[Path]:
    """The temporaries of ``target`` present in its directory (this run's or a killed run's)."""
    # exactly what create_temporary makes: the prefix, mkstemp's 8 random characters, the suffix
    # (a temporary of "out.laz.ply" is not one of "out.laz")
    pattern = re.compile(re.escape(f"{_hidden(target.name)}.") + r"[a-z0-9_]{8}" + re.escape(TEMP_SUFFIX)
                         + r"(\.[A-Za-z0-9]+)?")
    try:
        entries = list(os.scandir(target.parent))
    except OSError:
        return []
    return [Path(e.path) for e in entries if pattern.fullmatch(e.name) and e.is_file(follow_symlinks=False)]


@contextmanager
def replacing(target: Path, mode: str = "wb") -> Iterator[IO[Any]]:
    """A file object to write ``target``'s new contents into: a temporary renamed onto
    ``target`` when the block ends cleanly, removed when it raises."""
    fd, tmp = create_temporary(target)
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _holder(path: Path) -> dict[str, Any]:
    try:
        info: dict[str, Any] = json.loads(path.read_text())
        return info
    except (OSError, ValueError):
        return {}


def _describe(holder: dict[str, Any]) -> str:
    if not holder:
        return "another pcstream run"
    started = holder.get("started")
    when = f", started {time.strftime('%Y-%m-%d %H:%M:%S', time.localtime(started))}" if started else ""
    return f"pcstream run pid {holder.get('pid')} on host {holder.get('host')}{when}"


class Lock:
    """An exclusive lock on ``target`` (an output file, directory or tile store) for one run.

    ``acquire()`` raises :class:`InputError` naming the run that holds it; ``release()``
    removes the lock file. Use as a context manager.
    """

    def __init__(self, target: Path, what: str = "output") -> None:
        self.target = Path(target)
        self.what = what
        self.path = self.target.with_name(f"{_hidden(self.target.name)}{LOCK_SUFFIX}")
        self._fd: int | None = None

    def acquire(self) -> "Lock":
        with uninterruptible():  # a stop between making the file and holding it would leave it behind
            return self._acquire()

    def _acquire(self) -> "Lock":
        while self._fd is None:
            fd, created = self._open()
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BaseException as exc:
                os.close(fd)
                if isinstance(exc, BlockingIOError):
                    raise InputError(f"{self.target}: the {self.what} is in use by {_describe(_holder(self.path))}; "
                                     f"wait for it to finish, or stop it") from None
                if created:  # interrupted before holding it: the file this call made goes too
                    self.path.unlink(missing_ok=True)
                raise
            if not self._same_file(fd):  # the holder removed the file between our open and flock
                os.close(fd)
                continue
            self._fd = fd
        try:
            self._claim()
        except BaseException:
            self.release()
            raise
        return self

    def _open(self) -> tuple[int, bool]:
        """The lock file's descriptor, and whether this call created the file."""
        flags = os.O_RDWR | os.O_NOFOLLOW | os.O_CLOEXEC
        try:
            try:
                return os.open(self.path, flags | os.O_CREAT | os.O_EXCL, 0o644), True
            except FileExistsError:
                return os.open(self.path, flags), False
        except FileNotFoundError:
            raise InputError(f"{self.target}: the directory {self.target.parent} does not exist") from None
        except PermissionError:
            raise InputError(f"{self.target}: cannot create the lock {self.path} (permission denied)") from None
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise InputError(f"{self.path}: is a symbolic link, not a pcstream lock; remove it") from None
            raise ProcessingError(f"{self.path}: cannot create the lock: "
                                  f"{describe_os_error(exc, self.path.parent)}") from None

    def _claim(self) -> None:
        """Write this run into the held lock and remove a killed run's temporaries of the target."""
        assert self._fd is not None
        previous = _holder(self.path)
        if previous:
            log.info("%s: took over the lock left by %s (no longer running)", self.target, _describe(previous))
        try:
            os.ftruncate(self._fd, 0)
            os.pwrite(self._fd, json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                            "started": time.time()}).encode(), 0)
        except OSError as exc:
            raise ProcessingError(f"{self.path}: cannot write the lock: {describe_os_error(exc, self.path.parent)}") \
                from None
        for stale in temporaries(self.target):  # a killed run's: no live run writes them now
            stale.unlink(missing_ok=True)

    def _same_file(self, fd: int) -> bool:
        try:
            return os.stat(self.path, follow_symlinks=False).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            return False

    def release(self) -> None:
        if self._fd is None:
            return
        with uninterruptible():
            try:
                self.path.unlink(missing_ok=True)
            finally:
                os.close(self._fd)
                self._fd = None

    def __enter__(self) -> "Lock":
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
