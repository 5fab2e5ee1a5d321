"""Closed loop: a tracker follows each plan's waypoints to the goal in the real environment.

The plan is held by a TorchRL transform, :class:`WaypointFollower`, on top of the batched goal env
(``policies/goal_env.py``, all rollouts stepped at once in one MuJoCo model). It writes the tracker's
``goal`` at every step: the current waypoint, advanced once the agent is within ``switch_radius`` of it
(past every following waypoint already that close, in the same step) or has spent ``waypoint_steps``
steps on it; after the last waypoint the query's goal, and the rollout terminates once the agent is
within ``goal_radius`` of it. Before execution, legs of a plan that cut through an obstacle are replaced
by demonstrated passages at the plan's Δ (``momo_rl.planning.refine``; ``--no-refine`` turns it off).
Trackers are ``TensorDictModule``s reading ``observation`` and ``goal`` and writing ``action``: the SAC
tracker (``policies.sac.load_tracker``) or the PD controller (:class:`PDTracker`, ``policies/pd.py``).

Per rollout (:func:`roll_out`): the realised trajectory, per-step costs δ of the states reached (the
quantity the dataset labels are made of), realised CVaR_α with the dataset's α
(``momo_rl.data.cvar.cvar``), total cost, success, steps to goal (``max_steps`` when it failed: a
censored value, read it together with success) and steps in contact with an obstacle.
:func:`summarize_closed_loop` aggregates per Δ (means with bootstrap CIs over queries, success rates) and
ranks: Spearman(Δ, mean realised CVaR) and Spearman(Δ, mean steps to goal over the queries that reached
the goal at every Δ; the censored mean over all rollouts is reported beside it).
:func:`evaluate` is the ``evaluate --closed-loop`` hook (the open-loop plans, repaired as above).
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Unbounded
from torchrl.envs import Transform, TransformedEnv
from torchrl.envs.utils import step_mdp

from momo_rl.data.cvar import cvar
from momo_rl.evaluation.metrics import summarize_costs
from momo_rl.planning.refine import Demonstrations, RefineConfig, refine_plans
from policies.goal_env import GoalEnvConfig, make_goal_env
from policies.pd import PDConfig, pd_action

__all__ = [
    "ClosedLoopConfig",
    "PDTracker",
    "Rollouts",
    "WaypointFollower",
    "add_arguments",
    "evaluate",
    "grid_plans",
    "make_tracker",
    "plot_executed",
    "plot_realized_curves",
    "refine_summary",
    "roll_out",
    "summarize_closed_loop",
]


@dataclass
class ClosedLoopConfig:
    switch_radius: float = 0.25  # metres: move on to the next waypoint inside this distance
    waypoint_steps: int = 100  # ... or after this many steps on one waypoint
    goal_radius: float = 0.25  # metres: the rollout succeeds inside this distance of the goal
    max_steps: int = 1000  # step budget of a rollout
    alpha: float = 0.9  # CVaR level (use the dataset's)
    # metres: > 0 feeds the tracker a point at most this far towards its waypoint (0: the waypoint itself);
    # keeps far waypoints of a poor plan inside the SAC tracker's training range (goals <= ~2.5 m away)
    lookahead: float = 1.0
    # repair legs that cut through obstacles with demonstrated passages before executing
    # (momo_rl.planning.refine); the open-loop metrics always use the unrepaired plans
    refine: bool = True
    # the repair's settings (momo_rl.planning.refine.RefineConfig): clearance, passage radius, widest retry
    # radius, Δ tolerance; the rest of RefineConfig keeps its defaults
    refine_clearance: float = RefineConfig.clearance
    refine_radius: float = RefineConfig.radius
    refine_max_radius: float = RefineConfig.max_radius
    refine_delta_tolerance: float = RefineConfig.delta_tolerance

    def refine_config(self) -> RefineConfig:
        return RefineConfig(clearance=self.refine_clearance, radius=self.refine_radius,
                            max_radius=self.refine_max_radius, delta_tolerance=self.refine_delta_tolerance)

    def validate(self) -> None:
        if not (self.switch_radius > 0 and self.goal_radius > 0):
            raise ValueError(f"radii must be > 0: switch {self.switch_radius}, goal {self.goal_radius}")
        if self.waypoint_steps < 1 or self.max_steps < 1:
            raise ValueError(f"step budgets must be >= 1: {self.waypoint_steps}, {self.max_steps}")
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha must lie in (0, 1), got {self.alpha}")
        if self.lookahead < 0:
            raise ValueError(f"lookahead must be >= 0 (0: off), got {self.lookahead}")
        self.refine_config().validate()


class WaypointFollower(Transform):
    """Holds one plan per rollout and steers the env's ``goal`` through it (module docstring).

    ``waypoints`` [B, n, goal_dim] and ``goal`` [B, goal_dim] are in goal space (e.g. xy). Adds
    ``waypoint_index`` [B, 1] (n = heading for the goal) and sets ``terminated`` when the goal is reached.
    ``lookahead`` > 0 hands the tracker a carrot at most that far along the straight line to its
    waypoint, so a far waypoint stays inside the goal range the tracker was trained on.
    """

    def __init__(
        self,
        waypoints: torch.Tensor,
        goal: torch.Tensor,
        switch_radius: float,
        waypoint_steps: int,
        goal_radius: float,
        lookahead: float = 0.0,
    ) -> None:
        super().__init__(in_keys=[], out_keys=["goal", "waypoint_index"])
        if (
            waypoints.ndim != 3
            or goal.ndim != 2
            or waypoints.shape[0] != goal.shape[0]
            or waypoints.shape[-1] != goal.shape[-1]
        ):
            raise ValueError(
                f"waypoints [B, n, g] and goal [B, g] do not fit: {tuple(waypoints.shape)}, "
                f"{tuple(goal.shape)}"
            )
        if not (torch.isfinite(waypoints).all() and torch.isfinite(goal).all()):
            raise ValueError("waypoints or goal contain NaN/inf")
        self.targets = torch.cat([waypoints, goal[:, None]], dim=1)  # [B, n + 1, g]
        self.switch_radius, self.waypoint_steps, self.goal_radius = switch_radius, waypoint_steps, goal_radius
        self.lookahead = lookahead
        b = goal.shape[0]
        self.index = torch.zeros(b, dtype=torch.long, device=goal.device)
        self.steps_on = torch.zeros(b, dtype=torch.long, device=goal.device)

    @property
    def n_waypoints(self) -> int:
        return self.targets.shape[1] - 1

    def _current(self) -> torch.Tensor:
        return self.targets[torch.arange(len(self.index), device=self.index.device), self.index]

    def _fed(self, pos: torch.Tensor) -> torch.Tensor:
        """The tracker's goal: the current target, or a carrot towards it (``lookahead``)."""
        target = self._current()
        if self.lookahead <= 0:
            return target
        step = target - pos
        scale = (self.lookahead / step.norm(dim=-1, keepdim=True).clamp_min(1e-9)).clamp(max=1.0)
        return pos + step * scale

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        reset = tensordict.get("_reset", None) if tensordict is not None else None
        mask = torch.ones_like(self.index, dtype=torch.bool) if reset is None else reset.reshape(-1)
        self.index[mask] = 0
        self.steps_on[mask] = 0
        tensordict_reset.set("goal", self._fed(tensordict_reset.get("achieved_goal")))
        tensordict_reset.set("waypoint_index", self.index[:, None].clone())
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        pos = next_tensordict.get("achieved_goal")
        dist = (pos - self._current()).norm(dim=-1)
        self.steps_on += 1
        on_waypoint = self.index < self.n_waypoints
        advance = on_waypoint & ((dist <= self.switch_radius) | (self.steps_on >= self.waypoint_steps))
        for _ in range(self.n_waypoints):  # pass every waypoint already inside the radius in one step
            if not advance.any():
                break
            self.index[advance] += 1
            self.steps_on[advance] = 0
            dist = (pos - self._current()).norm(dim=-1)
            advance = (self.index < self.n_waypoints) & (dist <= self.switch_radius)
        at_goal = (pos - self.targets[:, -1]).norm(dim=-1) <= self.goal_radius
        arrived = (self.index == self.n_waypoints) & at_goal
        next_tensordict.set("goal", self._fed(pos))
        next_tensordict.set("waypoint_index", self.index[:, None].clone())
        terminated = next_tensordict.get("terminated") | arrived[:, None]
        next_tensordict.set("terminated", terminated)
        next_tensordict.set("done", next_tensordict.get("done") | terminated)
        return next_tensordict

    def transform_observation_spec(self, observation_spec):
        b = self.index.shape[0]
        spec = Unbounded((b, 1), dtype=torch.long, device=observation_spec.device)
        observation_spec["waypoint_index"] = spec
        return observation_spec


class PDTracker(TensorDictModuleBase):
    """The PD controller of ``policies/pd.py`` (no noise) as a tracker: a = clip(kp·(goal − pos) − kd·vel)."""

    def __init__(
        self,
        config: PDConfig | None = None,
        position_index: Sequence[int] = (0, 1),
        velocity_index: Sequence[int] = (2, 3),
    ) -> None:
        super().__init__()
        self.config = config or PDConfig(noise=0.0)
        self.position_index, self.velocity_index = list(position_index), list(velocity_index)
        self.in_keys, self.out_keys = ["observation", "goal"], ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("observation")
        o, g = obs.detach().cpu().numpy(), tensordict.get("goal").detach().cpu().numpy()
        pos, vel = o[..., self.position_index], o[..., self.velocity_index]
        a = pd_action(g, pos, vel, self.config.kp, self.config.kd)
        tensordict.set("action", torch.as_tensor(a, dtype=obs.dtype, device=obs.device))
        return tensordict


def make_tracker(spec: str, env: GoalEnvConfig, device: str | torch.device = "cpu") -> TensorDictModuleBase:
    """``"pd"`` → :class:`PDTracker`; anything else is a SAC tracker checkpoint (file or run directory),
    refused with ``CheckpointError`` when it was trained on another env than ``env``."""
    if spec == "pd":
        return PDTracker()
    from policies.sac import load_tracker

    return load_tracker(spec, env, device=device)


@dataclass
class Rollouts:
    """B closed-loop rollouts, padded to T steps (``steps`` [B] valid steps each)."""

    positions: torch.Tensor  # [B, T + 1, goal_dim] start, then the state after each step
    costs: torch.Tensor  # [B, T] δ of the state reached at each step
    contact: torch.Tensor  # [B, T] bool
    waypoint_index: torch.Tensor  # [B, T]
    steps: torch.Tensor  # [B] steps to goal (max_steps when it failed)
    success: torch.Tensor  # [B] bool
    cvar: torch.Tensor  # [B] realised CVaR_α over the valid steps
    total_cost: torch.Tensor  # [B]
    contact_steps: torch.Tensor  # [B]
    wall_s: float

    def numpy(self) -> dict[str, np.ndarray]:
        names = [f.name for f in dataclasses.fields(self) if f.name != "wall_s"]
        return {name: getattr(self, name).cpu().numpy() for name in names}


def roll_out(
    tracker: TensorDictModuleBase,
    env_cfg: GoalEnvConfig,
    starts: torch.Tensor,
    waypoints: torch.Tensor,
    goals: torch.Tensor,
    cfg: ClosedLoopConfig | None = None,
    device: str | torch.device = "cpu",
    grid_map: Any | None = None,
) -> Rollouts:
    """B rollouts at once: ``starts`` [B, g], ``waypoints`` [B, n, g], ``goals`` [B, g] (g: goal dims).

    ``grid_map`` (a loaded map) replaces ``env_cfg.map``.
    """
    cfg = cfg or ClosedLoopConfig()
    cfg.validate()
    device = torch.device(device)
    starts, waypoints, goals = (t.to(device, torch.float32) for t in (starts, waypoints, goals))
    b = starts.shape[0]
    if b == 0:
        raise ValueError("no rollouts: starts is empty")
    base = make_goal_env(env_cfg, b, sample_goals=False, device=device, grid_map=grid_map)
    follower = WaypointFollower(waypoints, goals, cfg.switch_radius, cfg.waypoint_steps, cfg.goal_radius,
                                cfg.lookahead)
    env = TransformedEnv(base, follower)
    t_max = cfg.max_steps
    positions = torch.zeros(b, t_max + 1, base.goal_dim, device=device)
    costs = torch.zeros(b, t_max, device=device)
    contact = torch.zeros(b, t_max, dtype=torch.bool, device=device)
    index = torch.zeros(b, t_max, dtype=torch.long, device=device)
    finished = torch.zeros(b, dtype=torch.bool, device=device)
    steps = torch.full((b,), t_max, dtype=torch.long, device=device)

    tic = time.perf_counter()
    td = env.reset(TensorDict({"start": starts}, batch_size=[b], device=device))
    positions[:, 0] = td.get("achieved_goal")
    t = 0
    with torch.no_grad():
        for t in range(t_max):
            td = env.step(tracker(td))
            nxt = td.get("next")
            positions[:, t + 1] = nxt.get("achieved_goal")
            costs[:, t] = nxt.get("cost").squeeze(-1)
            contact[:, t] = nxt.get("contact").squeeze(-1)
            index[:, t] = nxt.get("waypoint_index").squeeze(-1)
            arrived = nxt.get("terminated").squeeze(-1) & ~finished
            steps[arrived] = t + 1
            finished |= arrived
            if finished.all():
                break
            td = step_mdp(td)
    t_used = t + 1
    valid = torch.arange(t_used, device=device) < steps[:, None]
    costs, contact, index = costs[:, :t_used], contact[:, :t_used], index[:, :t_used]
    return Rollouts(
        positions=positions[:, : t_used + 1],
        costs=costs,
        contact=contact,
        waypoint_index=index,
        steps=steps,
        success=finished,
        cvar=cvar(costs, cfg.alpha, lengths=steps.clamp(max=t_used)),
        total_cost=(costs * valid).sum(1),
        contact_steps=(contact & valid).sum(1),
        wall_s=time.perf_counter() - tic,
    )


def summarize_closed_loop(
    rollouts: Rollouts, n_queries: int, deltas: Sequence[float], n_boot: int = 1000, seed: int = 0
) -> dict[str, Any]:
    """Per-Δ statistics of Q × K rollouts laid out query-major (rollout q·K + k = query q at deltas[k]).

    For each metric (realised CVaR, total cost, steps to goal, contact steps): mean per Δ with a 95 %
    bootstrap CI over queries, Spearman(Δ, mean curve) with its CI, median per-query Spearman; success
    rate per Δ. ``steps_to_goal`` counts a failed rollout as ``max_steps`` (censored);
    ``steps_to_goal_reached`` is the same over the ``reached_all_queries`` queries that reached the goal
    at every Δ. Headline: ``spearman_delta_cvar``, ``min_success`` and ``spearman_delta_steps`` (on
    ``steps_to_goal_reached``; None when fewer than two queries arrived at every Δ), with
    ``spearman_delta_steps_censored`` beside it.
    """
    k = len(deltas)
    if rollouts.steps.numel() != n_queries * k:
        raise ValueError(f"{rollouts.steps.numel()} rollouts do not make {n_queries} queries x {k} deltas")

    def grid(x: torch.Tensor) -> np.ndarray:
        return x.detach().cpu().double().numpy().reshape(n_queries, k)

    out: dict[str, Any] = {"queries": n_queries, "deltas": [float(d) for d in deltas]}
    success = grid(rollouts.success.float())
    reached_all = success.all(1).astype(bool)  # queries whose rollouts reached the goal at every Δ
    metrics = [
        ("realized_cvar", grid(rollouts.cvar)),
        ("total_cost", grid(rollouts.total_cost)),
        ("steps_to_goal", grid(rollouts.steps)),
        ("contact_steps", grid(rollouts.contact_steps)),
    ]
    if reached_all.sum() >= 2:
        metrics.append(("steps_to_goal_reached", grid(rollouts.steps)[reached_all]))
    for name, values in metrics:
        s = summarize_costs(values, deltas, n_boot=n_boot, seed=seed)
        out[name] = {
            "by_delta": {
                key: {"mean": v["mean"], "mean_ci": v["mean_ci"], "median": v["median"]}
                for key, v in s["cost_by_delta"].items()
            },
            "spearman": s["spearman_rho"],
            "spearman_ci": s["spearman_rho_ci"],
            "median_query_spearman": s["median_query_rho"],
            "delta_change": s["delta_c"],
            "notes": s["notes"],
        }
    rng = np.random.default_rng(seed)
    boot = success[rng.integers(0, n_queries, size=(n_boot, n_queries))].mean(1)  # [n_boot, K]
    lo, hi = np.quantile(boot, [0.025, 0.975], axis=0)
    out["success_by_delta"] = {
        f"{d:.6g}": {"rate": float(success[:, j].mean()), "ci": [float(lo[j]), float(hi[j])]}
        for j, d in enumerate(deltas)
    }
    out["spearman_delta_cvar"] = out["realized_cvar"]["spearman"]
    # "Higher Δ reaches the goal faster" compares time to arrival, so it is ranked on the queries that
    # arrived at every Δ (paired, nothing censored). The mean over all rollouts counts a failure as the
    # step budget, so it moves with max_steps and mixes success into speed; it is kept beside it.
    out["reached_all_queries"] = int(reached_all.sum())
    out["spearman_delta_steps"] = (out["steps_to_goal_reached"]["spearman"]
                                   if "steps_to_goal_reached" in out else None)
    out["spearman_delta_steps_censored"] = out["steps_to_goal"]["spearman"]
    out["min_success"] = float(success.mean(0).min())
    out["success"] = float(success.mean())
    out["contact_rate"] = float((rollouts.contact_steps > 0).float().mean())
    return out


def refine_summary(refined: Any, n_queries: int, deltas: Sequence[float], wall_s: float) -> dict[str, Any]:
    """What plan repair did, per Δ: share of plans with a blocked leg before and after, waypoints added."""
    k = len(deltas)

    def by_delta(x: torch.Tensor) -> dict[str, float]:
        grid = x.double().reshape(n_queries, k).mean(0)
        return {f"{d:.6g}": round(float(v), 4) for d, v in zip(deltas, grid)}

    return {
        "plans_blocked_before": by_delta(refined.blocked_before > 0),
        "plans_blocked_after": by_delta(refined.blocked_after > 0),
        "waypoints_added_mean": by_delta(refined.inserted),
        "wall_s": round(wall_s, 2),
    }


# -- plots ----------------------------------------------------------------------------------------------

def plot_executed(path: Any, grid_map: Any, rollouts: Rollouts, waypoints: torch.Tensor, goals: torch.Tensor,
                  n_queries: int, deltas: Sequence[float], queries: int = 4, max_deltas: int = 6,
                  title: str = "") -> Any:
    """Planned waypoints (dots) and executed trajectories (lines) of a few queries, coloured by Δ.

    Rollouts, ``waypoints`` [Q·K, n, ≥2] and ``goals`` [Q·K, ≥2] are query-major (see
    :func:`summarize_closed_loop`); a failed rollout ends in a cross.
    """
    from matplotlib.colors import Normalize

    from momo_rl.evaluation import plots

    plt = plots.plt
    k = len(deltas)
    shown = min(queries, n_queries)
    pick = np.unique(np.round(np.linspace(0, k - 1, min(max_deltas, k))).astype(int))
    norm = Normalize(0.0, 1.0)
    fig, axes = plt.subplots(1, shown, figsize=(3.6 * shown + 0.8, 3.8), squeeze=False)
    pos, steps, wps = rollouts.positions.cpu().numpy(), rollouts.steps.cpu().numpy(), waypoints.cpu().numpy()
    success, gxy = rollouts.success.cpu().numpy(), goals.cpu().numpy()
    for i, ax in enumerate(axes.flat):
        plots.draw_map(ax, grid_map)
        for j in pick:
            b = i * k + j
            color = plots.DELTA_CMAP(norm(deltas[j]))
            ax.plot(pos[b, : steps[b] + 1, 0], pos[b, : steps[b] + 1, 1], "-", color=color, lw=1.4, zorder=3)
            ax.plot(wps[b, :, 0], wps[b, :, 1], "o", color=color, ms=3.0, mec="white", mew=0.4, zorder=4)
            if not success[b]:
                ax.plot(*pos[b, steps[b], :2], marker="x", color=color, ms=7, mew=2, zorder=5, ls="none")
        b0 = i * k
        ax.plot(*pos[b0, 0], marker="o", color=plots.START_COLOR, ms=9, mec="black", zorder=5, ls="none")
        ax.plot(*gxy[b0, :2], marker="*", color=plots.GOAL_COLOR, ms=14, mec="black", zorder=5, ls="none")
        ax.set_title(f"query {i}", fontsize=9)
    sm = plt.cm.ScalarMappable(norm=norm, cmap=plots.DELTA_CMAP)
    fig.colorbar(sm, ax=axes.ravel().tolist(), shrink=0.85, pad=0.02).set_label("preference Δ")
    fig.suptitle(title or "executed (lines) vs planned waypoints (dots)", fontsize=11)
    return plots._save(fig, path)


def plot_realized_curves(path: Any, summaries: dict[str, dict[str, Any]], title: str = "") -> Any:
    """Realised CVaR and steps to goal vs Δ, one line per (method, tracker), 95 % CI bands of the mean."""
    from momo_rl.evaluation import plots

    plt = plots.plt
    fig, axes = plt.subplots(1, 3, figsize=(14.0, 3.8), layout="constrained")
    lowest = 1.0
    for i, (name, s) in enumerate(summaries.items()):
        d = np.asarray(s["deltas"])
        for ax, metric in zip(axes[:2], ("realized_cvar", "steps_to_goal_reached")):
            if metric not in s:
                continue
            rows = list(s[metric]["by_delta"].values())
            mean = np.array([r["mean"] for r in rows])
            lo, hi = np.array([r["mean_ci"] for r in rows]).T
            ax.plot(d, mean, "-o", ms=3, color=f"C{i}", label=name)
            ax.fill_between(d, lo, hi, color=f"C{i}", alpha=0.18, lw=0)
        rate = np.array([v["rate"] for v in s["success_by_delta"].values()])
        axes[2].plot(d, rate, "-o", ms=3, color=f"C{i}", label=name)
        lowest = min(lowest, float(rate.min()))
    # a fixed top and a bottom at least 0.2 below it: a 1 % dip should look like one
    axes[2].set_ylim(min(0.8, lowest - 0.05), 1.01)
    for ax, label in zip(axes, ("realised CVaR_α", "steps to goal (queries reached at every Δ)",
                                "success rate")):
        ax.set_xlabel("preference Δ")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=11)
    return plots._save(fig, path)


# -- the `evaluate --closed-loop` hook ---------------------------------------------------------------------


def add_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("closed loop (--closed-loop)")
    g.add_argument(
        "--tracker",
        action="append",
        default=[],
        metavar="[NAME=]PATH",
        help="SAC tracker checkpoint (train_tracker.py run dir or tracker.pt); repeatable. "
        "The PD controller is always evaluated too, as 'pd'",
    )
    # (flag, type, help); each flag's dest is the ClosedLoopConfig field it sets, its default the field's
    numeric = (
        ("--switch-radius", float, "metres: next waypoint inside this distance"),
        ("--waypoint-steps", int, "next waypoint after this many steps on one"),
        ("--goal-radius", float, "metres: success inside this distance of the goal"),
        ("--max-steps", int, "step budget per rollout"),
        ("--lookahead", float, "metres: feed the tracker a carrot at most this far towards its waypoint "
                               "(0: the waypoint)"),
        ("--refine-clearance", float, "metres: a leg closer than this to an obstacle is repaired"),
        ("--refine-radius", float, "metres: a repairing passage starts and ends this close to the leg's "
                                   "two ends"),
        ("--refine-max-radius", float, "metres: a leg with no passage is retried at twice the radius, up "
                                       "to this"),
        ("--refine-delta-tolerance", float, "passages whose trajectory Δ is at most this above the best "
                                            "match to the plan's Δ"),
    )
    for flag, kind, help_text in numeric:
        field_name = flag[2:].replace("-", "_")
        g.add_argument(flag, type=kind, default=getattr(ClosedLoopConfig, field_name), help=help_text)
    g.add_argument(
        "--no-refine",
        dest="refine",
        action="store_false",
        help="execute the plans as decoded: do not replace legs that cut through obstacles by "
        "demonstrated passages (momo_rl.planning.refine)",
    )


def evaluate(context: Any) -> dict[str, Any]:
    """Roll out every tracker through every method's plans (first training seed) on the Δ grid."""
    from momo_rl.checkpoint import CheckpointError
    from momo_rl.evaluation.cli import EvaluationError

    args = context.args
    alpha = float(context.dataset.meta.get("alpha", 0.9))
    # the CLI's flags are named after ClosedLoopConfig's fields (absent ones keep their defaults)
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(ClosedLoopConfig)
             if f.name != "alpha" and hasattr(args, f.name)}
    cfg = ClosedLoopConfig(**given, alpha=alpha)
    try:
        cfg.validate()
    except ValueError as e:
        raise EvaluationError(f"closed loop: {e}") from None
    env_cfg = GoalEnvConfig(map=context.grid_map.name)
    trackers: dict[str, TensorDictModuleBase] = {"pd": PDTracker()}
    sources = {"pd": "policies/pd.py PD controller, no noise"}
    for item in getattr(args, "tracker", []):
        name, path = item.split("=", 1) if "=" in item else ("sac" if "sac" not in trackers else item, item)
        sources[name] = path
        try:
            trackers[name] = make_tracker(path, env_cfg, device=context.device)
        except CheckpointError as e:
            raise EvaluationError(f"--tracker {path}: {e}") from None

    goal_index = torch.as_tensor(env_cfg.goal_index)
    queries = context.queries
    q, k = len(queries), len(context.deltas)
    starts = queries.start[:, goal_index].cpu().repeat_interleave(k, 0)  # query-major: q·K + k
    goals = queries.goal[:, goal_index].cpu().repeat_interleave(k, 0)
    report: dict[str, Any] = {
        "protocol": {
            **dataclasses.asdict(cfg),
            "map": context.grid_map.name,
            "queries": q,
            "deltas": list(context.deltas),
            "trackers": sources,
            "plans": "the open-loop plans of each method's first checkpoint",
            "costs": "δ of the state reached at each step, up to arrival (or max_steps)",
            "steps_to_goal": "max_steps for a failed rollout (censored); steps_to_goal_reached and the "
                             "headline spearman_delta_steps: the queries that reached the goal at every Δ",
            "refine": dataclasses.asdict(cfg.refine_config()) if cfg.refine else None,
        },
        "methods": {},
        "refine": {},
    }
    arrays: dict[str, np.ndarray] = {}
    demonstrations = Demonstrations.from_dataset(context.dataset) if cfg.refine else None
    preference = torch.as_tensor(context.deltas, dtype=torch.float32).repeat(q)
    for method, seeds in context.results.items():
        plans = torch.as_tensor(seeds[0].plans, dtype=torch.float32)  # [Q, K, n, obs_dim]
        plans = plans.reshape(q * k, plans.shape[2], plans.shape[3])
        report["methods"][method] = {}
        if demonstrations is not None:
            tic = time.perf_counter()
            refined = refine_plans(
                queries.start.cpu().float().repeat_interleave(k, 0),
                plans,
                queries.goal.cpu().float().repeat_interleave(k, 0),
                preference,
                demonstrations,
                context.grid_map,
                cfg.refine_config(),
            )
            report["refine"][method] = refine_summary(refined, q, context.deltas,
                                                                 time.perf_counter() - tic)
            plans = refined.waypoints
        waypoints = plans[..., goal_index]
        for tname, tracker in trackers.items():
            r = roll_out(tracker, env_cfg, starts, waypoints, goals, cfg, context.device, context.grid_map)
            summary = summarize_closed_loop(r, q, context.deltas, n_boot=args.bootstrap, seed=args.seed)
            summary["wall_s"] = round(r.wall_s, 2)
            report["methods"][method][tname] = summary
            for key, value in r.numpy().items():
                arrays[f"{method}/{tname}/{key}"] = value
            if getattr(args, "plot_queries", 4) > 0:
                plot_executed(context.out_dir / f"closed_loop_{method}_{tname}.png", context.grid_map, r,
                              waypoints, goals, q, context.deltas, queries=getattr(args, "plot_queries", 4),
                              title=f"{method} plans, {tname} tracker, on {context.grid_map.name}")
    np.savez_compressed(context.out_dir / "closed_loop.npz", **arrays)
    headline = ("spearman_delta_cvar", "min_success", "spearman_delta_steps", "spearman_delta_steps_censored")
    report["table"] = {m: {t: {key: s[key] for key in headline} for t, s in per.items()}
                       for m, per in report["methods"].items()}
    curves = {f"{m}/{t}": s for m, per in report["methods"].items() for t, s in per.items()}
    plot_realized_curves(context.out_dir / "closed_loop_curves.png", curves,
                         title=f"{context.grid_map.name}: closed loop, {q} queries")
    return report


# -- benchmark: `python -m momo_rl.evaluation.closed_loop [--tracker PATH]` -----------------------------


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


def _bench(argv: Sequence[str] | None = None) -> None:
    import json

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
    _bench()
