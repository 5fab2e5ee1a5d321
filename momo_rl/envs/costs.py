"""Per-state risk costs δ(s) and the obstacle distance d_o, batched, for numpy arrays and torch tensors.

Every function takes positions ``xy [..., 2]`` (world metres) and returns ``[...]`` of the same array type
(a torch tensor stays on its device and keeps its floating dtype), so planning and evaluation can cost
arbitrary states with the exact function the environment reports in ``info["cost"]``.

- ``obstacle_distance``: exact Euclidean distance from the agent centre to the nearest obstacle surface
  (the merged obstacle rectangles of the map, border walls included); 0 inside an obstacle.
- ``segment_clearance``: the smallest obstacle distance along straight segments (a plan's legs).
- ``risk_cost``: proximity maps δ = (1 − d_o/θ)·1(d_o < θ) ∈ [0, 1]; field maps the Gaussian-mixture value.
"""

from __future__ import annotations

from typing import Any, TypeVar

import numpy as np
import torch

from momo_rl.envs.maps import GaussianField, GridMap

Array = TypeVar("Array", np.ndarray, torch.Tensor)

# Points per chunk: bounds the [chunk, R] intermediate of the point-to-rectangle distances.
CHUNK = 1 << 16


def _check_xy(xy: Any) -> np.ndarray | torch.Tensor:
    if not isinstance(xy, (np.ndarray, torch.Tensor)):
        xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim == 0 or xy.shape[-1] != 2:
        raise ValueError(f"positions must have shape [..., 2], got {tuple(xy.shape)}")
    if isinstance(xy, np.ndarray) and not np.issubdtype(xy.dtype, np.floating):
        xy = xy.astype(np.float64)
    if isinstance(xy, torch.Tensor) and not xy.is_floating_point():
        xy = xy.double()
    return xy


def _rect_distance_np(xy: np.ndarray, rects: np.ndarray) -> np.ndarray:
    flat = xy.reshape(-1, 2)
    out = np.empty(len(flat), dtype=flat.dtype)
    r = rects.astype(flat.dtype)
    for i in range(0, len(flat), CHUNK):
        p = flat[i : i + CHUNK, None, :]  # [n, 1, 2]
        dx = np.maximum(np.maximum(r[None, :, 0] - p[..., 0], p[..., 0] - r[None, :, 2]), 0.0)
        dy = np.maximum(np.maximum(r[None, :, 1] - p[..., 1], p[..., 1] - r[None, :, 3]), 0.0)
        out[i : i + CHUNK] = np.sqrt((dx * dx + dy * dy).min(axis=1))
    return out.reshape(xy.shape[:-1])


def _rect_distance_torch(xy: torch.Tensor, rects: np.ndarray) -> torch.Tensor:
    flat = xy.reshape(-1, 2)
    r = torch.as_tensor(rects, dtype=flat.dtype, device=flat.device)
    chunks = []
    for i in range(0, flat.shape[0], CHUNK):
        p = flat[i : i + CHUNK, None, :]
        dx = torch.clamp(torch.maximum(r[None, :, 0] - p[..., 0], p[..., 0] - r[None, :, 2]), min=0.0)
        dy = torch.clamp(torch.maximum(r[None, :, 1] - p[..., 1], p[..., 1] - r[None, :, 3]), min=0.0)
        chunks.append(torch.sqrt((dx * dx + dy * dy).amin(dim=1)))
    out = torch.cat(chunks) if chunks else flat.new_zeros(0)
    return out.reshape(xy.shape[:-1])


def obstacle_distance(xy: Array, grid_map: GridMap) -> Array:
    """[..., 2] -> [...]: distance from each position to the nearest obstacle surface (metres)."""
    xy = _check_xy(xy)
    rects = grid_map.obstacle_rectangles()
    if isinstance(xy, torch.Tensor):
        return _rect_distance_torch(xy, rects)
    return _rect_distance_np(xy, rects)


def segment_clearance(
    a: torch.Tensor, b: torch.Tensor, grid_map: GridMap, spacing: float = 0.05
) -> torch.Tensor:
    """[S, 2], [S, 2] -> [S]: min obstacle distance over points at most ``spacing`` apart on each segment a→b.

    Exact at the sample points; between them the true minimum is at most ``spacing / 2`` lower.
    """
    if a.shape != b.shape or a.dim() != 2 or a.shape[-1] != 2:
        raise ValueError(f"segments need a, b of one shape [S, 2], got {tuple(a.shape)}, {tuple(b.shape)}")
    points = segment_points(a, b, spacing)  # [S, k, 2]
    if points.shape[0] == 0:
        return a.new_zeros(0)
    return obstacle_distance(points, grid_map).amin(dim=1)


def segment_points(a: torch.Tensor, b: torch.Tensor, spacing: float = 0.05) -> torch.Tensor:
    """[S, P], [S, P] -> [S, k, P]: points at most ``spacing`` apart on each segment a→b, both ends
    included (k the same for every segment, set by the longest; k >= 2)."""
    if not spacing > 0:
        raise ValueError(f"spacing must be > 0, got {spacing}")
    if a.shape[0] == 0:
        return a.new_zeros(0, 2, a.shape[-1])
    k = int(torch.ceil((b - a).norm(dim=-1).max() / spacing).item()) + 1
    t = torch.linspace(0.0, 1.0, max(k, 2), dtype=a.dtype, device=a.device)[None, :, None]
    return a[:, None] + t * (b - a)[:, None]


def proximity_cost(distance: Array, theta: float) -> Array:
    """δ = (1 − d/θ)·1(d < θ): 1 on an obstacle surface, falling linearly to 0 at the influence radius."""
    if not theta > 0:
        raise ValueError(f"influence radius theta must be > 0, got {theta}")
    if isinstance(distance, torch.Tensor):
        return torch.clamp(1.0 - distance / theta, min=0.0)
    return np.maximum(1.0 - np.asarray(distance) / theta, 0.0)


def field_value(xy: Array, field: GaussianField) -> Array:
    """[..., 2] -> [...]: Σ_k h_k exp(−‖x − c_k‖²/(2σ_k²)), clipped to [0, 1]."""
    xy = _check_xy(xy)
    if isinstance(xy, torch.Tensor):
        kw = {"dtype": xy.dtype, "device": xy.device}
        c, s, h = (torch.as_tensor(a, **kw) for a in (field.centers, field.sigmas, field.heights))
        d2 = ((xy[..., None, :] - c) ** 2).sum(-1)
        return torch.clamp((h * torch.exp(-d2 / (2 * s**2))).sum(-1), 0.0, 1.0)
    c, s, h = (a.astype(xy.dtype) for a in (field.centers, field.sigmas, field.heights))
    d2 = ((xy[..., None, :] - c) ** 2).sum(-1)
    return np.clip((h * np.exp(-d2 / (2 * s**2))).sum(-1), 0.0, 1.0)


def risk_cost(xy: Array, grid_map: GridMap) -> Array:
    """Per-state cost δ(xy) of the map: obstacle proximity or the cost field's value."""
    if grid_map.cost == "field":
        assert grid_map.field is not None
        return field_value(xy, grid_map.field)
    return proximity_cost(obstacle_distance(xy, grid_map), grid_map.theta)
