"""Optional dependencies: which ``pip install 'pcstream[EXTRA]'`` brings which module.

``pip install pcstream`` gives I/O, tiling, the engine, TPDn and smoothing; the heavy parts
come with extras, and a feature that needs a missing one says which to install.
"""
from __future__ import annotations

import importlib
import importlib.util
from typing import Any

from pcstream.errors import InputError

__all__ = ["EXTRAS", "MissingExtra", "require", "load", "cuda_problem"]

# extra → (module it provides, what needs it)
EXTRAS: dict[str, tuple[str, str]] = {
    "upsample": ("torch", "PU-Net upsampling (the punet stage, pcstream upsample, pcstream train)"),
    "eval": ("open3d", "meshes: point-to-face distances, synthetic scans, pcstream mesh"),
    "parquet": ("pyarrow", "Parquet input and output"),
    "plots": ("matplotlib", "pictures: --explain plots, training curves"),
}


class MissingExtra(InputError):
    """A feature whose optional dependency is not installed (exit code 2 from the CLI)."""


def require(module: str, what: str) -> None:
    """:class:`MissingExtra` naming the extra to install unless ``module`` (one of
    :data:`EXTRAS`' modules) is importable; ``what``: the feature that needs it."""
    if importlib.util.find_spec(module) is None:
        extra = next(name for name, (provides, _) in EXTRAS.items() if provides == module)
        raise MissingExtra(f"{what} needs {module}, which is not installed: pip install 'pcstream[{extra}]' "
                           "(or 'pcstream[all]')")


def load(module: str, what: str) -> Any:
    """``module`` imported (see :func:`require` for when it is missing), typed as Any: Open3D's
    stubs declare required arguments that its bindings default."""
    require(module, what)
    return importlib.import_module(module)


def cuda_problem(device: str) -> str | None:
    """Why the CUDA ``device`` ('cuda' or 'cuda:N') cannot be used in this process, or None."""
    if importlib.util.find_spec("torch") is None:
        return "torch is not installed"
    import torch

    if not torch.cuda.is_available():
        return "torch sees no CUDA device (torch.cuda.is_available() is False)"
    index = int(device.partition(":")[2] or 0)
    count = torch.cuda.device_count()
    return None if index < count else f"there are {count} CUDA device(s), numbered from 0"
