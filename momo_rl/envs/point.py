"""The 2-D Point agent: a MuJoCo point mass in a map, as a Gymnasium env and as a K-agent batch model.

Why a hand-written MJCF and not Gymnasium-Robotics PointMaze: the model here is the same physics as
D4RL's / Gymnasium-Robotics' ``point.xml`` (a sphere of radius 0.1 and density 1000 on two slide joints
with damping 1, two motors with gear 100 and ctrlrange [−1, 1], RK4 at dt = 0.01, one physics step per
env step), so trajectories have D4RL-like dynamics; but it is generated straight from a map file (walls
as merged box geoms, no floor, no generated temp files) and measured ≈ 7× faster (docs/DESIGN.md). The same
builder puts K agents in one model, colliding with walls but not with each other (agents: contype 1,
conaffinity 0; walls: contype 0, conaffinity 1), so data collection steps K agents per ``mj_step``.
PointMaze's velocity clip (±5 m/s) is not applied: the PD controller never gets near it.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import mujoco
import numpy as np
from gymnasium import spaces

from momo_rl.envs.costs import obstacle_distance, risk_cost
from momo_rl.envs.maps import GridMap, load_map

AGENT_RADIUS = 0.1
TIMESTEP = 0.01
WALL_HALF_HEIGHT = 0.4
MAX_SPEED = 100.0  # m/s, terminal speed of the motor (gear 100) against the joint damping (1)


def point_mjcf(grid_map: GridMap, n_agents: int = 1) -> str:
    """MJCF text of ``n_agents`` point masses inside ``grid_map``'s walls (agent k: joints x{k}, y{k})."""
    if n_agents < 1:
        raise ValueError(f"n_agents must be >= 1, got {n_agents}")
    walls = []
    for i, (x0, y0, x1, y1) in enumerate(grid_map.obstacle_rectangles()):
        walls.append(
            f'<geom name="wall{i}" type="box" pos="{(x0 + x1) / 2:.6g} {(y0 + y1) / 2:.6g} 0" '
            f'size="{(x1 - x0) / 2:.6g} {(y1 - y0) / 2:.6g} {WALL_HALF_HEIGHT}" '
            f'contype="0" conaffinity="1" rgba="0.4 0.4 0.45 1"/>'
        )
    agents, motors = [], []
    for k in range(n_agents):
        agents.append(
            f'<body name="agent{k}" pos="0 0 0">'
            f'<joint name="x{k}" type="slide" axis="1 0 0"/><joint name="y{k}" type="slide" axis="0 1 0"/>'
            f'<geom name="ball{k}" type="sphere" size="{AGENT_RADIUS}" contype="1" conaffinity="0" '
            f'rgba="0.1 0.3 0.9 1"/></body>'
        )
        motors.append(
            f'<motor joint="x{k}" ctrlrange="-1 1" ctrllimited="true" gear="100"/>'
            f'<motor joint="y{k}" ctrlrange="-1 1" ctrllimited="true" gear="100"/>'
        )
    return (
        f'<mujoco model="point_{grid_map.name}">'
        '<compiler angle="degree" inertiafromgeom="true"/>'
        f'<option integrator="RK4" timestep="{TIMESTEP}" gravity="0 0 0"/>'
        '<default><joint damping="1" limited="false"/>'
        '<geom condim="3" friction=".5 .1 .1" density="1000" margin="0.002"/></default>'
        f"<worldbody>{''.join(walls)}{''.join(agents)}</worldbody>"
        f"<actuator>{''.join(motors)}</actuator></mujoco>"
    )


def point_model(grid_map: GridMap, n_agents: int = 1) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(point_mjcf(grid_map, n_agents))


def agent_contacts(model: mujoco.MjModel, data: mujoco.MjData, n_agents: int) -> np.ndarray:
    """[K] bool: agent k touches a wall (only agent–wall contacts exist in the model)."""
    touching = np.zeros(n_agents, dtype=np.bool_)
    if data.ncon:
        geoms = np.concatenate([data.contact.geom1[: data.ncon], data.contact.geom2[: data.ncon]])
        bodies = model.geom_bodyid[geoms]  # agent k is body k + 1 (body 0 is the world)
        bodies = bodies[bodies > 0] - 1
        touching[bodies] = True
    return touching


def random_free_positions(grid_map: GridMap, n: int, rng: np.random.Generator) -> np.ndarray:
    """[n, 2] positions in uniformly drawn free cells, jittered so the ball stays inside its cell."""
    cells = grid_map.free_cells()
    rc = cells[rng.integers(len(cells), size=n)]
    centers = grid_map.cell_centers()[rc[:, 0], rc[:, 1]]
    half = max(grid_map.cell_size / 2 - AGENT_RADIUS, 0.0)
    return centers + rng.uniform(-half, half, size=(n, 2))


class PointEnv(gymnasium.Env):
    """Point mass in a map. Observation [x, y, vx, vy] (float32), action a force in [−1, 1]².

    ``reset(options={"start": (x, y)})`` places the agent exactly (at rest); without it the start is a
    random free position. ``options={"goal": (x, y)}`` optionally sets a goal: the reward is then 1 and
    the episode terminates once the agent is within ``goal_radius``; without a goal the reward is 0.
    ``info``: ``cost`` (δ at the new state), ``obstacle_distance`` (d_o), ``contact`` (touching a wall),
    and ``goal_distance`` when a goal is set. Episodes truncate after ``max_episode_steps``.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        map_name: str | GridMap = "four_obstacles",
        max_episode_steps: int = 1000,
        goal_radius: float = 0.25,
    ) -> None:
        self.grid_map = map_name if isinstance(map_name, GridMap) else load_map(map_name)
        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        self.max_episode_steps = int(max_episode_steps)
        self.goal_radius = float(goal_radius)
        self.model = point_model(self.grid_map, 1)
        self.data = mujoco.MjData(self.model)
        x0, x1, y0, y1 = self.grid_map.extent
        # Speeds are bounded by the terminal speed under full force: gear 100 N / damping 1 N·s/m.
        lo = np.array([x0, y0, -MAX_SPEED, -MAX_SPEED], dtype=np.float32)
        hi = np.array([x1, y1, MAX_SPEED, MAX_SPEED], dtype=np.float32)
        self.observation_space = spaces.Box(lo, hi, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.goal: np.ndarray | None = None
        self._steps = 0

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.data.qpos, self.data.qvel]).astype(np.float32)

    def _info(self) -> dict[str, Any]:
        xy = self.data.qpos.copy()
        info: dict[str, Any] = {
            "cost": float(risk_cost(xy, self.grid_map)),
            "obstacle_distance": float(obstacle_distance(xy, self.grid_map)),
            "contact": bool(agent_contacts(self.model, self.data, 1)[0]),
        }
        if self.goal is not None:
            info["goal_distance"] = float(np.linalg.norm(xy - self.goal))
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        if options.get("start") is not None:
            start = np.asarray(options["start"], dtype=np.float64).reshape(-1)
            if start.shape != (2,) or not np.all(np.isfinite(start)):
                raise ValueError(f"options['start'] must be a finite (x, y), got {options['start']!r}")
            if not self.grid_map.is_free(start):
                raise ValueError(f"start {start.tolist()} is not a free cell of map {self.grid_map.name!r}")
        else:
            start = random_free_positions(self.grid_map, 1, self.np_random)[0]
        self.goal = None
        if options.get("goal") is not None:
            goal = np.asarray(options["goal"], dtype=np.float64).reshape(-1)
            if goal.shape != (2,) or not self.grid_map.is_free(goal):
                raise ValueError(f"goal {options['goal']!r} must be an (x, y) in a free cell")
            self.goal = goal
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = start
        mujoco.mj_forward(self.model, self.data)
        self._steps = 0
        return self._obs(), self._info()

    def step(self, action: Any):
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (2,):
            raise ValueError(f"action must have shape (2,), got {np.shape(action)}")
        self.data.ctrl[:] = np.clip(a, -1.0, 1.0)
        mujoco.mj_step(self.model, self.data)
        self._steps += 1
        info = self._info()
        reward, terminated = 0.0, False
        if self.goal is not None and info["goal_distance"] <= self.goal_radius:
            reward, terminated = 1.0, True
        truncated = self._steps >= self.max_episode_steps and not terminated
        return self._obs(), reward, terminated, truncated, info


def make_point_env(map_name: str | GridMap, **kwargs: Any) -> PointEnv:
    """A :class:`PointEnv` on a map name (``configs/maps/<name>.yaml``), path or :class:`GridMap`."""
    return PointEnv(map_name, **kwargs)
