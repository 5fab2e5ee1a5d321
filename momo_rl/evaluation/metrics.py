"""The paper's open-loop planning metrics (Table "risk_profile_metrics", Figure "quantitative_modulation").

Given the total plan cost C[q, j] of query q planned at preference Δ_j (the sum of the per-step cost
δ over the decoded waypoints, :func:`plan_costs`) and the Δ grid:

* ΔC = mean C at Δ = 1 minus mean C at Δ = 0, over the same queries (grid ends if 0 or 1 is missing);
* ρ = Spearman correlation between Δ and the mean cost curve; also the median of the per-query ρ.
  A flat curve has no ranking: ρ is NaN and is reported as NaN (``null`` in JSON), never hidden;
* R_norm = Σ_j |C̄_{j+1} − 2 C̄_j + C̄_{j−1}| / |ΔC|, absolute second differences of the mean curve
  (a signed sum telescopes to the end slopes). It grows with the grid size, so the grid is reported;
* waypoint SSE by the protocol of IvI's reference code: plan from τ[0] to τ[−1] of a held-out
  trajectory at its own Δ, compare waypoint k with τ[⌊k·len(τ)/(n+1)⌋], squared error summed over
  state dimensions, averaged over the n waypoints; its ratio to IvI's on the same trajectories.

Confidence intervals are percentile bootstraps over queries (seeded); with several training seeds of a
method, :func:`aggregate_seeds` gives the mean over seeds and a bootstrap over seeds.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from typing import Any

import numpy as np
from scipy import stats

from momo_rl.preference import check_delta


def _as_costs(costs: Any, deltas: Any) -> tuple[np.ndarray, np.ndarray]:
    c = np.asarray(costs, dtype=np.float64)
    d = np.asarray(deltas, dtype=np.float64).reshape(-1)
    if c.ndim != 2 or c.shape[1] != d.shape[0] or c.shape[0] == 0:
        raise ValueError(f"costs must be [queries, len(deltas)] = [Q, {d.shape[0]}], Q > 0; got {c.shape}")
    check_delta(d, "deltas")
    if d.shape[0] > 1 and not (np.diff(d) > 0).all():
        raise ValueError(f"deltas must be strictly increasing, got {d.tolist()}")
    if not np.isfinite(c).all():
        raise ValueError("costs contain NaN or inf")
    return c, d


def plan_costs(waypoints_xy: Any, grid_map: Any) -> np.ndarray:
    """Total plan cost [...]: Σ over the n waypoints of δ(xy) (``momo_rl.envs.costs.risk_cost``).

    waypoints_xy: [..., n, 2] positions of the decoded waypoints (start and goal are not part of the plan).
    """
    from momo_rl.envs.costs import risk_cost

    xy = np.asarray(waypoints_xy, dtype=np.float64)
    if xy.ndim < 2 or xy.shape[-1] != 2:
        raise ValueError(f"waypoints_xy must be [..., n, 2], got {xy.shape}")
    return np.asarray(risk_cost(xy, grid_map), dtype=np.float64).sum(-1)


def rank_correlation(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Spearman ρ between x [K] and each row of y [..., K]; NaN where a row is constant (no ranking)."""
    y = np.asarray(y, dtype=np.float64)
    rx = stats.rankdata(np.asarray(x, dtype=np.float64))
    ry = stats.rankdata(y, axis=-1)
    rx = rx - rx.mean()
    ry = ry - ry.mean(-1, keepdims=True)
    denom = np.sqrt((rx**2).sum() * (ry**2).sum(-1))
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = (ry * rx).sum(-1) / denom
    return np.where(denom > 0, rho, np.nan)


def _endpoint_columns(d: np.ndarray) -> tuple[int, int]:
    return int(np.argmin(d)), int(np.argmax(d))


def curve_statistics(mean_curve: np.ndarray, query_costs: np.ndarray, deltas: np.ndarray) -> dict[str, Any]:
    """ΔC, ρ, R_norm of mean curves [..., K] and the median per-query ρ of query_costs [..., Q, K]."""
    lo, hi = _endpoint_columns(deltas)
    delta_c = mean_curve[..., hi] - mean_curve[..., lo]
    k = deltas.shape[0]
    rho = rank_correlation(deltas, mean_curve) if k >= 2 else np.full(delta_c.shape, np.nan)
    per_query = rank_correlation(deltas, query_costs) if k >= 2 else np.full(query_costs.shape[:-1], np.nan)
    with warnings.catch_warnings():  # all-NaN rows (every query flat) give NaN, reported as such
        warnings.simplefilter("ignore", RuntimeWarning)
        median_rho = np.nanmedian(per_query, axis=-1)
    if k >= 3:
        rough = np.abs(np.diff(mean_curve, n=2, axis=-1)).sum(-1)
        with np.errstate(invalid="ignore", divide="ignore"):
            r_norm = np.where(delta_c != 0, rough / np.abs(delta_c), np.nan)
    else:
        r_norm = np.full(delta_c.shape, np.nan)
    return {"delta_c": delta_c, "spearman_rho": rho, "median_query_rho": median_rho, "r_norm": r_norm}


def _nan_or(x: Any) -> float | None:
    """JSON-friendly float: NaN and inf become None (printed as null)."""
    v = float(x)
    return v if math.isfinite(v) else None


def _interval(samples: np.ndarray, level: float) -> list[float | None] | None:
    finite = samples[np.isfinite(samples)]
    if finite.size < max(10, samples.size // 2):  # mostly undefined: no honest interval
        return None
    lo, hi = np.quantile(finite, [(1 - level) / 2, (1 + level) / 2])
    return [float(lo), float(hi)]


def summarize_costs(
    costs: Any, deltas: Any, n_boot: int = 1000, seed: int = 0, level: float = 0.95
) -> dict[str, Any]:
    """Per-Δ cost statistics and ΔC, ρ, median per-query ρ, R_norm, each with a bootstrap CI over queries.

    costs: [Q, K] total plan cost of query q at deltas[k]; deltas: [K] strictly increasing in [0, 1].
    NaN (undefined) values are written as None with a reason in ``notes``.
    """
    c, d = _as_costs(costs, deltas)
    q, k = c.shape
    mean = c.mean(0)
    point = curve_statistics(mean, c, d)
    rng = np.random.default_rng(seed)
    boot_idx = rng.integers(0, q, size=(n_boot, q))
    boot_costs = c[boot_idx]  # [B, Q, K]
    boot_mean = boot_costs.mean(1)
    boot = curve_statistics(boot_mean, boot_costs, d)
    per_delta = {}
    mean_ci = np.quantile(boot_mean, [(1 - level) / 2, (1 + level) / 2], axis=0)
    q25, median, q75 = np.quantile(c, [0.25, 0.5, 0.75], axis=0)
    for j, dj in enumerate(d):
        per_delta[f"{dj:.6g}"] = {
            "delta": float(dj),
            "mean": float(mean[j]),
            "std": float(c[:, j].std(ddof=1)) if q > 1 else 0.0,
            "sem": float(c[:, j].std(ddof=1) / math.sqrt(q)) if q > 1 else 0.0,
            "median": float(median[j]),
            "q25": float(q25[j]),
            "q75": float(q75[j]),
            "mean_ci": [float(mean_ci[0, j]), float(mean_ci[1, j])],
        }
    lo, hi = _endpoint_columns(d)
    notes = []
    if not (d[lo] == 0.0 and d[hi] == 1.0):
        notes.append(f"delta_c is taken between the grid ends {d[lo]:g} and {d[hi]:g}, not 0 and 1")
    if k < 2:
        notes.append("a single Δ: no ΔC, ρ or R_norm")
    elif not math.isfinite(float(point["spearman_rho"])):
        notes.append("spearman_rho is NaN: the mean cost curve is flat over Δ")
    if k >= 2 and not math.isfinite(float(point["median_query_rho"])):
        notes.append("median_query_rho is NaN: every query's cost curve is flat")
    if k == 2:
        notes.append("r_norm needs at least 3 Δ values")
    elif k >= 3 and not math.isfinite(float(point["r_norm"])):
        notes.append("r_norm is NaN: ΔC = 0")
    per_query = rank_correlation(d, c) if k >= 2 else np.full(q, np.nan)
    out: dict[str, Any] = {
        "queries": q,
        "deltas": [float(x) for x in d],
        "cost_by_delta": per_delta,
        "flat_queries": int(np.isnan(per_query).sum()),
        "bootstrap": {"resamples": n_boot, "seed": seed, "level": level, "over": "queries"},
        "notes": notes,
    }
    for name in ("delta_c", "spearman_rho", "median_query_rho", "r_norm"):
        out[name] = _nan_or(point[name])
        out[f"{name}_ci"] = _interval(np.asarray(boot[name], dtype=np.float64).reshape(-1), level)
    out["r_norm_grid"] = {"size": k, "step": float(np.diff(d).mean()) if k > 1 else None}
    return out


def ivi_waypoint_targets(trajectory: Any, n: int) -> np.ndarray:
    """τ[⌊k·len(τ)/(n+1)⌋] for k = 1..n: the dataset states the n planned waypoints are compared with."""
    traj = np.asarray(trajectory)
    if traj.ndim != 2 or traj.shape[0] < 1:
        raise ValueError(f"trajectory must be [T, obs_dim] with T >= 1, got {traj.shape}")
    idx = np.floor(np.arange(1, n + 1) * traj.shape[0] / (n + 1)).astype(np.int64)
    return traj[idx]


def waypoint_sse(planned: Any, targets: Any) -> np.ndarray:
    """Per-trajectory SSE [T]: squared error summed over state dims, averaged over the n waypoints.

    planned, targets: [T, n, obs_dim].
    """
    p = np.asarray(planned, dtype=np.float64)
    t = np.asarray(targets, dtype=np.float64)
    if p.shape != t.shape or p.ndim != 3:
        raise ValueError(f"planned and targets must both be [T, n, obs_dim], got {p.shape} and {t.shape}")
    return ((p - t) ** 2).sum(-1).mean(-1)


def summarize_sse(
    sse: Any, reference: Any | None = None, n_boot: int = 1000, seed: int = 0, level: float = 0.95
) -> dict[str, Any]:
    """Mean waypoint SSE with a bootstrap CI; with ``reference`` (IvI's SSE on the same trajectories, [T])
    also the ratio mean(sse)/mean(reference), bootstrapped over paired trajectories."""
    s = np.asarray(sse, dtype=np.float64).reshape(-1)
    if s.size == 0 or not np.isfinite(s).all():
        raise ValueError("sse must be a non-empty array of finite values")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, s.size, size=(n_boot, s.size))
    out: dict[str, Any] = {
        "trajectories": int(s.size),
        "sse": float(s.mean()),
        "sse_ci": _interval(s[idx].mean(1), level),
    }
    if reference is not None:
        r = np.asarray(reference, dtype=np.float64).reshape(-1)
        if r.shape != s.shape:
            raise ValueError(f"reference SSE must have the same trajectories ({s.size}), got {r.size}")
        with np.errstate(divide="ignore", invalid="ignore"):
            out["sse_ratio"] = _nan_or(s.mean() / r.mean())
            out["sse_ratio_ci"] = _interval(s[idx].mean(1) / r[idx].mean(1), level)
        out["reference_sse"] = float(r.mean())
    return out


SEED_METRICS = ("delta_c", "spearman_rho", "median_query_rho", "r_norm", "sse", "sse_ratio", "path_cvar_rho",
                "path_cvar_median_query_rho", "path_delta_c", "path_r_norm", "path_cost_rho",
                "leg_collision_frac", "plans_with_collision_frac", "route_change_frac")


def aggregate_seeds(
    per_seed: Sequence[dict[str, Any]], n_boot: int = 1000, seed: int = 0, level: float = 0.95
) -> dict[str, Any]:
    """Mean over training seeds of each headline metric, with a bootstrap CI over seeds when ≥ 2."""
    rng = np.random.default_rng(seed)
    out: dict[str, Any] = {"seeds": len(per_seed)}
    for name in SEED_METRICS:
        values = [m.get(name) for m in per_seed if name in m]
        if not values:
            continue
        arr = np.array([np.nan if v is None else v for v in values], dtype=np.float64)
        finite = arr[np.isfinite(arr)]
        out[name] = float(finite.mean()) if finite.size else None
        if finite.size >= 2:
            boot = finite[rng.integers(0, finite.size, size=(n_boot, finite.size))].mean(1)
            out[f"{name}_ci"] = _interval(boot, level)
            out[f"{name}_seed_std"] = float(finite.std(ddof=1))
        if finite.size < arr.size:
            out[f"{name}_undefined_seeds"] = int(arr.size - finite.size)
    return out
