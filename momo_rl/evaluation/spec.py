"""``evaluate`` on an environment that is not a Point map (the Drone): everything is asked of its EnvSpec.

The protocol is the Point one (``momo_rl.evaluation.open_loop``): queries are held-out trajectories
(start τ[0], goal τ[−1], SSE at each one's own Δ), the decoding support is the rest of the held-out split,
plans are costed by the paper's waypoint sum and along their path. Positions are the spec's planning
coordinates (``plan_index``; the Drone's x, y, z), δ and clearance the spec's
(:func:`~momo_rl.evaluation.paths.spec_geometry`: the Drone's only obstacle is the column, and the floor).
What needs a grid map is skipped and recorded under ``protocol.skipped``: route-choice queries, the
"retrieval" baseline and the ``grid_detour`` layer. ``--closed-loop`` flies the plans with the spec's
reference tracker and with any ``--tracker`` SAC checkpoint trained on the same env
(``momo_rl.evaluation.spec_rollouts``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from momo_rl.config import to_dict
from momo_rl.evaluation.config import EvaluateConfig
from momo_rl.io import atomic_directory, atomic_write_json

SKIPPED = {
    "routes": "route-choice queries are drawn between a grid map's gates",
    "retrieval": "the retrieval baseline repairs plan legs by grid-map clearance",
    "grid_detour": "the grid_detour execution layer routes on an occupancy grid",
}


def spec_setup(cfg: EvaluateConfig, dataset: Any, spec: Any, deltas: list[float]) -> Any:
    """The open-loop setup of ``evaluate``'s flags on a dataset of ``spec``."""
    from momo_rl.evaluation.cli import EvaluationError
    from momo_rl.evaluation.open_loop import OpenLoopSetup
    from momo_rl.evaluation.paths import spec_geometry
    from momo_rl.evaluation.queries import sample_queries

    try:
        queries = sample_queries(dataset, cfg.queries, seed=cfg.seed, min_length=cfg.waypoints + 1,
                                 device=cfg.device)
    except ValueError as e:
        raise EvaluationError(f"--dataset {cfg.dataset}: {e}") from None
    return OpenLoopSetup(
        dataset, None, queries, deltas, n_waypoints=cfg.waypoints, knn=cfg.knn, n_boot=cfg.bootstrap,
        decode=cfg.decode, viterbi_weight=cfg.viterbi_weight, planner=cfg.planner,
        graph=cfg.graph_options(), seed=cfg.seed, max_support=cfg.max_support, device=cfg.device,
        routes=None, plan_index=spec.plan_index, alpha=float(dataset.meta.get("alpha", 0.9)),
        geometry=spec_geometry(spec), retrieval=False,
    )


def run_spec(cfg: EvaluateConfig, dataset: Any, spec: Any, deltas: list[float]) -> dict[str, Any]:
    """``evaluate`` on ``dataset`` of environment ``spec``: metrics.json, plans.npz, plots (module doc)."""
    from momo_rl.evaluation.cli import PROGRAM, _jsonable, closed_loop_config, load_methods
    from momo_rl.evaluation.open_loop import evaluate_open_loop, table

    trackers = _trackers(cfg, spec) if cfg.closed_loop.enabled else None  # a bad one fails before the work
    methods, ivi, loaded = load_methods(cfg, dataset, cfg.device)
    setup = spec_setup(cfg, dataset, spec, deltas)
    report, results = evaluate_open_loop(methods, setup, ivi=ivi)
    for name, infos in loaded.items():
        if name in report:
            report[name]["loaded"] = infos
    metrics: dict[str, Any] = {"protocol": protocol(cfg, dataset, spec, setup, [p for p, _ in ivi]),
                               "methods": report, "table": table(report), "closed_loop": None}
    with atomic_directory(cfg.out, overwrite=cfg.overwrite, program=PROGRAM,
                          legacy=("metrics.json",)) as tmp:
        atomic_write_json(tmp / "metrics.json", _jsonable(metrics))
        write_arrays(tmp / "plans.npz", results, setup, deltas)
        plot_outputs(tmp, metrics, results, setup, spec, cfg.plot_queries)
        if cfg.closed_loop.enabled:
            from momo_rl.evaluation.spec_rollouts import evaluate_spec_closed_loop

            closed = closed_loop_config(cfg, setup.alpha)
            metrics["closed_loop"] = evaluate_spec_closed_loop(spec, setup, results, closed, trackers)
            atomic_write_json(tmp / "metrics.json", _jsonable(metrics))
    return metrics


def _trackers(cfg: EvaluateConfig, spec: Any) -> tuple[dict[str, Any], dict[str, str]]:
    from momo_rl.checkpoint import CheckpointError
    from momo_rl.evaluation.cli import EvaluationError
    from momo_rl.evaluation.spec_rollouts import load_spec_trackers

    try:
        return load_spec_trackers(spec, list(cfg.closed_loop.tracker), cfg.device)
    except (CheckpointError, ValueError) as e:
        raise EvaluationError(f"--tracker: {e}") from None


def protocol(cfg: EvaluateConfig, dataset: Any, spec: Any, setup: Any, sse_reference: list[str]
             ) -> dict[str, Any]:
    from momo_rl.runs import describe_machine

    q = setup.queries
    return {
        "dataset": str(cfg.dataset),
        "dataset_hash": {"held": dataset.content_hash,
                         "train": dataset.meta.get("content_hash", {}).get("train")},
        "env_spec": spec.name, "map": dataset.meta.get("map"), "plan_index": list(spec.plan_index),
        "deltas": list(setup.deltas), "delta_spec": cfg.delta, "n_waypoints": cfg.waypoints,
        "knn": cfg.knn, "decode": cfg.decode, "viterbi_weight": cfg.viterbi_weight, "planner": cfg.planner,
        "graph_contrast": cfg.graph_contrast, "graph_excess_power": cfg.graph_excess_power,
        "graph_edge_cost": cfg.graph_edge_cost,
        "queries": len(q), "queries_requested": cfg.queries, "query_candidates": q.candidates,
        "query_trajectories": [int(i) for i in q.trajectory],
        "query_source": "held-out trajectories: start τ[0], goal τ[-1]; SSE at each one's own Δ",
        "seed": cfg.seed,
        "plan_cost": f"sum over the n decoded waypoints of the spec's δ of their positions ({spec.name})",
        "sse": "IvI protocol: Σ over state dims of (waypoint k − τ[⌊k·len/(n+1)⌋])², mean over k",
        "path_risk": "polyline start → waypoints → goal resampled every ≤ 0.05 m, the spec's δ at each "
                     "point (max δ inside an obstacle); path_cvar = CVaR_α of those points",
        "skipped": SKIPPED,
        "support": {"states": int(len(setup.support)), "held_out_states": len(dataset),
                    "held_out_trajectories": dataset.num_trajectories,
                    "excluded": "every row of the query trajectories"},
        "sse_reference": sse_reference or None,
        "bootstrap": {"resamples": cfg.bootstrap, "over": "queries (per seed), seeds (summary)"},
        "machine": describe_machine(str(cfg.device)), "torch": torch.__version__,
        "device": str(cfg.device),
        "config": to_dict(cfg),  # the resolved EvaluateConfig
    }


def write_arrays(path: Path, results: dict[str, list[Any]], setup: Any, deltas: list[float]) -> None:
    q = setup.queries
    arrays = {"deltas": np.asarray(deltas), "query_start": q.start.cpu().numpy(),
              "query_goal": q.goal.cpu().numpy(), "query_delta": q.delta.cpu().numpy()}
    for name, seeds in results.items():
        for i, r in enumerate(seeds):
            arrays.update({f"{name}/seed{i}/plans": r.plans, f"{name}/seed{i}/costs": r.costs,
                           f"{name}/seed{i}/sse": r.sse})
            arrays.update({f"{name}/seed{i}/{key}": value for key, value in r.path.items()})
    np.savez_compressed(path, **arrays)


def plot_outputs(out: Path, metrics: dict[str, Any], results: dict[str, list[Any]], setup: Any, spec: Any,
                 plot_queries: int) -> None:
    """Path-CVaR and waypoint cost vs Δ (seed-averaged curves) and top views of a few queries' plans."""
    from momo_rl.evaluation import plots

    if len(setup.deltas) >= 2:
        for key, name, label in (("path_cvar", "path_cvar_vs_delta.png", "path CVaR_0.9 of δ"),
                                 ("waypoint_cost", "cost_vs_delta.png", "total waypoint cost Σ δ")):
            curves = {}
            for method, m in metrics["methods"].items():
                rows = list(m["seed_averaged"][key]["cost_by_delta"].values())
                curves[method] = {"deltas": [r["delta"] for r in rows], "mean": [r["mean"] for r in rows],
                                  "lo": [r["mean_ci"][0] for r in rows],
                                  "hi": [r["mean_ci"][1] for r in rows]}
            plots.plot_cost_curves(out / name, curves, ylabel=label, title=f"{spec.name}: {label} vs Δ",
                                   band="95 % bootstrap CI over queries of the seed-averaged curve")
    k = min(plot_queries, len(setup.queries))
    for method, seeds in results.items():
        if k > 0:
            plot_top_view(out / f"plans_{method}.png", spec, seeds[0].plans[:k], setup, k,
                          title=f"{plots.method_label(method)} plans ({spec.name}, top view)")


def plot_top_view(path: Path, spec: Any, plans: np.ndarray, setup: Any, k: int, title: str) -> None:
    """One panel per query: the world (``spec.draw``) and the plan at each Δ, coloured by Δ."""
    from momo_rl.evaluation import plots

    xy = list(spec.plot_index)
    starts, goals = setup.queries.start[:k].cpu().numpy(), setup.queries.goal[:k].cpu().numpy()
    fig, axes = plots.plt.subplots(1, k, figsize=(3.6 * k, 3.8), squeeze=False)
    for i, ax in enumerate(axes.flat):
        spec.draw(ax)
        for j, d in enumerate(setup.deltas):
            line = np.concatenate([starts[i][xy][None], plans[i, j][:, xy], goals[i][xy][None]])
            ax.plot(line[:, 0], line[:, 1], "-o", ms=2, lw=1, color=plots.DELTA_CMAP(float(d)))
        ax.plot(*starts[i, xy], "k^")
        ax.plot(*goals[i, xy], "k*", ms=9)
        ax.set_title(f"trajectory {int(setup.queries.trajectory[i])}", fontsize=8)
    fig.suptitle(title)
    plots.save_figure(fig, path)
