"""Viterbi decoding: latent waypoints → held-out states that the learned dynamics can chain together.

Nearest-neighbour decoding maps each latent waypoint to its own nearest held-out state, independently;
two consecutive decoded states may then be ones the model thinks unreachable from each other under Δ
(a safe latent waypoint decoding to an unsafe state). Here each waypoint z_t proposes its k nearest
held-out states x_t^1..x_t^k (under ψ_Δ, nearest first), and the decoded sequence is the choice of one
candidate per waypoint that maximises the Gauss-Markov chain's likelihood with the ends fixed,

    log p(x_{1:n} | z_0, z_g) = −(1/2κ) Σ_{t=1}^{n+1} ‖x_t − κ A x_{t−1}‖² + const,  x_0 = z_0, x_{n+1} = z_g,

the transition p(z' | z) = N(κ A z, κ I), κ = c / (c + 1) of :mod:`momo_rl.planning.gauss_markov` (the
posterior there, restricted to the candidates). The chain is first-order, so dynamic programming finds
the best of the kⁿ sequences in O(n k² d). Only the model (ψ_Δ, A_Δ, c) and the support's states enter,
never the support's Δ labels. ``waypoint_weight`` w > 0 adds −(w/2)‖x_t − z_t‖², pulling each choice
towards its own waypoint (w → ∞ is nearest-neighbour decoding); k = 1 is nearest neighbour for any w.
"""

from __future__ import annotations

import torch
from torch import Tensor

from momo_rl.planning.gauss_markov import _kappa


def _check_shapes(z0: Tensor, zg: Tensor, candidates: Tensor, A: Tensor, waypoints: Tensor | None) -> None:
    if candidates.dim() < 3:
        raise ValueError(f"candidates must have shape [..., n, k, d], got {tuple(candidates.shape)}")
    d = candidates.shape[-1]
    if A.dim() < 2 or A.shape[-2:] != (d, d):
        raise ValueError(f"A must have shape [..., {d}, {d}] to match the candidates, got {tuple(A.shape)}")
    for name, z in (("z0", z0), ("zg", zg)):
        if z.dim() < 1 or z.shape[-1] != d:
            raise ValueError(f"{name} must have shape [..., {d}], got {tuple(z.shape)}")
    if waypoints is not None and waypoints.shape[-2:] != (candidates.shape[-3], d):
        raise ValueError(f"waypoints must have shape [..., {candidates.shape[-3]}, {d}] (one per candidate "
                         f"set), got {tuple(waypoints.shape)}")


def transition_log_likelihood(prev: Tensor, nxt: Tensor, A: Tensor, kappa: float) -> Tensor:
    """log N(nxt; κ A prev, κ I) up to a constant, for every pair: prev [..., k1, d], nxt [..., k2, d]
    → [..., k1, k2]."""
    predicted = kappa * prev @ A.mT
    diff = nxt.unsqueeze(-3) - predicted.unsqueeze(-2)
    return -0.5 / kappa * diff.square().sum(-1)


def transition_energy(prev: Tensor, nxt: Tensor, A: Tensor, kappa: float) -> Tensor:
    """−log N(nxt; κ A prev, κ I) up to a constant, pair by pair: prev, nxt [..., d] → [...] (≥ 0)."""
    return 0.5 / kappa * (nxt - kappa * prev @ A.mT).square().sum(-1)


def sequence_log_likelihood(z0: Tensor, zg: Tensor, sequence: Tensor, A: Tensor, c: float) -> Tensor:
    """The chain's log-likelihood −(1/2κ) Σ ‖x_t − κ A x_{t−1}‖² (no constant) of sequence [..., n, d]
    between z0 and zg [..., d]: [...]."""
    chain = torch.cat([z0.unsqueeze(-2), sequence, zg.unsqueeze(-2)], dim=-2)
    return -transition_energy(chain[..., :-1, :], chain[..., 1:, :], A, _kappa(c)).sum(-1)


def viterbi_path(z0: Tensor, zg: Tensor, candidates: Tensor, A: Tensor, c: float,
                 waypoints: Tensor | None = None, waypoint_weight: float = 0.0) -> Tensor:
    """Which candidate of each waypoint: indices [..., n] into k of the most likely chain.

    z0, zg [..., d]: the start's and goal's latents (fixed ends); candidates [..., n, k, d]: the k candidate
    embeddings of each of the n waypoints; A [..., d, d] (A_Δ; batch dims broadcast); c: the norm target
    (κ = c / (c + 1)). ``waypoints`` [..., n, d] and ``waypoint_weight`` add −(w/2)‖x_t − z_t‖² per step.
    Ties go to the lower index (the nearer candidate when they are sorted nearest first).
    """
    _check_shapes(z0, zg, candidates, A, waypoints)
    if waypoint_weight < 0 or (waypoint_weight > 0 and waypoints is None):
        raise ValueError(f"waypoint_weight must be >= 0 and needs waypoints, got {waypoint_weight!r}")
    kappa = _kappa(c)
    x = candidates.double()  # k² scores per step: cheap, and float32 would round away near-ties
    A, z0, zg = A.double(), z0.double(), zg.double()
    emission = None
    if waypoint_weight > 0:
        emission = -0.5 * waypoint_weight * (x - waypoints.double().unsqueeze(-2)).square().sum(-1)
    n = x.shape[-3]
    score = transition_log_likelihood(z0.unsqueeze(-2), x[..., 0, :, :], A, kappa).squeeze(-2)  # [..., k]
    back = []
    for t in range(n):
        if t > 0:
            total = score.unsqueeze(-1) + transition_log_likelihood(x[..., t - 1, :, :], x[..., t, :, :],
                                                                    A, kappa)
            score, best_prev = total.max(dim=-2)  # [..., k]: the best predecessor of each candidate
            back.append(best_prev)
        if emission is not None:
            score = score + emission[..., t, :]
    score = score + transition_log_likelihood(x[..., n - 1, :, :], zg.unsqueeze(-2), A, kappa).squeeze(-1)
    choice = [score.argmax(dim=-1)]
    for best_prev in reversed(back):
        choice.append(best_prev.gather(-1, choice[-1].unsqueeze(-1)).squeeze(-1))
    return torch.stack(choice[::-1], dim=-1)


def viterbi_rows(embeddings: Tensor, candidates: Tensor, latents: Tensor, z0: Tensor, zg: Tensor, A: Tensor,
                 c: float, waypoint_weight: float = 0.0) -> Tensor:
    """Support rows [..., n] of the most likely chain, one of each waypoint's candidate rows [..., n, k].

    embeddings [M, d]: ψ_Δ of the support; latents [..., n, d] the plan's latent waypoints, z0, zg [..., d]
    its ends, A [d, d] (A_Δ)."""
    choice = viterbi_path(z0, zg, embeddings[candidates].to(latents.dtype), A, c, latents, waypoint_weight)
    return candidates.gather(-1, choice.unsqueeze(-1)).squeeze(-1)


def viterbi_decode(index, latents: Tensor, z0: Tensor, zg: Tensor, A: Tensor, c: float, k: int = 16,
                   waypoint_weight: float = 0.0) -> Tensor:
    """Support indices [..., n] decoded by :func:`viterbi_path` from a planner's nearest-neighbour index.

    ``index``: a :class:`~momo_rl.planning.decoding.SupportIndex` over ψ_Δ(support) (``query`` gives the
    k nearest rows, ``embeddings`` the rows); latents [..., n, d] the plan's latent waypoints, z0, zg
    [..., d] its ends, A [d, d] (A_Δ). k is capped at the support's size.
    """
    if isinstance(k, bool) or not isinstance(k, int) or k < 1:
        raise ValueError(f"viterbi candidates k must be a positive int, got {k!r}")
    candidates, _ = index.query(latents, min(k, len(index)))  # [..., n, k], nearest first
    return viterbi_rows(index.embeddings, candidates, latents, z0, zg, A, c, waypoint_weight)


def planner_viterbi_rows(representation, index, candidates: Tensor, latents: Tensor, z0: Tensor, zg: Tensor,
                         delta: float, waypoint_weight: float = 0.0) -> Tensor:
    """``LatentPlanner(decode="viterbi")``: of each waypoint's ``knn`` nearest support rows [..., n, knn]
    (from ``index``, the planner's support index at this Δ), the ones on the most likely chain under the
    representation's A_Δ (its transition; the identity for kinds that plan by interpolation). Returns
    [..., n, 1], the layout of a 1-nearest-neighbour query."""
    d = int(representation.latent_dim)
    dtype, device = latents.dtype, latents.device
    delta_t = torch.tensor(delta, dtype=dtype, device=device) if representation.conditioned else None
    with torch.no_grad():
        A = representation.transition(delta_t).detach().to(dtype).reshape(d, d)
    rows = viterbi_rows(index.embeddings, candidates, latents, z0, zg, A, float(representation.norm_target),
                        waypoint_weight)
    return rows.unsqueeze(-1)
