"""Shape checks for public entry points and the one error type users see.

``check_shape(pose, ("B", 36), "pose")`` raises a ``ValueError`` that names the argument,
the expected and the actual shape (cf. kornia ``core/check.py``); symbolic sizes are only
checked for the number of dimensions.
"""
from __future__ import annotations

import torch


class InputError(Exception):
    """Bad user input (a file, a flag, a sequence). The CLI prints ``str(err)`` as one line and
    exits with code 2; the message names the file or option and the problem."""


def check_shape(t: torch.Tensor, shape: tuple, name: str) -> None:
    """Raise ValueError unless ``t`` has ``len(shape)`` dims and the integer sizes match."""
    if not isinstance(t, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor of shape {shape}, got {type(t).__name__}")
    ok = t.dim() == len(shape) and all(not isinstance(s, int) or s == n for s, n in zip(shape, t.shape))
    if not ok:
        raise ValueError(f"{name}: expected shape {tuple(shape)}, got {tuple(t.shape)}")

