"""Representations (IvI, MoMo, IvI-SA, PCA-SA, VIP-SA), their building blocks and their losses.

The configs (``momo_rl.models.config``) import nothing heavy; the representations are imported lazily on
first use, so that an entry point can parse and check its config before seconds of importing torch.
"""

from __future__ import annotations

import importlib
from typing import Any

from momo_rl.models.config import KINDS, LossConfig, ModelConfig
from momo_rl.preference import check_delta

_LAZY = {
    name: "momo_rl.models.representation"
    for name in ("IvIRepresentation", "IvISARepresentation", "MoMoRepresentation", "PCASARepresentation",
                 "Representation", "VIPSARepresentation", "make_representation", "representation_class")
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'momo_rl.models' has no attribute {name!r}")


__all__ = [
    "KINDS", "LossConfig", "ModelConfig", "Representation", "IvIRepresentation", "IvISARepresentation",
    "MoMoRepresentation", "PCASARepresentation", "VIPSARepresentation", "check_delta", "make_representation",
    "representation_class",
]
