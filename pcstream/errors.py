"""One error hierarchy for pcstream.

Every error a user can act on is a :class:`PcstreamError`. Subclasses also inherit the
fitting builtin so callers may catch ``ValueError`` / ``OSError`` as usual. Messages start
with the file or stage they concern. The CLI maps :class:`InputError` to exit code 2 and
every other :class:`PcstreamError` to exit code 1.
"""
from __future__ import annotations

__all__ = ["PcstreamError", "InputError", "FormatError", "ProcessingError"]


class PcstreamError(Exception):
    """Base class of every error pcstream raises on purpose."""


class InputError(PcstreamError, ValueError):
    """Bad input or usage: a missing or unreadable file, bad options (exit code 2)."""


class FormatError(InputError):
    """A file whose bytes do not match its format (bad magic, truncated, corrupt)."""


class ProcessingError(PcstreamError, RuntimeError):
    """A failure while processing valid input (exit code 1)."""
