"""Goal-reaching task: K agents stepped in lockstep as one batched TorchRL env, goals a short leg away.

Two layers, so the same task code serves the Point agent, the Drone and an Ant later:

- a *batch simulator* steps K agents at once and reports their observations and safety signals
  (:class:`PointSimulator`: K point masses in one MuJoCo model, ``momo_rl.envs.point``; ``env.kind=drone``:
  K quadrotors under their geometric controller, ``policies.drone_collect.DroneSimulator``), with a goal
  sampler (:class:`GridGoalSampler`: a few grid moves on a Point map; ``policies.drone_goals``: a
  column-free leg of ``min_distance``..``max_distance`` m for the Drone);
- :class:`GoalReachingEnv` turns it into a TorchRL env with a goal per agent. The goal lives in the goal
  space, a configurable slice of the observation (``goal_index``, ``[0, 1]`` = the xy position), and is
  read from the input tensordict at every step, so a transform may move it (the closed-loop
  :class:`~momo_rl.evaluation.closed_loop.WaypointFollower` steers it through a plan).

Keys (batch ``[K]``): ``observation`` [K, obs_dim], ``goal`` / ``achieved_goal`` [K, goal_dim],
``reward`` [K, 1] = −1 until the agent is within ``success_radius`` of its goal, then 0 (the sparse
goal-reaching reward HER relabels), ``is_success`` (within the radius now), ``reached`` (within the
radius at some step since the goal was set), ``cost`` / ``obstacle_distance`` [K, 1] and ``contact``
[K, 1] bool, the same signals as the Gymnasium env's ``info``. Episodes never terminate on success
(relabelled goals would make a stored termination wrong); they truncate after ``max_steps``.
``reset(TensorDict({"start": xy}))`` places the agents exactly; without it starts are sampled.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from typing import Protocol

import mujoco
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from momo_rl.envs.base import MujocoState
from momo_rl.envs.costs import obstacle_distance, risk_cost, segment_clearance
from momo_rl.envs.maps import GridMap, load_map
from momo_rl.envs.point import AGENT_RADIUS, agent_contacts, point_model
from policies.grid_planner import build_graph
from policies.tracker_config import GoalEnvConfig

__all__ = [
    "BatchSimulator",
    "GoalEnvConfig",
    "GoalReachingEnv",
    "GoalSampler",
    "GridGoalSampler",
    "PointSimulator",
    "evaluate_goal_reaching",
    "make_goal_env",
]


class BatchSimulator(Protocol):
    """K agents stepped together; everything is numpy on the host."""

    num_agents: int
    obs_dim: int
    action_dim: int

    def reset(self, ids: np.ndarray, starts: np.ndarray) -> None: ...  # place agents ids [m] at [m, goal_dim]
    def step(self, actions: np.ndarray) -> None: ...  # [K, action_dim] in [-1, 1]
    def observation(self) -> np.ndarray: ...  # [K, obs_dim] float32
    def safety(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...  # cost, obstacle distance, contact [K]


class GoalSampler(Protocol):
    """Where episodes start and which goals they get (:class:`GridGoalSampler`, the Drone's sampler)."""

    def starts(self, n: int, rng: np.random.Generator) -> np.ndarray: ...  # [n, goal_dim]
    def goals(self, starts: np.ndarray, rng: np.random.Generator) -> np.ndarray: ...  # [n, goal_dim]
    def strata(self, starts: np.ndarray, goals: np.ndarray) -> dict[str, np.ndarray]: ...  # label -> [n] mask


class PointSimulator(MujocoState):
    """K point masses in one MuJoCo model (they hit the walls, not each other): one ``mj_step`` per step."""

    def __init__(self, grid_map: GridMap, num_agents: int) -> None:
        self.grid_map = grid_map
        self.num_agents = int(num_agents)
        self.model = point_model(grid_map, self.num_agents)
        self.data = mujoco.MjData(self.model)
        self.obs_dim, self.action_dim = 4, 2

    def reset(self, ids: np.ndarray, starts: np.ndarray) -> None:
        starts = np.asarray(starts, dtype=np.float64).reshape(len(ids), 2)
        if not np.all(self.grid_map.is_free(starts)):
            bad = starts[~self.grid_map.is_free(starts)][0]
            raise ValueError(f"start {bad.tolist()} is not in a free cell of map {self.grid_map.name!r}")
        qpos = self.data.qpos.reshape(-1, 2)
        qpos[ids] = starts
        self.data.qvel.reshape(-1, 2)[ids] = 0.0
        self.data.ctrl.reshape(-1, 2)[ids] = 0.0
        mujoco.mj_forward(self.model, self.data)

    def step(self, actions: np.ndarray) -> None:
        self.data.ctrl[:] = np.clip(actions, -1.0, 1.0).reshape(-1)
        mujoco.mj_step(self.model, self.data)

    def observation(self) -> np.ndarray:
        obs = np.concatenate([self.data.qpos.reshape(-1, 2), self.data.qvel.reshape(-1, 2)], 1)
        return obs.astype(np.float32)

    def safety(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        xy = self.data.qpos.reshape(-1, 2)
        contact = agent_contacts(self.model, self.data, self.num_agents)
        return risk_cost(xy, self.grid_map), obstacle_distance(xy, self.grid_map), contact

class GridGoalSampler:
    """Starts uniform over free space; goals ``min_cells``..``max_cells`` grid moves away, hence reachable.

    Moves are the grid planner's (8-connected, no corner cutting: ``policies.grid_planner.build_graph``).

    Positions are jittered inside their cell so the ball (radius 0.1) never overlaps a wall.
    ``hidden_fraction`` of the goals (when a start cell has any) are drawn among the candidates whose
    centre a wall hides from the start cell's centre (the straight segment passes closer than the agent's
    radius to an obstacle): the goals a tracker must go round a corner to reach.
    """

    def __init__(self, grid_map: GridMap, min_cells: int, max_cells: int,
                 hidden_fraction: float = 0.0) -> None:
        self.grid_map = grid_map
        graph = build_graph(grid_map)
        self.cells, self.cell_index = graph.cells, graph.index  # [F, 2], [H, W]
        self.hops = graph.distance  # [F, F] grid moves, inf between disconnected cells
        self.candidates = [np.flatnonzero((h >= min_cells) & (h <= max_cells)) for h in self.hops]
        if not any(len(c) for c in self.candidates):
            raise ValueError(f"map {grid_map.name!r} has no free cells {min_cells}..{max_cells} steps apart")
        self.half = max(grid_map.cell_size / 2 - AGENT_RADIUS, 0.0)
        self.hidden_fraction = float(hidden_fraction)
        self.hidden = self._hidden_candidates() if self.hidden_fraction > 0 else None
        self.min_cells, self.max_cells = int(min_cells), int(max_cells)

    def _hidden_candidates(self) -> list[np.ndarray]:
        centers = self.grid_map.cell_centers()[self.cells[:, 0], self.cells[:, 1]]  # [F, 2]
        src = np.concatenate([np.full(len(c), i) for i, c in enumerate(self.candidates)]).astype(np.int64)
        dst = np.concatenate(self.candidates).astype(np.int64)
        clear = segment_clearance(torch.as_tensor(centers[src]), torch.as_tensor(centers[dst]), self.grid_map)
        blocked = (clear < AGENT_RADIUS).numpy()
        return [dst[(src == i) & blocked] for i in range(len(self.candidates))]

    def _place(self, cell_ids: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        rc = self.cells[cell_ids]
        centers = self.grid_map.cell_centers()[rc[:, 0], rc[:, 1]]
        return centers + rng.uniform(-self.half, self.half, size=(len(cell_ids), 2))

    def _cell_ids(self, xy: np.ndarray) -> np.ndarray:
        """Free-cell index of each position [n, 2] -> [n] (−1 on an obstacle cell)."""
        rc = np.clip(self.grid_map.xy_to_cell(xy), 0, np.array(self.grid_map.shape) - 1)
        return self.cell_index[rc[:, 0], rc[:, 1]]

    def moves(self, starts: np.ndarray, goals: np.ndarray) -> np.ndarray:
        """Grid moves from each start's cell to its goal's cell ([n, 2], [n, 2] -> [n]; inf: unreachable)."""
        src, dst = self._cell_ids(starts), self._cell_ids(goals)
        out = np.full(len(starts), np.inf)
        ok = (src >= 0) & (dst >= 0)
        out[ok] = self.hops[src[ok], dst[ok]]
        return out

    def strata(self, starts: np.ndarray, goals: np.ndarray) -> dict[str, np.ndarray]:
        """Goals by grid moves from the start (``<m>_moves``, m = min_cells..max_cells)."""
        moves = self.moves(starts, goals)
        return {f"{m}_moves": moves == m for m in range(self.min_cells, self.max_cells + 1)}

    def starts(self, n: int, rng: np.random.Generator) -> np.ndarray:
        ok = np.flatnonzero([len(c) > 0 for c in self.candidates])
        return self._place(ok[rng.integers(len(ok), size=n)], rng)

    def goals(self, starts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One goal per start ([n, 2] -> [n, 2]); a start in a cell with no candidate keeps its own cell."""
        ids = self._cell_ids(starts)
        goal_ids = ids.copy()
        # uniform draws take the same random numbers as without hidden goals (seeded runs stay the same)
        hide = rng.random(len(ids)) < self.hidden_fraction if self.hidden is not None else None
        for k, i in enumerate(ids):
            if i >= 0 and len(self.candidates[i]):
                pool = self.candidates[i]
                if hide is not None and hide[k] and len(self.hidden[i]):
                    pool = self.hidden[i]
                goal_ids[k] = pool[rng.integers(len(pool))]
        goal_ids[goal_ids < 0] = 0
        return self._place(goal_ids, rng)


class GoalReachingEnv(EnvBase):
    """A batch simulator as a TorchRL env of batch size ``[K]`` with one goal per agent (module docstring)."""

    def __init__(
        self,
        simulator: BatchSimulator,
        goal_index: Sequence[int],
        success_radius: float,
        max_steps: int | None = None,
        sampler: GoalSampler | None = None,
        chain_goals: bool = False,
        seed: int = 0,
        device: str | torch.device = "cpu",
    ) -> None:
        k = simulator.num_agents
        super().__init__(device=device, batch_size=torch.Size([k]))
        self.simulator = simulator
        self.goal_index = torch.as_tensor(list(goal_index), dtype=torch.long)
        if self.goal_index.max() >= simulator.obs_dim or self.goal_index.min() < 0:
            raise ValueError(f"goal_index {list(goal_index)} out of range for obs_dim {simulator.obs_dim}")
        self.goal_dim = len(goal_index)
        self.obs_dim, self.action_dim = simulator.obs_dim, simulator.action_dim
        self.success_radius = float(success_radius)
        self.max_steps = max_steps
        self.sampler = sampler
        self.chain_goals = chain_goals
        self.rng = np.random.default_rng(seed)
        scalar = (k, 1)
        self.observation_spec = Composite(
            observation=Unbounded((k, self.obs_dim), device=self.device),
            goal=Unbounded((k, self.goal_dim), device=self.device),
            achieved_goal=Unbounded((k, self.goal_dim), device=self.device),
            is_success=Categorical(2, scalar, dtype=torch.bool, device=self.device),
            reached=Categorical(2, scalar, dtype=torch.bool, device=self.device),
            cost=Unbounded(scalar, device=self.device),
            obstacle_distance=Unbounded(scalar, device=self.device),
            contact=Categorical(2, scalar, dtype=torch.bool, device=self.device),
            shape=(k,),
            device=self.device,
        )
        # "start" (where the episode began) is state, so TransformedEnv passes it on to _reset.
        self.state_spec = Composite(start=Unbounded((k, self.goal_dim), device=self.device), shape=(k,))
        self.action_spec = Bounded(-1.0, 1.0, (k, self.action_dim), device=self.device)
        self.reward_spec = Unbounded(scalar, device=self.device)
        self.done_spec = Composite(
            done=Categorical(2, scalar, dtype=torch.bool, device=self.device),
            terminated=Categorical(2, scalar, dtype=torch.bool, device=self.device),
            truncated=Categorical(2, scalar, dtype=torch.bool, device=self.device),
            shape=(k,),
            device=self.device,
        )
        self._goal = torch.zeros(k, self.goal_dim, device=self.device)
        self._start = torch.zeros(k, self.goal_dim, device=self.device)
        self._reached = torch.zeros(k, 1, dtype=torch.bool, device=self.device)
        self._steps = torch.zeros(k, dtype=torch.long, device=self.device)

    def achieved(self, observation: torch.Tensor) -> torch.Tensor:
        return observation[..., self.goal_index.to(observation.device)]

    def _tensor(self, x: np.ndarray, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x), dtype=dtype).to(self.device)

    def _observe(self) -> TensorDict:
        obs = self._tensor(self.simulator.observation())
        cost, dist, contact = self.simulator.safety()
        achieved = self.achieved(obs)
        k = self.batch_size[0]
        return TensorDict(
            {
                "observation": obs,
                "achieved_goal": achieved,
                "cost": self._tensor(cost).view(k, 1),
                "obstacle_distance": self._tensor(dist).view(k, 1),
                "contact": self._tensor(contact, torch.bool).view(k, 1),
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        k = self.batch_size[0]
        mask = torch.ones(k, dtype=torch.bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(k).cpu()
        ids = mask.nonzero().squeeze(-1).numpy()
        start = tensordict.get("start", None) if tensordict is not None else None
        if start is not None:
            if start.shape != (k, self.goal_dim) or not torch.isfinite(start).all():
                raise ValueError(f"'start' must be finite [{k}, {self.goal_dim}], got {tuple(start.shape)}")
            starts = start.detach().cpu().numpy()[ids]
        elif self.sampler is not None:
            starts = self.sampler.starts(len(ids), self.rng)
        else:
            raise ValueError("reset needs a 'start' entry [K, goal_dim]: this env has no goal sampler")
        self.simulator.reset(ids, starts)
        out = self._observe()
        mask_dev = mask.to(self.device)
        if self.sampler is not None:
            self._goal[mask_dev] = self._tensor(self.sampler.goals(starts, self.rng))
        else:  # goals come from outside (a transform); until then the goal is where the agent stands
            self._goal[mask_dev] = out["achieved_goal"][mask_dev]
        self._start[mask_dev] = self._tensor(starts)
        self._reached[mask_dev] = False
        self._steps[mask_dev] = 0
        out["start"] = self._start.clone()
        out["goal"] = self._goal.clone()
        out["is_success"] = torch.zeros(k, 1, dtype=torch.bool, device=self.device)
        out["reached"] = self._reached.clone()
        out.update(self.done_spec.zero())
        return out

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        self._goal = tensordict.get("goal", self._goal).to(self.device).clone()
        self.simulator.step(action.detach().cpu().numpy())
        out = self._observe()
        k = self.batch_size[0]
        self._steps += 1
        success = (out["achieved_goal"] - self._goal).norm(dim=-1, keepdim=True) <= self.success_radius
        self._reached |= success
        out["is_success"] = success
        out["reached"] = self._reached.clone()
        out["reward"] = success.float() - 1.0
        out["goal"] = self._goal.clone()
        out["start"] = self._start.clone()
        if self.chain_goals and self.sampler is not None and success.any():
            hit = success.squeeze(-1)
            here = out["achieved_goal"][hit].cpu().numpy()
            self._goal[hit] = self._tensor(self.sampler.goals(here, self.rng))
            self._reached[hit] = False
            out["goal"] = self._goal.clone()
        truncated = torch.zeros(k, 1, dtype=torch.bool, device=self.device)
        if self.max_steps is not None:
            truncated = (self._steps >= self.max_steps).view(k, 1)
        out["truncated"] = truncated
        out["terminated"] = torch.zeros_like(truncated)
        out["done"] = truncated.clone()
        return out

    def _set_seed(self, seed: int | None) -> None:
        self.rng = np.random.default_rng(seed)

    def snapshot(self) -> dict:
        """Everything the next steps depend on: simulator state, goals, counters and the goal RNG (plain
        tensors and ints, so a checkpoint can hold it); :meth:`restore` puts it back."""
        get_state = getattr(self.simulator, "get_state", None)
        if get_state is None:
            raise TypeError(f"{type(self.simulator).__name__} cannot save its state (no get_state())")
        return {"simulator": torch.from_numpy(get_state()), "goal": self._goal.cpu().clone(),
                "start": self._start.cpu().clone(), "reached": self._reached.cpu().clone(),
                "steps": self._steps.cpu().clone(), "rng": self.rng.bit_generator.state}

    def restore(self, snapshot: dict) -> None:
        self.simulator.set_state(snapshot["simulator"].cpu().numpy())
        for name in ("goal", "start", "reached", "steps"):
            saved = snapshot[name]
            current = getattr(self, f"_{name}")
            if saved.shape != current.shape:
                raise ValueError(f"env snapshot {name}: {list(saved.shape)}, env: {list(current.shape)}")
            current.copy_(saved.to(current.device))
        rng = np.random.default_rng()
        rng.bit_generator.state = snapshot["rng"]
        self.rng = rng


def make_goal_env(
    cfg: GoalEnvConfig,
    num_envs: int,
    *,
    sample_goals: bool = True,
    seed: int = 0,
    device: str | torch.device = "cpu",
    grid_map: GridMap | None = None,
) -> GoalReachingEnv:
    """The configured task with ``num_envs`` agents; ``sample_goals=False``: starts and goals from outside.

    ``grid_map`` replaces loading ``cfg.map`` (a map already in memory, e.g. the evaluated dataset's).
    """
    cfg.validate()
    simulator, sampler = _simulator_and_sampler(cfg, num_envs, grid_map)
    return GoalReachingEnv(
        simulator,
        goal_index=cfg.goal_index,
        success_radius=cfg.success_radius,
        max_steps=cfg.max_steps if sample_goals else None,
        sampler=sampler if sample_goals else None,
        chain_goals=cfg.chain_goals and sample_goals,
        seed=seed,
        device=device,
    )


def _simulator_and_sampler(cfg: GoalEnvConfig, num_envs: int, grid_map: GridMap | None
                           ) -> tuple[BatchSimulator, GoalSampler]:
    if cfg.kind == "drone":  # imported here: the Point task never loads the quadrotor
        from policies.drone_collect import DroneSimulator
        from policies.drone_goals import DroneGoalSampler

        return DroneSimulator(num_envs), DroneGoalSampler(cfg.min_distance, cfg.max_distance)
    grid_map = grid_map if grid_map is not None else load_map(cfg.map)
    sampler = GridGoalSampler(grid_map, cfg.min_cells, cfg.max_cells, cfg.hidden_goal_fraction)
    return PointSimulator(grid_map, num_envs), sampler


def evaluate_goal_reaching(
    policy: Callable[[TensorDictBase], TensorDictBase],
    cfg: GoalEnvConfig,
    episodes: int,
    *,
    seed: int = 0,
    device: str | torch.device = "cpu",
) -> dict[str, float]:
    """Success rate of a tracker on ``episodes`` random goals (the same goals for the same ``seed``).

    All episodes run at once for ``cfg.max_steps`` steps, goals fixed (no chaining) and uniform over
    ``min_cells``..``max_cells`` (``hidden_goal_fraction`` is a training device, not scored). ``success``: the
    agent came within ``cfg.success_radius`` of its goal; ``steps``: mean first step it did so (failures
    count ``max_steps``); ``final_distance``: mean distance to the goal at the end; ``success_<label>``:
    the success rate on the ``goals_<label>`` goals of one of the sampler's strata. Point: ``<m>_moves``,
    m grid moves away (a plan's legs are 1–2 moves; 4–5 are detours round walls that only random goals
    ask for; goals are uniform over the candidate cells, so farther distances, having more cells, get
    more of them). Drone: three bins of the goal's distance, e.g. ``0.2-0.5m``.
    """
    fixed = dataclasses.replace(cfg, chain_goals=False, hidden_goal_fraction=0.0)  # uniform goals
    env = make_goal_env(fixed, episodes, seed=seed, device=device)
    with torch.no_grad():
        rollout = env.rollout(cfg.max_steps, policy, break_when_any_done=False)
    reached = rollout.get(("next", "reached")).squeeze(-1)  # [episodes, T]
    never = torch.full(reached.shape[:1], float(cfg.max_steps), device=reached.device)
    first = torch.where(reached.any(1), reached.float().argmax(1) + 1.0, never)
    last = rollout[:, -1]
    final_distance = (last.get(("next", "achieved_goal")) - last.get("goal")).norm(dim=-1)
    success = reached[:, -1].float()
    result = {
        "success": success.mean().item(),
        "steps": first.float().mean().item(),
        "final_distance": final_distance.mean().item(),
    }
    starts = rollout[:, 0].get("achieved_goal").cpu().numpy()  # the reset positions
    strata = env.sampler.strata(starts, last.get("goal").cpu().numpy())
    for label, mask in strata.items():
        chosen = torch.as_tensor(mask, device=success.device)
        if bool(chosen.any()):
            result[f"success_{label}"] = success[chosen].mean().item()
            result[f"goals_{label}"] = float(chosen.sum().item())
    return result
