"""Plan risk as a path: what a robot on the plan's straight legs would cross, not what its waypoints sit on.

The paper costs a plan by the sum of δ at its n decoded waypoints. That number can drop without the route
changing: a plan that jumps a long leg across the risky stretch simply puts fewer waypoints in costly places.
Here a plan is the polyline start → w_1 → … → w_n → goal in the planning coordinates, resampled uniformly in
arclength (every ≤ ``spacing`` metres, midpoints of equal sub-segments) and costed there with the world's own
per-state cost δ; a point inside an obstacle costs the maximum δ. Per plan:

* ``cost``: the line integral of δ along the path (Σ δ(p_j) · L / m, units δ·metres);
* ``cvar``: CVaR_α of δ over the resampled points (``momo_rl.data.cvar.cvar``: points are equal-length
  pieces, so this is the CVaR of the risk met per metre travelled);
* ``length``: the path length in metres; ``clearance``: the smallest obstacle distance along it (0 when
  it enters an obstacle);
* ``leg_collision``: the fraction of its n + 1 legs that pass through an obstacle.

The geometry is asked through :class:`PathGeometry` (positions [..., d] → costs, distances, occupancy), so
the same code costs a 2-D Point plan and a plan in any other planning space; :func:`map_geometry` adapts a
Point ``GridMap``, :func:`spec_geometry` any environment spec (the Drone's 3-D positions).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from momo_rl.data.cvar import cvar

DEFAULT_SPACING = 0.05  # metres between resampled points (the evaluation issue's "≤ 0.05 m")
POINT_CHUNK = 1 << 18  # points per geometry call: bounds memory on long paths


class PathGeometry(Protocol):
    """What path metrics need from a world, on positions [..., d] in planning coordinates."""

    max_cost: float  # δ of a point inside an obstacle

    def cost(self, points: np.ndarray) -> np.ndarray: ...  # [..., d] -> [...] δ

    def clearance(self, points: np.ndarray) -> np.ndarray: ...  # [..., d] -> [...] metres, 0 inside

    def blocked(self, points: np.ndarray) -> np.ndarray: ...  # [..., d] -> [...] bool: inside an obstacle


@dataclass(frozen=True)
class MapGeometry:
    """:class:`PathGeometry` of a Point ``GridMap`` (δ from ``risk_cost``, occupancy from the grid)."""

    grid_map: Any
    max_cost: float = 1.0  # both Point cost kinds are clipped to [0, 1]

    def cost(self, points: np.ndarray) -> np.ndarray:
        from momo_rl.envs.costs import risk_cost

        return np.asarray(risk_cost(points, self.grid_map), dtype=np.float64)

    def clearance(self, points: np.ndarray) -> np.ndarray:
        from momo_rl.envs.costs import obstacle_distance

        return np.asarray(obstacle_distance(points, self.grid_map), dtype=np.float64)

    def blocked(self, points: np.ndarray) -> np.ndarray:
        return ~np.asarray(self.grid_map.is_free(points), dtype=bool)


def map_geometry(grid_map: Any) -> MapGeometry:
    return MapGeometry(grid_map)


@dataclass(frozen=True)
class SpecGeometry:
    """:class:`PathGeometry` of any environment spec (``momo_rl.envs.EnvSpec``): δ from the spec's cost of
    planning points, clearance from the spec's (clipped at 0), blocked where that clearance is ≤ 0 (the
    Drone: inside the column or below the floor)."""

    spec: Any
    max_cost: float = 1.0  # δ inside an obstacle; the specs' δ are clipped to [0, 1]

    def cost(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(self.spec.point_cost(np.asarray(points, dtype=np.float64)), dtype=np.float64)

    def clearance(self, points: np.ndarray) -> np.ndarray:
        distance = self.spec.clearance(np.asarray(points, dtype=np.float64))
        return np.maximum(np.asarray(distance, dtype=np.float64), 0.0)

    def blocked(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(self.spec.clearance(np.asarray(points, dtype=np.float64)), dtype=np.float64) <= 0


def spec_geometry(spec: Any) -> SpecGeometry:
    return SpecGeometry(spec, float(spec.extras.get("max_cost", 1.0)))


@dataclass
class PathMetrics:
    """Per-plan path statistics, each of the plans' batch shape (module docstring)."""

    cost: np.ndarray
    cvar: np.ndarray
    length: np.ndarray
    clearance: np.ndarray
    leg_collision: np.ndarray

    def as_dict(self) -> dict[str, np.ndarray]:
        return {
            "path_cost": self.cost,
            "path_cvar": self.cvar,
            "path_length": self.length,
            "path_clearance": self.clearance,
            "leg_collision": self.leg_collision,
        }


def polylines(start: Any, waypoints: Any, goal: Any) -> np.ndarray:
    """[..., d], [..., n, d], [..., d] -> vertices [..., n + 2, d] (start, waypoints, goal)."""
    s, w, g = (np.asarray(a, dtype=np.float64) for a in (start, waypoints, goal))
    if w.ndim < 2 or s.shape != g.shape or s.shape != w.shape[:-2] + w.shape[-1:]:
        raise ValueError(
            f"start [..., d], waypoints [..., n, d], goal [..., d] do not fit: "
            f"{s.shape}, {w.shape}, {g.shape}"
        )
    return np.concatenate([s[..., None, :], w, g[..., None, :]], axis=-2)


def _chunked(fn: Any, points: np.ndarray) -> np.ndarray:
    flat = points.reshape(-1, points.shape[-1])
    out = [fn(flat[i : i + POINT_CHUNK]) for i in range(0, len(flat), POINT_CHUNK)]
    return np.concatenate(out).reshape(points.shape[:-1]) if out else np.zeros(points.shape[:-1])


def resample(
    vertices: np.ndarray, spacing: float = DEFAULT_SPACING
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Uniform arclength resampling of polylines [P, V, d].

    Returns points [P, M, d] (midpoints of m_p equal pieces of each path, padded by repeating the last),
    counts m_p [P] (≥ 1, each piece ≤ ``spacing`` long) and lengths L_p [P].
    """
    if not spacing > 0:
        raise ValueError(f"spacing must be > 0 metres, got {spacing}")
    v = np.asarray(vertices, dtype=np.float64)
    legs = np.linalg.norm(np.diff(v, axis=1), axis=-1)  # [P, V-1]
    cum = np.concatenate([np.zeros((len(v), 1)), np.cumsum(legs, axis=1)], axis=1)  # [P, V]
    length = cum[:, -1]
    counts = np.maximum(np.ceil(length / spacing).astype(np.int64), 1)
    m = int(counts.max())
    j = np.minimum(np.arange(m)[None, :], counts[:, None] - 1)
    s = (j + 0.5) * (length / counts)[:, None]  # [P, M] arclength of each midpoint
    leg = np.clip(
        np.stack([np.searchsorted(c[1:], row, side="right") for c, row in zip(cum, s)]), 0, v.shape[1] - 2
    )
    rows = np.arange(len(v))[:, None]
    t = np.where(legs[rows, leg] > 0, (s - cum[rows, leg]) / np.maximum(legs[rows, leg], 1e-12), 0.0)
    points = v[rows, leg] + np.clip(t, 0.0, 1.0)[..., None] * (v[rows, leg + 1] - v[rows, leg])
    return points, counts, length


def _leg_collisions(vertices: np.ndarray, geometry: PathGeometry, spacing: float) -> np.ndarray:
    """[P, V, d] -> [P] fraction of legs with a sample point (≤ ``spacing`` apart) inside an obstacle."""
    from momo_rl.envs.costs import segment_points

    p, v, d = vertices.shape
    legs = torch.as_tensor(vertices)
    samples = segment_points(legs[:, :-1].reshape(-1, d), legs[:, 1:].reshape(-1, d), spacing)  # [L, k, d]
    hit = _chunked(geometry.blocked, samples.numpy()).any(-1)
    return hit.reshape(p, v - 1).mean(-1)


def path_metrics(
    start: Any,
    waypoints: Any,
    goal: Any,
    geometry: PathGeometry,
    spacing: float = DEFAULT_SPACING,
    alpha: float = 0.9,
) -> PathMetrics:
    """Path statistics of plans (module docstring): ``start`` [..., d], ``waypoints`` [..., n, d] (n ≥ 0),
    ``goal`` [..., d], all in planning coordinates; returns arrays of the batch shape ``[...]``."""
    vertices = polylines(start, waypoints, goal)
    batch = vertices.shape[:-2]
    flat = vertices.reshape(-1, *vertices.shape[-2:])
    if flat.shape[0] == 0:
        raise ValueError("no plans to cost")
    if not np.isfinite(flat).all():
        raise ValueError("plans contain NaN or inf")
    points, counts, length = resample(flat, spacing)
    blocked = _chunked(geometry.blocked, points)
    delta = np.where(blocked, geometry.max_cost, _chunked(geometry.cost, points))
    valid = np.arange(points.shape[1])[None, :] < counts[:, None]
    risk = cvar(torch.as_tensor(np.where(valid, delta, 0.0)), alpha, lengths=torch.as_tensor(counts))
    clearance = np.where(valid, _chunked(geometry.clearance, points), np.inf).min(1)
    clearance = np.minimum(clearance, _chunked(geometry.clearance, flat).min(1))
    integral = (np.where(valid, delta, 0.0).sum(1)) * length / counts
    return PathMetrics(
        cost=integral.reshape(batch),
        cvar=risk.numpy().reshape(batch),
        length=length.reshape(batch),
        clearance=np.where(blocked.any(1) & valid.any(1), 0.0, clearance).reshape(batch),
        leg_collision=_leg_collisions(flat, geometry, spacing).reshape(batch),
    )
