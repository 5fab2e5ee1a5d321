"""The Drone's onboard controller: a vectorised geometric (Lee-style, SE(3)) position controller.

Lee, Leok & McClamroch (2010): from a position / velocity / acceleration reference, the desired force
F = −k_x e_x − k_v e_v + m g e₃ + m a_ref (tilt limited), the collective thrust f = F · R e₃, the desired
attitude R_d with b₃ = F/‖F‖ and the reference yaw, the attitude error e_R = ½ (R_dᵀR − RᵀR_d)^∨ and the
body torques τ = −k_R e_R − k_Ω Ω + Ω × JΩ; a mixer inverts the rotors' thrust/torque map and clips each
rotor to its thrust range. Gains are set as natural frequencies (k = m ω² or J ω², damping 2 ζ ω).
Everything is numpy over K vehicles at once.

:class:`DroneStepper` runs one environment step (10 physics steps at 100 Hz) of K vehicles in one MuJoCo
model from a 6-D action per vehicle (``momo_rl/envs/drone.py``: a setpoint offset and a velocity);
:class:`DroneWaypointFollower` is the reference tracker of waypoint lists (the closed loop).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from momo_rl.envs.drone import (
    DRONE,
    PHYSICS_DT,
    SUBSTEPS,
    DroneWorld,
    drone_model,
    observations,
    vehicle_contacts,
)

__all__ = ["DroneStepper", "DroneWaypointFollower", "LeeController", "LeeGains", "PolicyWaypointFollower",
           "quat_to_matrix"]


@dataclass(frozen=True)
class LeeGains:
    position: float = 5.0  # natural frequency of the position loop (rad/s)
    position_damping: float = 1.0
    attitude: float = 25.0  # roll / pitch natural frequency (rad/s); 0.25 rad per 100 Hz step
    yaw: float = 10.0
    attitude_damping: float = 0.9
    max_tilt_deg: float = 35.0


def _bilinear_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Fixed tables turning small per-vehicle products into one matmul each (numpy's per-call overhead,
    not arithmetic, dominates at K ≈ 64): quaternion outer product -> rotation matrix [16, 9], outer
    product of two 3-vectors -> their cross product [9, 3], a 3x3 matrix -> the vee of its skew part
    [9, 3]."""
    quat = np.zeros((4, 4, 3, 3))
    for (i, j, r, c), v in {  # R[r, c] = Σ v q_i q_j, q = (w, x, y, z)
        (0, 0, 0, 0): 1, (1, 1, 0, 0): 1, (2, 2, 0, 0): -1, (3, 3, 0, 0): -1,
        (1, 2, 0, 1): 2, (0, 3, 0, 1): -2, (1, 3, 0, 2): 2, (0, 2, 0, 2): 2,
        (1, 2, 1, 0): 2, (0, 3, 1, 0): 2, (0, 0, 1, 1): 1, (1, 1, 1, 1): -1, (2, 2, 1, 1): 1,
        (3, 3, 1, 1): -1, (2, 3, 1, 2): 2, (0, 1, 1, 2): -2, (1, 3, 2, 0): 2, (0, 2, 2, 0): -2,
        (2, 3, 2, 1): 2, (0, 1, 2, 1): 2, (0, 0, 2, 2): 1, (1, 1, 2, 2): -1, (2, 2, 2, 2): -1,
        (3, 3, 2, 2): 1,
    }.items():
        quat[i, j, r, c] = v
    cross = np.zeros((3, 3, 3))
    for i, j, k in ((1, 2, 0), (2, 0, 1), (0, 1, 2)):
        cross[i, j, k], cross[j, i, k] = 1.0, -1.0
    vee = np.zeros((3, 3, 3))
    for (r, c, k) in ((2, 1, 0), (0, 2, 1), (1, 0, 2)):
        vee[r, c, k], vee[c, r, k] = 0.5, -0.5
    return quat.reshape(16, 9), cross.reshape(9, 3), vee.reshape(9, 3)


_QUAT_TO_ROT, _CROSS, _VEE = _bilinear_tables()


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """[K, 4] unit quaternions (w, x, y, z) -> [K, 3, 3] rotation matrices (body to world)."""
    return ((q[:, :, None] * q[:, None, :]).reshape(-1, 16) @ _QUAT_TO_ROT).reshape(-1, 3, 3)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of [K, 3] arrays."""
    return (a[:, :, None] * b[:, None, :]).reshape(-1, 9) @ _CROSS


def mixer(world: DroneWorld) -> np.ndarray:
    """[4, 4] map from rotor thrusts to (collective thrust, τx, τy, τz) in the body frame."""
    xy = world.rotor_xy
    return np.stack([np.ones(4), xy[:, 1], -xy[:, 0], world.rotor_spin * world.yaw_coefficient])


class LeeController:
    """K vehicles' rotor thrusts [K, 4] (N) from their state and a position/velocity(/acceleration)
    reference."""

    def __init__(self, world: DroneWorld = DRONE, gains: LeeGains | None = None) -> None:
        self.world = world
        self.gains = gains or LeeGains()
        g = self.gains
        m, inertia = world.mass, np.asarray(world.inertia)
        self.kx = m * g.position**2
        self.kv = m * 2 * g.position_damping * g.position
        freq = np.array([g.attitude, g.attitude, g.yaw])
        self.k_rot = inertia * freq**2
        self.k_rate = inertia * 2 * g.attitude_damping * freq
        self.inertia = inertia
        self.unmix = np.linalg.inv(mixer(world))
        self.tan_tilt = np.tan(np.radians(g.max_tilt_deg))

    def desired_force(self, pos: np.ndarray, vel: np.ndarray, p_ref: np.ndarray, v_ref: np.ndarray,
                      a_ref: np.ndarray | None = None) -> np.ndarray:
        """[K, 3] the world-frame force the position loop asks for, tilt limited."""
        w = self.world
        force = -self.kx * (pos - p_ref) - self.kv * (vel - v_ref)
        force[:, 2] += w.mass * w.gravity
        if a_ref is not None:
            force += w.mass * a_ref
        force[:, 2] = np.maximum(force[:, 2], 0.2 * w.mass * w.gravity)  # never ask to fall freely
        horizontal = np.sqrt(force[:, 0] ** 2 + force[:, 1] ** 2)
        limit = force[:, 2] * self.tan_tilt
        scale = np.where(horizontal > limit, limit / np.maximum(horizontal, 1e-12), 1.0)
        force[:, :2] *= scale[:, None]
        return force

    def __call__(self, pos: np.ndarray, vel: np.ndarray, quat: np.ndarray, omega: np.ndarray,
                 p_ref: np.ndarray, v_ref: np.ndarray, a_ref: np.ndarray | None = None,
                 yaw_ref: np.ndarray | float = 0.0) -> np.ndarray:
        force = self.desired_force(pos, vel, p_ref, v_ref, a_ref)
        rot = quat_to_matrix(quat)
        thrust = np.maximum((force * rot[:, :, 2]).sum(1), 0.0)
        b3 = force / np.sqrt((force * force).sum(1, keepdims=True))
        yaw = np.broadcast_to(np.asarray(yaw_ref, dtype=np.float64), (len(pos),))
        b1c = np.zeros_like(b3)
        b1c[:, 0], b1c[:, 1] = np.cos(yaw), np.sin(yaw)
        b2 = _cross(b3, b1c)
        b2 /= np.sqrt((b2 * b2).sum(1, keepdims=True))
        rot_ref = np.stack([_cross(b2, b3), b2, b3], -1)  # columns b1, b2, b3
        e_rot = np.matmul(rot_ref.transpose(0, 2, 1), rot).reshape(-1, 9) @ _VEE  # ½ (R_dᵀR − RᵀR_d)^∨
        torque = -self.k_rot * e_rot - self.k_rate * omega + _cross(omega, self.inertia * omega)
        wrench = np.concatenate([thrust[:, None], torque], 1)
        return np.clip(wrench @ self.unmix.T, 0.0, self.world.max_rotor_thrust)


class DroneStepper:
    """K quadrotors in one MuJoCo model, each stepped by a 6-D action through the onboard controller.

    An action a ∈ [−1, 1]⁶ is held for one environment step (``SUBSTEPS`` physics steps): the setpoint
    starts at p_k + max_offset · a[0:3] (p_k: the position at the step's start) and moves at
    max_speed · a[3:6]; the controller tracks it at every physics step.
    """

    def __init__(self, n_vehicles: int, world: DroneWorld = DRONE, gains: LeeGains | None = None) -> None:
        self.world = world
        self.num_agents = int(n_vehicles)
        self.obs_dim, self.action_dim = 18, 6
        self.model = drone_model(world, self.num_agents)
        self.data = mujoco.MjData(self.model)
        self.controller = LeeController(world, gains)
        self.hover = world.mass * world.gravity / 4
        self.thrust = np.full((self.num_agents, 4), self.hover)
        self.physics_steps = 0

    def reset(self, ids: np.ndarray, starts: np.ndarray) -> None:
        """Place vehicles ``ids`` [m] hovering level (yaw 0, at rest) at ``starts`` [m, 3]."""
        starts = np.asarray(starts, dtype=np.float64).reshape(len(ids), 3)
        qpos = self.data.qpos.reshape(-1, 7)
        qpos[ids, :3] = starts
        qpos[ids, 3:] = (1.0, 0.0, 0.0, 0.0)
        self.data.qvel.reshape(-1, 6)[ids] = 0.0
        self.thrust[ids] = self.hover
        mujoco.mj_forward(self.model, self.data)

    def step(self, actions: np.ndarray) -> None:
        a = np.clip(np.asarray(actions, dtype=np.float64).reshape(self.num_agents, 6), -1.0, 1.0)
        qpos = self.data.qpos.reshape(-1, 7)
        qvel = self.data.qvel.reshape(-1, 6)
        setpoint = qpos[:, :3] + self.world.max_offset * a[:, :3]
        velocity = self.world.max_speed * a[:, 3:]
        for j in range(SUBSTEPS):
            self.thrust = self.controller(qpos[:, :3], qvel[:, :3], qpos[:, 3:], qvel[:, 3:],
                                          setpoint + velocity * (j * PHYSICS_DT), velocity)
            self.data.ctrl[:] = self.thrust.reshape(-1)
            mujoco.mj_step(self.model, self.data)
        self.physics_steps += SUBSTEPS

    def observation(self) -> np.ndarray:
        return observations(self.model, self.data, self.thrust, self.world)

    def contacts(self) -> np.ndarray:
        return vehicle_contacts(self.model, self.data, self.num_agents)


class DroneWaypointFollower:
    """K vehicles, each flying through its own waypoint list ([L, 3] positions, the last the goal).

    Each step commands a velocity of ``speed`` toward the current waypoint (slowing inside
    ``slow_radius`` of the last one) with the setpoint one step ahead along it; a vehicle moves on to the
    next waypoint once within ``switch_radius``. ``__call__(pos, vel)`` returns [K, 6] actions.
    """

    def __init__(self, n_agents: int, world: DroneWorld = DRONE, speed: float = 1.0,
                 switch_radius: float = 0.15, slow_radius: float = 0.5) -> None:
        if not 0 < speed <= world.max_speed or switch_radius <= 0 or slow_radius <= 0:
            raise ValueError(f"need 0 < speed <= {world.max_speed} and positive radii, got {speed}, "
                             f"{switch_radius}, {slow_radius}")
        self.world = world
        self.n_agents = int(n_agents)
        self.speed, self.switch_radius = float(speed), float(switch_radius)
        self.slow_radius = float(slow_radius)
        self._waypoints: list[np.ndarray] = [np.zeros((1, 3))] * self.n_agents
        self.index = np.zeros(self.n_agents, dtype=np.int64)
        self.target = np.zeros((self.n_agents, 3))
        self.last = np.ones(self.n_agents, dtype=np.bool_)

    def assign(self, agent_ids: Sequence[int] | np.ndarray, waypoints: Sequence[np.ndarray]) -> None:
        for k, w in zip(agent_ids, waypoints, strict=True):
            w = np.asarray(w, dtype=np.float64).reshape(-1, 3)
            if len(w) == 0:
                raise ValueError("a waypoint list needs at least one waypoint (the goal)")
            self._waypoints[k] = w
            self.index[k] = 0
            self.target[k] = w[0]
            self.last[k] = len(w) == 1

    def advance(self, pos: np.ndarray) -> None:
        """Move each vehicle within ``switch_radius`` of its waypoint on to the next one."""
        reached = ~self.last & (np.linalg.norm(pos - self.target, axis=-1) < self.switch_radius)
        for k in np.flatnonzero(reached):
            self.index[k] += 1
            self.target[k] = self._waypoints[k][self.index[k]]
            self.last[k] = self.index[k] == len(self._waypoints[k]) - 1

    def act(self, observation: np.ndarray) -> np.ndarray:
        """[K, 18] observations -> [K, 6] actions (the rollout loop's entry point)."""
        return self(observation[:, :3], observation[:, 3:6])

    def __call__(self, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        self.advance(pos)
        to_target = self.target - pos
        dist = np.linalg.norm(to_target, axis=-1, keepdims=True)
        speed = self.speed * np.where(self.last[:, None], np.minimum(1.0, dist / self.slow_radius), 1.0)
        velocity = speed * to_target / np.maximum(dist, 1e-9)
        step = SUBSTEPS * PHYSICS_DT
        offset = np.where(dist > speed * step, velocity * step, to_target)  # never past the target
        return np.clip(np.concatenate([offset / self.world.max_offset, velocity / self.world.max_speed], 1),
                       -1.0, 1.0)


class PolicyWaypointFollower(DroneWaypointFollower):
    """The same waypoint switching, but the actions come from a goal-conditioned policy (a SAC tracker):
    its goal is the current waypoint, or a carrot ``lookahead`` metres towards it (0: the waypoint)."""

    def __init__(self, n_agents: int, policy: Callable[[Any], Any], world: DroneWorld = DRONE,
                 lookahead: float = 1.0, switch_radius: float = 0.15) -> None:
        super().__init__(n_agents, world, switch_radius=switch_radius)
        self.policy, self.lookahead = policy, float(lookahead)

    def act(self, observation: np.ndarray) -> np.ndarray:
        import torch
        from tensordict import TensorDict

        from momo_rl.evaluation.rollouts import carrot

        pos = observation[:, :3]
        self.advance(pos)
        goal = carrot(torch.as_tensor(pos), torch.as_tensor(self.target), self.lookahead)
        td = TensorDict({"observation": torch.as_tensor(observation, dtype=torch.float32),
                         "goal": goal.float()}, batch_size=[len(pos)])
        return self.policy(td).get("action").detach().cpu().numpy().astype(np.float64)
