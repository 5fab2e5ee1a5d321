"""Closed loop for environments that are not Point maps: the spec's simulator, its reference tracker
and any SAC tracker trained on it.

:func:`rollout_function` dispatches on the spec: the Drone's plans are flown by its geometric (Lee SE(3))
controller through :class:`~policies.drone_control.DroneWaypointFollower` (``spec.make_tracker``) in the
spec's batched MuJoCo simulator (``spec.make_simulator``), every rollout of a batch in one model. The
follower gets each plan's waypoints then the goal; it moves on to the next waypoint inside
``switch_radius`` or after ``waypoint_steps`` steps on one; a rollout succeeds once it is heading for the
goal and within ``goal_radius`` of it. A SAC tracker (``train_tracker.py`` with ``env.kind=drone``)
replaces only the follower's commands (:class:`~policies.drone_control.PolicyWaypointFollower`: the same
switching, its goal a carrot at most ``lookahead`` m towards the waypoint). Per step the δ of the state
reached (the spec's cost, what the dataset labels are made of) and contact with the column or the floor
are recorded; the result is the Point closed loop's :class:`~momo_rl.evaluation.rollouts.Rollouts`
(realised CVaR_α, success, steps).

:func:`evaluate_spec_closed_loop` runs each chosen method's plans, with each tracker, as decoded (no
execution layer: the grid-map layers need an occupancy grid) and through ``geometry_detour`` when the spec
offers a detour (the Drone: tangents and an arc round the column;
``momo_rl.planning.execution.GeometryDetour``), each with the same controls as the Point closed loop: the
fixed plan (each query's Δ = 0.5 plan executed at every Δ; ``fixed_plan_rho``) and IvI's ΔC of realised
CVaR.
"""

from __future__ import annotations

import dataclasses
import inspect
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from momo_rl.evaluation.closed_loop import (
    ClosedLoopConfig,
    fixed_plans,
    headline_table,
    summarize_closed_loop,
    tracker_paths,
    with_controls,
)
from momo_rl.evaluation.rollouts import RolloutConfig, Rollouts
from momo_rl.planning.execution import ExecutionLayer, make_layer

__all__ = ["SPEC_ROLLOUTS", "evaluate_spec_closed_loop", "load_spec_trackers", "roll_out_drone",
           "rollout_function"]

TRACKER = "geometric"  # the name the report gives the spec's reference tracker


def _advance_stuck(tracker: Any, plans: list[np.ndarray], offset: np.ndarray, steps_on: np.ndarray,
                   waypoint_steps: int) -> None:
    """Hand the follower the rest of a plan past a waypoint it has spent ``waypoint_steps`` steps on."""
    for k in np.flatnonzero((steps_on >= waypoint_steps) & ~tracker.last):
        offset[k] += int(tracker.index[k]) + 1
        tracker.assign([k], [plans[k][offset[k]:]])
        steps_on[k] = 0


def roll_out_drone(spec: Any, starts: np.ndarray, waypoints: np.ndarray, goals: np.ndarray,
                   cfg: RolloutConfig | None = None, policy: Any = None) -> Rollouts:
    """B Drone rollouts at once: ``starts`` [B, 3], ``waypoints`` [B, n, 3], ``goals`` [B, 3] (positions).

    ``policy`` (a goal-conditioned TensorDict module, e.g. a SAC tracker) replaces the geometric
    follower's commands; the waypoint switching and the carrot (``cfg.lookahead``) are the same.
    """
    cfg = cfg or RolloutConfig()
    cfg.validate()
    starts, goals = np.asarray(starts, dtype=np.float64), np.asarray(goals, dtype=np.float64)
    waypoints = np.asarray(waypoints, dtype=np.float64)
    b, t_max = len(starts), cfg.max_steps
    if b == 0:
        raise ValueError("no rollouts: starts is empty")
    sim, tracker = spec.make_simulator(b), _drone_follower(spec, b, cfg, policy)
    plans = [np.concatenate([w, g[None]]) for w, g in zip(waypoints, goals)]
    sim.reset(np.arange(b), starts)
    tracker.assign(range(b), plans)
    positions = np.zeros((b, t_max + 1, 3))
    costs, contact = np.zeros((b, t_max)), np.zeros((b, t_max), dtype=bool)
    index = np.zeros((b, t_max), dtype=np.int64)
    offset, steps_on = np.zeros(b, dtype=np.int64), np.zeros(b, dtype=np.int64)
    steps, finished = np.full(b, t_max, dtype=np.int64), np.zeros(b, dtype=bool)
    tic = time.perf_counter()
    obs = sim.observation().astype(np.float64)
    positions[:, 0] = obs[:, :3]
    t = 0
    for t in range(t_max):
        before = offset + tracker.index
        sim.step(tracker.act(obs))
        obs = sim.observation().astype(np.float64)
        positions[:, t + 1] = obs[:, :3]
        costs[:, t], _, contact[:, t] = sim.safety()
        steps_on = np.where(offset + tracker.index == before, steps_on + 1, 0)
        index[:, t] = offset + tracker.index
        arrived = tracker.last & (np.linalg.norm(obs[:, :3] - goals, axis=-1) <= cfg.goal_radius) & ~finished
        steps[arrived] = t + 1
        finished |= arrived
        if finished.all():
            break
        _advance_stuck(tracker, plans, offset, steps_on, cfg.waypoint_steps)
    used = t + 1
    return Rollouts.from_traces(positions[:, : used + 1], costs[:, :used], contact[:, :used], index[:, :used],
                                steps, finished, cfg.alpha, time.perf_counter() - tic)


def _drone_follower(spec: Any, b: int, cfg: RolloutConfig, policy: Any) -> Any:
    """The spec's geometric waypoint follower, or one that asks ``policy`` for the commands."""
    if policy is None:
        tracker = spec.make_tracker(b)
    else:
        from policies.drone_control import PolicyWaypointFollower

        tracker = PolicyWaypointFollower(b, policy, spec.world, lookahead=cfg.lookahead)
    tracker.switch_radius = cfg.switch_radius
    return tracker


# env name -> rollout(spec, starts, waypoints, goals, cfg[, policy=...]); with a ``policy`` keyword the env's
# closed loop also flies learned trackers (``--tracker``), without one its reference tracker only
SPEC_ROLLOUTS: dict[str, Callable[..., Rollouts]] = {"drone": roll_out_drone}


def rollout_function(spec: Any) -> Callable[..., Rollouts]:
    """The closed-loop rollout of ``spec`` (``SPEC_ROLLOUTS`` by name); ValueError when it has none."""
    try:
        return SPEC_ROLLOUTS[spec.name]
    except KeyError:
        raise ValueError(f"no closed-loop rollout for environment {spec.name!r} "
                         f"(known: {', '.join(sorted(SPEC_ROLLOUTS))})") from None


def _execute(spec: Any, setup: Any, plans: np.ndarray, cfg: ClosedLoopConfig, layer: ExecutionLayer,
             policy: Any = None) -> dict[str, Any]:
    """Plans [Q, K, n, obs_dim] of the setup's queries at its K Δ, through ``layer``, flown and summarised
    per Δ."""
    idx = list(setup.plan_index)
    q, k = plans.shape[:2]
    start = np.repeat(setup.queries.start[:, idx].cpu().double().numpy(), k, 0)
    goal = np.repeat(setup.queries.goal[:, idx].cpu().double().numpy(), k, 0)
    preference = torch.as_tensor(np.tile(np.asarray(setup.deltas, dtype=np.float64), q))
    decoded = torch.as_tensor(plans[..., idx].reshape(q * k, plans.shape[2], -1))
    waypoints, _ = layer(torch.as_tensor(start), decoded, torch.as_tensor(goal), preference)
    learned = {} if policy is None else {"policy": policy}  # a registered rollout may fly its tracker only
    r = rollout_function(spec)(spec, start, waypoints.double().numpy(), goal, cfg.rollout, **learned)
    s = summarize_closed_loop(r, q, list(setup.deltas), n_boot=cfg.bootstrap, seed=cfg.seed)
    s["wall_s"] = round(r.wall_s, 2)
    return s


def spec_layers(spec: Any, names: tuple[str, ...]) -> tuple[dict[str, ExecutionLayer], dict[str, str]]:
    """The execution layers of ``names`` this spec can run, and why each other one is skipped."""
    layers: dict[str, ExecutionLayer] = {}
    skipped: dict[str, str] = {}
    for name in names:
        if name == "grid_detour":
            skipped[name] = "needs an occupancy grid (Point maps)"
        elif name == "geometry_detour" and spec.detour is None:
            skipped[name] = f"environment {spec.name!r} offers no detour (EnvSpec.detour)"
        else:
            layers[name] = make_layer(name, None, spec=spec)
    return layers, skipped


def _layer_row(spec: Any, setup: Any, plans: np.ndarray, cfg: ClosedLoopConfig, layer: ExecutionLayer,
               ivi_row: dict[str, Any] | None, policy: Any = None) -> dict[str, Any]:
    """One method's plans through one layer, with the fixed-plan control and IvI's ΔC beside it."""
    deltas = list(setup.deltas)
    row = _execute(spec, setup, plans, cfg, layer, policy)
    fixed = _execute(spec, setup, fixed_plans(plans, deltas, cfg.control_delta), cfg, layer, policy)
    return with_controls(row, fixed, deltas, ivi_row)


def load_spec_trackers(spec: Any, items: list[str], device: Any = "cpu"
                       ) -> tuple[dict[str, Any], dict[str, str]]:
    """The spec's reference tracker (``None``: its own follower) and the SAC trackers of ``--tracker
    [NAME=]PATH`` items, refused (``CheckpointError``) unless trained on this env; and their sources."""
    from policies.goal_env import GoalEnvConfig
    from policies.sac import load_tracker

    trackers: dict[str, Any] = {TRACKER: None}
    sources = {TRACKER: "the spec's reference tracker (Drone: Lee SE(3) controller + waypoint follower)"}
    if items and "policy" not in inspect.signature(rollout_function(spec)).parameters:
        raise ValueError(f"the {spec.name} closed loop flies its reference tracker only (its rollout "
                         "function takes no policy=)")
    env = GoalEnvConfig(kind=spec.name, goal_index=list(spec.plan_index))
    for name, path in tracker_paths(items, (TRACKER,)).items():
        trackers[name] = load_tracker(path, env, device=device)
        sources[name] = f"{path} (SAC tracker, {trackers[name].trained_frames} frames)"
    return trackers, sources


def evaluate_spec_closed_loop(spec: Any, setup: Any, results: dict[str, list[Any]], cfg: ClosedLoopConfig,
                              trackers: tuple[dict[str, Any], dict[str, str]] | None = None
                              ) -> dict[str, Any]:
    """Each chosen method's plans (first training seed) flown by each tracker (the spec's reference one,
    then ``trackers`` from :func:`load_spec_trackers`) through each layer, with the controls; the report
    has the Point closed loop's shape (methods → tracker → layer → row, and a table)."""
    cfg.validate()
    policies, sources = trackers if trackers is not None else load_spec_trackers(spec, cfg.trackers)
    methods = [m for m in cfg.methods if m in results]
    report: dict[str, Any] = {"methods": {}}
    tic = time.perf_counter()
    layers, skipped = spec_layers(spec, tuple(cfg.layers))
    for tname, policy in policies.items():
        for lname, layer in layers.items():
            ivi_row = None
            for method in sorted(methods, key=lambda m: m != "ivi"):  # IvI first: its row is a control
                row = _layer_row(spec, setup, results[method][0].plans, cfg, layer, ivi_row, policy)
                if method == "ivi":
                    ivi_row = row
                    row["control_ivi_delta_c"] = row["realized_cvar"]["delta_change"]
                report["methods"].setdefault(method, {}).setdefault(tname, {})[lname] = row
    report["protocol"] = {
        **dataclasses.asdict(cfg.rollout), "env": spec.name, "queries": len(setup.queries),
        "deltas": list(setup.deltas),
        "trackers": sources, "layers": list(layers), "methods": methods, "skipped": skipped,
        "controls": f"fixed plan: each query's Δ = {cfg.control_delta} plan at every Δ; ivi: IvI's plans",
        "costs": "δ (the spec's cost) of the state reached at each step, up to arrival (or max_steps)",
    }
    report["wall_s"] = round(time.perf_counter() - tic, 1)
    report["table"] = headline_table(report["methods"])
    return report
