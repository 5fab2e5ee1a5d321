"""CVaR statistic and Δ scaler: hand-computed cases and the contracts in docs/DESIGN.md."""

from __future__ import annotations

import json

import pytest
import torch

import momo_rl
from momo_rl.data.cvar import cvar, segment_cvar
from momo_rl.data.scaler import DeltaScaler


def test_more_than_alpha_of_the_steps_cost_zero():
    # The degenerate "≥ quantile" tail set gives the plain mean 0.03; RU CVaR averages the worst 20 steps.
    costs = torch.zeros(200)
    costs[50:60] = 0.6
    assert cvar(costs, alpha=0.9).item() == pytest.approx(0.3, abs=1e-7)
    assert momo_rl.cvar(costs.flip(0)).item() == pytest.approx(0.3, abs=1e-7)


def test_fractional_boundary_step():
    # 15 steps, α = 0.9: tail mass 1.5 steps = the worst step plus half of the second worst.
    shuffle = torch.randperm(15, generator=torch.Generator().manual_seed(0))
    costs = torch.arange(15, dtype=torch.float64)[shuffle]
    assert cvar(costs).item() == pytest.approx((14 + 0.5 * 13) / 1.5)
    # α = 0.75 on 10 steps: 2.5 steps → (9 + 8 + 0.5·7) / 2.5.
    assert cvar(torch.arange(10.0), alpha=0.75).item() == pytest.approx((9 + 8 + 3.5) / 2.5, rel=1e-6)


def test_ru_definition_matches_var_plus_excess():
    # CVaR = VaR + E[(δ − VaR)+] / (1 − α) with VaR the α-quantile (lower) of the empirical distribution.
    g = torch.Generator().manual_seed(3)
    for n in (7, 15, 40, 201):
        costs = torch.rand(n, generator=g, dtype=torch.float64) ** 3
        for alpha in (0.5, 0.8, 0.9, 0.95):
            s = torch.sort(costs).values
            var = s[min(int(torch.tensor(alpha * n).ceil()) - 1, n - 1)]
            expected = var + (costs - var).clamp_min(0).mean() / (1 - alpha)
            assert cvar(costs, alpha).item() == pytest.approx(expected.item(), rel=1e-9)


def test_short_trajectory_is_its_maximum():
    # Fewer than 1 / (1 − α) = 10 steps: the tail is less than one step.
    assert cvar(torch.tensor([0.1, 0.7, 0.2])).item() == pytest.approx(0.7)
    assert cvar(torch.tensor([0.4])).item() == pytest.approx(0.4)
    assert cvar(torch.tensor([0.0, 0.3, 0.0, 0.3]), alpha=0.99).item() == pytest.approx(0.3)


def test_ties_and_constants():
    assert cvar(torch.full((37,), 0.25)).item() == pytest.approx(0.25)
    assert cvar(torch.zeros(100)).item() == 0.0
    # 20 steps, tail mass 2: two tied worst steps.
    costs = torch.zeros(20)
    costs[[3, 9, 11]] = torch.tensor([0.5, 0.5, 0.2])
    assert cvar(costs).item() == pytest.approx(0.5)


def test_batched_equals_per_row_with_lengths_and_mask():
    g = torch.Generator().manual_seed(0)
    lengths = torch.tensor([1, 9, 10, 15, 33, 50])
    costs = torch.rand(6, 50, generator=g) * (torch.rand(6, 50, generator=g) < 0.2)
    padded = costs.clone()
    padded[torch.arange(50) >= lengths[:, None]] = 1e6  # padding must be ignored
    per_row = torch.stack([cvar(costs[b, : lengths[b]]) for b in range(6)])
    torch.testing.assert_close(cvar(padded, lengths=lengths), per_row)
    mask = torch.arange(50) < lengths[:, None]
    torch.testing.assert_close(cvar(padded, mask=mask), per_row)
    torch.testing.assert_close(cvar(costs), torch.stack([cvar(r) for r in costs]))
    flat = torch.cat([costs[b, : lengths[b]] for b in range(6)])
    torch.testing.assert_close(segment_cvar(flat, lengths), per_row)


def test_dtype_and_device_preserved():
    for dtype in (torch.float32, torch.float64):
        out = cvar(torch.rand(30, dtype=dtype))
        assert out.dtype == dtype and out.shape == () and out.device.type == "cpu"
    assert cvar(torch.rand(3, 30, dtype=torch.float64)).dtype == torch.float64


@pytest.mark.parametrize(
    "costs, kwargs, message",
    [
        (torch.rand(10), {"alpha": 1.0}, "alpha"),
        (torch.rand(10), {"alpha": 0.0}, "alpha"),
        (torch.tensor([0.1, float("nan")]), {}, "NaN"),
        (torch.tensor([0.1, -0.2]), {}, "non-negative"),
        (torch.zeros(0), {}, "empty"),
        (torch.rand(2, 5), {"lengths": torch.tensor([5, 0])}, "empty"),
        (torch.rand(2, 5), {"lengths": torch.tensor([5, 6])}, "exceed"),
        (torch.rand(2, 3, 4), {}, "shape"),
    ],
)
def test_bad_input_is_rejected(costs, kwargs, message):
    with pytest.raises(ValueError, match=message):
        cvar(costs, **kwargs)


# ----------------------------------------------------------------------------------------- scaler


@pytest.mark.parametrize("kind", ["quantile", "minmax", "clipped"])
def test_scaler_is_monotone_clips_and_round_trips(kind):
    g = torch.Generator().manual_seed(1)
    raw = torch.cat([torch.zeros(40), torch.rand(200, generator=g) ** 4])
    scaler = DeltaScaler(kind).fit(raw)
    grid = torch.linspace(-1.0, 2.0, 2001)
    out = scaler.transform(grid)
    assert (out[1:] >= out[:-1]).all()
    assert out.min() == 0.0 and out.max() == 1.0
    assert scaler.transform(torch.tensor([-5.0, 7.0])).tolist() == [0.0, 1.0]
    state = json.loads(json.dumps(scaler.state_dict()))
    restored = DeltaScaler.from_state_dict(state)
    torch.testing.assert_close(restored.transform(grid), out)
    assert restored.kind == kind


def test_minmax_is_the_papers_scaling():
    scaler = DeltaScaler("minmax").fit(torch.tensor([2.0, 4.0, 10.0]))
    torch.testing.assert_close(scaler.transform(torch.tensor([2.0, 4.0, 6.0, 10.0])),
                               torch.tensor([0.0, 0.25, 0.5, 1.0]))


def test_quantile_fills_the_unit_interval_where_minmax_does_not():
    # A heavy right tail: min-max leaves almost no labels near 1, rank scaling spreads them uniformly.
    raw = torch.exp(1.5 * torch.randn(5000, generator=torch.Generator().manual_seed(2)))
    quantile = DeltaScaler("quantile").fit(raw).transform(raw)
    minmax = DeltaScaler("minmax").fit(raw).transform(raw)
    assert (minmax > 0.9).float().mean() < 0.01
    assert (quantile > 0.9).float().mean() == pytest.approx(0.1, abs=0.01)
    assert quantile.min() == 0.0 and quantile.max() == 1.0
    # Rank scaling keeps the order of the raw values.
    order = torch.argsort(raw)
    assert (quantile[order][1:] >= quantile[order][:-1]).all()


def test_quantile_ties_share_one_label_and_extremes_map_to_ends():
    raw = torch.tensor([0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0])
    delta = DeltaScaler("quantile").fit(raw).transform(raw)
    assert delta[:4].tolist() == [0.0] * 4
    assert delta[-1] == 1.0
    assert 0.0 < delta[4] < delta[5] < 1.0


def test_quantile_knot_budget_keeps_state_small():
    raw = torch.rand(20000, dtype=torch.float64)
    scaler = DeltaScaler("quantile", max_knots=101).fit(raw)
    assert len(scaler.state_dict()["knots_x"]) <= 101
    exact = DeltaScaler("quantile", max_knots=10**6).fit(raw)
    assert (scaler.transform(raw) - exact.transform(raw)).abs().max() < 0.02


def test_clipped_uses_percentiles():
    raw = torch.arange(101, dtype=torch.float64)  # percentile p is the value p
    scaler = DeltaScaler("clipped", percentiles=(10, 90)).fit(raw)
    raw_query = torch.tensor([5.0, 10.0, 50.0, 90.0, 95.0], dtype=torch.float64)
    expected = torch.tensor([0.0, 0.0, 0.5, 1.0, 1.0], dtype=torch.float64)
    torch.testing.assert_close(scaler.transform(raw_query), expected)


def test_scaler_errors():
    with pytest.raises(ValueError, match="kind"):
        DeltaScaler("zscore")
    with pytest.raises(RuntimeError, match="before fit"):
        DeltaScaler().transform(torch.tensor([1.0]))
    with pytest.raises(ValueError, match="no range"):
        DeltaScaler("minmax").fit(torch.full((10,), 0.3))
    with pytest.raises(ValueError, match="NaN"):
        DeltaScaler().fit(torch.tensor([0.1, float("nan")]))
    with pytest.raises(ValueError, match="NaN"):
        DeltaScaler().fit(torch.tensor([0.1, 0.5])).transform(torch.tensor([float("nan")]))
    with pytest.raises(ValueError, match="version"):
        DeltaScaler.from_state_dict({**DeltaScaler().fit(torch.rand(5)).state_dict(), "version": 99})
    with pytest.raises(ValueError, match="corrupt"):
        DeltaScaler.from_state_dict({**DeltaScaler().fit(torch.rand(5)).state_dict(), "knots_x": [1.0, 0.0]})
