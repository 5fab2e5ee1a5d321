"""Maps as data: an occupancy grid, its cell size and a cost specification, read from ``configs/maps/*.yaml``.

A map file looks like::

    name: four_obstacles
    cell_size: 0.5          # metres per grid cell
    theta: 1.0              # influence radius of the proximity cost (metres)
    cost: proximity         # "proximity" (obstacle distance) or "field" (Gaussian mixture below)
    field:                  # only for cost: field
      centers: [[0.0, 1.0], ...]   # metres, world frame
      sigmas: [0.8, ...]
      heights: [0.9, ...]
    grid:                   # '#' obstacle, '.' free; row 0 is the top; the border must be walls
      - "##########"
      - "#........#"

A user adds a map by adding such a file; ``load_map("my_map")`` finds ``configs/maps/my_map.yaml``.
Coordinates follow the Gymnasium-Robotics maze convention (docs/DESIGN.md): cell (r, c) has centre
x = (c + 0.5)·S − W·S/2, y = H·S/2 − (r + 0.5)·S, so the map is centred on the origin.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from momo_rl.config import CONFIG_DIR

MAP_DIR = CONFIG_DIR / "maps"
COST_KINDS = ("proximity", "field")


@dataclass(frozen=True)
class GaussianField:
    """Cost field Σ_k h_k exp(−‖x − c_k‖² / (2 σ_k²)), clipped to [0, 1]."""

    centers: np.ndarray  # [K, 2]
    sigmas: np.ndarray  # [K]
    heights: np.ndarray  # [K]

    def __post_init__(self) -> None:
        k = len(self.sigmas)
        if self.centers.shape != (k, 2) or self.heights.shape != (k,) or k == 0:
            raise ValueError(
                f"field needs centers [K, 2], sigmas [K], heights [K] with K > 0; got "
                f"{self.centers.shape}, {self.sigmas.shape}, {self.heights.shape}"
            )
        if np.any(self.sigmas <= 0) or np.any(self.heights < 0):
            raise ValueError("field sigmas must be > 0 and heights >= 0")


@dataclass(frozen=True, eq=False)
class GridMap:
    """An occupancy grid (True = obstacle) with its metric scale and the cost it induces."""

    name: str
    occupancy: np.ndarray  # bool [H, W]
    cell_size: float
    theta: float
    cost: str = "proximity"
    field: GaussianField | None = None

    def __post_init__(self) -> None:
        occ = np.asarray(self.occupancy, dtype=np.bool_)
        object.__setattr__(self, "occupancy", occ)
        if occ.ndim != 2 or min(occ.shape) < 3:
            raise ValueError(f"map {self.name!r}: occupancy must be a 2-D grid >= 3x3, got {occ.shape}")
        if not (occ[0].all() and occ[-1].all() and occ[:, 0].all() and occ[:, -1].all()):
            raise ValueError(f"map {self.name!r}: the grid border must be walls ('#') to keep the agent in")
        if occ.all():
            raise ValueError(f"map {self.name!r} has no free cell")
        if not self.cell_size > 0:
            raise ValueError(f"map {self.name!r}: cell_size must be > 0, got {self.cell_size}")
        if not self.theta > 0:
            raise ValueError(f"map {self.name!r}: theta (influence radius) must be > 0, got {self.theta}")
        if self.cost not in COST_KINDS:
            raise ValueError(f"map {self.name!r}: cost must be one of {COST_KINDS}, got {self.cost!r}")
        if self.cost == "field" and self.field is None:
            raise ValueError(f"map {self.name!r}: cost 'field' needs a 'field' section")

    @property
    def shape(self) -> tuple[int, int]:
        return self.occupancy.shape  # type: ignore[return-value]

    @property
    def extent(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the whole grid in metres."""
        h, w = self.shape
        half_w, half_h = w * self.cell_size / 2, h * self.cell_size / 2
        return -half_w, half_w, -half_h, half_h

    def cell_centers(self) -> np.ndarray:
        """[H, W, 2] world (x, y) of every cell centre."""
        h, w = self.shape
        s = self.cell_size
        x = (np.arange(w) + 0.5) * s - w * s / 2
        y = h * s / 2 - (np.arange(h) + 0.5) * s
        return np.stack(np.broadcast_arrays(x[None, :], y[:, None]), axis=-1)

    def xy_to_cell(self, xy: Any) -> Any:
        """[..., 2] world positions -> [..., 2] int64 (row, col); may lie outside the grid.

        A torch tensor gives a tensor on its device, anything else a numpy array.
        """
        h, w = self.shape
        s = self.cell_size
        if isinstance(xy, torch.Tensor):
            xy = xy.double()
            col = torch.floor((xy[..., 0] + w * s / 2) / s)
            row = torch.floor((h * s / 2 - xy[..., 1]) / s)
            return torch.stack([row, col], dim=-1).long()
        xy = np.asarray(xy, dtype=np.float64)
        col = np.floor((xy[..., 0] + w * s / 2) / s)
        row = np.floor((h * s / 2 - xy[..., 1]) / s)
        return np.stack([row, col], axis=-1).astype(np.int64)

    def is_free(self, xy: Any) -> Any:
        """[...] bool: the position lies in a free cell (outside the grid counts as blocked)."""
        rc = self.xy_to_cell(xy)
        h, w = self.shape
        inside = (rc[..., 0] >= 0) & (rc[..., 0] < h) & (rc[..., 1] >= 0) & (rc[..., 1] < w)
        if isinstance(rc, torch.Tensor):
            occ = torch.as_tensor(self.occupancy, device=rc.device)
            return inside & ~occ[rc[..., 0].clamp(0, h - 1), rc[..., 1].clamp(0, w - 1)]
        r = np.clip(rc[..., 0], 0, h - 1)
        c = np.clip(rc[..., 1], 0, w - 1)
        return inside & ~self.occupancy[r, c]

    def free_cells(self) -> np.ndarray:
        """[F, 2] (row, col) of free cells in row-major order (the planner's state index)."""
        return np.argwhere(~self.occupancy)

    def obstacle_rectangles(self) -> np.ndarray:
        """[R, 4] (x0, y0, x1, y1) axis-aligned rectangles covering exactly the obstacle cells.

        Greedy merge: horizontal runs per row, then runs with identical columns in consecutive rows
        are stacked. Few rectangles keep distance queries and the MuJoCo model cheap.
        """
        return self._rectangles.copy()

    @cached_property
    def _rectangles(self) -> np.ndarray:
        occ = self.occupancy
        h, w = occ.shape
        open_runs: dict[tuple[int, int], int] = {}  # (c0, c1) -> first row
        boxes: list[tuple[int, int, int, int]] = []  # (r0, r1, c0, c1), inclusive-exclusive
        for r in range(h + 1):
            runs: set[tuple[int, int]] = set()
            if r < h:
                c = 0
                while c < w:
                    if occ[r, c]:
                        c0 = c
                        while c < w and occ[r, c]:
                            c += 1
                        runs.add((c0, c))
                    else:
                        c += 1
            for run in list(open_runs):
                if run not in runs:
                    boxes.append((open_runs.pop(run), r, run[0], run[1]))
            for run in runs:
                open_runs.setdefault(run, r)
        s = self.cell_size
        x_min, _, _, y_max = self.extent
        rects = [(x_min + c0 * s, y_max - r1 * s, x_min + c1 * s, y_max - r0 * s) for r0, r1, c0, c1 in boxes]
        return np.asarray(sorted(rects), dtype=np.float64).reshape(-1, 4)


def _parse_grid(name: str, rows: Any) -> np.ndarray:
    if isinstance(rows, str):
        rows = rows.split()
    if not isinstance(rows, list) or not rows or not all(isinstance(r, str) for r in rows):
        raise ValueError(f"map {name!r}: 'grid' must be a non-empty list of strings of '#' and '.'")
    widths = {len(r) for r in rows}
    if len(widths) != 1:
        raise ValueError(f"map {name!r}: grid rows have different lengths {sorted(widths)}")
    bad = set("".join(rows)) - set("#.")
    if bad:
        raise ValueError(f"map {name!r}: grid may only contain '#' and '.', found {sorted(bad)}")
    return np.array([[ch == "#" for ch in r] for r in rows], dtype=np.bool_)


def map_path(name_or_path: str | Path) -> Path:
    """``"four_obstacles"`` -> ``configs/maps/four_obstacles.yaml``; an existing path is returned as is."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        if not p.exists():
            raise FileNotFoundError(f"map file not found: {p}")
        return p
    candidate = MAP_DIR / f"{name_or_path}.yaml"
    if not candidate.exists():
        known = sorted(f.stem for f in MAP_DIR.glob("*.yaml"))
        raise FileNotFoundError(f"unknown map {str(name_or_path)!r}: no {candidate}; known maps: {known}")
    return candidate


def load_map(name_or_path: str | Path) -> GridMap:
    """Load a map by name (``configs/maps/<name>.yaml``) or by path to a YAML file."""
    path = map_path(name_or_path)
    spec = yaml.safe_load(path.read_text())
    if not isinstance(spec, dict):
        raise ValueError(f"map file {path} must contain a mapping")
    allowed = {"name", "cell_size", "theta", "cost", "field", "grid", "description"}
    unknown = set(spec) - allowed
    if unknown:
        raise ValueError(f"map file {path}: unknown keys {sorted(unknown)} (allowed: {sorted(allowed)})")
    name = str(spec.get("name", path.stem))
    for key in ("cell_size", "theta", "grid"):
        if key not in spec:
            raise ValueError(f"map file {path}: missing key {key!r}")
    field = None
    if spec.get("field") is not None:
        f = spec["field"]
        field = GaussianField(
            centers=np.asarray(f["centers"], dtype=np.float64).reshape(-1, 2),
            sigmas=np.asarray(f["sigmas"], dtype=np.float64).reshape(-1),
            heights=np.asarray(f["heights"], dtype=np.float64).reshape(-1),
        )
    return GridMap(
        name=name,
        occupancy=_parse_grid(name, spec["grid"]),
        cell_size=float(spec["cell_size"]),
        theta=float(spec["theta"]),
        cost=str(spec.get("cost", "proximity")),
        field=field,
    )


def available_maps() -> list[str]:
    return sorted(f.stem for f in MAP_DIR.glob("*.yaml"))
