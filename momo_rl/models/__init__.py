"""Representations (IvI, MoMo, IvI-SA, PCA-SA, VIP-SA), their building blocks and their losses."""

from momo_rl.models.config import KINDS, LossConfig, ModelConfig
from momo_rl.models.representation import (
    IvIRepresentation,
    IvISARepresentation,
    MoMoRepresentation,
    PCASARepresentation,
    Representation,
    VIPSARepresentation,
    make_representation,
    representation_class,
)
from momo_rl.preference import check_delta

__all__ = [
    "KINDS", "LossConfig", "ModelConfig", "Representation", "IvIRepresentation", "IvISARepresentation",
    "MoMoRepresentation", "PCASARepresentation", "VIPSARepresentation", "check_delta", "make_representation",
    "representation_class",
]
