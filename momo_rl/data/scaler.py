"""Map raw trajectory CVaRs to preference labels Δ ∈ [0, 1], fitted on the training split only.

Three kinds, all monotone non-decreasing, clipping values outside the fitted range to 0 or 1:

- ``"quantile"`` (default): rank scaling, the empirical CDF of the training CVaRs interpolated linearly
  between knots. Ties share one knot at their mid-rank, then the knots are stretched so the smallest
  training value maps to 0 and the largest to 1. The labels fill [0, 1] roughly uniformly.
- ``"minmax"``: the paper's choice, (x − min) / (max − min) over the training CVaRs.
- ``"clipped"``: min-max between two percentiles of the training CVaRs (default 1 and 99).

Why quantile is the default: an early prototype of the method found that min-max is set by a few
extreme trajectories, so only ~1 % of labels fell above 0.9; plans queried at Δ near 1 were then
off-distribution and the cost curve dropped at Δ = 1. Rank scaling keeps the order and covers [0, 1].

The fitted state is a small JSON-serialisable dict (``state_dict``) stored in the dataset metadata and in
every checkpoint, so a model is always queried on the scale it was trained on.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from torch import Tensor

__all__ = ["DeltaScaler", "SCALER_KINDS", "ZERO_RISK", "check_zero_risk", "preference_labels"]

SCALER_KINDS = ("quantile", "minmax", "clipped")
ZERO_RISK = ("lowest", "uniform")  # labels of cost-free trajectories (preference_labels)
_STATE_VERSION = 1


def _as_float64(raw: Any, what: str) -> Tensor:
    t = torch.as_tensor(raw).detach().to("cpu", torch.float64).reshape(-1)
    if t.numel() == 0:
        raise ValueError(f"{what} is empty")
    if torch.isnan(t).any():
        raise ValueError(f"{what} contains NaN")
    return t


class DeltaScaler:
    """Raw CVaR → Δ ∈ [0, 1]. ``fit`` on training CVaRs, then ``transform`` anything.

    Args:
        kind: ``"quantile"`` | ``"minmax"`` | ``"clipped"`` (see the module docstring).
        percentiles: (low, high) percentiles in [0, 100] for ``"clipped"``.
        max_knots: the quantile scaler keeps at most this many knots (evenly spread in Δ) so its state stays
            small with many trajectories; the interpolation error is then below ~1 / max_knots in Δ.
    """

    def __init__(
        self, kind: str = "quantile", *, percentiles: tuple[float, float] = (1.0, 99.0), max_knots: int = 1001
    ) -> None:
        if kind not in SCALER_KINDS:
            raise ValueError(f"unknown Δ scaler kind {kind!r}; choose one of {SCALER_KINDS}")
        low, high = (float(p) for p in percentiles)
        if not 0.0 <= low < high <= 100.0:
            raise ValueError(f"clipped-scaler percentiles need 0 <= low < high <= 100, got {percentiles}")
        if max_knots < 2:
            raise ValueError(f"max_knots must be at least 2, got {max_knots}")
        self.kind = kind
        self.percentiles = (low, high)
        self.max_knots = int(max_knots)
        self.knots_x: Tensor | None = None  # float64 [K], strictly increasing raw values
        self.knots_y: Tensor | None = None  # float64 [K], strictly increasing from 0 to 1

    @property
    def fitted(self) -> bool:
        return self.knots_x is not None

    def fit(self, raw: Tensor) -> DeltaScaler:
        """Fit on the training split's raw CVaRs (any shape, flattened). Returns ``self``."""
        x = _as_float64(raw, "raw CVaRs to fit the Δ scaler on")
        if torch.isinf(x).any():
            raise ValueError("raw CVaRs to fit the Δ scaler on contain inf")
        if self.kind == "minmax":
            lo, hi = x.min(), x.max()
            knots_x, knots_y = torch.stack([lo, hi]), torch.tensor([0.0, 1.0], dtype=torch.float64)
        elif self.kind == "clipped":
            q = torch.tensor(self.percentiles, dtype=torch.float64) / 100.0
            lo, hi = torch.quantile(x, q)
            knots_x, knots_y = torch.stack([lo, hi]), torch.tensor([0.0, 1.0], dtype=torch.float64)
        else:
            knots_x, knots_y = self._rank_knots(x)
        if knots_x.numel() < 2 or not bool(knots_x[-1] > knots_x[0]):
            raise ValueError(
                f"cannot fit a {self.kind!r} Δ scaler: the training CVaRs span no range "
                f"(all equal to {x[0].item():.6g} within the fitted percentiles): no preference signal"
            )
        self.knots_x, self.knots_y = knots_x, knots_y
        return self

    def _rank_knots(self, x: Tensor) -> tuple[Tensor, Tensor]:
        values, counts = torch.unique(x, sorted=True, return_counts=True)
        cdf_after = torch.cumsum(counts, 0).to(torch.float64) / x.numel()
        mid_rank = cdf_after - 0.5 * counts / x.numel()  # a tie block sits at the middle of its CDF jump
        if values.numel() < 2:
            return values, mid_rank
        y = (mid_rank - mid_rank[0]) / (mid_rank[-1] - mid_rank[0])
        if values.numel() > self.max_knots:
            # Keep the knots nearest to evenly spaced Δ levels (and both ends): the curve stays monotone.
            targets = torch.linspace(0.0, 1.0, self.max_knots, dtype=torch.float64)
            keep = torch.unique(torch.searchsorted(y, targets).clamp_max(values.numel() - 1))
            values, y = values[keep], y[keep]
        return values, y

    def transform(self, raw: Tensor | float) -> Tensor:
        """Δ for raw CVaRs (any shape). Floating input keeps its dtype and device; values clip to [0, 1]."""
        if not self.fitted:
            raise RuntimeError("DeltaScaler.transform called before fit (or from_state_dict)")
        raw_t = torch.as_tensor(raw)
        out_dtype = raw_t.dtype if raw_t.is_floating_point() else torch.get_default_dtype()
        x = raw_t.detach().to(torch.float64)
        if torch.isnan(x).any():
            raise ValueError("raw CVaRs to transform contain NaN")
        kx = self.knots_x.to(x.device)
        ky = self.knots_y.to(x.device)
        flat = x.reshape(-1).contiguous()
        # Piecewise-linear interpolation through the knots, constant (0 or 1) outside them.
        right = torch.searchsorted(kx, flat, right=True).clamp(1, kx.numel() - 1)
        x0, x1, y0, y1 = kx[right - 1], kx[right], ky[right - 1], ky[right]
        t = ((flat - x0) / (x1 - x0)).clamp(0.0, 1.0)
        delta = (y0 + t * (y1 - y0)).clamp(0.0, 1.0)
        return delta.reshape(x.shape).to(out_dtype)

    __call__ = transform

    def state_dict(self) -> dict[str, Any]:
        if not self.fitted:
            raise RuntimeError("DeltaScaler.state_dict called before fit")
        return {
            "version": _STATE_VERSION,
            "kind": self.kind,
            "percentiles": list(self.percentiles),
            "max_knots": self.max_knots,
            "knots_x": [float(v) for v in self.knots_x],
            "knots_y": [float(v) for v in self.knots_y],
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> DeltaScaler:
        try:
            version, kind = state["version"], state["kind"]
            knots_x, knots_y = state["knots_x"], state["knots_y"]
        except (KeyError, TypeError) as e:
            raise ValueError(f"not a DeltaScaler state: missing {e}") from None
        if version != _STATE_VERSION:
            raise ValueError(f"DeltaScaler state version {version} unsupported (expected {_STATE_VERSION})")
        scaler = cls(kind, percentiles=tuple(state.get("percentiles", (1.0, 99.0))),
                     max_knots=int(state.get("max_knots", 1001)))
        kx = torch.tensor(knots_x, dtype=torch.float64)
        ky = torch.tensor(knots_y, dtype=torch.float64)
        if (
            kx.ndim != 1 or kx.shape != ky.shape or kx.numel() < 2
            or not all(math.isfinite(v) for v in knots_x + knots_y)
            or not bool((kx[1:] > kx[:-1]).all()) or not bool((ky[1:] >= ky[:-1]).all())
            or ky[0] != 0.0 or ky[-1] != 1.0
        ):
            raise ValueError("corrupt DeltaScaler state: knots must be finite, increasing, onto [0, 1]")
        scaler.knots_x, scaler.knots_y = kx, ky
        return scaler

    def __repr__(self) -> str:
        if not self.fitted:
            return f"DeltaScaler(kind={self.kind!r}, unfitted)"
        return (f"DeltaScaler(kind={self.kind!r}, range=[{self.knots_x[0].item():.4g}, "
                f"{self.knots_x[-1].item():.4g}], knots={self.knots_x.numel()})")


def check_zero_risk(zero_risk: str) -> None:
    """Refuse a ``zero_risk`` :func:`preference_labels` does not know (callers check before collecting)."""
    if zero_risk not in ZERO_RISK:
        raise ValueError(f"zero_risk must be one of {', '.join(ZERO_RISK)}, got {zero_risk!r}")


def preference_labels(cvar: Tensor, fit_on: Tensor, scaler: DeltaScaler, zero_risk: str = "lowest",
                      seed: int = 0) -> Tensor:
    """Δ labels [E] of trajectories with raw CVaRs ``cvar`` [E]; an unfitted ``scaler`` is fitted on the
    rows ``fit_on`` [E] (bool: the training split).

    ``zero_risk`` says what a trajectory of zero CVaR (it never incurs a cost) is labelled:

    - ``"lowest"`` (default, the paper's): the scaler's label of 0, the lowest Δ. Then Δ = 0 is the point
      mass of every cost-free trajectory; on the apartment those are 11 % of the trajectories, they keep
      clear of every wall, and none of them crosses from one room to another.
    - ``"uniform"``: a cost-free trajectory is what any preference would do for its task, so it reveals
      none: its label is drawn uniformly from [0, 1] (seeded), and the scaler is fitted on the trajectories
      with a cost, which alone span the preferences. Δ = 0 is then the least risky of those.
    """
    check_zero_risk(zero_risk)
    cvar, fit_on = cvar.reshape(-1), fit_on.reshape(-1).bool()
    free = cvar <= 0 if zero_risk == "uniform" else torch.zeros_like(fit_on)
    if not scaler.fitted:
        if not bool((fit_on & ~free).any()):
            raise ValueError("zero_risk='uniform' needs training trajectories with a positive CVaR")
        scaler.fit(cvar[fit_on & ~free])
    delta = scaler.transform(cvar).to(torch.float32)
    if bool(free.any()):
        generator = torch.Generator().manual_seed(int(seed))
        delta[free] = torch.rand(int(free.sum()), generator=generator)
    return delta
