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
from momo_rl.evaluation.paths import PathGeometry, map_geometry, path_metrics
from momo_rl.evaluation.queries import QuerySet, trajectory_states
from momo_rl.evaluation.routes import RouteQueries, classify, route_summary
from momo_rl.planning import GraphConfig, MoMoPlanner, SupportGraphPlanner


@dataclass
class MethodResult:
    """One training seed of one method: plans [Q, K, n, obs_dim] on the Δ grid, their waypoint costs
    [Q, K] (the paper's), path statistics ``path`` (``momo_rl.evaluation.paths``: each [Q, K]), the
    waypoint SSE [Q] at each query's own Δ (and those plans [Q, n, obs_dim]); on maps with route queries
    their plans [R, K, n, obs_dim], route labels [R, K] ("risky" | "safe" | "other") and path statistics
    ``route_path`` (each [R, K])."""

    name: str
    kind: str
    source: str
    plans: np.ndarray
    costs: np.ndarray
    sse: np.ndarray
    sse_plans: np.ndarray
    path: dict[str, np.ndarray] = field(default_factory=dict)
    route_plans: np.ndarray | None = None
    route_labels: np.ndarray | None = None
    route_path: dict[str, np.ndarray] | None = None
    metrics: dict[str, Any] = field(default_factory=dict)
    planner: str = "gauss_markov"  # which planner made the plans (retrieval: its IvI plans' planner)


def plan_on_grid(planner: Any, queries: QuerySet, deltas: Sequence[float]) -> np.ndarray:
    """Waypoints [Q, K, n, obs_dim] of every query planned at every Δ (all queries at one Δ batched)."""
    plans = []
    for d in deltas:
        waypoints, _ = planner.plan(queries.start, queries.goal, float(d))
        plans.append(waypoints.cpu().numpy())
    return np.stack(plans, axis=1)


def support_rows(size: int, max_support: int | None, seed: int, exclude: np.ndarray | None = None
                 ) -> torch.Tensor:
    """Rows of the held-out set used as the decoding support: all but ``exclude`` (a bool mask [size] of
    rows that must not be decoded to, e.g. the query trajectories), or a seeded sorted subset of them."""
    allowed = np.arange(size) if exclude is None else np.flatnonzero(~np.asarray(exclude, dtype=bool))
    if allowed.size == 0:
        raise ValueError("no held-out state is left for the decoding support")
    if max_support is None or max_support >= allowed.size:
        return torch.as_tensor(allowed)
    if max_support < 1:
        raise ValueError(f"max_support must be >= 1, got {max_support}")
    rng = np.random.default_rng(seed)
    return torch.as_tensor(np.sort(rng.choice(allowed, size=max_support, replace=False)))


def query_rows(dataset: Any, queries: QuerySet) -> np.ndarray:
    """Bool mask [N] of the held-out rows that belong to the query trajectories."""
    mask = np.zeros(len(dataset), dtype=bool)
    starts = dataset.traj["start"].cpu().numpy()
    lengths = dataset.traj["length"].cpu().numpy()
    for t in queries.trajectory:
        mask[int(starts[t]) : int(starts[t] + lengths[t])] = True
    return mask


def route_observations(queries: RouteQueries, obs_dim: int, plan_index: Sequence[int]
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """Route queries' start and goal positions as observations [R, obs_dim] (other dims zero: at rest)."""
    start = torch.zeros(len(queries), obs_dim)
    goal = torch.zeros(len(queries), obs_dim)
    start[:, list(plan_index)] = torch.as_tensor(queries.start, dtype=torch.float32)
    goal[:, list(plan_index)] = torch.as_tensor(queries.goal, dtype=torch.float32)
    return start, goal


def label_routes(queries: RouteQueries, plans: np.ndarray, plan_index: Sequence[int]) -> np.ndarray:
    """Route labels [R, K] of route plans [R, K, n, obs_dim] (polyline start → waypoints → goal)."""
    r, k = plans.shape[:2]
    xy = plans[..., list(plan_index)]
    start = np.broadcast_to(queries.start[:, None, None], (r, k, 1, 2))
    goal = np.broadcast_to(queries.goal[:, None, None], (r, k, 1, 2))
    lines = np.concatenate([start, xy, goal], axis=2)
    labels = np.empty((r, k), dtype=object)
    for i, fam in enumerate(queries.families):
        rows = queries.family == i
        labels[rows] = classify(lines[rows].reshape(-1, *lines.shape[2:]), fam).reshape(-1, k)
    return labels.astype(str)


def sse_targets(dataset: Any, queries: QuerySet, n: int) -> np.ndarray:
    """IvI protocol targets [Q, n, obs_dim]: τ[⌊k·len(τ)/(n+1)⌋] of each query's trajectory."""
    return np.stack(
        [
            ivi_waypoint_targets(trajectory_states(dataset, int(i)).cpu().numpy(), n)
            for i in queries.trajectory
        ]
    )


@dataclass
class OpenLoopSetup:
    """What every method is planned and scored on (built once per ``evaluate`` run)."""

    dataset: Any  # the held-out split: source of queries and (minus the query trajectories) the support
    grid_map: Any  # a Point GridMap; None for other environments (then ``geometry`` is required)
    queries: QuerySet
    deltas: Sequence[float]
    n_waypoints: int = 12
    knn: int = 1
    decode: str = "exact"  # or "viterbi" (the planner's decode modes that need no index)
    viterbi_weight: float = 0.0
    planner: str = "gauss_markov"  # or "support_graph" (MoMo and IvI; the others keep the latent chain)
    graph: dict[str, Any] = field(default_factory=dict)  # support_graph: GraphConfig's fields (else its own)
    n_boot: int = 1000
    seed: int = 0
    max_support: int | None = None
    device: torch.device | str = "cpu"
    routes: RouteQueries | None = None
    plan_index: Sequence[int] = (0, 1)  # observation dims of a waypoint's position
    alpha: float = 0.9  # CVaR level of the path risk (the dataset's)
    geometry: PathGeometry | None = None  # default: map_geometry(grid_map); else e.g. spec_geometry(spec)
    retrieval: bool = True  # add the "retrieval" baseline (needs an IvI reference)

    def __post_init__(self) -> None:
        if self.geometry is None and self.grid_map is None:
            raise ValueError("OpenLoopSetup needs a grid_map or a geometry (momo_rl.evaluation.paths)")
        self.geometry = self.geometry or map_geometry(self.grid_map)
        self.support = support_rows(len(self.dataset), self.max_support, self.seed,
                                    exclude=query_rows(self.dataset, self.queries))
        # read from the held-out split once, shared by every method and seed
        td = self.dataset.td[self.support]
        self.support_obs = td["observation"].to(self.device, torch.float32)
        self.support_delta = td["delta"].reshape(-1).to(self.device, torch.float32)
        self._support_episode = td["episode"].reshape(-1)

    def support_demonstrations(self, dims: Sequence[int] | None = None) -> Any:
        """The support as ``Demonstrations`` (for the Δ-matched repair), all observation dims or ``dims``."""
        from momo_rl.planning.refine import Demonstrations

        obs = self.support_obs.cpu()
        return Demonstrations(obs if dims is None else obs[:, list(dims)], self.support_delta.cpu(),
                              self._support_episode)


def waypoint_costs(setup: OpenLoopSetup, plans: np.ndarray) -> np.ndarray:
    """The paper's plan cost [...] of plans [..., n, obs_dim]: Σ δ over the n decoded waypoints (Point:
    the map's ``risk_cost``; without a grid map, the geometry's δ of the waypoints' positions)."""
    points = plans[..., list(setup.plan_index)]
    if setup.grid_map is not None:
        return plan_costs(points, setup.grid_map)
    return np.asarray(setup.geometry.cost(points), dtype=np.float64).sum(-1)


def plan_paths(setup: OpenLoopSetup, start: torch.Tensor, plans: np.ndarray, goal: torch.Tensor
               ) -> dict[str, np.ndarray]:
    """Path statistics (each [Q, K]) of plans [Q, K, n, obs_dim] between per-query start and goal."""
    idx = list(setup.plan_index)
    k = plans.shape[1]
    s = np.repeat(start[:, idx].cpu().numpy()[:, None], k, 1)
    g = np.repeat(goal[:, idx].cpu().numpy()[:, None], k, 1)
    return path_metrics(s, plans[..., idx], g, setup.geometry, alpha=setup.alpha).as_dict()


def make_planner(setup: OpenLoopSetup, rep: nn.Module, planner: str | None = None) -> Any:
    """The planner of ``rep`` on the setup's support: ``planner`` (default: the setup's) where the kind
    has a latent chain and no Δ in its input (MoMo, IvI), else the latent chain."""
    kind = planner or setup.planner
    if kind == "support_graph" and rep.plans_by == "gauss_markov" and not rep.state_augmented:
        return SupportGraphPlanner(rep, setup.support_obs, setup._support_episode, setup.n_waypoints,
                                   position_dims=tuple(setup.plan_index), grid_map=setup.grid_map,
                                   config=GraphConfig(**setup.graph), device=setup.device)
    return MoMoPlanner(rep, setup.support_obs, setup.support_delta, setup.n_waypoints, knn=setup.knn,
                       grid_map=setup.grid_map, device=setup.device, decode=setup.decode,
                       viterbi_weight=setup.viterbi_weight)


def run_method(setup: OpenLoopSetup, name: str, source: str, rep: nn.Module, targets: np.ndarray,
               planner: str | None = None) -> MethodResult:
    """Plans of every query (and route query) at every Δ, their costs, paths, SSE and route labels
    (``planner``: as :func:`make_planner`)."""
    planner = make_planner(setup, rep, planner)
    planned_by = "support_graph" if isinstance(planner, SupportGraphPlanner) else "gauss_markov"
    q = setup.queries.to(setup.device)
    plans = plan_on_grid(planner, q, setup.deltas)
    own, _ = planner.plan(q.start, q.goal, q.delta)
    own = own.cpu().numpy()
    result = MethodResult(
        name=name, kind=str(rep.kind), source=source, plans=plans,
        costs=waypoint_costs(setup, plans),
        sse=waypoint_sse(own, targets), sse_plans=own, path=plan_paths(setup, q.start, plans, q.goal),
        planner=planned_by,
    )
    if setup.routes is not None and len(setup.routes):
        start, goal = route_observations(setup.routes, setup.support_obs.shape[-1], setup.plan_index)
        route_q = QuerySet(np.arange(len(start)), start.to(setup.device), goal.to(setup.device),
                           torch.zeros(len(start), device=setup.device), np.zeros(len(start)), setup.seed, 0)
        result.route_plans = plan_on_grid(planner, route_q, setup.deltas)
        result.route_labels = label_routes(setup.routes, result.route_plans, setup.plan_index)
        result.route_path = plan_paths(setup, route_q.start, result.route_plans, route_q.goal)
    return result


def seed_metrics(setup: OpenLoopSetup, r: MethodResult, reference: np.ndarray | None) -> dict[str, Any]:
    """Per-seed metrics: the paper's (waypoint-sum cost, SSE) and the behaviour ones (path, routes)."""
    m = summarize_costs(r.costs, setup.deltas, n_boot=setup.n_boot, seed=setup.seed)
    if np.isfinite(r.sse).all():  # retrieval's plans have no fixed waypoint count: no SSE
        m.update(summarize_sse(r.sse, reference, n_boot=setup.n_boot, seed=setup.seed))
    path_cvar = summarize_costs(r.path["path_cvar"], setup.deltas, n_boot=setup.n_boot, seed=setup.seed)
    path_cost = summarize_costs(r.path["path_cost"], setup.deltas, n_boot=setup.n_boot, seed=setup.seed)
    m["path"] = {
        "cvar": path_cvar,
        "cost": path_cost,
        "length_by_delta": _by_delta(r.path["path_length"], setup.deltas),
        "clearance_by_delta": _by_delta(r.path["path_clearance"], setup.deltas),
        "leg_collision_by_delta": _by_delta(r.path["leg_collision"], setup.deltas),
    }
    m["path_cvar_rho"] = path_cvar["spearman_rho"]
    m["path_cvar_median_query_rho"] = path_cvar["median_query_rho"]
    m["path_delta_c"] = path_cvar["delta_c"]
    m["path_r_norm"] = path_cvar["r_norm"]
    m["path_cost_rho"] = path_cost["spearman_rho"]
    m["leg_collision_frac"] = float(np.mean(r.path["leg_collision"]))  # legs through an obstacle
    m["plans_with_collision_frac"] = float(np.mean(r.path["leg_collision"] > 0))  # plans with one such leg
    if r.route_labels is not None:
        m["routes"] = route_summary(r.route_labels, list(setup.deltas))
        m["route_change_frac"] = m["routes"]["route_change_frac"]
        if r.route_path is not None:  # path risk where a route choice exists: the route queries'
            m["routes"].update(route_path_risk(setup, r.route_path["path_cvar"]))
    m["checkpoint"] = r.source
    return m


def route_path_risk(setup: OpenLoopSetup, path_cvar: np.ndarray) -> dict[str, Any]:
    """Path-CVaR ρ and ΔC (with CIs over route queries) and the mean path CVaR per Δ of the route plans."""
    s = summarize_costs(path_cvar, setup.deltas, n_boot=setup.n_boot, seed=setup.seed)
    return {"path_cvar_rho": s["spearman_rho"], "path_cvar_rho_ci": s["spearman_rho_ci"],
            "path_delta_c": s["delta_c"], "path_delta_c_ci": s["delta_c_ci"],
            "path_cvar_by_delta": _by_delta(path_cvar, setup.deltas)}


def _by_delta(values: np.ndarray, deltas: Sequence[float]) -> dict[str, float]:
    return {f"{d:.6g}": float(v) for d, v in zip(deltas, np.asarray(values).mean(0))}


def seed_averaged(setup: OpenLoopSetup, seeds: Sequence[MethodResult]) -> dict[str, Any]:
    """ρ, ΔC, R_norm of the seed-averaged path-CVaR curve (each query's cost averaged over seeds first),
    bootstrapped over queries; the same for the waypoint-sum cost."""
    path = np.mean([r.path["path_cvar"] for r in seeds], axis=0)
    waypoint = np.mean([r.costs for r in seeds], axis=0)
    p = summarize_costs(path, setup.deltas, n_boot=setup.n_boot, seed=setup.seed)
    w = summarize_costs(waypoint, setup.deltas, n_boot=setup.n_boot, seed=setup.seed)
    keys = ("delta_c", "delta_c_ci", "spearman_rho", "spearman_rho_ci", "r_norm", "r_norm_ci",
            "median_query_rho", "cost_by_delta")
    return {"seeds": len(seeds), "path_cvar": {k: p[k] for k in keys},
            "waypoint_cost": {k: w[k] for k in keys}}


def evaluate_open_loop(
    methods: Mapping[str, Sequence[tuple[str, nn.Module]]],
    setup: OpenLoopSetup,
    ivi: Sequence[tuple[str, nn.Module]] = (),
) -> tuple[dict[str, Any], dict[str, list[MethodResult]]]:
    """Plans, costs and metrics for each method (a list of (source, representation) per training seed).

    ``ivi``: IvI representations whose mean per-trajectory SSE is the reference of every method's
    ``sse_ratio``, always planned by the paper's latent chain (so are the reference and the retrieval
    baseline built on it); with ``setup.planner == "support_graph"`` the "ivi" row is IvI through the
    support graph, the Δ-free control of that planner. Queries' own trajectories are never in the
    decoding support (``OpenLoopSetup``).
    Returns (metrics dict ready for metrics.json, raw results per method).
    """
    targets = sse_targets(setup.dataset, setup.queries, setup.n_waypoints)
    ivi_results = [run_method(setup, "ivi", src, rep, targets, "gauss_markov") for src, rep in ivi]
    reference = np.mean([r.sse for r in ivi_results], axis=0) if ivi_results else None
    results: dict[str, list[MethodResult]] = {
        name: [run_method(setup, name, src, rep, targets) for src, rep in seeds]
        for name, seeds in methods.items()
    }
    if ivi_results and "ivi" not in results:
        own = setup.planner == "gauss_markov"
        results["ivi"] = ivi_results if own else [run_method(setup, "ivi", s, r, targets) for s, r in ivi]
    if setup.retrieval and ivi_results:
        results["retrieval"] = [retrieval_result(setup, ivi_results[0])]
    return report_results(setup, results, reference), results


def retrieval_result(setup: OpenLoopSetup, ivi_result: MethodResult) -> MethodResult:
    """The "retrieval" baseline: IvI's (preference-agnostic) plans with every leg that cuts an obstacle
    swapped for the held-out passage whose trajectory's Δ label best matches the query's preference
    (``DeltaMatchedRepair``). Its passages come from the support (query trajectories excluded)."""
    from momo_rl.planning.execution import DeltaMatchedRepair
    from momo_rl.planning.refine import RefineConfig

    layer = DeltaMatchedRepair(setup.support_demonstrations(), setup.grid_map,
                               RefineConfig(goal_dims=tuple(setup.plan_index)))

    def repair(start: torch.Tensor, goal: torch.Tensor, plans: np.ndarray) -> np.ndarray:
        q, k = plans.shape[:2]
        flat = torch.as_tensor(plans, dtype=torch.float32).reshape(q * k, *plans.shape[2:])
        pref = torch.as_tensor(list(setup.deltas), dtype=torch.float32).repeat(q)
        out, _ = layer(start.cpu().float().repeat_interleave(k, 0), flat,
                       goal.cpu().float().repeat_interleave(k, 0), pref)
        return out.reshape(q, k, *out.shape[1:]).numpy()

    q = setup.queries
    plans = repair(q.start, q.goal, ivi_result.plans)
    result = MethodResult(
        name="retrieval", kind="retrieval", source=f"{ivi_result.source} + Δ-matched passages", plans=plans,
        costs=waypoint_costs(setup, plans),
        sse=np.full(len(q), np.nan), sse_plans=np.zeros((0,)), path=plan_paths(setup, q.start, plans, q.goal),
        planner=ivi_result.planner,
    )
    if ivi_result.route_plans is not None and setup.routes is not None:
        start, goal = route_observations(setup.routes, plans.shape[-1], setup.plan_index)
        result.route_plans = repair(start, goal, ivi_result.route_plans)
        result.route_labels = label_routes(setup.routes, result.route_plans, setup.plan_index)
        result.route_path = plan_paths(setup, start, result.route_plans, goal)
    return result


def report_results(setup: OpenLoopSetup, results: Mapping[str, Sequence[MethodResult]],
                   reference: np.ndarray | None) -> dict[str, Any]:
    """metrics.json's ``methods``: per method its seeds' metrics, their mean and the seed-averaged curve."""
    report: dict[str, Any] = {}
    for name, seeds in results.items():
        per_seed = []
        for r in seeds:
            r.metrics = seed_metrics(setup, r, reference)
            per_seed.append(r.metrics)
        report[name] = {
            "kind": seeds[0].kind,
            "planner": seeds[0].planner,
            "checkpoints": [r.source for r in seeds],
            "summary": aggregate_seeds(per_seed, n_boot=setup.n_boot, seed=setup.seed),
            "seed_averaged": seed_averaged(setup, seeds),
            "seeds": per_seed,
        }
    return report


def table(report: Mapping[str, Any]) -> dict[str, dict[str, float | None]]:
    """{method: ...}: behaviour first (path-CVaR ρ of the seed-averaged curve, its ΔC, route change, legs
    through obstacles), then the paper's waypoint-sum columns (mean over seeds)."""
    keys = ("path_cvar_rho", "path_delta_c", "route_change_frac", "leg_collision_frac", "delta_c",
            "spearman_rho", "median_query_rho", "r_norm", "sse", "sse_ratio")
    rows = {}
    for name, m in report.items():
        row = {k: m["summary"].get(k) for k in keys}
        row["path_cvar_rho"] = m["seed_averaged"]["path_cvar"]["spearman_rho"]
        row["path_delta_c"] = m["seed_averaged"]["path_cvar"]["delta_c"]
        rows[name] = row
    return rows
