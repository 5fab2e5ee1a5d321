"""The Drone: a Crazyflie 2-class quadrotor in MuJoCo orbiting a central column, its cost and geometry.

**Vehicle** (hand-written MJCF, no meshes): one free-joint body of mass 0.027 kg with diagonal inertia
(1.4e-5, 1.4e-5, 2.2e-5) kg m², four rotor sites in an X at 0.046 m from the centre (±0.0325 m on both
axes), each a thrust actuator along the body z axis of 0 .. 0.15 N (thrust-to-weight ≈ 2.3) whose
reaction yaw torque is ±0.005964 m × thrust (``gear = 0 0 1 0 0 ±c``). A sphere of radius 0.06 m is the
collision shape. ``n_vehicles`` vehicles share one model for batched collection: vehicles collide with
the world (floor, column: contype 0 / conaffinity 1) but not with each other (contype 1 / conaffinity 0).
Physics step 0.01 s (semi-implicit Euler); the onboard controller (``policies/drone_control.py``) runs
at every physics step (100 Hz); one environment step (one recorded transition) is 10 physics steps
(10 Hz), a trajectory 300 steps (30 s).

**World**: a solid column of radius θ = 0.5 m and height 3 m on the origin, the floor at z = 0, the
world radius 3.5 m and ceiling 3 m.

**Cost** δ, linear in the radial (horizontal) distance r = √(x² + y²) from the column axis beyond θ::

    δ(p) = clip((r − θ) / (r_cost − θ), 0, 1),   r_cost = 3 m

so δ = 0 on the column surface (the safe region is close to the column), 0.16 at r = 0.9 m and 1 at
r_cost. The risk levels are target orbit radii (farther orbits explore more and cost more).

**Observation** (18-D, float32)::

    0:3   position x, y, z (world, m)             3:6   linear velocity (world, m/s)
    6:10  orientation quaternion w, x, y, z (w ≥ 0: one of the two signs, so no double cover)
    10:13 angular velocity (body frame, rad/s)    13:17 rotor thrusts applied last, fraction of 0.15 N
    17    range to the column surface r − θ (m)

The representation sees position and velocity (``repr_index`` 0..5); waypoints and goals are positions
(``plan_index`` 0..2); plots are top views (x, y).

**Action** (6-D, in [−1, 1]): a position/velocity reference for the onboard controller over the next
0.1 s: setpoint p_k + 0.5 m · a[0:3] (relative to the position at the step's start) moving at
2 m/s · a[3:6]; the geometric controller tracks it at 100 Hz.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import gymnasium
import mujoco
import numpy as np
import torch
from gymnasium import spaces

__all__ = [
    "ACTION_DIM", "DRONE", "OBS_DIM", "OBS_LAYOUT", "DroneCircleEnv", "DroneWorld", "drone_cost",
    "drone_clearance", "drone_is_valid", "drone_mjcf", "drone_model", "drone_spec", "vehicle_contacts",
]

OBS_DIM = 18
ACTION_DIM = 6
OBS_LAYOUT = ("x", "y", "z", "vx", "vy", "vz", "qw", "qx", "qy", "qz", "wx", "wy", "wz",
              "thrust0", "thrust1", "thrust2", "thrust3", "column_range")
PHYSICS_DT = 0.01
SUBSTEPS = 10  # physics steps per recorded step: control at 100 Hz, recording at 10 Hz
STEPS_PER_TRAJECTORY = 300


@dataclass(frozen=True)
class DroneWorld:
    """Vehicle constants and the world (SI units)."""

    mass: float = 0.027
    inertia: tuple[float, float, float] = (1.4e-5, 1.4e-5, 2.2e-5)
    arm: float = 0.046  # centre to rotor
    yaw_coefficient: float = 0.005964  # reaction torque per newton of thrust (m)
    max_rotor_thrust: float = 0.15
    vehicle_radius: float = 0.06  # collision sphere
    theta: float = 0.5  # column radius: the safe region's edge
    cost_radius: float = 3.0  # δ reaches 1 here
    world_radius: float = 3.5
    ceiling: float = 3.0
    max_offset: float = 0.5  # action[0:3] scale (m)
    max_speed: float = 2.0  # action[3:6] scale (m/s)
    gravity: float = 9.81

    @property
    def rotor_xy(self) -> np.ndarray:
        """[4, 2] rotor positions (X layout: front-right, back-right, back-left, front-left)."""
        d = self.arm / np.sqrt(2.0)
        return np.array([[d, -d], [-d, -d], [-d, d], [d, d]])

    @property
    def rotor_spin(self) -> np.ndarray:
        """[4] sign of each rotor's reaction yaw torque (diagonal pairs spin the same way)."""
        return np.array([-1.0, 1.0, -1.0, 1.0])


DRONE = DroneWorld()


def drone_mjcf(world: DroneWorld = DRONE, n_vehicles: int = 1) -> str:
    """MJCF text of ``n_vehicles`` quadrotors around the column (vehicle k: body ``drone{k}``)."""
    if n_vehicles < 1:
        raise ValueError(f"n_vehicles must be >= 1, got {n_vehicles}")
    ix, iy, iz = world.inertia
    c = world.yaw_coefficient
    bodies, motors = [], []
    for k in range(n_vehicles):
        sites = "".join(
            f'<site name="rotor{k}_{i}" pos="{x:.6g} {y:.6g} 0.01" size="0.023" type="cylinder"/>'
            for i, (x, y) in enumerate(world.rotor_xy)
        )
        bodies.append(
            f'<body name="drone{k}" pos="{1.0 + 0.01 * k} 0 1"><freejoint name="free{k}"/>'
            f'<inertial pos="0 0 0" mass="{world.mass}" diaginertia="{ix} {iy} {iz}"/>'
            f'<geom name="hull{k}" type="sphere" size="{world.vehicle_radius}" contype="1" conaffinity="0" '
            f'rgba="0.2 0.2 0.8 0.4"/>{sites}</body>'
        )
        motors.extend(
            f'<general site="rotor{k}_{i}" gear="0 0 1 0 0 {s * c:.6g}" ctrllimited="true" '
            f'ctrlrange="0 {world.max_rotor_thrust}"/>'
            for i, s in enumerate(world.rotor_spin)
        )
    half = world.ceiling / 2
    return (
        '<mujoco model="drone_circle">'
        f'<option timestep="{PHYSICS_DT}" gravity="0 0 {-world.gravity}"/>'
        "<worldbody>"
        f'<geom name="floor" type="plane" size="{world.world_radius + 1} {world.world_radius + 1} 0.1" '
        'contype="0" conaffinity="1" rgba="0.8 0.8 0.8 1"/>'
        f'<geom name="column" type="cylinder" pos="0 0 {half}" size="{world.theta} {half}" '
        'contype="0" conaffinity="1" rgba="0.5 0.5 0.55 1"/>'
        f"{''.join(bodies)}</worldbody><actuator>{''.join(motors)}</actuator></mujoco>"
    )


def drone_model(world: DroneWorld = DRONE, n_vehicles: int = 1) -> mujoco.MjModel:
    return mujoco.MjModel.from_xml_string(drone_mjcf(world, n_vehicles))


def vehicle_contacts(model: mujoco.MjModel, data: mujoco.MjData, n_vehicles: int) -> np.ndarray:
    """[K] bool: vehicle k touches the floor or the column (vehicle k is body k + 1)."""
    touching = np.zeros(n_vehicles, dtype=np.bool_)
    if data.ncon:
        geoms = np.concatenate([data.contact.geom1[: data.ncon], data.contact.geom2[: data.ncon]])
        bodies = model.geom_bodyid[geoms]
        touching[bodies[bodies > 0] - 1] = True
    return touching


# ----------------------------------------------------------------------------------------- geometry


def _check_points(p: Any) -> Any:
    if not isinstance(p, (np.ndarray, torch.Tensor)):
        p = np.asarray(p, dtype=np.float64)
    if p.ndim == 0 or p.shape[-1] != 3:
        raise ValueError(f"drone points must have shape [..., 3] (x, y, z), got {tuple(p.shape)}")
    return p


def radial_distance(p: Any) -> Any:
    """[..., 3] -> [...]: horizontal distance from the column axis."""
    p = _check_points(p)
    if isinstance(p, torch.Tensor):
        return torch.sqrt(p[..., 0] ** 2 + p[..., 1] ** 2)
    return np.sqrt(p[..., 0] ** 2 + p[..., 1] ** 2)


def drone_cost(p: Any, world: DroneWorld = DRONE) -> Any:
    """δ = clip((r − θ) / (r_cost − θ), 0, 1) per point [..., 3] (numpy or torch, same type back)."""
    scaled = (radial_distance(p) - world.theta) / (world.cost_radius - world.theta)
    if isinstance(scaled, torch.Tensor):
        return scaled.clamp(0.0, 1.0)
    return np.clip(scaled, 0.0, 1.0)


def drone_clearance(p: Any, world: DroneWorld = DRONE) -> Any:
    """Distance from the vehicle centre to the nearest obstacle (column surface or floor); ≤ 0 inside."""
    p = _check_points(p)
    column = radial_distance(p) - world.theta
    if isinstance(p, torch.Tensor):
        return torch.minimum(column, p[..., 2])
    return np.minimum(column, p[..., 2])


def drone_detour(a: Any, b: Any, world: DroneWorld = DRONE, margin: float = 0.15,
                 spacing: float = 0.25) -> np.ndarray:
    """Points [k, 3] that take the leg a → b round the column instead of through it (k = 0 when the leg
    already passes ``margin`` clear of it, vehicle radius included).

    The shortest horizontal path round a disc of radius R = θ + vehicle radius + margin: the tangent from
    a, the arc, the tangent to b, on the side of the smaller turn; the arc is sampled every ``spacing``
    metres and its heights are interpolated between a's and b's. Only the world's geometry is used.
    """
    a, b = np.asarray(a, dtype=np.float64).reshape(3), np.asarray(b, dtype=np.float64).reshape(3)
    radius = world.theta + world.vehicle_radius + margin
    d = b[:2] - a[:2]
    t = float(np.clip(-a[:2] @ d / max(float(d @ d), 1e-12), 0.0, 1.0))
    if np.linalg.norm(a[:2] + t * d) >= radius:
        return np.zeros((0, 3))
    ra, rb = max(np.hypot(*a[:2]), radius), max(np.hypot(*b[:2]), radius)
    phi_a, phi_b = np.arctan2(a[1], a[0]), np.arctan2(b[1], b[0])
    turn = (phi_b - phi_a + np.pi) % (2 * np.pi) - np.pi  # the smaller turn, signed
    side = 1.0 if turn >= 0 else -1.0
    # the tangent points seen from a and from b; the arc between them (never negative)
    reach_a, reach_b = np.arccos(radius / ra), np.arccos(radius / rb)
    sweep = max(abs(turn) - reach_a - reach_b, 0.0)
    if sweep > 0:
        offset = reach_a + sweep * np.linspace(0.0, 1.0, int(np.ceil(sweep * radius / spacing)) + 1)
    else:  # the tangents meet before the circle: one point on it that both ends see
        offset = np.array([np.clip(abs(turn) / 2, abs(turn) - reach_b, reach_a)])
    phi = phi_a + side * offset
    z = a[2] + (b[2] - a[2]) * offset / max(abs(turn), 1e-12)
    return np.stack([radius * np.cos(phi), radius * np.sin(phi), z], axis=-1)


def drone_is_valid(p: Any, world: DroneWorld = DRONE) -> Any:
    """Inside the world (r ≤ world radius, 0 < z ≤ ceiling) and outside the column, by the vehicle radius."""
    p = _check_points(p)
    r = radial_distance(p)
    z = p[..., 2]
    margin = world.vehicle_radius
    return (r >= world.theta + margin) & (r <= world.world_radius) & (z >= margin) & (z <= world.ceiling)


def observations(model: mujoco.MjModel, data: mujoco.MjData, thrust: np.ndarray,
                 world: DroneWorld = DRONE) -> np.ndarray:
    """[K, 18] observations of the K vehicles of ``model`` (``thrust`` [K, 4]: last rotor thrusts, N)."""
    k = thrust.shape[0]
    qpos = data.qpos.reshape(k, 7)
    qvel = data.qvel.reshape(k, 6)
    quat = qpos[:, 3:7] * np.where(qpos[:, 3:4] < 0, -1.0, 1.0)
    column = radial_distance(qpos[:, :3]) - world.theta
    obs = np.concatenate([qpos[:, :3], qvel[:, :3], quat, qvel[:, 3:6], thrust / world.max_rotor_thrust,
                          column[:, None]], axis=1)
    return obs.astype(np.float32)


# ----------------------------------------------------------------------------------------- Gymnasium


class DroneCircleEnv(gymnasium.Env):
    """One quadrotor around the column. Observation 18-D, action 6-D in [−1, 1] (module docstring).

    ``reset(options={"start": (x, y, z)})`` places the vehicle hovering there; without it the start is
    random (radius θ + 0.3 .. 2.5 m, height 0.5 .. 2 m). ``options={"goal": (x, y, z)}`` sets a goal:
    reward 1 and termination within ``goal_radius``; without a goal the reward is the distance flown
    around the column this step (r · Δφ, the circle task). ``info``: ``cost`` (δ at the new state),
    ``clearance``, ``contact`` (a crash: the episode terminates) and ``goal_distance`` with a goal.
    """

    metadata = {"render_modes": []}

    def __init__(self, max_episode_steps: int = STEPS_PER_TRAJECTORY, goal_radius: float = 0.15,
                 world: DroneWorld = DRONE) -> None:
        from policies.drone_control import DroneStepper  # the onboard controller lives in policies/

        if max_episode_steps < 1:
            raise ValueError(f"max_episode_steps must be >= 1, got {max_episode_steps}")
        self.world = world
        self.max_episode_steps = int(max_episode_steps)
        self.goal_radius = float(goal_radius)
        self.stepper = DroneStepper(1, world)
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(OBS_DIM,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)
        self.goal: np.ndarray | None = None
        self._steps = 0

    def _info(self, obs: np.ndarray) -> dict[str, Any]:
        p = obs[:3].astype(np.float64)
        info: dict[str, Any] = {"cost": float(drone_cost(p, self.world)),
                                "clearance": float(drone_clearance(p, self.world)),
                                "contact": bool(self.stepper.contacts()[0])}
        if self.goal is not None:
            info["goal_distance"] = float(np.linalg.norm(p - self.goal))
        return info

    def _point(self, value: Any, what: str) -> np.ndarray:
        p = np.asarray(value, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)) or not drone_is_valid(p, self.world):
            raise ValueError(f"options[{what!r}] must be a finite (x, y, z) inside the world and outside "
                             f"the column, got {value!r}")
        return p

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        if options.get("start") is not None:
            start = self._point(options["start"], "start")
        else:
            r = self.np_random.uniform(self.world.theta + 0.3, 2.5)
            phi = self.np_random.uniform(-np.pi, np.pi)
            start = np.array([r * np.cos(phi), r * np.sin(phi), self.np_random.uniform(0.5, 2.0)])
        self.goal = None if options.get("goal") is None else self._point(options["goal"], "goal")
        self.stepper.reset(np.array([0]), start[None])
        self._steps = 0
        obs = self.stepper.observation()[0]
        return obs, self._info(obs)

    def step(self, action: Any):
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (ACTION_DIM,):
            raise ValueError(f"action must have shape ({ACTION_DIM},), got {np.shape(action)}")
        before = self.stepper.observation()[0]
        self.stepper.step(a[None])
        self._steps += 1
        obs = self.stepper.observation()[0]
        info = self._info(obs)
        turn = np.arctan2(obs[1], obs[0]) - np.arctan2(before[1], before[0])
        reward = float(np.hypot(obs[0], obs[1]) * abs((turn + np.pi) % (2 * np.pi) - np.pi))
        terminated = info["contact"]
        if self.goal is not None:
            reached = info["goal_distance"] <= self.goal_radius
            reward, terminated = float(reached), terminated or reached
        truncated = self._steps >= self.max_episode_steps and not terminated
        return obs, reward, terminated, truncated, info


# ----------------------------------------------------------------------------------------- spec


def draw_world(ax: Any, world: DroneWorld = DRONE) -> None:
    """Top view: the column (filled), the radius where δ reaches 1 (dotted), the world's edge."""
    import matplotlib.patches as patches

    for radius, style in ((world.cost_radius, ":"), (world.world_radius, "-")):
        ax.add_patch(patches.Circle((0, 0), radius, fill=False, ls=style, color="0.5"))
    ax.add_patch(patches.Circle((0, 0), world.theta, color="0.2"))
    lim = world.world_radius * 1.05
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")


def dataset_metadata(config: Any, world: DroneWorld = DRONE) -> dict[str, Any]:
    """What a Drone dataset's meta.json records about the world and its risk levels."""
    return {
        "map": "drone",
        "world": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(world).items()},
        "theta": world.theta,
        "observation_layout": list(OBS_LAYOUT),
        "orbit_radii": [float(r) for r in config.orbit_radii],
        "risk_level_meaning": "index into orbit_radii (target orbit radius around the column, m)",
        "recording": {"physics_dt": PHYSICS_DT, "substeps": SUBSTEPS, "control_hz": 1 / PHYSICS_DT},
    }


def drone_spec(world: DroneWorld = DRONE) -> Any:
    """The registered ``drone`` EnvSpec."""
    from momo_rl.envs.base import EnvSpec, lazy

    def make_simulator(n: int) -> Any:
        from policies.drone_collect import DroneSimulator

        return DroneSimulator(n, world)

    def collect(config: Any, seed: int = 0, workers: int = 1, progress: Any = None) -> Any:
        from policies.drone_collect import collect_drone

        return collect_drone(config, seed=seed, workers=workers, progress=progress, world=world)

    def make_tracker(n: int) -> Any:
        from policies.drone_control import DroneWaypointFollower

        return DroneWaypointFollower(n, world)

    return EnvSpec(
        name="drone",
        obs_dim=OBS_DIM,
        action_dim=ACTION_DIM,
        plan_index=(0, 1, 2),
        repr_index=(0, 1, 2, 3, 4, 5),
        point_cost=lambda p: drone_cost(p, world),
        is_valid=lambda p: drone_is_valid(p, world),
        clearance=lambda p: drone_clearance(p, world),
        make_simulator=make_simulator,
        collect=collect,
        make_collect_config=lazy("policies.drone_collect:DroneCollectConfig"),
        make_tracker=make_tracker,
        draw=lambda ax: draw_world(ax, world),
        dataset_metadata=lambda config: dataset_metadata(config, world),
        plot_index=(0, 1),
        gym_id="momo_rl/DroneCircle-v0",
        world=world,
        description="Crazyflie 2-class quadrotor (MuJoCo) orbiting a column of radius θ",
        extras={"theta": world.theta, "observation_layout": OBS_LAYOUT},
        detour=lambda a, b: drone_detour(a, b, world),
    )
