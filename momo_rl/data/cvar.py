"""Empirical CVaR of per-step costs: the trajectory's raw preference statistic (paper §4.1).

We use the Rockafellar–Uryasev CVaR of the empirical (uniform over steps) cost distribution:

    CVaR_α = VaR_α + E[(δ − VaR_α)+] / (1 − α),

which equals the mean of the worst ``(1 − α)·T`` steps, the boundary step weighted by the fractional part.
The paper's literal tail set ``{t : δ_t ≥ q_α}`` is NOT used: when more than a fraction α of a trajectory
costs 0 (the usual case), q_α = 0, the "tail" is the whole trajectory and CVaR collapses to the plain mean
(200 steps, 10 of cost 0.6: the degenerate set gives 0.03, the RU CVaR 0.3). A trajectory shorter than
``1 / (1 − α)`` steps has a tail mass below one step, so its CVaR is its maximum cost.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["cvar", "segment_cvar"]


def _check_alpha(alpha: float) -> float:
    alpha = float(alpha)
    if not 0.0 < alpha < 1.0:
        raise ValueError(f"CVaR level alpha must lie in (0, 1), got {alpha}")
    return alpha


def _check_costs(costs: Tensor) -> Tensor:
    if not isinstance(costs, Tensor):
        raise TypeError(f"costs must be a torch.Tensor, got {type(costs).__name__}")
    if not costs.is_floating_point():
        costs = costs.to(torch.get_default_dtype())
    if torch.isnan(costs).any():
        raise ValueError("costs contain NaN")
    if torch.isinf(costs).any():
        raise ValueError("costs contain inf")
    if (costs < 0).any():
        raise ValueError(f"costs must be non-negative, got a minimum of {costs.min().item()}")
    return costs


def segment_cvar(costs: Tensor, lengths: Tensor, alpha: float = 0.9) -> Tensor:
    """CVaR_α of consecutive segments of a flat cost vector (one segment per trajectory).

    ``costs`` [N] holds the trajectories back to back, ``lengths`` [E] (positive, summing to N) their
    lengths; returns [E] in the dtype of ``costs``, on its device. O(N log N), no padding, so one very long
    trajectory costs no more memory than its own steps.
    """
    alpha = _check_alpha(alpha)
    costs = _check_costs(costs)
    if costs.ndim != 1:
        raise ValueError(f"segment_cvar expects flat costs [N], got shape {tuple(costs.shape)}")
    lengths = torch.as_tensor(lengths, device=costs.device)
    if lengths.ndim != 1 or lengths.is_floating_point():
        raise ValueError(f"lengths must be a 1-D integer tensor, got shape {tuple(lengths.shape)}")
    lengths = lengths.to(torch.int64)
    if lengths.numel() == 0:
        raise ValueError("no trajectories: lengths is empty")
    if (lengths <= 0).any():
        raise ValueError(f"empty trajectory: lengths contain {lengths.min().item()}")
    if int(lengths.sum()) != costs.numel():
        raise ValueError(f"lengths sum to {int(lengths.sum())} but there are {costs.numel()} costs")

    n_seg = lengths.numel()
    seg = torch.repeat_interleave(torch.arange(n_seg, device=costs.device), lengths)
    # Sort by cost (descending), then stably by segment: each segment's costs end up contiguous, worst first.
    by_cost = torch.sort(costs, descending=True, stable=True).indices
    by_seg = torch.sort(seg[by_cost], stable=True).indices
    order = by_cost[by_seg]
    sorted_costs = costs[order].to(torch.float64)

    starts = torch.cumsum(lengths, 0) - lengths
    rank = torch.arange(costs.numel(), device=costs.device) - starts[seg]  # 0 = worst step of its segment
    tail_mass = (1.0 - alpha) * lengths.to(torch.float64)  # m = (1 − α)·T steps
    # (1 − α)·T is often an integer up to rounding (α = 0.9, T = 200): snap it so the boundary step is exact.
    snapped = torch.round(tail_mass)
    tail_mass = torch.where((tail_mass - snapped).abs() < 1e-9 * lengths, snapped, tail_mass)
    # If m < 1 the tail is a fraction of the worst step and the CVaR is the maximum; the weights below give
    # exactly that (weight m on the worst step, divided by m).
    tail_mass = tail_mass.clamp_min(torch.finfo(torch.float64).tiny)
    weight = (tail_mass[seg] - rank).clamp(0.0, 1.0)
    tail_sum = torch.zeros(n_seg, dtype=torch.float64, device=costs.device)
    tail_sum.index_add_(0, seg, weight * sorted_costs)
    return (tail_sum / tail_mass).to(costs.dtype)


def cvar(
    costs: Tensor, alpha: float = 0.9, lengths: Tensor | None = None, *, mask: Tensor | None = None
) -> Tensor:
    """Rockafellar–Uryasev empirical CVaR_α of per-step costs (see the module docstring).

    - ``costs`` [T] (one trajectory) → scalar tensor.
    - ``costs`` [B, T] → [B]; row b uses its first ``lengths[b]`` steps (padding ignored), or the steps
      where ``mask[b]`` is True; with neither, every row is a full trajectory of T steps.

    The result has the dtype and device of ``costs`` (integer costs become the default float dtype).
    Raises ``ValueError`` for α outside (0, 1), NaN/inf or negative costs, and empty trajectories.
    """
    alpha = _check_alpha(alpha)
    if not isinstance(costs, Tensor):
        raise TypeError(f"costs must be a torch.Tensor, got {type(costs).__name__}")
    if costs.ndim == 1:
        if lengths is not None or mask is not None:
            raise ValueError("lengths/mask apply to batched costs [B, T]; got a 1-D trajectory")
        if costs.numel() == 0:
            raise ValueError("empty trajectory: costs has no steps")
        return segment_cvar(costs, torch.tensor([costs.numel()], device=costs.device), alpha)[0]
    if costs.ndim != 2:
        raise ValueError(f"costs must be [T] or [B, T], got shape {tuple(costs.shape)}")
    if lengths is not None and mask is not None:
        raise ValueError("pass lengths or mask, not both")
    batch, horizon = costs.shape
    if batch == 0:
        raise ValueError("no trajectories: costs has batch size 0")
    if mask is None:
        if lengths is None:
            lengths = torch.full((batch,), horizon, dtype=torch.int64, device=costs.device)
        lengths = torch.as_tensor(lengths, device=costs.device)
        if lengths.shape != (batch,) or lengths.is_floating_point():
            raise ValueError(f"lengths must be an integer tensor [{batch}], got {tuple(lengths.shape)}")
        if (lengths > horizon).any():
            raise ValueError(f"lengths exceed the padded horizon {horizon}: max {int(lengths.max())}")
        mask = torch.arange(horizon, device=costs.device) < lengths[:, None]
    else:
        mask = torch.as_tensor(mask, device=costs.device)
        if mask.shape != costs.shape or mask.dtype != torch.bool:
            raise ValueError(f"mask must be a bool tensor of shape {tuple(costs.shape)}")
    counts = mask.sum(1)
    if (counts == 0).any():
        raise ValueError(f"empty trajectory: row {int((counts == 0).nonzero()[0])} has no steps")
    # Boolean indexing flattens row-major, so each row's valid steps stay contiguous and in row order.
    return segment_cvar(costs[mask], counts, alpha)
