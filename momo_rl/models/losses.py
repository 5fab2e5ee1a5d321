"""Contrastive objectives (IvI's symmetric InfoNCE, MoMo's conditioned InfoNCE), VIP, the norm dual.

Every InfoNCE here takes the logit matrix M [G, K, K] with M[i, j] = log S_ij (for MoMo S^{Δ_i}_ij, so
the column term S^{Δ_j}_ji of paper eq. conditioned-info-nce is column i of the same matrix). The loss is
the mean over anchors of (row term + column term) / 2, the IvI reference code's normalisation.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from momo_rl.models.representation import MoMoRepresentation, Representation


def info_nce(logits: Tensor, convention: str = "softmax") -> tuple[Tensor, Tensor]:
    """Symmetric InfoNCE over logits [G, K, K] (or [K, K]); returns (loss, positive-retrieval accuracy).

    ``softmax``: −log softmax with the positive in the denominator (paper's implementation note);
    ``exclude_positive``: the equation's Σ_{j≠i} denominators; ``ivi_code``: the IvI reference code,
    alignment Σ_dims(φ−ψ)² plus logsumexp of −mean_dims(φ−ψ)² with the diagonal logit set to 0.
    """
    if logits.dim() == 2:
        logits = logits.unsqueeze(0)
    if logits.dim() != 3 or logits.shape[-1] != logits.shape[-2]:
        raise ValueError(f"logits must be [G, K, K], got {tuple(logits.shape)}")
    K = logits.shape[-1]
    eye = torch.eye(K, dtype=torch.bool, device=logits.device)
    pos = torch.diagonal(logits, dim1=-2, dim2=-1)  # [G, K]
    if convention == "softmax":
        row = torch.logsumexp(logits, dim=-1) - pos
        col = torch.logsumexp(logits, dim=-2) - pos
    elif convention == "exclude_positive":
        if K < 2:
            raise ValueError("exclude_positive needs at least two pairs per group")
        neg = logits.masked_fill(eye, -math.inf)
        row = torch.logsumexp(neg, dim=-1) - pos
        col = torch.logsumexp(neg, dim=-2) - pos
    elif convention == "ivi_code":
        raise ValueError("use ivi_code_info_nce(logits, latent_dim) for the IvI-code convention")
    else:
        raise ValueError(f"unknown InfoNCE convention {convention!r}")
    loss = 0.5 * (row + col).mean()
    return loss, retrieval_accuracy(logits)


def ivi_code_info_nce(logits: Tensor, latent_dim: int) -> tuple[Tensor, Tensor]:
    """The IvI reference code's loss, written from M = −½‖φ−ψ‖² (so ‖φ−ψ‖² = −2M)."""
    if logits.dim() == 2:
        logits = logits.unsqueeze(0)
    K = logits.shape[-1]
    eye = torch.eye(K, dtype=torch.bool, device=logits.device)
    sq = -2.0 * logits
    align = torch.diagonal(sq, dim1=-2, dim2=-1)
    neg = (-(sq / latent_dim)).masked_fill(eye, 0.0)
    unif = 0.5 * (torch.logsumexp(neg, dim=-1) + torch.logsumexp(neg, dim=-2))
    return (align + unif).mean(), retrieval_accuracy(logits)


def retrieval_accuracy(logits: Tensor) -> Tensor:
    """Fraction of anchors whose highest-scoring future is their own positive."""
    target = torch.arange(logits.shape[-1], device=logits.device)
    return (logits.argmax(-1) == target).float().mean()


def contrastive_loss(model: Representation, anchor: Tensor, future: Tensor, delta: Tensor,
                     convention: str = "softmax", group: int = 0, bf16: bool = False,
                     preference_candidates: int = 0) -> tuple[Tensor, dict[str, Tensor], Tensor]:
    """(loss, metrics, l2) for IvI / IvI-SA / MoMo; l2 = mean of ψ² over anchors and positive futures.
    ``preference_candidates`` > 0 (MoMo) adds ``metrics["preference"]``, :func:`preference_nce`."""
    logits, psi_a, psi_f = model.contrastive_logits(anchor, future, delta, group=group, bf16=bf16)
    if convention == "ivi_code":
        loss, acc = ivi_code_info_nce(logits, model.latent_dim)
    else:
        loss, acc = info_nce(logits, convention)
    l2 = 0.5 * (psi_a.pow(2).mean() + psi_f.pow(2).mean())
    metrics = {"accuracy": acc}
    if preference_candidates:
        positive = torch.diagonal(logits, dim1=-2, dim2=-1).reshape(-1)
        metrics["preference"] = preference_nce(model, anchor, future, delta, positive, preference_candidates)
    return loss, metrics, l2


def preference_nce(model: MoMoRepresentation, anchor: Tensor, future: Tensor, delta: Tensor, positive: Tensor,
                   candidates: int = 16) -> Tensor:
    """Which preference explains pair i (an addition to the paper, ``loss.preference_weight``):

        −log S^{Δi}_ii / (S^{Δi}_ii + Σ_{c ≠ i} S^{Δc}_ii),  c over the batch's first ``candidates`` rows,

    the mean over anchors. The B×B InfoNCE contrasts pair i with other *futures*, nearly all far from s_i,
    so it is lowered mostly by Δ-free geometry; here the same (s_i, s⁺_i) competes with itself under other
    batch rows' preferences, so a transition that only risk-tolerant trajectories make (the short risky
    passage) must score lower under a cautious Δ. Candidates are Δ labels of other sampled pairs, drawn from
    the data's marginal over Δ like the futures of the B×B term; ``positive`` [B] is log S^{Δi}_ii (the
    B×B logits' diagonal)."""
    P = model.preference_logits(anchor, future, delta, candidates)  # [B, C]
    B, C = P.shape
    own = torch.arange(B, device=P.device).unsqueeze(1) == torch.arange(C, device=P.device)  # c = i
    logits = torch.cat([positive.unsqueeze(1), P.masked_fill(own, -math.inf)], dim=1)
    return (torch.logsumexp(logits, dim=1) - positive).mean()


def conditioned_info_nce_reference(model: MoMoRepresentation, anchor: Tensor, future: Tensor, delta: Tensor,
                                   convention: str = "softmax") -> Tensor:
    """Slow, obviously-correct paper eq. conditioned-info-nce: one loop over anchors, plain encode calls.

    For anchor i: row_i = −log S^{Δi}_ii / Σ_j S^{Δi}_ij and col_i = −log S^{Δi}_ii / Σ_j S^{Δj}_ji.
    """
    B = anchor.shape[0]
    delta = delta.reshape(B, 1)
    rows = []
    for i in range(B):
        d_i = delta[i].expand(B, 1)
        phi_i = model.transition(delta[i]) @ model.encode(anchor[i], delta[i])
        psi_j = model.encode(future, d_i)  # every future under Δ_i
        rows.append(-0.5 * ((phi_i - psi_j) ** 2).sum(-1))
    log_s = torch.stack(rows)  # log_s[i, j] = log S^{Δi}_ij
    total = anchor.new_zeros(())
    for i in range(B):
        keep = torch.ones(B, dtype=torch.bool, device=anchor.device)
        if convention == "exclude_positive":
            keep[i] = False
        elif convention != "softmax":
            raise ValueError(f"reference implements softmax | exclude_positive, got {convention!r}")
        row = torch.logsumexp(log_s[i, keep], 0) - log_s[i, i]
        col = torch.logsumexp(log_s[keep, i], 0) - log_s[i, i]
        total = total + 0.5 * (row + col)
    return total / B


class NormConstraint(nn.Module):
    """(1/d_z)·E‖ψ‖² ≤ c by dual descent (IvI): penalty λ·l2 with λ = exp(log λ) held fixed in the primal
    term, plus the dual term log λ · (c − stopgrad(l2)), whose gradient c − l2 raises λ while l2 > c."""

    def __init__(self, target: float = 10.0, init: float = 1e-3, device: torch.device | str | None = None):
        super().__init__()
        if not init > 0:
            raise ValueError(f"dual multiplier must start > 0, got {init}")
        self.target = float(target)
        self.log_multiplier = nn.Parameter(torch.tensor(math.log(init), device=device))

    @property
    def multiplier(self) -> Tensor:
        return self.log_multiplier.detach().exp()

    def forward(self, l2: Tensor) -> Tensor:
        return self.multiplier * l2 + self.log_multiplier * (self.target - l2.detach())


def vip_loss(model: Representation, first: Tensor, obs: Tensor, next_obs: Tensor, goal: Tensor, delta: Tensor,
             gamma: float = 0.98, eps: float = 1e-6) -> tuple[Tensor, dict[str, Tensor]]:
    """VIP (Ma et al. 2023) with V(o, g) = −‖φ(o) − φ(g)‖₂ (the real L2 norm; IvI's public VIP
    baseline squares the sum of differences instead) and r = −1:
    (1−γ)·mean(−V(o_0, g)) + log(ε + mean exp(−(r + γ V(o', g) − V(o, g)))), all inputs [B, d_obs]."""
    z0, z, z1, zg = (model.encode(x, delta) for x in (first, obs, next_obs, goal))

    def value(a: Tensor, b: Tensor) -> Tensor:
        return -torch.sqrt(((a - b) ** 2).sum(-1) + 1e-12)

    v0, v, v1 = value(z0, zg), value(z, zg), value(z1, zg)
    value_term = (1 - gamma) * (-v0).mean()
    # log(ε + mean exp(x)) computed stably as logaddexp(logsumexp(x) − log B, log ε)
    x = -(-1.0 + gamma * v1 - v)
    neg_term = torch.logaddexp(torch.logsumexp(x, 0) - math.log(x.shape[0]), x.new_tensor(math.log(eps)))
    return value_term + neg_term, {"value_term": value_term.detach(), "neg_term": neg_term.detach()}
