"""Upsampler registry: a model name → how to build it and which weights it ships with.

PU-Net is registered here; another generator (e.g. PU-GAN's) registers an
:class:`Upsampler` with the same contract: a module mapping (B, patch_size, 3) float32
unit-sphere patches to (B, ratio·patch_size, 3).
"""
from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple

from pcstream.errors import InputError

if TYPE_CHECKING:
    from torch import nn

__all__ = ["Upsampler", "register", "get_upsampler", "build_model", "upsampler_names"]


class Upsampler(NamedTuple):
    """build(ratio) → module; weights: file name in pcstream/upsampling/weights (or None);
    min_points: the fewest input points the model can upsample (its smallest patch)."""

    name: str
    build: Callable[[int], "nn.Module"]
    ratio: int
    patch_size: int
    weights: str | None
    min_points: int


_REGISTRY: dict[str, Upsampler] = {}


def register(upsampler: Upsampler) -> None:
    """Add (or replace) an upsampler under its name."""
    _REGISTRY[upsampler.name] = upsampler


def upsampler_names() -> list[str]:
    return list(_REGISTRY)


def get_upsampler(name: str) -> Upsampler:
    """The registered upsampler ``name``, or :class:`InputError` listing the known names."""
    if name not in _REGISTRY:
        raise InputError(f"punet: unknown upsampler {name!r}; known: {', '.join(_REGISTRY)}")
    return _REGISTRY[name]


def build_model(name: str, *, ratio: int | None = None) -> "nn.Module":
    """A freshly initialised model ``name`` at ``ratio`` (default: its shipped ratio)."""
    up = get_upsampler(name)
    return up.build(up.ratio if ratio is None else ratio)


def _punet(ratio: int) -> "nn.Module":
    from pcstream.upsampling.model import PUNet

    return PUNet(ratio)


# PU-Net's patches hold a multiple of 8 points (levels N, N/2, N/4, N/8), and the coarsest
# level feeds a 3-NN interpolation: N/8 ≥ 3.
register(Upsampler(name="punet", build=_punet, ratio=4, patch_size=256, weights="punet_x4.pt", min_points=24))
