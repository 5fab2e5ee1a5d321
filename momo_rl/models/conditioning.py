"""Preference conditioning: Fourier features of Δ, the shared condition embedding, FiLM, low-rank A_Δ."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn


def mlp(in_dim: int, hidden: int, n_hidden: int, out_dim: int, activation: type[nn.Module],
        device: torch.device | str | None = None) -> nn.Sequential:
    """``n_hidden`` hidden layers of width ``hidden`` with ``activation``, then a linear output layer."""
    layers: list[nn.Module] = []
    d = in_dim
    for _ in range(n_hidden):
        layers += [nn.Linear(d, hidden, device=device), activation()]
        d = hidden
    layers.append(nn.Linear(d, out_dim, device=device))
    return nn.Sequential(*layers)


class FourierFeatures(nn.Module):
    """Δ [..., 1] → [Δ, sin 2πkΔ, cos 2πkΔ for k in frequencies]; counters the spectral bias towards Δ."""

    def __init__(self, frequencies: Sequence[float] = (1, 2)):
        super().__init__()
        self.frequencies = tuple(float(k) for k in frequencies)
        self.out_dim = 1 + 2 * len(self.frequencies)

    def forward(self, delta: Tensor) -> Tensor:
        feats = [delta]
        for k in self.frequencies:
            feats += [torch.sin(2 * math.pi * k * delta), torch.cos(2 * math.pi * k * delta)]
        return torch.cat(feats, dim=-1)


class ConditionEmbedding(nn.Module):
    """Δ [..., 1] → e(Δ) [..., embed_dim], shared by the FiLM generator and by U, V."""

    def __init__(self, frequencies: Sequence[float] = (1, 2), width: int = 16, n_hidden: int = 2,
                 out_dim: int = 16, device: torch.device | str | None = None):
        super().__init__()
        self.features = FourierFeatures(frequencies)
        self.net = mlp(self.features.out_dim, width, n_hidden, out_dim, nn.SiLU, device)
        self.out_dim = out_dim

    def forward(self, delta: Tensor) -> Tensor:
        return self.net(self.features(delta))


class FiLMGenerator(nn.Module):
    """e(Δ) → (λ, β) for every modulation site of the encoder, each [..., width].

    The output layer starts at zero, so λ = 1 and β = 0 at initialisation: training starts from the
    unconditioned encoder and learns how far each preference departs from it.
    """

    def __init__(self, embed_dim: int, num_sites: int, site_width: int, hidden: int = 128,
                 n_hidden: int = 5, device: torch.device | str | None = None):
        super().__init__()
        self.num_sites, self.site_width = num_sites, site_width
        self.net = mlp(embed_dim, hidden, n_hidden, 2 * num_sites * site_width, nn.SiLU, device)
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, embedding: Tensor) -> tuple[list[Tensor], list[Tensor]]:
        out = self.net(embedding).unflatten(-1, (self.num_sites, 2, self.site_width))
        scales = [1.0 + out[..., s, 0, :] for s in range(self.num_sites)]
        shifts = [out[..., s, 1, :] for s in range(self.num_sites)]
        return scales, shifts


class LowRankTransition(nn.Module):
    """A_Δ = A0 + U(Δ)V(Δ)ᵀ (paper eq. conditioned-transition); A0 starts at the identity."""

    def __init__(self, embed_dim: int, latent_dim: int, rank: int = 2, hidden: int = 64, n_hidden: int = 2,
                 device: torch.device | str | None = None):
        super().__init__()
        self.latent_dim, self.rank = latent_dim, rank
        self.A0 = nn.Parameter(torch.eye(latent_dim, device=device))
        self.U = mlp(embed_dim, hidden, n_hidden, latent_dim * rank, nn.ReLU, device)
        self.V = mlp(embed_dim, hidden, n_hidden, latent_dim * rank, nn.ReLU, device)

    def forward(self, embedding: Tensor) -> Tensor:
        U = self.U(embedding).unflatten(-1, (self.latent_dim, self.rank))
        V = self.V(embedding).unflatten(-1, (self.latent_dim, self.rank))
        return self.A0 + U @ V.transpose(-1, -2)
