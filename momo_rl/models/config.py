"""Configuration of the representation models; the defaults are the paper's architecture table (Point)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

KINDS = ("momo", "ivi", "ivi_sa", "pca_sa", "vip_sa")


@dataclass
class ModelConfig:
    kind: str = "momo"  # momo | ivi | ivi_sa | pca_sa | vip_sa
    obs_dim: int = 4  # observation size before any Δ augmentation
    # observation dims the encoder sees (the env spec's repr_index, e.g. the Drone's 6 of 18); [] = all
    # obs_dim dims. Callers always pass full observations: the representation selects these itself.
    repr_index: list[int] = field(default_factory=list)
    latent_dim: int = 4  # d_z: 4 Point / Manipulator, 6 Drone, 24 Ant
    norm_target: float = 10.0  # c in (1/d_z)·E‖ψ‖² ≤ c and in κ = c/(c+1)
    # encoder ψ: Linear(d_in→width)+swish, n_blocks residual blocks, Linear(width→d_z)
    width: int = 64
    n_blocks: int = 5
    # FiLM modulates the pre-activation of the input layer and of every block output (n_blocks + 1 sites);
    # film_inner also modulates the activation inside each block (2·n_blocks + 1 sites)
    film_inner: bool = False
    film_width: int = 128
    film_layers: int = 5
    # condition embedding: Fourier features [Δ, sin 2πkΔ, cos 2πkΔ for k in fourier_frequencies] → MLP.
    # Integer k (the paper's 1, 2) repeat with period 1, so Δ = 0 and Δ = 1 differ only in the raw Δ
    # feature; a k < 1 (e.g. 0.5) gives a feature that is monotone over [0, 1] (docs/experiments.md)
    fourier_frequencies: list[float] = field(default_factory=lambda: [1.0, 2.0])
    embed_width: int = 16
    embed_layers: int = 2
    embed_dim: int = 16
    # A_Δ = A0 + U(Δ)V(Δ)ᵀ, U and V MLPs with ReLU
    rank: int = 2
    lowrank_width: int = 64
    lowrank_layers: int = 2

    def validate(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"model.kind must be one of {KINDS}, got {self.kind!r}")
        for name in ("obs_dim", "latent_dim", "width", "film_width", "embed_width", "embed_dim",
                     "lowrank_width"):
            if getattr(self, name) < 1:
                raise ValueError(f"model.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("n_blocks", "film_layers", "embed_layers", "lowrank_layers"):
            if getattr(self, name) < 0:
                raise ValueError(f"model.{name} must be >= 0, got {getattr(self, name)}")
        index = list(self.repr_index)
        if len(set(index)) != len(index) or not all(0 <= i < self.obs_dim for i in index):
            raise ValueError(f"model.repr_index must list distinct dims in [0, obs_dim={self.obs_dim}), "
                             f"got {index}")
        if not 1 <= self.rank <= self.latent_dim:
            raise ValueError(f"model.rank must be in [1, latent_dim={self.latent_dim}], got {self.rank}")
        if self.norm_target <= 0:
            raise ValueError(f"model.norm_target must be > 0, got {self.norm_target}")
        if not all(math.isfinite(k) and k > 0 for k in self.fourier_frequencies):
            raise ValueError(f"model.fourier_frequencies must be finite and > 0, "
                             f"got {self.fourier_frequencies}")

    @property
    def input_dim(self) -> int:
        """Size of the observation part the encoder sees (len(repr_index), or obs_dim when it is empty)."""
        return len(self.repr_index) or self.obs_dim


@dataclass
class LossConfig:
    # "softmax": diagonal in the denominator (the paper's implementation note, default);
    # "exclude_positive": the equation's j ≠ i denominators; "ivi_code": the IvI reference code's variant
    convention: str = "softmax"
    # "mean" over anchors (the IvI reference code's normalisation, default) or "sum" (the paper's Σ_i):
    # the sum scales the InfoNCE gradient by the batch size against the 1.0 clip and the dual's λ·l2
    reduction: str = "mean"
    # approximations, off by default: contrast only inside groups of this many pairs (0 = the whole batch),
    # and bf16 autocast of the B×B conditioned future encoding
    negatives_group: int = 0
    bf16: bool = False
    # weight of preference_nce (not in the paper; 0 = off): pair i contrasted with itself under the Δ of
    # the first preference_candidates rows of the batch
    preference_weight: float = 0.0
    preference_candidates: int = 16
    dual_init: float = 1e-3  # initial norm-constraint multiplier λ
    dual_lr: float = 0.0  # Adam learning rate of log λ (0: the model's learning rate, as in the paper)
    vip_gamma: float = 0.98  # VIP-SA discount
    vip_eps: float = 1e-6  # VIP-SA: the ε inside log(ε + mean exp(·))

    def validate(self) -> None:
        if self.convention not in ("softmax", "exclude_positive", "ivi_code"):
            raise ValueError(f"loss.convention must be softmax | exclude_positive | ivi_code, got "
                             f"{self.convention!r}")
        if self.reduction not in ("mean", "sum"):
            raise ValueError(f"loss.reduction must be mean | sum, got {self.reduction!r}")
        if self.negatives_group < 0:
            raise ValueError(f"loss.negatives_group must be >= 0, got {self.negatives_group}")
        if not self.preference_weight >= 0:
            raise ValueError(f"loss.preference_weight must be >= 0, got {self.preference_weight}")
        if self.preference_candidates < 1:
            raise ValueError(f"loss.preference_candidates must be >= 1, got {self.preference_candidates}")
        if not self.dual_init > 0:
            raise ValueError(f"loss.dual_init must be > 0, got {self.dual_init}")
        if self.dual_lr < 0:
            raise ValueError(f"loss.dual_lr must be >= 0, got {self.dual_lr}")
        if not 0 < self.vip_gamma < 1:
            raise ValueError(f"loss.vip_gamma must be in (0, 1), got {self.vip_gamma}")
