"""Closed-loop timing and sanity on oracle grid plans (no representation): the risk-weighted grid planner's
cell path at each Δ, executed by the PD controller or a SAC tracker.

    python benchmarks/bench_closed_loop.py --map four_obstacles --tracker pd --queries 100
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from momo_rl.evaluation.closed_loop import summarize_closed_loop
from momo_rl.evaluation.rollouts import make_tracker, roll_out
from policies.goal_env import GoalEnvConfig


def grid_plans(
    grid_map: Any,
    n_queries: int,
    deltas: Sequence[float],
    n_waypoints: int = 12,
    seed: int = 0,
    max_risk_weight: float = 10.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Oracle plans without a representation: the risk-weighted grid planner's cell path, Δ → weight
    w = (1 − Δ)·max_risk_weight, subsampled to ``n_waypoints`` cell centres. Returns query-major
    starts [Q·K, 2], waypoints [Q·K, n, 2], goals [Q·K, 2] (queries between cells ≥ 12 moves apart)."""
    from policies.grid_planner import GridPlanner

    weights = [(1.0 - float(d)) * max_risk_weight for d in deltas]
    planner = GridPlanner(grid_map, weights)
    rng = np.random.default_rng(seed)
    g = planner.graph
    far = np.argwhere(np.isfinite(g.distance) & (g.distance >= 12))
    pairs = far[rng.choice(len(far), size=n_queries, replace=False)]
    centers = grid_map.cell_centers()
    starts, waypoints, goals = [], [], []
    for s, t in pairs:
        k = len(deltas)
        paths = planner.paths(np.repeat(g.cells[[s]], k, 0), np.repeat(g.cells[[t]], k, 0), np.arange(k), rng)
        for path in paths:
            pick = np.linspace(0, len(path) - 1, n_waypoints + 2).round().astype(int)[1:-1]
            waypoints.append(centers[path[pick, 0], path[pick, 1]])
            starts.append(centers[path[0, 0], path[0, 1]])
            goals.append(centers[path[-1, 0], path[-1, 1]])
    as_t = lambda x: torch.as_tensor(np.stack(x), dtype=torch.float32)  # noqa: E731
    return as_t(starts), as_t(waypoints), as_t(goals)


def main(argv: Sequence[str] | None = None) -> None:
    from momo_rl.envs.maps import load_map

    p = argparse.ArgumentParser(description="Closed-loop timing and sanity on oracle grid plans")
    p.add_argument("--map", default="four_obstacles")
    p.add_argument("--queries", type=int, default=100)
    p.add_argument("--deltas", type=int, default=11)
    p.add_argument("--tracker", action="append", default=["pd"], help="'pd' or a SAC tracker checkpoint")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    deltas = np.linspace(0, 1, args.deltas).tolist()
    tic = time.perf_counter()
    starts, waypoints, goals = grid_plans(load_map(args.map), args.queries, deltas)
    plan_s = time.perf_counter() - tic
    env_cfg = GoalEnvConfig(map=args.map)
    for spec in args.tracker:
        r = roll_out(
            make_tracker(spec, env_cfg, args.device), env_cfg, starts, waypoints, goals, device=args.device
        )
        s = summarize_closed_loop(r, args.queries, deltas, n_boot=1000)
        print(
            json.dumps(
                {
                    "tracker": spec,
                    "map": args.map,
                    "rollouts": len(starts),
                    "plan_s": round(plan_s, 1),
                    "rollout_s": round(r.wall_s, 1),
                    "steps_run": r.costs.shape[1],
                    "spearman_delta_cvar": s["spearman_delta_cvar"],
                    "spearman_delta_steps": s["spearman_delta_steps"],
                    "spearman_delta_steps_censored": s["spearman_delta_steps_censored"],
                    "min_success": s["min_success"],
                    "cvar_by_delta": [round(v["mean"], 3) for v in s["realized_cvar"]["by_delta"].values()],
                    "steps_by_delta": [round(v["mean"], 1) for v in s["steps_to_goal"]["by_delta"].values()],
                    "contact_rate": s["contact_rate"],
                }
            )
        )


if __name__ == "__main__":
    main()
