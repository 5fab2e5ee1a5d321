"""Stochastic PD waypoint follower for the Point agent, batched over K agents (numpy).

D4RL's maze controller, whose defaults the paper does not state: a = clip(kp·(w − pos) − kd·vel + ε,
−1, 1), ε ~ N(0, noise²), with kp = 10, kd = 1, noise 0.5; the agent moves to the next waypoint once it
is within ``switch_radius`` (in cell units) of the current one; intermediate waypoints are jittered
inside their cell so that many distinct trajectories follow one cell path. The same class, with
``noise=0``, is the reference tracker for planned waypoints.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np


def pd_action(
    target: np.ndarray, pos: np.ndarray, vel: np.ndarray, kp: float = 10.0, kd: float = 1.0
) -> np.ndarray:
    """[..., 2] deterministic PD force toward ``target``, clipped to the action box [−1, 1]."""
    return np.clip(kp * (target - pos) - kd * vel, -1.0, 1.0)


@dataclass
class PDConfig:
    kp: float = 10.0
    kd: float = 1.0
    noise: float = 0.5  # std of the Gaussian action noise
    switch_radius: float = 0.1  # cell units: advance to the next waypoint inside this distance
    jitter: float = 0.5  # intermediate waypoints uniform in ±jitter/2 of a cell around its centre

    def validate(self) -> None:
        if self.kp <= 0 or self.kd < 0 or self.noise < 0 or self.switch_radius <= 0:
            raise ValueError(f"PD gains/noise/switch radius out of range: {self}")
        if not 0 <= self.jitter <= 1:
            raise ValueError(f"jitter must be in [0, 1] (fraction of a cell), got {self.jitter}")


class WaypointFollower:
    """K agents, each following its own list of waypoints with a noisy PD controller.

    ``assign(agent_ids, waypoints)`` gives agents new waypoint lists ([L, 2] world positions, the last one
    the goal); ``__call__(pos, vel)`` returns the [K, 2] actions and advances waypoints that were reached.
    """

    def __init__(
        self,
        n_agents: int,
        cell_size: float,
        config: PDConfig | None = None,
        seed: int | None = None,
        rng: np.random.Generator | None = None,
    ) -> None:
        self.config = config or PDConfig()
        self.config.validate()
        self.n_agents = n_agents
        self.cell_size = float(cell_size)
        self.rng = rng if rng is not None else np.random.default_rng(seed)
        self._waypoints: list[np.ndarray] = [np.zeros((1, 2))] * n_agents
        self.index = np.zeros(n_agents, dtype=np.int64)
        self.target = np.zeros((n_agents, 2))
        self.last = np.ones(n_agents, dtype=np.bool_)

    def jitter(self, waypoints: np.ndarray) -> np.ndarray:
        """Jitter all but the last waypoint inside its cell (the last is the exact goal)."""
        out = np.array(waypoints, dtype=np.float64, copy=True)
        half = self.config.jitter * self.cell_size / 2
        if len(out) > 1 and half > 0:
            out[:-1] += self.rng.uniform(-half, half, size=(len(out) - 1, 2))
        return out

    def assign(
        self, agent_ids: Sequence[int] | np.ndarray, waypoints: Sequence[np.ndarray], jitter: bool = True
    ) -> None:
        for k, w in zip(agent_ids, waypoints, strict=True):
            w = np.asarray(w, dtype=np.float64).reshape(-1, 2)
            if len(w) == 0:
                raise ValueError("a waypoint list needs at least one waypoint (the goal)")
            self._waypoints[k] = self.jitter(w) if jitter else w
            self.index[k] = 0
            self.target[k] = self._waypoints[k][0]
            self.last[k] = len(w) == 1

    def __call__(self, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        c = self.config
        reached = ~self.last & (np.linalg.norm(pos - self.target, axis=-1) < c.switch_radius * self.cell_size)
        for k in np.flatnonzero(reached):
            self.index[k] += 1
            w = self._waypoints[k]
            self.target[k] = w[self.index[k]]
            self.last[k] = self.index[k] == len(w) - 1
        a = c.kp * (self.target - pos) - c.kd * vel
        if c.noise > 0:
            a = a + self.rng.normal(0.0, c.noise, size=a.shape)
        return np.clip(a, -1.0, 1.0)
