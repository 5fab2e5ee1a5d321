"""The preference Δ: the one check that a value is a preference, and the one cache key per Δ.

A preference is a float in [0, 1] (0: risk-averse, 1: risk-tolerant). Every public entry point passes the
Δ it is given through :func:`check_delta`, so a NaN or out-of-range value is refused with the same
``ValueError`` wherever it enters. Caches kept per Δ (the planner's frozen encoders, plan operators and
support indices) are keyed by :func:`delta_key`.
"""

from __future__ import annotations

import sys
from typing import Any

import numpy as np


def delta_error(name: str, value: Any) -> ValueError:
    return ValueError(f"{name} must lie in [0, 1] (and not NaN), got {value}")


def check_delta(delta: Any, name: str = "preference delta") -> None:
    """Raise ``ValueError`` naming ``name`` and the first value that is NaN or outside [0, 1].

    ``delta``: a number, a sequence, a numpy array or a torch tensor of any shape (a tensor is checked
    where it lives: one reduction, one host sync). Importing this module does not import torch."""
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(delta, torch.Tensor):
        bad = ~((delta >= 0) & (delta <= 1))  # NaN fails both comparisons
        if delta.numel() and bool(bad.any()):
            raise delta_error(name, delta[bad].flatten()[0].item())
        return
    values = np.asarray(delta, dtype=np.float64)
    bad = ~((values >= 0) & (values <= 1))
    if bad.any():
        raise delta_error(name, values[bad].flatten()[0].item())


def delta_key(delta: Any) -> float | None:
    """The cache key of one Δ (a number or a one-element tensor; None: Δ-independent), checked: Δ rounded
    to float32, so that 0.3 given as a Python float and as a float32 tensor share one entry."""
    if delta is None:
        return None
    value = float(delta)
    if not 0.0 <= value <= 1.0:  # NaN fails too
        raise delta_error("preference delta", value)
    return float(np.float32(value))
