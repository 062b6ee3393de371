"""``pcstream.denoise(xyz)`` and ``pcstream.upsample(xyz)`` although both are also packages.

Importing ``pcstream.denoising.tpdn`` binds the *package* ``pcstream.denoising`` on ``pcstream``,
which would shadow a function of the same name; so the package itself is made callable.
"""
from __future__ import annotations

import sys
import types
from collections.abc import Callable
from typing import Any

__all__ = ["make_package_callable"]


def make_package_callable(package: str, function: Callable[..., Any]) -> None:
    """Calling the module ``package`` calls ``function`` with the same arguments."""

    class _CallablePackage(types.ModuleType):
        __doc__ = function.__doc__

        def __call__(self, *args: Any, **kwargs: Any) -> Any:
            return function(*args, **kwargs)

    sys.modules[package].__class__ = _CallablePackage
