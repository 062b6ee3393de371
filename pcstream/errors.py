"""One error hierarchy for pcstream.

Every error a user can act on is a :class:`PcstreamError`. Subclasses also inherit the
fitting builtin so callers may catch ``ValueError`` / ``OSError`` as usual. Messages start
with the file or stage they concern. The CLI maps :class:`InputError` to exit code 2 and
every other :class:`PcstreamError` to exit code 1.
"""
from __future__ import annotations

import errno
import os
import shutil

__all__ = ["PcstreamError", "InputError", "FormatError", "ProcessingError", "describe_os_error", "is_disk_full", "Interrupted"]


class PcstreamError(Exception):
    """Base class of every error pcstream raises on purpose."""


class InputError(PcstreamError, ValueError):
    """Bad input or usage: a missing or unreadable file, bad options (exit code 2)."""


class FormatError(InputError):
    """A file whose bytes do not match its format (bad magic, truncated, corrupt)."""


class ProcessingError(PcstreamError, RuntimeError):
    """A failure while processing valid input (exit code 1)."""


def _free(directory: os.PathLike[str] | str | None) -> int | None:
    try:
        return None if directory is None else shutil.disk_usage(directory).free
    except OSError:
        return None


def is_disk_full(error: BaseException, directory: os.PathLike[str] | str | None = None) -> bool:
    """Whether ``error`` (raised while writing, maybe wrapped by a codec or by pcstream) means that
    the disk or quota is full: ENOSPC / EDQUOT, or a failed or short write that says no more
    (numpy's "N requested and M written", lazrs's "Failed to call write") with under 1 MiB left
    on ``directory``'s filesystem."""
    text = str(error)
    if getattr(error, "errno", None) in (errno.ENOSPC, errno.EDQUOT) or "No space left" in text or "disk full" in text:
        return True
    free = _free(directory)
    return "writ" in text.lower() and free is not None and free < 2**20


def describe_os_error(error: BaseException, directory: os.PathLike[str] | str | None = None) -> str:
    """``error`` (an ``OSError`` or a codec's error wrapping one) in words a user can act on: a
    full disk or quota names ``directory``'s free space; otherwise the system's own message."""
    code = getattr(error, "errno", None)
    text = str(error) or type(error).__name__
    free = _free(directory)
    if is_disk_full(error, directory):
        where = f" on the filesystem of {directory} ({free / 2**20:,.1f} MiB free)" if free is not None else ""
        return f"disk full{where}: free space or write elsewhere"
    if code == errno.EROFS:
        return f"read-only filesystem{f' at {directory}' if directory is not None else ''}"
    if code == errno.EACCES:
        return "permission denied"
    return getattr(error, "strerror", None) or text


class Interrupted(KeyboardInterrupt):
    """The run was stopped by a signal (``signum``: SIGINT, SIGTERM or SIGHUP). A
    ``KeyboardInterrupt``, so that every cleanup that handles Ctrl-C handles it too; ``note``
    says what the run leaves behind, when it leaves something."""

    def __init__(self, signum: int, note: str | None = None) -> None:
        super().__init__(signum)
        self.signum = signum
        self.note = note
