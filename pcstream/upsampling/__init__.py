"""Stage 2: PU-Net ×4 upsampling (model, training, patch-wise inference on any cloud).

Importing this package does not import torch; the model loads on first use.
"""
from __future__ import annotations

from pcstream.upsampling.infer import generate, upsample
from pcstream.upsampling.registry import Upsampler, get_upsampler, register


__all__ = ["upsample", "generate", "Upsampler", "get_upsampler", "register"]
