"""Batched Drone data collection: K quadrotors in one MuJoCo model fly scripted orbits around the column.

Each trajectory gets a risk level (balanced: trajectory i gets level i mod L), i.e. a target orbit
radius r_T, and draws: a start radius in [θ + 0.25, r_T + 0.3] m, a random phase and direction, a start
height and a target height, an orbit speed, and approach time constants. Its reference spirals from the
start onto the orbit, r(t) = r_T + (r₀ − r_T) e^{−t/τ_r} (the height likewise), at a speed ramped up from
rest, with Ornstein–Uhlenbeck noise on the reference position. Every 0.1 s the scripted policy turns the
reference into the environment's 6-D action (``momo_rl/envs/drone.py``): the setpoint is the reference
position plus a_ref / ω_p² (the acceleration the position loop then produces: feed-forward through the
setpoint), the velocity the reference velocity; the geometric controller tracks it at 100 Hz. A
trajectory is 300 recorded steps (30 s); one whose vehicle comes within its radius of the column or the
floor is dropped (counted as ``truncated``).

Output: the layout of ``policies/collect.py`` (flat TensorDict [N] with observation, action,
("next", "observation"), ("next", "cost"), ("next", "done"), episode; risk_level [E]); deterministic in
(config, seed), independent of ``workers`` (chunks of ``chunk_trajectories`` have their own seeds).
"""

from __future__ import annotations

import multiprocessing as mp
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from tensordict import TensorDict

from momo_rl.envs.base import MujocoState
from momo_rl.envs.drone import (
    DRONE,
    PHYSICS_DT,
    STEPS_PER_TRAJECTORY,
    SUBSTEPS,
    DroneWorld,
    drone_clearance,
    drone_cost,
    drone_is_valid,
)
from policies.collect import CollectStats
from policies.drone_control import DroneStepper, LeeGains

__all__ = ["DroneCollectConfig", "DroneSimulator", "collect_drone", "orbit_reference"]


@dataclass
class DroneCollectConfig:
    orbit_radii: list[float] = field(default_factory=lambda: [0.9, 1.4, 1.9, 2.4])  # m; level i = radius i
    n_trajectories: int = 7200
    n_vehicles: int = 64  # vehicles simulated together in one MuJoCo model
    steps: int = STEPS_PER_TRAJECTORY  # recorded steps per trajectory (0.1 s each)
    speed: list[float] = field(default_factory=lambda: [0.4, 1.2])  # orbit speed range (m/s)
    height: list[float] = field(default_factory=lambda: [0.8, 2.0])  # orbit height range (m)
    start_height: list[float] = field(default_factory=lambda: [0.5, 2.2])
    approach_time: list[float] = field(default_factory=lambda: [2.0, 6.0])  # τ_r, τ_h range (s)
    ramp_time: float = 1.0  # speed ramp time constant from rest (s)
    reference_noise: float = 0.05  # OU std of the reference position (m)
    noise_time: float = 1.5  # OU correlation time (s)
    chunk_trajectories: int = 512  # trajectories per independently seeded chunk (the unit of parallelism)

    def validate(self) -> None:
        w = DRONE
        if not self.orbit_radii:
            raise ValueError("orbit_radii must list at least one radius")
        lo, hi = w.theta + 0.3, w.world_radius - 0.5
        if any(not lo <= r <= hi for r in self.orbit_radii):
            raise ValueError(f"orbit radii must lie in [{lo}, {hi}] m (outside the column, inside the "
                             f"world), got {self.orbit_radii}")
        if min(self.n_trajectories, self.n_vehicles, self.steps, self.chunk_trajectories) < 1:
            raise ValueError("n_trajectories, n_vehicles, steps and chunk_trajectories must be >= 1")
        for name in ("speed", "height", "start_height", "approach_time"):
            pair = getattr(self, name)
            if len(pair) != 2 or not 0 < pair[0] <= pair[1]:
                raise ValueError(f"{name} must be a range [low, high] with 0 < low <= high, got {pair}")
        if self.speed[1] > w.max_speed or max(self.height[1], self.start_height[1]) > w.ceiling - 0.3:
            raise ValueError(f"speed must stay <= {w.max_speed} m/s and heights <= {w.ceiling - 0.3} m")
        if self.ramp_time <= 0 or self.noise_time <= 0 or self.reference_noise < 0:
            raise ValueError("ramp_time and noise_time must be > 0, reference_noise >= 0")


@dataclass
class OrbitPlan:
    """Per-vehicle orbit parameters [K] (see the module docstring)."""

    r_target: np.ndarray
    r_start: np.ndarray
    phase: np.ndarray
    direction: np.ndarray
    speed: np.ndarray
    h_target: np.ndarray
    h_start: np.ndarray
    tau_r: np.ndarray
    tau_h: np.ndarray
    ramp: float

    @classmethod
    def draw(cls, cfg: DroneCollectConfig, levels: np.ndarray, rng: np.random.Generator) -> OrbitPlan:
        k = len(levels)
        r_target = np.asarray(cfg.orbit_radii, dtype=np.float64)[levels]
        return cls(
            r_target=r_target,
            r_start=rng.uniform(DRONE.theta + 0.25, r_target + 0.3),
            phase=rng.uniform(-np.pi, np.pi, k),
            direction=rng.choice([-1.0, 1.0], k),
            speed=rng.uniform(*cfg.speed, k),
            h_target=rng.uniform(*cfg.height, k),
            h_start=rng.uniform(*cfg.start_height, k),
            tau_r=rng.uniform(*cfg.approach_time, k),
            tau_h=rng.uniform(*cfg.approach_time, k),
            ramp=cfg.ramp_time,
        )

    def start(self) -> np.ndarray:
        r, phase = self.r_start, self.phase
        return np.stack([r * np.cos(phase), r * np.sin(phase), self.h_start], 1)


def orbit_reference(plan: OrbitPlan, t: float, phi: np.ndarray) -> tuple[np.ndarray, ...]:
    """Reference position, velocity, acceleration [K, 3] at time ``t`` and phase ``phi`` [K]; dφ/dt [K]."""
    er, eh, ev = np.exp(-t / plan.tau_r), np.exp(-t / plan.tau_h), np.exp(-t / plan.ramp)
    gap_r, gap_h = plan.r_start - plan.r_target, plan.h_start - plan.h_target
    r, dr, ddr = plan.r_target + gap_r * er, -gap_r / plan.tau_r * er, gap_r / plan.tau_r**2 * er
    h, dh, ddh = plan.h_target + gap_h * eh, -gap_h / plan.tau_h * eh, gap_h / plan.tau_h**2 * eh
    u, du = plan.speed * (1 - ev), plan.speed / plan.ramp * ev
    w = plan.direction * u / r  # dφ/dt
    dw = plan.direction * (du * r - u * dr) / r**2
    c, s = np.cos(phi), np.sin(phi)
    pos = np.stack([r * c, r * s, h], 1)
    vel = np.stack([dr * c - r * s * w, dr * s + r * c * w, dh], 1)
    acc = np.stack([ddr * c - 2 * dr * s * w - r * c * w**2 - r * s * dw,
                    ddr * s + 2 * dr * c * w - r * s * w**2 + r * c * dw, ddh], 1)
    return pos, vel, acc, w


def scripted_actions(p_ref: np.ndarray, v_ref: np.ndarray, a_ref: np.ndarray, pos: np.ndarray,
                     world: DroneWorld, gains: LeeGains) -> np.ndarray:
    """[K, 6] actions making the onboard controller follow the reference (a_ref fed through the setpoint)."""
    offset = p_ref - pos + a_ref / gains.position**2
    return np.clip(np.concatenate([offset / world.max_offset, v_ref / world.max_speed], 1), -1.0, 1.0)


def _fly_batch(cfg: DroneCollectConfig, levels: np.ndarray, rng: np.random.Generator,
               world: DroneWorld) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One batch of len(levels) vehicles: observations [K, T + 1, 18], actions [K, T, 6], crashed [K]."""
    k, steps, dt = len(levels), cfg.steps, SUBSTEPS * PHYSICS_DT
    plan = OrbitPlan.draw(cfg, levels, rng)
    stepper = DroneStepper(k, world)
    gains = stepper.controller.gains
    stepper.reset(np.arange(k), plan.start())
    obs = np.empty((steps + 1, k, 18), dtype=np.float32)
    act = np.empty((steps, k, 6), dtype=np.float32)
    obs[0] = stepper.observation()
    phi, noise = plan.phase.copy(), np.zeros((k, 3))
    decay = np.exp(-dt / cfg.noise_time)
    kick = cfg.reference_noise * np.sqrt(1 - decay**2)
    for i in range(steps):
        t = i * dt
        p_ref, v_ref, a_ref, _ = orbit_reference(plan, t, phi)
        act[i] = scripted_actions(p_ref + noise, v_ref, a_ref, obs[i, :, :3].astype(np.float64), world, gains)
        stepper.step(act[i])
        obs[i + 1] = stepper.observation()
        phi = phi + orbit_reference(plan, t + dt / 2, phi)[3] * dt  # midpoint rule for the phase
        noise = noise * decay + kick * rng.standard_normal((k, 3))
    positions = obs[:, :, :3].astype(np.float64)
    crashed = (drone_clearance(positions, world) < world.vehicle_radius).any(0)
    return obs.transpose(1, 0, 2), act.transpose(1, 0, 2), crashed


def _collect_chunk(
    cfg: DroneCollectConfig, first: int, n: int, seed: int, world: DroneWorld,
    progress: Callable[[int], None] | None = None,
) -> tuple[dict[str, np.ndarray], np.ndarray, int]:
    """Trajectories ``first .. first + n − 1``: their steps, levels and the number dropped."""
    rng = np.random.default_rng(seed)
    levels = (first + np.arange(n)) % len(cfg.orbit_radii)
    parts: dict[str, list[np.ndarray]] = {"observation": [], "action": [], "next_observation": []}
    kept_levels, dropped = [], 0
    for lo in range(0, n, cfg.n_vehicles):
        batch_levels = levels[lo : lo + cfg.n_vehicles]
        obs, act, crashed = _fly_batch(cfg, batch_levels, rng, world)
        keep = ~crashed
        dropped += int(crashed.sum())
        parts["observation"].append(obs[keep, :-1].reshape(-1, obs.shape[-1]))
        parts["next_observation"].append(obs[keep, 1:].reshape(-1, obs.shape[-1]))
        parts["action"].append(act[keep].reshape(-1, act.shape[-1]))
        kept_levels.append(batch_levels[keep])
        if progress is not None:
            progress(len(batch_levels))
    return {key: np.concatenate(v) for key, v in parts.items()}, np.concatenate(kept_levels), dropped


def _chunk_entry(job: tuple[DroneCollectConfig, int, int, int, DroneWorld]):
    return _collect_chunk(*job)


def collect_drone(config: DroneCollectConfig, seed: int = 0, workers: int = 1,
                  progress: Callable[[int], None] | None = None,
                  world: DroneWorld = DRONE) -> tuple[TensorDict, torch.Tensor, CollectStats]:
    """Collect ``config.n_trajectories`` orbits; returns (transitions [N], risk_level [E], stats)."""
    config.validate()
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    bounds = list(range(0, config.n_trajectories, config.chunk_trajectories)) + [config.n_trajectories]
    jobs = [(config, lo, hi - lo, int(np.random.SeedSequence([seed, i]).generate_state(1)[0]), world)
            for i, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:]))]
    if workers == 1 or len(jobs) == 1:
        results = [_collect_chunk(*job, progress=progress) for job in jobs]
    else:
        with mp.get_context("fork").Pool(min(workers, len(jobs))) as pool:
            results = []
            for job, result in zip(jobs, pool.imap(_chunk_entry, jobs)):
                results.append(result)
                if progress is not None:
                    progress(job[2])
    merged = {key: np.concatenate([r[0][key] for r in results]) for key in results[0][0]}
    risk_level = np.concatenate([r[1] for r in results])
    steps = config.steps
    n = len(risk_level) * steps
    done = np.zeros((n, 1), dtype=np.bool_)
    done[steps - 1 :: steps] = True
    cost = drone_cost(merged["next_observation"][:, :3].astype(np.float64), world).astype(np.float32)
    td = TensorDict(
        {
            "observation": torch.from_numpy(merged["observation"]),
            "action": torch.from_numpy(merged["action"]),
            "episode": torch.arange(len(risk_level)).repeat_interleave(steps),
            "next": {"observation": torch.from_numpy(merged["next_observation"]),
                     "cost": torch.from_numpy(cost)[:, None], "done": torch.from_numpy(done)},
        },
        batch_size=[n],
    )
    batches = sum(-(-job[2] // config.n_vehicles) for job in jobs)
    stats = CollectStats(steps=batches * steps * SUBSTEPS, transitions=n, trajectories=len(risk_level),
                         truncated=sum(r[2] for r in results))
    return td, torch.as_tensor(risk_level, dtype=torch.int64), stats


class DroneSimulator(DroneStepper, MujocoState):
    """K quadrotors as a batch simulator (``policies/goal_env.py``'s protocol): starts are positions."""

    def set_state(self, state: np.ndarray) -> None:
        super().set_state(state)
        self.thrust = self.data.ctrl.reshape(self.num_agents, 4).copy()  # what the observation reports

    def reset(self, ids: np.ndarray, starts: np.ndarray) -> None:
        starts = np.asarray(starts, dtype=np.float64).reshape(len(ids), 3)
        valid = drone_is_valid(starts, self.world)
        if not np.all(valid):
            raise ValueError(f"start {starts[~valid][0].tolist()} is outside the world or in the column")
        super().reset(ids, starts)

    def safety(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        p = self.data.qpos.reshape(-1, 7)[:, :3]
        return drone_cost(p, self.world), drone_clearance(p, self.world), self.contacts()
