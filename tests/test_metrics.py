"""The paper's planning metrics on curves whose values are known by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from momo_rl.evaluation.metrics import (
    aggregate_seeds,
    ivi_waypoint_targets,
    plan_costs,
    rank_correlation,
    summarize_costs,
    summarize_sse,
    waypoint_sse,
)

GRID = np.linspace(0.0, 1.0, 11)


def test_rank_correlation_matches_scipy_and_is_nan_for_flat_rows() -> None:
    rng = np.random.default_rng(0)
    y = rng.normal(size=(5, 11))
    y[2] = 3.0  # flat
    y[3, :4] = y[3, 0]  # ties
    rho = rank_correlation(GRID, y)
    for i in (0, 1, 3, 4):
        assert rho[i] == pytest.approx(stats.spearmanr(GRID, y[i]).statistic)
    assert math.isnan(rho[2])


def test_linear_increasing_curve() -> None:
    costs = 2.0 + 3.0 * GRID[None, :] + np.zeros((7, 1))
    m = summarize_costs(costs, GRID, n_boot=200)
    assert m["delta_c"] == pytest.approx(3.0)
    assert m["spearman_rho"] == pytest.approx(1.0)
    assert m["median_query_rho"] == pytest.approx(1.0)
    assert m["r_norm"] == pytest.approx(0.0, abs=1e-12)  # a straight line has no second differences
    assert m["r_norm_grid"] == {"size": 11, "step": pytest.approx(0.1)}
    assert m["cost_by_delta"]["0.5"]["mean"] == pytest.approx(3.5)
    assert m["notes"] == []


def test_r_norm_uses_absolute_second_differences() -> None:
    # mean curve 0, 2, 1, 3 on Δ = 0, 1/3, 2/3, 1: second differences −3, +3 → Σ|·| = 6; ΔC = 3
    d = np.array([0.0, 1 / 3, 2 / 3, 1.0])
    m = summarize_costs(np.array([[0.0, 2.0, 1.0, 3.0]] * 4), d, n_boot=50)
    assert m["delta_c"] == pytest.approx(3.0)
    assert m["r_norm"] == pytest.approx(2.0)  # a signed sum would give 0
    assert m["spearman_rho"] == pytest.approx(stats.spearmanr(d, [0, 2, 1, 3]).statistic)


def test_decreasing_and_flat_curves() -> None:
    dec = summarize_costs(5.0 - GRID[None, :] ** 2 + np.zeros((3, 1)), GRID, n_boot=50)
    assert dec["spearman_rho"] == pytest.approx(-1.0)
    assert dec["delta_c"] == pytest.approx(-1.0)
    flat = summarize_costs(np.full((6, 11), 4.0), GRID, n_boot=50)
    assert flat["delta_c"] == 0.0
    assert flat["spearman_rho"] is None and flat["median_query_rho"] is None and flat["r_norm"] is None
    assert flat["spearman_rho_ci"] is None
    assert flat["flat_queries"] == 6
    assert any("flat" in n for n in flat["notes"])


def test_median_per_query_rho_differs_from_the_mean_curve_rho() -> None:
    # 3 queries increase, 2 decrease more steeply: the mean curve decreases, the median query increases.
    up = GRID
    down = -3 * GRID
    costs = np.stack([up, up, up, down, down]) + 10
    m = summarize_costs(costs, GRID, n_boot=100)
    assert m["spearman_rho"] == pytest.approx(-1.0)
    assert m["median_query_rho"] == pytest.approx(1.0)


def test_bootstrap_is_seeded_and_brackets_the_estimate() -> None:
    rng = np.random.default_rng(1)
    costs = 3 * GRID[None, :] + rng.normal(0, 1.0, size=(40, 11))
    a = summarize_costs(costs, GRID, n_boot=300, seed=5)
    b = summarize_costs(costs, GRID, n_boot=300, seed=5)
    c = summarize_costs(costs, GRID, n_boot=300, seed=6)
    assert a["delta_c_ci"] == b["delta_c_ci"] and a["delta_c_ci"] != c["delta_c_ci"]
    lo, hi = a["delta_c_ci"]
    assert lo < a["delta_c"] < hi
    for row in a["cost_by_delta"].values():
        assert row["mean_ci"][0] <= row["mean"] <= row["mean_ci"][1]


def test_grid_without_the_ends_and_single_delta_are_stated() -> None:
    d = np.array([0.2, 0.5, 0.8])
    m = summarize_costs(np.array([[1.0, 2.0, 4.0]] * 3), d, n_boot=20)
    assert m["delta_c"] == pytest.approx(3.0)
    assert any("grid ends 0.2 and 0.8" in n for n in m["notes"])
    one = summarize_costs(np.array([[1.0], [2.0]]), [0.3], n_boot=20)
    assert one["delta_c"] == 0.0 and one["spearman_rho"] is None and one["r_norm"] is None


@pytest.mark.parametrize(
    "costs, deltas, match",
    [
        (np.ones((2, 3)), [0.0, 0.5], "costs must be"),
        (np.ones((2, 2)), [0.5, 0.2], "strictly increasing"),
        (np.ones((2, 2)), [0.0, 1.5], "in \\[0, 1\\]"),
        (np.full((2, 2), np.nan), [0.0, 1.0], "NaN"),
    ],
)
def test_bad_inputs(costs, deltas, match) -> None:
    with pytest.raises(ValueError, match=match):
        summarize_costs(costs, deltas)


def test_plan_cost_sums_the_map_cost_over_waypoints() -> None:
    from momo_rl.envs.costs import risk_cost
    from momo_rl.envs.maps import load_map

    grid = load_map("four_obstacles")
    rng = np.random.default_rng(0)
    xy = rng.uniform(-4, 4, size=(3, 5, 12, 2))
    total = plan_costs(xy, grid)
    assert total.shape == (3, 5)
    assert total[1, 2] == pytest.approx(sum(float(risk_cost(xy[1, 2, k], grid)) for k in range(12)))
    assert (total >= 0).all() and total.max() > 0


def test_ivi_protocol_targets_and_sse() -> None:
    traj = np.arange(26, dtype=float)[:, None] * np.ones((1, 4))  # state t = [t, t, t, t]
    targets = ivi_waypoint_targets(traj, 12)
    np.testing.assert_array_equal(targets[:, 0], 2 * np.arange(1, 13))  # ⌊k·26/13⌋ = 2k
    short = ivi_waypoint_targets(np.arange(5.0)[:, None], 12)  # fewer states than waypoints: repeats
    np.testing.assert_array_equal(short[:, 0], np.floor(np.arange(1, 13) * 5 / 13))
    planned = targets + np.array([1.0, 0.0, 0.0, 0.0])
    planned[0] += np.array([0.0, 2.0, 0.0, 0.0])  # waypoint 1: 1 + 4
    sse = waypoint_sse(planned[None], targets[None])
    assert sse[0] == pytest.approx((12 * 1 + 4) / 12)
    with pytest.raises(ValueError):
        waypoint_sse(planned, targets)


def test_sse_ratio_and_seed_aggregation() -> None:
    sse = np.array([1.0, 2.0, 3.0, 6.0])
    ref = np.array([2.0, 2.0, 2.0, 2.0])
    m = summarize_sse(sse, ref, n_boot=200)
    assert m["sse"] == pytest.approx(3.0) and m["sse_ratio"] == pytest.approx(1.5)
    assert m["reference_sse"] == pytest.approx(2.0)
    with pytest.raises(ValueError, match="same trajectories"):
        summarize_sse(sse, ref[:3])
    agg = aggregate_seeds([{"delta_c": 1.0, "spearman_rho": None}, {"delta_c": 3.0, "spearman_rho": 0.5}])
    assert agg["seeds"] == 2 and agg["delta_c"] == pytest.approx(2.0)
    assert agg["delta_c_ci"][0] >= 1.0 and agg["delta_c_ci"][1] <= 3.0
    assert agg["spearman_rho"] == pytest.approx(0.5) and agg["spearman_rho_undefined_seeds"] == 1
