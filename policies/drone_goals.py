"""Goals for a Drone tracker: short legs through the region the dataset flies, never through the column.

The Drone's goal-reaching task (``policies/goal_env.py`` with ``env.kind=drone``) samples starts uniformly
(by area, then height) in the annulus round the column that the dataset's orbits and approaches cover,
and each goal ``min_distance``..``max_distance`` metres away in a uniform 3-D direction, inside the same
region and with the straight leg clear of the column. A plan's legs are of this kind: the closed loop
feeds the tracker a carrot at most ``lookahead`` (1 m) ahead, and a leg that would cut the column is
taken round it by the ``geometry_detour`` layer, not by the tracker.
"""

from __future__ import annotations

import numpy as np

from momo_rl.envs.drone import DRONE, DroneWorld

__all__ = ["DroneGoalSampler", "leg_column_distance"]

REGION_RADIUS = (0.7, 2.7)  # m from the column axis: orbits 0.9-2.4 m and their approaches
REGION_HEIGHT = (0.4, 2.3)  # m: orbit heights 0.8-2.0 m, starts 0.5-2.2 m
LEG_MARGIN = 0.05  # m of air between the vehicle's sphere and the column along a training leg
ROUNDS = 100  # rejection-sampling rounds before a goal falls back to its start


def leg_column_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Horizontal distance from the column axis to the segment a → b ([n, 3], [n, 3] -> [n])."""
    d = b[:, :2] - a[:, :2]
    t = np.clip(-(a[:, :2] * d).sum(1) / np.maximum((d * d).sum(1), 1e-12), 0.0, 1.0)
    return np.linalg.norm(a[:, :2] + t[:, None] * d, axis=1)


class DroneGoalSampler:
    """Starts in the flown region; goals a short, column-free leg away (module docstring)."""

    def __init__(self, min_distance: float, max_distance: float, world: DroneWorld = DRONE) -> None:
        if not 0 < min_distance <= max_distance:
            raise ValueError(f"need 0 < min_distance <= max_distance, got {min_distance}..{max_distance}")
        self.world = world
        self.min_distance, self.max_distance = float(min_distance), float(max_distance)
        self.clear = world.theta + world.vehicle_radius + LEG_MARGIN

    def _inside(self, p: np.ndarray) -> np.ndarray:
        r = np.hypot(p[:, 0], p[:, 1])
        return ((r >= REGION_RADIUS[0]) & (r <= REGION_RADIUS[1])
                & (p[:, 2] >= REGION_HEIGHT[0]) & (p[:, 2] <= REGION_HEIGHT[1]))

    def starts(self, n: int, rng: np.random.Generator) -> np.ndarray:
        r = np.sqrt(rng.uniform(REGION_RADIUS[0] ** 2, REGION_RADIUS[1] ** 2, n))
        phi = rng.uniform(-np.pi, np.pi, n)
        z = rng.uniform(*REGION_HEIGHT, n)
        return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)

    def goals(self, starts: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """One goal per start ([n, 3] -> [n, 3]); one not found in ``ROUNDS`` draws is its start."""
        starts = np.asarray(starts, dtype=np.float64).reshape(-1, 3)
        goals, todo = starts.copy(), np.arange(len(starts))
        for _ in range(ROUNDS):
            if len(todo) == 0:
                break
            direction = rng.normal(size=(len(todo), 3))
            direction /= np.linalg.norm(direction, axis=1, keepdims=True)
            dist = rng.uniform(self.min_distance, self.max_distance, len(todo))
            cand = starts[todo] + dist[:, None] * direction
            ok = self._inside(cand) & (leg_column_distance(starts[todo], cand) >= self.clear)
            goals[todo[ok]] = cand[ok]
            todo = todo[~ok]
        return goals

    def strata(self, starts: np.ndarray, goals: np.ndarray) -> dict[str, np.ndarray]:
        """Goals by distance from the start, three equal bins of [min_distance, max_distance]."""
        dist = np.linalg.norm(np.asarray(goals) - np.asarray(starts), axis=1)
        edges = np.linspace(self.min_distance, self.max_distance, 4)
        upper = edges[1:].copy()
        upper[-1] = np.inf
        return {f"{lo:.1f}-{hi:.1f}m": (dist >= lo) & (dist < u)
                for lo, hi, u in zip(edges[:-1], edges[1:], upper, strict=True)}
