"""Closed-loop rollouts: a tracker follows each plan's waypoints to the goal in the real environment.

The plan is held by a TorchRL transform, :class:`WaypointFollower`, on top of the batched goal env
(``policies/goal_env.py``, all rollouts stepped at once in one MuJoCo model). It writes the tracker's
``goal`` at every step: the current waypoint, advanced once the agent is within ``switch_radius`` of it
(past every following waypoint already that close, in the same step) or has spent ``waypoint_steps``
steps on it; after the last waypoint the query's goal, and the rollout terminates once the agent is
within ``goal_radius`` of it. Trackers are ``TensorDictModule``s reading ``observation`` and ``goal`` and
writing ``action``: the SAC tracker (``policies.sac.load_tracker``) or the PD controller
(:class:`PDTracker`, ``policies/pd.py``).

Per rollout (:func:`roll_out`): the realised trajectory, per-step costs δ of the states reached (the
quantity the dataset labels are made of), realised CVaR_α with the dataset's α
(``momo_rl.data.cvar.cvar``), total cost, success, steps to goal (``max_steps`` when it failed: a
censored value, read it together with success) and steps in contact with an obstacle.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Unbounded
from torchrl.envs import Transform, TransformedEnv
from torchrl.envs.utils import step_mdp

from momo_rl.data.cvar import cvar

if TYPE_CHECKING:  # the simulator and controllers live in policies/, imported when a rollout runs
    from policies.goal_env import GoalEnvConfig
    from policies.pd import PDConfig

__all__ = ["PDTracker", "RolloutConfig", "Rollouts", "WaypointFollower", "carrot", "make_tracker", "roll_out"]


def carrot(pos: torch.Tensor, target: torch.Tensor, lookahead: float) -> torch.Tensor:
    """The goal a tracker is fed: the point at most ``lookahead`` from ``pos`` towards ``target`` (the target
    itself when ``lookahead`` <= 0); keeps a far waypoint inside a learned tracker's training range."""
    if lookahead <= 0:
        return target
    step = target - pos
    return pos + step * (lookahead / step.norm(dim=-1, keepdim=True).clamp_min(1e-9)).clamp(max=1.0)


@dataclass
class RolloutConfig:
    switch_radius: float = 0.25  # metres: move on to the next waypoint inside this distance
    waypoint_steps: int = 100  # ... or after this many steps on one waypoint
    goal_radius: float = 0.25  # metres: the rollout succeeds inside this distance of the goal
    max_steps: int = 1000  # step budget of a rollout
    alpha: float = 0.9  # CVaR level (use the dataset's)
    # metres: > 0 feeds the tracker a point at most this far towards its waypoint (0: the waypoint itself);
    # keeps far waypoints of a poor plan inside the SAC tracker's training range (goals <= ~2.5 m away)
    lookahead: float = 1.0

    def validate(self) -> None:
        if not (self.switch_radius > 0 and self.goal_radius > 0):
            raise ValueError(f"radii must be > 0: switch {self.switch_radius}, goal {self.goal_radius}")
        if self.waypoint_steps < 1 or self.max_steps < 1:
            raise ValueError(f"step budgets must be >= 1: {self.waypoint_steps}, {self.max_steps}")
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha must lie in (0, 1), got {self.alpha}")
        if self.lookahead < 0:
            raise ValueError(f"lookahead must be >= 0 (0: off), got {self.lookahead}")


@dataclass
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
        return carrot(pos, self._current(), self.lookahead)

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
        from policies.pd import PDConfig

        self.config = config or PDConfig(noise=0.0)
        self.position_index, self.velocity_index = list(position_index), list(velocity_index)
        self.in_keys, self.out_keys = ["observation", "goal"], ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("observation")
        o, g = obs.detach().cpu().numpy(), tensordict.get("goal").detach().cpu().numpy()
        pos, vel = o[..., self.position_index], o[..., self.velocity_index]
        from policies.pd import pd_action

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

    @classmethod
    def from_traces(cls, positions: Any, costs: Any, contact: Any, waypoint_index: Any, steps: Any,
                    success: Any, alpha: float, wall_s: float) -> Rollouts:
        """Rollouts from traces (tensors or arrays) cut to the T steps used: ``costs`` [B, T], ``positions``
        [B, T + 1, g]; the totals and the CVaR count only each rollout's first ``steps`` steps."""
        cost_t, contact_t, steps_t = torch.as_tensor(costs), torch.as_tensor(contact), torch.as_tensor(steps)
        used = cost_t.shape[1]
        valid = torch.arange(used, device=cost_t.device) < steps_t[:, None]
        return cls(
            positions=torch.as_tensor(positions, dtype=torch.float32),
            costs=cost_t.float(),
            contact=contact_t,
            waypoint_index=torch.as_tensor(waypoint_index),
            steps=steps_t,
            success=torch.as_tensor(success),
            cvar=cvar(cost_t, alpha, lengths=steps_t.clamp(max=used)).float(),
            total_cost=(cost_t * valid).sum(1).float(),
            contact_steps=(contact_t & valid).sum(1),
            wall_s=wall_s,
        )


def roll_out(
    tracker: TensorDictModuleBase,
    env_cfg: GoalEnvConfig,
    starts: torch.Tensor,
    waypoints: torch.Tensor,
    goals: torch.Tensor,
    cfg: RolloutConfig | None = None,
    device: str | torch.device = "cpu",
    grid_map: Any | None = None,
) -> Rollouts:
    """B rollouts at once: ``starts`` [B, g], ``waypoints`` [B, n, g], ``goals`` [B, g] (g: goal dims).

    ``grid_map`` (a loaded map) replaces ``env_cfg.map``.
    """
    cfg = cfg or RolloutConfig()
    cfg.validate()
    device = torch.device(device)
    starts, waypoints, goals = (t.to(device, torch.float32) for t in (starts, waypoints, goals))
    b = starts.shape[0]
    if b == 0:
        raise ValueError("no rollouts: starts is empty")
    from policies.goal_env import make_goal_env

    base = make_goal_env(env_cfg, b, sample_goals=False, device=device, grid_map=grid_map)
    follower = WaypointFollower(waypoints, goals, cfg.switch_radius, cfg.waypoint_steps, cfg.goal_radius,
                                cfg.lookahead)
    env = TransformedEnv(base, follower)
    tic = time.perf_counter()
    trace = _run_episode(env, tracker, starts, cfg.max_steps, base.goal_dim)
    return Rollouts.from_traces(**trace, alpha=cfg.alpha, wall_s=time.perf_counter() - tic)


def _run_episode(env: TransformedEnv, tracker: TensorDictModuleBase, starts: torch.Tensor, t_max: int,
                 goal_dim: int) -> dict[str, torch.Tensor]:
    """Step the B rollouts until all have arrived or t_max steps pass; traces cut to the steps used."""
    b, device = starts.shape[0], starts.device
    positions = torch.zeros(b, t_max + 1, goal_dim, device=device)
    costs = torch.zeros(b, t_max, device=device)
    contact = torch.zeros(b, t_max, dtype=torch.bool, device=device)
    index = torch.zeros(b, t_max, dtype=torch.long, device=device)
    finished = torch.zeros(b, dtype=torch.bool, device=device)
    steps = torch.full((b,), t_max, dtype=torch.long, device=device)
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
    n = t + 1
    return {"positions": positions[:, : n + 1], "costs": costs[:, :n], "contact": contact[:, :n],
            "waypoint_index": index[:, :n], "steps": steps, "success": finished}


