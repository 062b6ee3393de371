"""Reading model files without running code from them: ``torch.load(weights_only=True)``.

A weights file (a state dict) or a training checkpoint (a dict of state dicts, RNG states and
plain values) holds tensors and plain Python values only; anything else in its pickle, such
as a crafted object whose unpickling would call a function, is refused, naming the file.
"""
from __future__ import annotations

import os
import pickle
import zipfile
from typing import Any

from pcstream.errors import InputError

__all__ = ["load_checkpoint", "load_state_dict"]


def load_checkpoint(path: str | os.PathLike[str], *, device: str = "cpu") -> dict[str, Any]:
    """The dict saved at ``path`` (tensors mapped to ``device``); :class:`InputError` naming the
    file when it is missing, is not a torch file, or holds anything but tensors and plain values."""
    import torch

    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise InputError(f"{path}: is a directory, not a model file") from None
    except pickle.UnpicklingError as err:
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise InputError(f"{path}: refused: it holds objects other than tensors and plain values, which "
                         f"loading could run as code ({first})") from None
    except (OSError, RuntimeError, EOFError, ValueError, TypeError, AttributeError, IndexError, KeyError,
            zipfile.BadZipFile) as err:
        raise InputError(f"{path}: not a torch model file ({type(err).__name__}: {err})") from None
    if not isinstance(state, dict):
        raise InputError(f"{path}: expected a dict of tensors, found {type(state).__name__}")
    return state


def load_state_dict(path: str | os.PathLike[str], *, device: str = "cpu") -> dict[str, Any]:
    """The model state dict at ``path``: a weights file, or a training checkpoint's ``"model"``."""
    state = load_checkpoint(path, device=device)
    model = state.get("model")
    return model if isinstance(model, dict) else state
