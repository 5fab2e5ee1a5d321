"""Execution layers: what may stand between a decoded plan and the tracker that drives it.

A layer turns plans (start [B, g], waypoints [B, n, g], goal [B, g] in planning coordinates) into the
waypoints a tracker follows ([B, m, g], padded by repeating each plan's last waypoint, with ``lengths``
[B]). It is handed each plan's preference only so that a test can prove it ignores it: a layer that
claims ``reads_preference = False`` must return bit-identical output for every preference
(:func:`check_preference_agnostic`), and the closed loop reports, beside every result, the fixed-plan and
IvI controls that would expose a layer adding a preference of its own.

* :class:`AsDecoded` (``"none"``): the plan as decoded.
* :class:`GridDetour` (``"grid_detour"``): a leg whose straight segment comes closer than ``clearance``
  to an obstacle is replaced by the shortest 8-connected path on the occupancy grid between the cells of
  its two ends (no corner cutting), shortened by keeping only the cell centres needed to stay
  ``pull_clearance`` clear. It uses the map, never a Δ label or the preference.
* :class:`GeometryDetour` (``"geometry_detour"``): a leg that comes closer than ``clearance`` to an
  obstacle gets the environment's own detour points (``EnvSpec.detour``; the Drone: tangents and an arc
  round the column). It uses the world's geometry, never a Δ label or the preference.
* :class:`DeltaMatchedRepair` (``reads_preference = True``): the earlier repair that swaps blocked legs
  for held-out passages chosen by their trajectories' Δ labels (``momo_rl.planning.refine``). It reads
  the preference by design, so it is not an execution layer but the "retrieval" baseline.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from momo_rl.envs.costs import segment_clearance
from momo_rl.planning.refine import Demonstrations, RefineConfig, refine_plans

__all__ = ["AsDecoded", "DeltaMatchedRepair", "ExecutionLayer", "GridDetour", "check_preference_agnostic",
           "GeometryDetour", "LegDetour", "make_layer", "pad_plans"]


class ExecutionLayer:
    """Base class: ``layer(start, waypoints, goal, preference) -> (waypoints [B, m, g], lengths [B])``."""

    name = "base"
    reads_preference = False

    def __call__(self, start: Tensor, waypoints: Tensor, goal: Tensor, preference: Tensor
                 ) -> tuple[Tensor, Tensor]:
        if waypoints.dim() != 3 or start.shape != goal.shape or start.shape != (waypoints.shape[0],
                                                                                 waypoints.shape[2]):
            raise ValueError(f"need start, goal [B, g] and waypoints [B, n, g]: {tuple(start.shape)}, "
                             f"{tuple(goal.shape)}, {tuple(waypoints.shape)}")
        if preference.reshape(-1).shape[0] != start.shape[0]:
            raise ValueError(f"preference must have {start.shape[0]} values, got {preference.numel()}")
        return self.apply(start, waypoints, goal, preference.reshape(-1))

    def apply(self, start: Tensor, waypoints: Tensor, goal: Tensor, preference: Tensor
              ) -> tuple[Tensor, Tensor]:
        raise NotImplementedError


def pad_plans(plans: list[Tensor]) -> tuple[Tensor, Tensor]:
    """Waypoint lists [n_b, g] (n_b ≥ 1) -> padded [B, max n_b, g] (last waypoint repeated), lengths [B]."""
    lengths = torch.tensor([len(p) for p in plans])
    n = int(lengths.max())
    return torch.stack([torch.cat([p, p[-1:].expand(n - len(p), -1)]) for p in plans]), lengths


class AsDecoded(ExecutionLayer):
    name = "none"

    def apply(self, start, waypoints, goal, preference):
        return waypoints, torch.full((waypoints.shape[0],), waypoints.shape[1], dtype=torch.long)


class LegDetour(ExecutionLayer):
    """Base of the layers that keep a plan's waypoints and insert detour points into its blocked legs: a
    subclass says which legs are blocked (``_blocked``) and how to go round (``_detour``), from the world's
    geometry only."""

    dtype = torch.float32  # the precision the layer's geometry works in

    def _blocked(self, a: Tensor, b: Tensor) -> Tensor:
        """[S, g], [S, g] -> [S] bool: the legs a→b that come too close to an obstacle."""
        raise NotImplementedError

    def _detour(self, a: Tensor, b: Tensor) -> Tensor:
        """[g], [g] -> the points [k, g] (k may be 0) that take a blocked leg a→b round the obstacle."""
        raise NotImplementedError

    def apply(self, start, waypoints, goal, preference):
        plans = torch.cat([start[:, None], waypoints, goal[:, None]], dim=1).to("cpu", self.dtype)
        g = plans.shape[-1]
        blocked = self._blocked(plans[:, :-1].reshape(-1, g), plans[:, 1:].reshape(-1, g))
        blocked = blocked.reshape(len(plans), -1)
        out = []
        for plan, bad in zip(plans, blocked):
            pieces = [plan[:1]]
            for leg in range(len(plan) - 1):
                if bad[leg]:
                    pieces.append(self._detour(plan[leg], plan[leg + 1]))
                pieces.append(plan[leg + 1 : leg + 2])
            joined = torch.cat(pieces)
            out.append(joined[1:-1] if len(joined) > 2 else plan[-1:])
        padded, lengths = pad_plans(out)
        return padded.to(waypoints.device, waypoints.dtype), lengths


class GridDetour(LegDetour):
    """Blocked legs -> shortest grid path between their cells (module docstring). Preference-agnostic."""

    name = "grid_detour"

    def __init__(self, grid_map: Any, clearance: float = 0.1, pull_clearance: float = 0.2) -> None:
        from policies.grid_planner import build_graph  # the grid search lives with the planners

        if not (clearance >= 0 and pull_clearance >= 0):
            raise ValueError(f"clearances must be >= 0 metres, got {clearance}, {pull_clearance}")
        self.grid_map, self.clearance, self.pull_clearance = grid_map, clearance, pull_clearance
        self.graph = build_graph(grid_map)
        rows, cols = self.graph.cells[:, 0], self.graph.cells[:, 1]
        self.centers = torch.as_tensor(grid_map.cell_centers()[rows, cols], dtype=torch.float32)
        self._memo: dict[tuple[float, ...], Tensor] = {}

    def _state(self, xy: Tensor) -> int:
        """The free cell holding xy, or the nearest free cell centre when xy lies in a blocked one."""
        r, c = (int(v) for v in self.grid_map.xy_to_cell(xy.double().numpy()))
        h, w = self.graph.index.shape
        if 0 <= r < h and 0 <= c < w and self.graph.index[r, c] >= 0:
            return int(self.graph.index[r, c])
        return int((self.centers - xy).norm(dim=-1).argmin())

    def _cells(self, s: int, t: int) -> list[int]:
        """Greedy descent on the BFS distances: a shortest 8-connected path of states from s to t."""
        if not np.isfinite(self.graph.distance[s, t]):
            return []
        path = [s]
        while path[-1] != t:
            nxt = self.graph.successors[path[-1]]
            path.append(int(nxt[np.argmin(self.graph.distance[nxt, t])]))
        return path

    def _pull(self, points: Tensor) -> Tensor:
        """Keep the fewest points of a path (ends included) whose straight joins stay pull_clearance clear."""
        kept, i = [0], 0
        while i < len(points) - 1:
            ahead = torch.arange(i + 1, len(points))
            ok = segment_clearance(points[i].expand(len(ahead), -1), points[ahead], self.grid_map) \
                >= self.pull_clearance
            ok[0] = True  # neighbouring cell centres are always joined
            i = int(ahead[ok.nonzero().max()])
            kept.append(i)
        return points[kept]

    def _detour(self, a: Tensor, b: Tensor) -> Tensor:
        key = (*a.tolist(), *b.tolist())
        if key not in self._memo:
            cells = self._cells(self._state(a), self._state(b))
            if not cells:
                self._memo[key] = a.new_zeros(0, a.shape[0])
            else:
                inner = self.centers[cells]
                self._memo[key] = self._pull(torch.cat([a[None], inner, b[None]]))[1:-1]
        return self._memo[key]

    def _blocked(self, a: Tensor, b: Tensor) -> Tensor:
        return segment_clearance(a, b, self.grid_map) < self.clearance


class DeltaMatchedRepair(ExecutionLayer):
    """Held-out passages chosen by Δ label for blocked legs: the "retrieval" baseline (reads Δ)."""

    name = "delta_matched_repair"
    reads_preference = True

    def __init__(self, demonstrations: Demonstrations, grid_map: Any,
                 config: RefineConfig | None = None) -> None:
        self.demonstrations, self.grid_map = demonstrations, grid_map
        self.config = config or RefineConfig(goal_dims=(0, 1))

    def apply(self, start, waypoints, goal, preference):
        out = refine_plans(start.float().cpu(), waypoints.float().cpu(), goal.float().cpu(), preference.cpu(),
                           self.demonstrations, self.grid_map, self.config)
        return out.waypoints.to(waypoints.device, waypoints.dtype), out.lengths


def make_layer(name: str, grid_map: Any, demonstrations: Demonstrations | None = None,
               spec: Any = None) -> ExecutionLayer:
    """``"none"`` | ``"grid_detour"`` (a Point map) | ``"geometry_detour"`` (a spec with a detour) |
    ``"delta_matched_repair"`` (needs demonstrations in plan coords)."""
    if name == "none":
        return AsDecoded()
    if name == "geometry_detour":
        if spec is None:
            raise ValueError("geometry_detour needs an environment spec")
        return GeometryDetour(spec)
    if name == "grid_detour":
        return GridDetour(grid_map)
    if name == "delta_matched_repair":
        if demonstrations is None:
            raise ValueError("delta_matched_repair needs demonstrations")
        return DeltaMatchedRepair(demonstrations, grid_map)
    raise ValueError(f"unknown execution layer {name!r}: none | grid_detour | geometry_detour | "
                     "delta_matched_repair")


def check_preference_agnostic(layer: ExecutionLayer, start: Tensor, waypoints: Tensor, goal: Tensor,
                              preferences: tuple[float, ...] = (0.0, 0.5, 1.0)) -> bool:
    """True when the layer's output for these plans is bit-identical at every preference."""
    outs = [layer(start, waypoints, goal, torch.full((start.shape[0],), p)) for p in preferences]
    return all(torch.equal(o[0], outs[0][0]) and torch.equal(o[1], outs[0][1]) for o in outs[1:])


class GeometryDetour(LegDetour):
    """Blocked legs -> the environment's own detour round its obstacles (``EnvSpec.detour``), e.g. the
    Drone's tangent-and-arc path round the column. Uses the world's geometry only, never Δ."""

    name = "geometry_detour"
    dtype = torch.float64

    def __init__(self, spec: Any, clearance: float = 0.1) -> None:
        if spec.detour is None:
            raise ValueError(f"environment {spec.name!r} offers no detour (EnvSpec.detour is None)")
        if not clearance >= 0:
            raise ValueError(f"clearance must be >= 0 metres, got {clearance}")
        self.spec, self.clearance = spec, clearance

    def _blocked(self, a: Tensor, b: Tensor) -> Tensor:
        return self.spec.segment_clearance(a, b) < self.clearance

    def _detour(self, a: Tensor, b: Tensor) -> Tensor:
        points = np.asarray(self.spec.detour(a.numpy(), b.numpy()))
        return torch.as_tensor(points, dtype=a.dtype).reshape(-1, a.shape[-1])
