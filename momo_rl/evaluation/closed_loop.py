"""Closed loop: the plans of each method, executed in the simulator, and the controls that keep it honest.

For every tracker (the PD reference and any SAC checkpoint) and every execution layer
(``momo_rl.planning.execution``: ``"none"`` runs the plans as decoded, ``"grid_detour"`` routes blocked
legs round obstacles on the occupancy grid), each method's plans of every query at every Δ are rolled out
(``momo_rl.evaluation.rollouts``) and summarised per Δ (:func:`summarize_closed_loop`). Beside every
result, two controls that a layer adding a preference of its own would fail:

* **fixed plan**: per query the plan made at Δ = 0.5, sent through the same layer with each Δ of the grid
  as its preference and executed. Nothing about the plan changes with Δ, so Spearman(Δ, realised CVaR)
  must stay near 0 (``control_fixed_plan_rho``; a curve identical at every Δ has no trend and counts 0);
* **IvI**: the preference-agnostic IvI plans through the same layer: ΔC of realised CVaR ≈ 0
  (``control_ivi_delta_c``).

The Δ-matched passage repair that earlier versions applied before execution reads each passage's Δ label;
it is kept only as the "retrieval" method (planned in the open loop) and, as a diagnostic, run once as if
it were a layer: its fixed-plan control shows what reading Δ in the layer does (``diagnostics``).
Route queries (``momo_rl.evaluation.routes``) are executed too and their executed routes classified. Every
route query has a shorter risky route, so steps to goal falling with Δ is asked of them
(``routes.closed_loop``, with the fixed-plan control for steps and for CVaR); over the evaluation queries,
most of which have one route only, a steps trend can rest on a few queries.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from momo_rl.evaluation.metrics import rank_correlation, summarize_costs
from momo_rl.evaluation.rollouts import RolloutConfig, Rollouts, make_tracker, roll_out
from momo_rl.evaluation.routes import classify, route_summary
from momo_rl.planning.execution import ExecutionLayer, make_layer
from momo_rl.preference import check_delta

__all__ = ["ClosedLoopConfig", "ClosedLoopInputs", "evaluate", "fixed_plan_rho", "fixed_plans",
           "headline_table", "summarize_closed_loop", "with_controls"]

LAYERS = ("none", "grid_detour", "geometry_detour")  # each path runs those its world supports
GRID_LAYERS = ("none", "grid_detour")
HEADLINE = ("spearman_delta_cvar", "min_success", "spearman_delta_steps", "spearman_delta_steps_censored",
            "control_fixed_plan_rho", "control_ivi_delta_c")


@dataclass
class ClosedLoopConfig:
    trackers: list[str] = field(default_factory=list)  # SAC checkpoints, [NAME=]PATH; "pd" always runs
    layers: tuple[str, ...] = GRID_LAYERS  # execution layers (momo_rl.planning.execution), each with controls
    methods: tuple[str, ...] = ("momo", "ivi", "retrieval")  # those present in the open loop are run
    rollout: RolloutConfig = field(default_factory=RolloutConfig)
    control_delta: float = 0.5  # the fixed-plan control executes each query's plan made at this Δ
    bootstrap: int = 1000
    seed: int = 0
    plot_queries: int = 4

    def validate(self) -> None:
        self.rollout.validate()
        for name in self.layers:
            if name not in LAYERS:
                raise ValueError(f"unknown execution layer {name!r}: choose from {', '.join(LAYERS)}")
        check_delta(self.control_delta, "control_delta")
        tracker_paths(self.trackers, ("pd",))  # a name given twice


@dataclass
class ClosedLoopInputs:
    """What the open loop hands over: its setup (dataset, map, queries, Δ grid, route queries, planning
    coordinates) and its results (plans per method and seed)."""

    setup: Any
    results: dict[str, list[Any]]
    out_dir: Path
    device: str | torch.device = "cpu"


def summarize_closed_loop(
    rollouts: Rollouts, n_queries: int, deltas: Sequence[float], n_boot: int = 1000, seed: int = 0
) -> dict[str, Any]:
    """Per-Δ statistics of Q × K rollouts laid out query-major (rollout q·K + k = query q at deltas[k]).

    For each metric (realised CVaR, total cost, steps to goal, contact steps): mean per Δ with a 95 %
    bootstrap CI over queries, Spearman(Δ, mean curve) with its CI, median per-query Spearman; success
    rate per Δ. ``steps_to_goal`` counts a failed rollout as ``max_steps`` (censored);
    ``steps_to_goal_reached`` is the same over the queries that reached the goal at every Δ. Headline:
    ``spearman_delta_cvar``, ``min_success``, ``spearman_delta_steps`` (on ``steps_to_goal_reached``;
    None when fewer than two queries arrived at every Δ) and ``spearman_delta_steps_censored``.
    """
    k = len(deltas)
    if rollouts.steps.numel() != n_queries * k:
        raise ValueError(f"{rollouts.steps.numel()} rollouts do not make {n_queries} queries x {k} deltas")

    def grid(x: torch.Tensor) -> np.ndarray:
        return x.detach().cpu().double().numpy().reshape(n_queries, k)

    out: dict[str, Any] = {"queries": n_queries, "deltas": [float(d) for d in deltas]}
    success = grid(rollouts.success.float())
    reached_all = success.all(1).astype(bool)
    metrics = [("realized_cvar", grid(rollouts.cvar)), ("total_cost", grid(rollouts.total_cost)),
               ("steps_to_goal", grid(rollouts.steps)), ("contact_steps", grid(rollouts.contact_steps))]
    if reached_all.sum() >= 2:
        metrics.append(("steps_to_goal_reached", grid(rollouts.steps)[reached_all]))
    for name, values in metrics:
        s = summarize_costs(values, deltas, n_boot=n_boot, seed=seed)
        out[name] = {
            "by_delta": {key: {"mean": v["mean"], "mean_ci": v["mean_ci"], "median": v["median"]}
                         for key, v in s["cost_by_delta"].items()},
            "spearman": s["spearman_rho"], "spearman_ci": s["spearman_rho_ci"],
            "median_query_spearman": s["median_query_rho"], "delta_change": s["delta_c"], "notes": s["notes"],
        }
    rng = np.random.default_rng(seed)
    boot = success[rng.integers(0, n_queries, size=(n_boot, n_queries))].mean(1)
    lo, hi = np.quantile(boot, [0.025, 0.975], axis=0)
    out["success_by_delta"] = {f"{d:.6g}": {"rate": float(success[:, j].mean()),
                                            "ci": [float(lo[j]), float(hi[j])]} for j, d in enumerate(deltas)}
    out["spearman_delta_cvar"] = out["realized_cvar"]["spearman"]
    out["reached_all_queries"] = int(reached_all.sum())
    out["spearman_delta_steps"] = out.get("steps_to_goal_reached", {}).get("spearman")
    out["spearman_delta_steps_censored"] = out["steps_to_goal"]["spearman"]
    out["min_success"] = float(success.mean(0).min())
    out["success"] = float(success.mean())
    out["contact_rate"] = float((rollouts.contact_steps > 0).float().mean())
    return out


def fixed_plan_rho(summary: dict[str, Any], deltas: Sequence[float], tolerance: float = 1e-9,
                   metric: str = "realized_cvar") -> float:
    """Spearman(Δ, mean ``metric``) of a control run (realised CVaR unless told); 0 when the curve is the
    same at every Δ (within ``tolerance``: identical plans give identical rollouts, and a constant has no
    trend)."""
    curve = np.array([v["mean"] for v in summary[metric]["by_delta"].values()])
    if np.ptp(curve) <= tolerance:
        return 0.0
    return float(rank_correlation(np.asarray(deltas), curve))


def fixed_plans(plans: np.ndarray, deltas: Sequence[float], control_delta: float) -> np.ndarray:
    """Plans [Q, K, ...] -> each query's plan at the Δ nearest ``control_delta``, repeated at every Δ."""
    j = int(np.argmin(np.abs(np.asarray(deltas) - control_delta)))
    return np.repeat(plans[:, j : j + 1], plans.shape[1], axis=1)


def headline_table(methods: dict[str, Any]) -> dict[str, Any]:
    """{method: {tracker: {layer: row}}} -> the same nesting with only the HEADLINE numbers of each row,
    and the route queries' steps trend with its fixed-plan control where route queries were run."""
    def headline(row: dict[str, Any]) -> dict[str, Any]:
        route_loop = (row.get("routes") or {}).get("closed_loop") or {}
        return {**{k: row.get(k) for k in HEADLINE},
                "route_spearman_delta_steps": route_loop.get("spearman_delta_steps"),
                "route_control_fixed_plan_steps_rho": route_loop.get("control_fixed_plan_steps_rho")}

    return {m: {t: {lname: headline(row) for lname, row in per_layer.items()} for t, per_layer in per.items()}
            for m, per in methods.items()}


def with_controls(main: dict[str, Any], fixed: dict[str, Any], deltas: Sequence[float],
                  ivi_row: dict[str, Any] | None) -> dict[str, Any]:
    """A closed-loop summary with its controls written beside it: the fixed-plan run's ρ (and curve) and
    the ΔC of IvI's plans through the same tracker and layer (None until IvI's row exists)."""
    main["control_fixed_plan_rho"] = fixed_plan_rho(fixed, deltas)
    main["control_fixed_plan"] = {key: fixed[key] for key in ("spearman_delta_cvar", "min_success")}
    main["control_fixed_plan"]["realized_cvar_by_delta"] = {
        d: v["mean"] for d, v in fixed["realized_cvar"]["by_delta"].items()}
    main["control_ivi_delta_c"] = None if ivi_row is None else ivi_row["realized_cvar"]["delta_change"]
    return main


class _Runner:
    """Rolls plans out through a layer with one tracker; holds what every run shares."""

    def __init__(self, inputs: ClosedLoopInputs, cfg: ClosedLoopConfig, env_cfg: Any) -> None:
        self.inputs, self.cfg, self.env_cfg = inputs, cfg, env_cfg
        self.setup = inputs.setup
        self.idx = list(self.setup.plan_index)
        self.deltas = list(self.setup.deltas)

    def _plans_xy(self, plans: np.ndarray) -> torch.Tensor:
        q, k = plans.shape[:2]
        return torch.as_tensor(plans[..., self.idx], dtype=torch.float32).reshape(q * k, plans.shape[2], -1)

    def execute(self, tracker: Any, layer: ExecutionLayer, start: torch.Tensor, plans: np.ndarray,
                goal: torch.Tensor) -> Rollouts:
        """Plans [Q, K, n, obs_dim] of Q queries (start/goal [Q, obs_dim]) at the K grid Δ."""
        q, k = plans.shape[:2]
        s = start[:, self.idx].cpu().float().repeat_interleave(k, 0)
        g = goal[:, self.idx].cpu().float().repeat_interleave(k, 0)
        pref = torch.as_tensor(self.deltas, dtype=torch.float32).repeat(q)
        waypoints, _ = layer(s, self._plans_xy(plans), g, pref)
        return roll_out(tracker, self.env_cfg, s, waypoints, g, self.cfg.rollout, self.inputs.device,
                        self.setup.grid_map)

    def summary(self, r: Rollouts, n_queries: int) -> dict[str, Any]:
        s = summarize_closed_loop(r, n_queries, self.deltas, n_boot=self.cfg.bootstrap, seed=self.cfg.seed)
        s["wall_s"] = round(r.wall_s, 2)
        return s

    def fixed_plans(self, plans: np.ndarray) -> np.ndarray:
        """Each query's plan at the Δ nearest ``control_delta``, repeated at every Δ of the grid."""
        return fixed_plans(plans, self.deltas, self.cfg.control_delta)

    def routes(self, tracker: Any, layer: ExecutionLayer, route_plans: np.ndarray) -> dict[str, Any]:
        """Executed routes of the route queries: per Δ the share on the safe / risky route."""
        from momo_rl.evaluation.open_loop import route_observations

        routes = self.setup.routes
        start, goal = route_observations(routes, route_plans.shape[-1], self.setup.plan_index)
        r = self.execute(tracker, layer, start, route_plans, goal)
        pos = r.positions.cpu().numpy()
        valid = np.arange(pos.shape[1] - 1)[None] < r.steps.cpu().numpy()[:, None]
        k = len(self.deltas)
        labels = np.empty((len(routes), k), dtype=object)
        for i, fam in enumerate(routes.families):
            rows = np.repeat(routes.family == i, k)
            labels[routes.family == i] = classify(pos[rows], fam, valid[rows]).reshape(-1, k)
        out = route_summary(labels.astype(str), self.deltas)
        out["success"] = float(r.success.float().mean())
        fixed = self.execute(tracker, layer, start, self.fixed_plans(route_plans), goal)
        out["closed_loop"] = self.route_closed_loop(r, fixed)
        return out

    def route_closed_loop(self, run: Rollouts, fixed: Rollouts) -> dict[str, Any]:
        """Steps and realised CVaR of the route queries' rollouts (every one has a shorter risky route, so
        this is where "fewer steps as Δ rises" can be asked), with their fixed-plan controls."""
        n = len(self.setup.routes)
        main, control = self.summary(run, n), self.summary(fixed, n)
        steps = "steps_to_goal_reached" if "steps_to_goal_reached" in main else "steps_to_goal"
        fixed_steps = "steps_to_goal_reached" if "steps_to_goal_reached" in control else "steps_to_goal"
        return {
            "queries": n, "reached_all_queries": main["reached_all_queries"],
            "min_success": main["min_success"],
            "spearman_delta_steps": main["spearman_delta_steps"],
            "spearman_delta_cvar": main["spearman_delta_cvar"],
            "steps_by_delta": {d: v["mean"] for d, v in main[steps]["by_delta"].items()},
            "steps_of": steps,  # the queries that reached the goal at every Δ, else all (failures censored)
            "realized_cvar_by_delta": {d: v["mean"] for d, v in main["realized_cvar"]["by_delta"].items()},
            "control_fixed_plan_steps_rho": fixed_plan_rho(control, self.deltas, metric=fixed_steps),
            "control_fixed_plan_rho": fixed_plan_rho(control, self.deltas),
        }


def tracker_paths(items: Sequence[str], taken: Sequence[str]) -> dict[str, str]:
    """``--tracker [NAME=]PATH`` items -> {name: path}: an unnamed one is "sac" (its path once "sac" is
    taken); a name in ``taken`` (the built-in trackers) or given twice is refused."""
    paths: dict[str, str] = {}
    for item in items:
        name, path = item.split("=", 1) if "=" in item else ("sac" if "sac" not in paths else item, item)
        if name in paths or name in taken:
            raise ValueError(f"tracker name {name!r} is used twice (built in: {', '.join(taken)})")
        paths[name] = path
    return paths


def _trackers(cfg: ClosedLoopConfig, env_cfg: Any, device: Any) -> tuple[dict[str, Any], dict[str, str]]:
    trackers: dict[str, Any] = {"pd": make_tracker("pd", env_cfg)}
    sources = {"pd": "policies/pd.py PD controller, no noise"}
    for name, path in tracker_paths(cfg.trackers, ("pd",)).items():
        sources[name] = path
        trackers[name] = make_tracker(path, env_cfg, device=device)  # CheckpointError: the caller's
    return trackers, sources


def _row(runner: _Runner, tracker: Any, layer: ExecutionLayer, result: Any, ivi_row: dict[str, Any] | None
         ) -> dict[str, Any]:
    """One (method, tracker, layer) cell: the run, its fixed-plan control, the IvI control, routes."""
    q = runner.setup.queries
    main = runner.summary(runner.execute(tracker, layer, q.start, result.plans, q.goal), len(q))
    fixed = runner.summary(runner.execute(tracker, layer, q.start, runner.fixed_plans(result.plans), q.goal),
                           len(q))
    with_controls(main, fixed, runner.deltas, ivi_row)
    if result.route_plans is not None and runner.setup.routes is not None:
        main["routes"] = runner.routes(tracker, layer, result.route_plans)
    return main


def _diagnostic(runner: _Runner, tracker: Any, results: dict[str, list[Any]]) -> dict[str, Any] | None:
    """The Δ-matched repair run as if it were a layer on MoMo's fixed Δ = 0.5 plans (it reads Δ labels)."""
    from momo_rl.planning.execution import DeltaMatchedRepair
    from momo_rl.planning.refine import RefineConfig

    setup = runner.setup
    if "momo" not in results or setup.dataset is None:
        return None
    # the layer sees plans in planning coordinates, so the passages are too
    layer = DeltaMatchedRepair(setup.support_demonstrations(runner.idx), setup.grid_map,
                               RefineConfig(goal_dims=tuple(range(len(runner.idx)))))
    fixed = runner.summary(runner.execute(tracker, layer, setup.queries.start,
                                          runner.fixed_plans(results["momo"][0].plans), setup.queries.goal),
                           len(setup.queries))
    return {"layer": "delta_matched_repair (reads Δ labels)", "tracker": "pd",
            "control_fixed_plan_rho": fixed_plan_rho(fixed, runner.deltas),
            "realized_cvar_by_delta": {d: v["mean"] for d, v in fixed["realized_cvar"]["by_delta"].items()}}


def evaluate(inputs: ClosedLoopInputs, cfg: ClosedLoopConfig) -> dict[str, Any]:
    """Every chosen method's plans (first training seed) × tracker × layer, with controls (module doc)."""
    from policies.goal_env import GoalEnvConfig

    cfg.validate()
    setup = inputs.setup
    env_cfg = GoalEnvConfig(map=setup.grid_map.name)
    trackers, sources = _trackers(cfg, env_cfg, inputs.device)
    runner = _Runner(inputs, cfg, env_cfg)
    methods = [m for m in cfg.methods if m in inputs.results]
    report: dict[str, Any] = {"protocol": _protocol(cfg, setup, sources, methods), "methods": {}}
    tic = time.perf_counter()
    for tname, tracker in trackers.items():
        for lname in [name for name in cfg.layers if name in GRID_LAYERS]:  # geometry_detour: spec worlds
            layer = make_layer(lname, setup.grid_map)
            ivi_row = None
            for method in sorted(methods, key=lambda m: m != "ivi"):  # IvI first: its row is a control
                row = _row(runner, tracker, layer, inputs.results[method][0], ivi_row)
                if method == "ivi":
                    ivi_row = row
                    row["control_ivi_delta_c"] = row["realized_cvar"]["delta_change"]
                report["methods"].setdefault(method, {}).setdefault(tname, {})[lname] = row
    report["diagnostics"] = {"delta_matched_repair_as_layer": _diagnostic(runner, trackers["pd"],
                                                                          inputs.results)}
    report["wall_s"] = round(time.perf_counter() - tic, 1)
    report["table"] = headline_table(report["methods"])
    _plots(inputs, cfg, report)
    return report


def _protocol(cfg: ClosedLoopConfig, setup: Any, sources: dict[str, str], methods: list[str]
              ) -> dict[str, Any]:
    return {
        **dataclasses.asdict(cfg.rollout), "map": setup.grid_map.name, "queries": len(setup.queries),
        "deltas": list(setup.deltas), "trackers": sources,
        "layers": [name for name in cfg.layers if name in GRID_LAYERS], "methods": methods,
        "skipped": {name: "needs an environment detour (EnvSpec.detour); Point maps use grid_detour"
                    for name in cfg.layers if name not in GRID_LAYERS},
        "plans": "the open-loop plans of each method's first checkpoint, as decoded or through a layer",
        "costs": "δ of the state reached at each step, up to arrival (or max_steps)",
        "controls": f"fixed plan: each query's Δ = {cfg.control_delta} plan through the same layer at every "
                    "Δ (|ρ| must stay <= 0.3); ivi: IvI's plans through the same layer (ΔC ≈ 0)",
        "steps_to_goal": "max_steps for a failed rollout (censored); spearman_delta_steps: the queries "
                         "that reached the goal at every Δ",
    }


def _plots(inputs: ClosedLoopInputs, cfg: ClosedLoopConfig, report: dict[str, Any]) -> None:
    from momo_rl.evaluation import plots

    curves = {f"{m}/{t}/{lname}": row for m, per in report["methods"].items() for t, per_layer in per.items()
              for lname, row in per_layer.items()}
    if curves:
        plots.plot_realized_curves(inputs.out_dir / "closed_loop_curves.png", curves,
                                   title=f"{inputs.setup.grid_map.name}: closed loop, "
                                         f"{len(inputs.setup.queries)} queries")
