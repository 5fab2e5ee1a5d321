"""Open-loop evaluation: plan every query at every Δ of a grid, cost the decoded waypoints, and score.

:func:`evaluate_open_loop` is what the ``evaluate`` command runs once checkpoints, dataset and map are
loaded; it takes representations directly, so it is testable (and usable from a notebook) without files.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import nn

from momo_rl.evaluation.metrics import (
    aggregate_seeds,
    ivi_waypoint_targets,
    plan_costs,
    summarize_costs,
    summarize_sse,
    waypoint_sse,
)
from momo_rl.evaluation.queries import QuerySet, trajectory_states
from momo_rl.planning import MoMoPlanner


@dataclass
class MethodResult:
    """One training seed of one method: plans [Q, K, n, obs_dim] on the Δ grid, their costs [Q, K],
    the waypoint SSE [Q] at each query's own Δ (and those plans [Q, n, obs_dim])."""

    name: str
    kind: str
    source: str
    plans: np.ndarray
    costs: np.ndarray
    sse: np.ndarray
    sse_plans: np.ndarray
    metrics: dict[str, Any] = field(default_factory=dict)


def plan_on_grid(planner: MoMoPlanner, queries: QuerySet, deltas: Sequence[float]) -> np.ndarray:
    """Waypoints [Q, K, n, obs_dim] of every query planned at every Δ (all queries at one Δ batched)."""
    plans = []
    for d in deltas:
        waypoints, _ = planner.plan(queries.start, queries.goal, float(d))
        plans.append(waypoints.cpu().numpy())
    return np.stack(plans, axis=1)


def support_rows(size: int, max_support: int | None, seed: int) -> torch.Tensor:
    """Rows of the held-out set used as the decoding support: all, or a seeded sorted random subset."""
    if max_support is None or max_support >= size:
        return torch.arange(size)
    if max_support < 1:
        raise ValueError(f"max_support must be >= 1, got {max_support}")
    rng = np.random.default_rng(seed)
    return torch.as_tensor(np.sort(rng.choice(size, size=max_support, replace=False)))


def sse_targets(dataset: Any, queries: QuerySet, n: int) -> np.ndarray:
    """IvI protocol targets [Q, n, obs_dim]: τ[⌊k·len(τ)/(n+1)⌋] of each query's trajectory."""
    return np.stack(
        [
            ivi_waypoint_targets(trajectory_states(dataset, int(i)).cpu().numpy(), n)
            for i in queries.trajectory
        ]
    )


def evaluate_open_loop(
    methods: Mapping[str, Sequence[tuple[str, nn.Module]]],
    dataset: Any,
    grid_map: Any,
    queries: QuerySet,
    deltas: Sequence[float],
    n_waypoints: int = 12,
    ivi: Sequence[tuple[str, nn.Module]] = (),
    knn: int = 1,
    n_boot: int = 1000,
    seed: int = 0,
    max_support: int | None = None,
    device: torch.device | str = "cpu",
) -> tuple[dict[str, Any], dict[str, list[MethodResult]]]:
    """Plans, costs and metrics for each method (a list of (source, representation) per training seed).

    dataset: the held-out split (the decoding support and the source of ``queries``). ``ivi``: IvI
    representations whose mean per-trajectory SSE is the reference of every method's ``sse_ratio``.
    ``max_support``: decode among a seeded random subset of this many held-out states (all by default).
    Returns (metrics dict ready for metrics.json, raw results per method).
    """
    rows = support_rows(len(dataset), max_support, seed)
    support_obs = dataset.td["observation"][rows].to(device, torch.float32)
    support_delta = dataset.td["delta"][rows].reshape(-1).to(device, torch.float32)
    queries = queries.to(device)
    targets = sse_targets(dataset, queries, n_waypoints)

    def run(name: str, source: str, rep: nn.Module) -> MethodResult:
        planner = MoMoPlanner(
            rep, support_obs, support_delta, n_waypoints, knn=knn, grid_map=grid_map, device=device
        )
        plans = plan_on_grid(planner, queries, deltas)
        own, _ = planner.plan(queries.start, queries.goal, queries.delta)
        own = own.cpu().numpy()
        return MethodResult(
            name=name,
            kind=str(rep.kind),
            source=source,
            plans=plans,
            costs=plan_costs(plans[..., :2], grid_map),
            sse=waypoint_sse(own, targets),
            sse_plans=own,
        )

    reference = None
    ivi_results = [run("ivi", src, rep) for src, rep in ivi]
    if ivi_results:
        reference = np.mean([r.sse for r in ivi_results], axis=0)

    results: dict[str, list[MethodResult]] = {}
    for name, seeds in methods.items():
        results[name] = [run(name, src, rep) for src, rep in seeds]
    if ivi_results and "ivi" not in results:
        results["ivi"] = ivi_results

    report: dict[str, Any] = {}
    for name, seeds in results.items():
        per_seed = []
        for r in seeds:
            m = summarize_costs(r.costs, deltas, n_boot=n_boot, seed=seed)
            m.update(summarize_sse(r.sse, reference, n_boot=n_boot, seed=seed))
            m["checkpoint"] = r.source
            r.metrics = m
            per_seed.append(m)
        report[name] = {
            "kind": seeds[0].kind,
            "checkpoints": [r.source for r in seeds],
            "summary": aggregate_seeds(per_seed, n_boot=n_boot, seed=seed),
            "seeds": per_seed,
        }
    return report, results


def table(report: Mapping[str, Any]) -> dict[str, dict[str, float | None]]:
    """{method: {delta_c, spearman_rho, r_norm, sse_ratio}}: the paper's table columns (mean over seeds)."""
    keys = ("delta_c", "spearman_rho", "median_query_rho", "r_norm", "sse", "sse_ratio")
    return {name: {k: m["summary"].get(k) for k in keys} for name, m in report.items()}
