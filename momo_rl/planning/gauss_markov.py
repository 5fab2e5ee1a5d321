"""Planning by inference in the Gauss-Markov latent chain of a contrastive representation (IvI, MoMo).

The contrastive representation induces latent dynamics p(z' | z) = N(κ A z, κ I) with κ = c / (c + 1)
(paper eq. latent-dynamics). Conditioning on both endpoints z_0 and z_g = z_{n+1} of a chain of n
latent waypoints gives a Gaussian posterior over z_{1:n} with precision and information vector

    Λ = block-tridiag(sub = −A, diag = (1/κ) I + κ AᵀA, super = −Aᵀ),
    η = [A z_0, 0, …, 0, Aᵀ z_g],

mean Λ⁻¹ η and covariance Λ⁻¹. The paper's appendix "Planning Using Contrastive Representations" writes
the same diagonal as (c/(c+1)) AᵀA + ((c+1)/c) I; expanding −(1/2κ) Σ_k ‖z_k − κ A z_{k−1}‖² gives it too.

Λ is symmetric positive definite and block-tridiagonal, so a block Cholesky factorisation Λ = L Lᵀ with
L lower block-bidiagonal (diagonal blocks L_k, sub-diagonal blocks M_k) costs O(n d³) instead of the dense
O(n³ d³). Everything is batched over leading dimensions, with one A per query; A's batch shape may be
smaller than the endpoints' (e.g. one A_Δ for 1000 queries at the same Δ), in which case the factor is
computed once and broadcast.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor


def _kappa(c: float) -> float:
    if not (isinstance(c, int | float) and math.isfinite(c) and c > 0):
        raise ValueError(f"norm target c must be a finite positive number, got {c!r}")
    return float(c) / (float(c) + 1.0)


def _check_n(n: int) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"number of waypoints n must be a positive int, got {n!r}")
    return n


def _check_transition(A: Tensor) -> int:
    if not isinstance(A, Tensor) or A.dim() < 2 or A.shape[-1] != A.shape[-2]:
        shape = tuple(A.shape) if isinstance(A, Tensor) else type(A).__name__
        raise ValueError(f"A must be a tensor of shape [..., d, d], got {shape}")
    if not A.is_floating_point():
        raise ValueError(f"A must be a floating-point tensor, got dtype {A.dtype}")
    return A.shape[-1]


def _check_endpoints(A: Tensor, z0: Tensor, zg: Tensor) -> torch.Size:
    d = _check_transition(A)
    for name, z in (("z0", z0), ("zg", zg)):
        if not isinstance(z, Tensor) or z.dim() < 1 or z.shape[-1] != d:
            shape = tuple(z.shape) if isinstance(z, Tensor) else type(z).__name__
            raise ValueError(f"{name} must have shape [..., {d}] to match A [..., {d}, {d}], got {shape}")
    try:
        return torch.broadcast_shapes(A.shape[:-2], z0.shape[:-1], zg.shape[:-1])
    except RuntimeError:
        raise ValueError(
            f"batch shapes do not broadcast: A {tuple(A.shape)}, z0 {tuple(z0.shape)}, zg {tuple(zg.shape)}"
        ) from None


@dataclass
class GaussMarkovFactor:
    """Block Cholesky factor of Λ = L Lᵀ: diagonal blocks ``diag`` [..., n, d, d], sub-diagonal ``sub``
    [..., n−1, d, d]."""

    A: Tensor
    diag: Tensor
    sub: Tensor

    @property
    def n(self) -> int:
        return self.diag.shape[-3]


def _factor_blocks(A: Tensor, n: int, c: float) -> tuple[list[Tensor], list[Tensor]]:
    """The block Cholesky recursion: L_1..L_n and M_2..M_n of Λ = L Lᵀ as lists of [..., d, d]."""
    d = _check_transition(A)
    n = _check_n(n)
    kappa = _kappa(c)
    eye = torch.eye(d, dtype=A.dtype, device=A.device)
    D = eye / kappa + kappa * A.mT @ A
    minus_At = -A.mT
    diag = [torch.linalg.cholesky(D)]
    sub = []
    for _ in range(1, n):
        # M_k L_{k-1}ᵀ = −A  ⇔  L_{k-1} M_kᵀ = −Aᵀ
        M = torch.linalg.solve_triangular(diag[-1], minus_At, upper=False).mT
        diag.append(torch.linalg.cholesky(D - M @ M.mT))
        sub.append(M)
    return diag, sub


def gauss_markov_factor(A: Tensor, n: int, c: float) -> GaussMarkovFactor:
    """Block Cholesky factorisation of the posterior precision Λ(A, n, c); O(n d³), batched over A's batch."""
    diag, sub = _factor_blocks(A, n, c)
    d = A.shape[-1]
    sub_t = torch.stack(sub, dim=-3) if sub else A.new_zeros((*A.shape[:-2], 0, d, d))
    return GaussMarkovFactor(A=A, diag=torch.stack(diag, dim=-3), sub=sub_t)


def information_vector(A: Tensor, z0: Tensor, zg: Tensor, n: int) -> Tensor:
    """η = [A z_0, 0, …, 0, Aᵀ z_g] as [..., n, d] (for n = 1 both terms land on the single waypoint)."""
    batch = _check_endpoints(A, z0, zg)
    n = _check_n(n)
    d = A.shape[-1]
    first = (A @ z0.unsqueeze(-1)).squeeze(-1)
    last = (A.mT @ zg.unsqueeze(-1)).squeeze(-1)
    eta = torch.zeros((*batch, n, d), dtype=A.dtype, device=A.device)
    eta[..., 0, :] += first
    eta[..., n - 1, :] += last
    return eta


# The solves run on per-block lists (one unbind instead of an index op per block and step): the
# recursions are a few tiny matmuls per block, so the op count is their cost (n = 12, d = 4: the plan
# operator 0.55 → 0.37 ms).
def _forward_blocks(
    diag: Sequence[Tensor], sub: Sequence[Tensor], b: Sequence[Tensor | None]
) -> list[Tensor]:
    """Solve L y = b block by block; b[k] [..., d, r], or None for a zero block (k > 0)."""
    ys = [torch.linalg.solve_triangular(diag[0], b[0], upper=False)]
    for k in range(1, len(diag)):
        carried = sub[k - 1] @ ys[-1]
        rhs = carried.neg_() if b[k] is None else b[k] - carried
        ys.append(torch.linalg.solve_triangular(diag[k], rhs, upper=False))
    return ys


def _backward_blocks(diag: Sequence[Tensor], sub: Sequence[Tensor], y: Sequence[Tensor]) -> Tensor:
    """Solve Lᵀ x = y block by block; returns x stacked as [..., n, d, r]."""
    n = len(diag)
    xs = [torch.linalg.solve_triangular(diag[n - 1].mT, y[n - 1], upper=True)]
    for k in range(n - 2, -1, -1):
        rhs = y[k] - sub[k].mT @ xs[-1]
        xs.append(torch.linalg.solve_triangular(diag[k].mT, rhs, upper=True))
    return torch.stack(xs[::-1], dim=-3)


def _backward_solve(factor: GaussMarkovFactor, y: Tensor) -> Tensor:
    """Solve Lᵀ x = y for y [..., n, d, r]."""
    return _backward_blocks(factor.diag.unbind(-3), factor.sub.unbind(-3), y.unbind(-3))


def _solve(factor: GaussMarkovFactor, b: Tensor) -> Tensor:
    """Λ⁻¹ b for b [..., n, d, r] (r right-hand sides per block)."""
    diag, sub = factor.diag.unbind(-3), factor.sub.unbind(-3)
    return _backward_blocks(diag, sub, _forward_blocks(diag, sub, b.unbind(-3)))


def gauss_markov_mean(factor: GaussMarkovFactor, z0: Tensor, zg: Tensor) -> Tensor:
    """Posterior mean Λ⁻¹ η [..., n, d] from a precomputed factor (reuse it across endpoints of one A)."""
    eta = information_vector(factor.A, z0, zg, factor.n)
    return _solve(factor, eta.unsqueeze(-1)).squeeze(-1)


def gauss_markov_operator(A: Tensor, n: int, c: float) -> tuple[Tensor, Tensor]:
    """The posterior mean as a linear map of the endpoints: mean_k = P_k z0 + Q_k zg.

    Returns P, Q [..., n, d, d] (P = Λ⁻¹ E_1 A, Q = Λ⁻¹ E_n Aᵀ, E_k the k-th block column of the identity).
    A planner caches them per Δ, so planning a query at a seen Δ is two small matmuls.
    """
    diag, sub = _factor_blocks(A, n, c)
    d = A.shape[-1]
    zero = torch.zeros_like(A)
    rhs: list[Tensor | None] = [None] * len(diag)  # only the first and the last block are nonzero
    rhs[0] = torch.cat([A, zero], dim=-1)
    rhs[-1] = torch.cat([A if len(diag) == 1 else zero, A.mT], dim=-1)  # n = 1: both on one block
    sol = _backward_blocks(diag, sub, _forward_blocks(diag, sub, rhs))
    return sol[..., :d], sol[..., d:]


def apply_operator(P: Tensor, Q: Tensor, z0: Tensor, zg: Tensor) -> Tensor:
    """mean [..., n, d] = P z0 + Q zg for P, Q [..., n, d, d] and z0, zg [..., d] (batch dims broadcast)."""
    return (P @ z0.unsqueeze(-2).unsqueeze(-1) + Q @ zg.unsqueeze(-2).unsqueeze(-1)).squeeze(-1)


def gauss_markov_waypoints(A: Tensor, z0: Tensor, zg: Tensor, n: int, c: float) -> Tensor:
    """Posterior mean of the n latent waypoints between z0 and zg.

    A: [..., d, d] (the transition A_Δ), z0, zg: [..., d] (ψ_Δ of start and goal), c: the norm target.
    Batch dimensions broadcast. Returns [..., n, d] in A's dtype and device.
    """
    _check_endpoints(A, z0, zg)
    return gauss_markov_mean(gauss_markov_factor(A, n, c), z0.to(A.dtype), zg.to(A.dtype))


def gauss_markov_covariance(
    A: Tensor, n: int, c: float, cross: bool = False
) -> Tensor | tuple[Tensor, Tensor]:
    """Marginal covariance blocks Σ_kk = (Λ⁻¹)_kk [..., n, d, d] by block selected inversion, O(n d³).

    With ``cross=True`` also returns the neighbour blocks Σ_{k+1,k} [..., n−1, d, d]. The posterior
    covariance does not depend on the endpoints.
    """
    factor = gauss_markov_factor(A, n, c)
    # Λ = L Lᵀ, Σ = L⁻ᵀ L⁻¹. Row k of Lᵀ Σ = L⁻¹ gives, with G_k = M_{k+1} L_k⁻¹,
    # Σ_{k+1,k} = −Σ_{k+1,k+1} G_k and Σ_kk = (L_k L_kᵀ)⁻¹ + G_kᵀ Σ_{k+1,k+1} G_k.
    eye = torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
    inv_diag = torch.linalg.solve_triangular(factor.diag, eye.expand_as(factor.diag), upper=False)  # L_k⁻¹
    sigma = [inv_diag[..., -1, :, :].mT @ inv_diag[..., -1, :, :]]
    sigma_cross = []
    for k in range(factor.n - 2, -1, -1):
        G = factor.sub[..., k, :, :] @ inv_diag[..., k, :, :]
        sigma_cross.append(-sigma[-1] @ G)
        sigma.append(inv_diag[..., k, :, :].mT @ inv_diag[..., k, :, :] + G.mT @ sigma[-1] @ G)
    blocks = torch.stack(sigma[::-1], dim=-3)
    if not cross:
        return blocks
    cross_t = (
        torch.stack(sigma_cross[::-1], dim=-3)
        if sigma_cross
        else blocks.new_zeros((*blocks.shape[:-3], 0, *blocks.shape[-2:]))
    )
    return blocks, cross_t


def gauss_markov_samples(
    A: Tensor,
    z0: Tensor,
    zg: Tensor,
    n: int,
    c: float,
    num_samples: int,
    generator: torch.Generator | None = None,
) -> Tensor:
    """Posterior samples [num_samples, ..., n, d]: mean + L⁻ᵀ ε with ε ~ N(0, I), so Cov = L⁻ᵀ L⁻¹ = Λ⁻¹."""
    if isinstance(num_samples, bool) or not isinstance(num_samples, int) or num_samples < 1:
        raise ValueError(f"num_samples must be a positive int, got {num_samples!r}")
    batch = _check_endpoints(A, z0, zg)
    factor = gauss_markov_factor(A, n, c)
    mean = gauss_markov_mean(factor, z0.to(A.dtype), zg.to(A.dtype))
    noise = torch.randn(
        (num_samples, *batch, n, A.shape[-1]), generator=generator, dtype=A.dtype, device=A.device
    )
    return mean + _backward_solve(factor, noise.unsqueeze(-1)).squeeze(-1)


def dense_precision(A: Tensor, n: int, c: float) -> Tensor:
    """Λ as a dense [..., n d, n d] matrix: the O((n d)³) reference the block solver is tested against."""
    d = _check_transition(A)
    n = _check_n(n)
    kappa = _kappa(c)
    eye = torch.eye(d, dtype=A.dtype, device=A.device)
    D = eye / kappa + kappa * A.mT @ A
    lam = torch.zeros((*A.shape[:-2], n * d, n * d), dtype=A.dtype, device=A.device)
    for k in range(n):
        lam[..., k * d : (k + 1) * d, k * d : (k + 1) * d] = D
        if k > 0:
            lam[..., k * d : (k + 1) * d, (k - 1) * d : k * d] = -A
            lam[..., (k - 1) * d : k * d, k * d : (k + 1) * d] = -A.mT
    return lam
