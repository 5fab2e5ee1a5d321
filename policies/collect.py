"""Batched data collection: K Point agents in one MuJoCo model follow risk-weighted grid plans.

Each trajectory draws a start and a goal (random positions in two free cells at least
``min_cell_distance`` BFS hops apart, optionally only cells of low cost: ``task_max_risk``) and a risk
level (balanced: trajectory i gets level i mod L),
plans a cell path with :class:`~policies.grid_planner.GridPlanner` under that level's w_Δ, and tracks it
with the stochastic PD controller. It ends on reaching the goal (within ``goal_radius``) or at
``max_steps`` (such truncated trajectories are dropped unless ``keep_truncated``). An agent that finishes
is restarted at once on a new trajectory, so every physics step advances K trajectories.

Output (the DESIGN layout): a flat TensorDict [N] with ``observation``, ``action``,
``("next", "observation")``, ``("next", "cost")`` [N, 1], ``("next", "done")`` [N, 1] and ``episode`` [N]
(0..E−1, trajectories contiguous and in time order), and ``risk_level`` [E] (index into the weights).
The result is a deterministic function of (map, config, seed); the number of worker processes does not
change it (each chunk of ``chunk_trajectories`` has its own seed).
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable
from dataclasses import dataclass, field

import mujoco
import numpy as np
import torch
from tensordict import TensorDict

from momo_rl.envs.costs import risk_cost
from momo_rl.envs.maps import GridMap, load_map
from momo_rl.envs.point import AGENT_RADIUS, point_model
from policies.grid_planner import GridPlanner
from policies.pd import PDConfig, WaypointFollower


@dataclass
class CollectConfig:
    risk_weights: list[float] = field(default_factory=lambda: [0.0, 2.0, 6.0])
    n_trajectories: int = 1000
    n_agents: int = 256  # agents simulated together in one MuJoCo model
    max_steps: int = 1000
    goal_radius: float = 0.25  # metres
    min_cell_distance: int = 4  # BFS hops between start and goal cells
    # Starts and goals lie in cells whose centre costs at most this (1.0: anywhere). Starting beside a
    # wall would put the same high-cost steps in every risk level's CVaR tail, hiding the route's risk.
    task_max_risk: float = 1.0
    keep_truncated: bool = False
    chunk_trajectories: int = 4096  # trajectories per independently seeded chunk (the unit of parallelism)
    gamma: float = 0.99  # Q-iteration discount
    pd: PDConfig = field(default_factory=PDConfig)

    def validate(self) -> None:
        if not self.risk_weights:
            raise ValueError("risk_weights must list at least one weight")
        if any(not np.isfinite(w) or w < 0 for w in self.risk_weights):
            raise ValueError(f"risk weights must be finite and >= 0, got {self.risk_weights}")
        if min(self.n_trajectories, self.n_agents, self.max_steps, self.chunk_trajectories) < 1:
            raise ValueError("n_trajectories, n_agents, max_steps and chunk_trajectories must be >= 1")
        if self.goal_radius <= 0 or self.min_cell_distance < 1:
            raise ValueError("goal_radius must be > 0 and min_cell_distance >= 1")
        if not 0 <= self.task_max_risk <= 1:
            raise ValueError(f"task_max_risk must be in [0, 1], got {self.task_max_risk}")
        self.pd.validate()


@dataclass
class CollectStats:
    steps: int = 0  # physics steps of the batch
    transitions: int = 0  # kept transitions
    trajectories: int = 0  # kept trajectories
    truncated: int = 0  # trajectories that hit max_steps


def _draw_tasks(planner: GridPlanner, n: int, min_hops: int, max_risk: float, rng: np.random.Generator):
    """Start and goal positions [n, 2]: uniform in free cells with δ(centre) ≤ ``max_risk``, jittered
    inside the cell, ≥ ``min_hops`` BFS hops apart."""
    g = planner.graph
    allowed = np.flatnonzero(g.risk <= max_risk)
    d = g.distance[np.ix_(allowed, allowed)]
    if not np.any(np.isfinite(d) & (d >= min_hops)):
        raise ValueError(
            f"map {planner.grid_map.name!r}: no two free cells with cost <= {max_risk} are "
            f"{min_hops} or more hops apart; lower min_cell_distance or raise task_max_risk"
        )
    cell_size = planner.grid_map.cell_size
    half = max(cell_size / 2 - AGENT_RADIUS, 0.0)
    centers = planner.grid_map.cell_centers()
    s_idx = np.empty(n, dtype=np.int64)
    g_idx = np.empty(n, dtype=np.int64)
    todo = np.arange(n)
    while len(todo):
        s = allowed[rng.integers(len(allowed), size=len(todo))]
        t = allowed[rng.integers(len(allowed), size=len(todo))]
        hops = g.distance[s, t]
        ok = np.isfinite(hops) & (hops >= min_hops)
        s_idx[todo[ok]], g_idx[todo[ok]] = s[ok], t[ok]
        todo = todo[~ok]
    s_rc, g_rc = g.cells[s_idx], g.cells[g_idx]
    starts = centers[s_rc[:, 0], s_rc[:, 1]] + rng.uniform(-half, half, size=(n, 2))
    goals = centers[g_rc[:, 0], g_rc[:, 1]] + rng.uniform(-half, half, size=(n, 2))
    return starts, goals, s_rc, g_rc


_Chunk = tuple[dict[str, np.ndarray], np.ndarray, CollectStats]  # a chunk's arrays, risk levels and stats


class _ChunkRun:
    """K agents in one MuJoCo model collecting one chunk's trajectories: every agent that finishes (goal
    reached or step budget spent) starts the chunk's next episode until ``n_episodes`` have run."""

    def __init__(self, planner: GridPlanner, cfg: CollectConfig, first_episode: int, n_episodes: int,
                 rng: np.random.Generator) -> None:
        self.planner, self.cfg, self.n_episodes, self.rng = planner, cfg, n_episodes, rng
        grid_map = planner.grid_map
        k = self.k = min(cfg.n_agents, n_episodes)
        self.model = point_model(grid_map, k)
        self.data = mujoco.MjData(self.model)
        self.follower = WaypointFollower(k, grid_map.cell_size, cfg.pd, rng=rng)
        self.centers = grid_map.cell_centers()
        self.episode_of_agent = -np.ones(k, dtype=np.int64)
        self.step_of_agent = np.zeros(k, dtype=np.int64)
        self.goal_of_agent = np.zeros((k, 2))
        self.next_episode = 0  # local counter
        self.levels = (first_episode + np.arange(n_episodes)) % len(cfg.risk_weights)
        self.records: dict[str, list[np.ndarray]] = {
            "observation": [], "action": [], "next_observation": [], "done": [], "episode": []}
        self.stats = CollectStats()
        self.truncated_eps: list[int] = []

    def start(self, agents: np.ndarray) -> None:
        """Give ``agents`` the next episodes: a task, its cell path at the episode's level, a reset."""
        agents = agents[: max(0, self.n_episodes - self.next_episode)]
        if len(agents) == 0:
            return
        eps = self.next_episode + np.arange(len(agents))
        self.next_episode += len(agents)
        cfg, centers = self.cfg, self.centers
        s, g, s_rc, g_rc = _draw_tasks(self.planner, len(agents), cfg.min_cell_distance, cfg.task_max_risk,
                                       self.rng)
        paths = self.planner.paths(s_rc, g_rc, self.levels[eps], self.rng)
        # Waypoints: the path's cells after the start cell, the last one replaced by the exact goal.
        wps = [np.concatenate([centers[p[1:-1, 0], p[1:-1, 1]], g[i : i + 1]]) for i, p in enumerate(paths)]
        self.follower.assign(agents, wps)
        self.data.qpos.reshape(self.k, 2)[agents] = s
        self.data.qvel.reshape(self.k, 2)[agents] = 0.0
        self.episode_of_agent[agents] = eps
        self.step_of_agent[agents] = 0
        self.goal_of_agent[agents] = g

    def step(self) -> np.ndarray:
        """One physics step of every agent, recorded for the active ones; the agents that finished."""
        k, data = self.k, self.data
        active = self.episode_of_agent >= 0
        pos = data.qpos.reshape(k, 2).copy()
        vel = data.qvel.reshape(k, 2).copy()
        action = self.follower(pos, vel)
        action[~active] = 0.0
        data.ctrl[:] = action.reshape(-1)
        mujoco.mj_step(self.model, data)
        self.stats.steps += 1
        npos = data.qpos.reshape(k, 2).copy()
        nvel = data.qvel.reshape(k, 2).copy()
        self.step_of_agent += active
        reached = np.linalg.norm(npos - self.goal_of_agent, axis=-1) <= self.cfg.goal_radius
        done = active & (reached | (self.step_of_agent >= self.cfg.max_steps))
        idx = np.flatnonzero(active)
        rec = self.records
        rec["observation"].append(np.concatenate([pos, vel], axis=1)[idx].astype(np.float32))
        rec["action"].append(action[idx].astype(np.float32))
        rec["next_observation"].append(np.concatenate([npos, nvel], axis=1)[idx].astype(np.float32))
        rec["episode"].append(self.episode_of_agent[idx].copy())
        rec["done"].append(done[idx])
        finished = np.flatnonzero(done)
        self.truncated_eps.extend(self.episode_of_agent[finished[~reached[finished]]].tolist())
        return finished

    def run(self, progress: Callable[[int], None] | None) -> None:
        self.start(np.arange(self.k))
        mujoco.mj_forward(self.model, self.data)
        while np.any(self.episode_of_agent >= 0):
            finished = self.step()
            if len(finished):
                self.episode_of_agent[finished] = -1
                self.start(finished)
                if progress is not None:
                    progress(len(finished))

    def result(self) -> _Chunk:
        """Transitions by trajectory (steps in time order, episodes renumbered 0..), their levels, stats."""
        episode = np.concatenate(self.records["episode"])
        order = np.argsort(episode, kind="stable")  # contiguous trajectories, steps in time order
        out = {key: (episode if key == "episode" else np.concatenate(parts))[order]
               for key, parts in self.records.items()}
        self.stats.truncated = len(self.truncated_eps)
        if self.truncated_eps and not self.cfg.keep_truncated:
            keep = ~np.isin(out["episode"], np.asarray(self.truncated_eps))
            out = {k: v[keep] for k, v in out.items()}
        kept_eps, out["episode"] = np.unique(out["episode"], return_inverse=True)
        return out, self.levels[kept_eps], self.stats


def _collect_chunk(
    planner: GridPlanner,
    cfg: CollectConfig,
    first_episode: int,
    n_episodes: int,
    seed: int,
    progress: Callable[[int], None] | None = None,
) -> _Chunk:
    """Trajectories ``first_episode .. first_episode + n_episodes - 1`` of the run, from their own seed."""
    chunk = _ChunkRun(planner, cfg, first_episode, n_episodes, np.random.default_rng(seed))
    chunk.run(progress)
    return chunk.result()


_PLANNER: GridPlanner | None = None  # shared with forked workers (copy-on-write), built once per run


def _chunk_entry(job: tuple[CollectConfig, int, int, int]):
    assert _PLANNER is not None
    return _collect_chunk(_PLANNER, *job)


def _run_chunks(planner: GridPlanner, jobs: list[tuple[CollectConfig, int, int, int]], workers: int,
                progress: Callable[[int], None] | None) -> list[_Chunk]:
    """Every chunk's result, in order; more than one worker forks processes that share the planner."""
    global _PLANNER
    if workers == 1 or len(jobs) == 1:
        return [_collect_chunk(planner, *job, progress=progress) for job in jobs]
    _PLANNER = planner
    try:
        with mp.get_context("fork").Pool(min(workers, len(jobs))) as pool:
            results = []
            for (_, _, n_eps, _), result in zip(jobs, pool.imap(_chunk_entry, jobs)):
                results.append(result)
                if progress is not None:
                    progress(n_eps)
            return results
    finally:
        _PLANNER = None


def _assemble(results: list[_Chunk], grid_map: GridMap,
              device: str | torch.device) -> tuple[TensorDict, torch.Tensor, CollectStats]:
    """The chunks joined into one transitions TensorDict (episodes renumbered, costs from the map)."""
    parts, level_parts, stats = [], [], CollectStats()
    offset = 0
    for out, lv, st in results:
        out["episode"] = out["episode"] + offset
        offset += len(lv)
        parts.append(out)
        level_parts.append(lv)
        stats.steps += st.steps
        stats.truncated += st.truncated
    merged = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    next_xy = merged["next_observation"][:, :2].astype(np.float64)
    cost = np.asarray(risk_cost(next_xy, grid_map), dtype=np.float32)
    n = len(merged["episode"])
    td = TensorDict(
        {
            "observation": torch.from_numpy(merged["observation"]),
            "action": torch.from_numpy(merged["action"]),
            "episode": torch.from_numpy(merged["episode"].astype(np.int64)),
            "next": {
                "observation": torch.from_numpy(merged["next_observation"]),
                "cost": torch.from_numpy(cost).unsqueeze(-1),
                "done": torch.from_numpy(merged["done"]).unsqueeze(-1),
            },
        },
        batch_size=[n],
        device=device,
    )
    risk_level = torch.as_tensor(np.concatenate(level_parts), dtype=torch.int64, device=device)
    stats.transitions = n
    stats.trajectories = len(risk_level)
    return td, risk_level, stats


def collect(
    grid_map: GridMap | str,
    config: CollectConfig,
    seed: int = 0,
    workers: int = 1,
    device: str | torch.device = "cpu",
    progress: Callable[[int], None] | None = None,
    planner: GridPlanner | None = None,
) -> tuple[TensorDict, torch.Tensor, CollectStats]:
    """Collect ``config.n_trajectories`` trajectories; returns (transitions [N], risk_level [E], stats).

    The run is cut into chunks of ``config.chunk_trajectories`` trajectories, chunk i seeded with
    ``SeedSequence([seed, i])``: the data depend on (map, config, seed) only, not on ``workers`` (> 1 runs
    the chunks in forked processes). ``progress(n)`` is told each time n more trajectories are finished.
    A prebuilt ``planner`` (same map and risk weights) skips the Q-iteration.
    """
    config.validate()
    grid_map = load_map(grid_map) if isinstance(grid_map, str) else grid_map
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if planner is None:
        planner = GridPlanner(grid_map, config.risk_weights, gamma=config.gamma)
    elif planner.risk_weights != [float(w) for w in config.risk_weights] or planner.grid_map is not grid_map:
        raise ValueError("the given planner was built for another map or other risk weights")
    bounds = list(range(0, config.n_trajectories, config.chunk_trajectories)) + [config.n_trajectories]
    jobs = [
        (config, lo, hi - lo, int(np.random.SeedSequence([seed, i]).generate_state(1)[0]))
        for i, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:]))
    ]
    results = _run_chunks(planner, jobs, workers, progress)
    return _assemble(results, grid_map, device)
