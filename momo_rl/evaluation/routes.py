"""Route choice: which passage a plan (or an executed rollout) takes between a start and a goal.

Each map may have a route file ``configs/routes/<map>.yaml``: families of queries whose start lies in one
box and goal in another, joined by a short route through a narrow, risky passage and by longer routes with
clearance. A passage is marked by a *gate*, a segment across it from obstacle to obstacle (or obstacle to
border). A path is

* ``"risky"`` when it crosses a risky gate (the short passage),
* ``"safe"`` when it crosses a safe gate and no risky one,
* ``"other"`` when it crosses neither: it cut through an obstacle or wandered off (never counted safe).

Positions are world metres in the planning coordinates (x, y for the Point maps). The file format::

    families:
      - name: gap                      # a label for the family
        start: [x0, y0, x1, y1]        # box the starts are drawn from (free positions, clearance >= margin)
        goal: [x0, y0, x1, y1]
        queries: 20                    # how many start-goal pairs (seeded)
        risky: [[[x0, y0], [x1, y1]]]  # gates across the short risky passage(s)
        safe: [[[x0, y0], [x1, y1]], ...]
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

ROUTE_DIR = Path(__file__).resolve().parents[2] / "configs" / "routes"
LABELS = ("risky", "safe", "other")
START_MARGIN = 0.3  # metres of clearance a drawn start or goal keeps from obstacles


@dataclass(frozen=True)
class RouteFamily:
    name: str
    start_box: tuple[float, float, float, float]
    goal_box: tuple[float, float, float, float]
    queries: int
    risky: np.ndarray  # [R, 2, 2] gate segments
    safe: np.ndarray  # [S, 2, 2]


@dataclass
class RouteQueries:
    """Start-goal pairs of route families: ``start``/``goal`` [Q, 2] positions, ``family`` [Q] index."""

    families: list[RouteFamily]
    start: np.ndarray
    goal: np.ndarray
    family: np.ndarray

    def __len__(self) -> int:
        return int(self.start.shape[0])


def _box(value: Any, where: str) -> tuple[float, float, float, float]:
    box = np.asarray(value, dtype=np.float64).reshape(-1)
    if box.shape != (4,) or not (box[0] < box[2] and box[1] < box[3]):
        raise ValueError(f"{where}: a box is [x0, y0, x1, y1] with x0 < x1, y0 < y1, got {value}")
    return tuple(float(v) for v in box)  # type: ignore[return-value]


def _gates(value: Any, where: str) -> np.ndarray:
    gates = np.asarray(value if value is not None else [], dtype=np.float64)
    if gates.size == 0:
        return np.zeros((0, 2, 2))
    if gates.ndim != 3 or gates.shape[1:] != (2, 2):
        raise ValueError(f"{where}: gates are a list of segments [[x0, y0], [x1, y1]], got {value}")
    return gates


def load_routes(name_or_path: str | Path) -> list[RouteFamily]:
    """The route families of a map (by map name: ``configs/routes/<name>.yaml``, or a YAML path);
    ``[]`` when the map has no route file."""
    path = Path(name_or_path)
    if path.suffix not in (".yaml", ".yml"):
        path = ROUTE_DIR / f"{name_or_path}.yaml"
    if not path.is_file():
        return []
    spec = yaml.safe_load(path.read_text()) or {}
    families = []
    for i, f in enumerate(spec.get("families", [])):
        where = f"{path} family {i}"
        risky = _gates(f.get("risky"), where)
        if len(risky) == 0:
            raise ValueError(f"{where}: needs at least one risky gate")
        families.append(
            RouteFamily(
                name=str(f.get("name", f"family{i}")),
                start_box=_box(f["start"], where),
                goal_box=_box(f["goal"], where),
                queries=int(f.get("queries", 20)),
                risky=risky,
                safe=_gates(f.get("safe"), where),
            )
        )
    return families


def _draw(
    box: tuple[float, float, float, float], count: int, clearance: Any, rng: np.random.Generator, where: str
) -> np.ndarray:
    """``count`` positions uniform in ``box`` whose obstacle clearance is at least START_MARGIN."""
    lo, hi = np.array(box[:2]), np.array(box[2:])
    out: list[np.ndarray] = []
    for _ in range(100):
        xy = lo + rng.random((4 * count, 2)) * (hi - lo)
        out.extend(xy[np.asarray(clearance(xy)) >= START_MARGIN])
        if len(out) >= count:
            return np.asarray(out[:count])
    raise ValueError(f"{where}: fewer than {count} positions with {START_MARGIN} m clearance in box {box}")


def sample_route_queries(families: list[RouteFamily], clearance: Any, seed: int = 0) -> RouteQueries:
    """Seeded start-goal pairs of every family; ``clearance`` maps positions [N, 2] to obstacle distance."""
    rng = np.random.default_rng(seed)
    starts, goals, index = [], [], []
    for i, f in enumerate(families):
        starts.append(_draw(f.start_box, f.queries, clearance, rng, f"route family {f.name} start"))
        goals.append(_draw(f.goal_box, f.queries, clearance, rng, f"route family {f.name} goal"))
        index.append(np.full(f.queries, i))
    if not families:
        return RouteQueries([], np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, dtype=np.int64))
    return RouteQueries(families, np.concatenate(starts), np.concatenate(goals), np.concatenate(index))


def _cross(o: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ax, ay = a[..., 0] - o[..., 0], a[..., 1] - o[..., 1]
    bx, by = b[..., 0] - o[..., 0], b[..., 1] - o[..., 1]
    return ax * by - ay * bx


def crosses(paths: np.ndarray, gates: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """[P, V, 2] polylines × [G, 2, 2] gates -> [P] bool: some leg properly intersects some gate.

    ``valid`` [P, V - 1] masks legs (padding of rollouts of different lengths)."""
    if len(gates) == 0:
        return np.zeros(paths.shape[0], dtype=bool)
    p, q = paths[:, :-1, None, :], paths[:, 1:, None, :]  # [P, L, 1, 2]
    a, b = gates[None, None, :, 0], gates[None, None, :, 1]  # [1, 1, G, 2]
    d1, d2 = _cross(a, b, p), _cross(a, b, q)
    d3, d4 = _cross(p, q, a), _cross(p, q, b)
    hit = (d1 * d2 < 0) & (d3 * d4 <= 0)
    hit = hit.any(-1)
    if valid is not None:
        hit &= valid
    return hit.any(-1)


def classify(paths: np.ndarray, family: RouteFamily, valid: np.ndarray | None = None) -> np.ndarray:
    """[P, V, 2] polylines of one family's queries -> [P] labels "risky" | "safe" | "other"."""
    paths = np.asarray(paths, dtype=np.float64)[..., :2]
    risky = crosses(paths, family.risky, valid)
    safe = crosses(paths, family.safe, valid)
    return np.where(risky, "risky", np.where(safe, "safe", "other"))


def route_summary(labels: np.ndarray, deltas: list[float]) -> dict[str, Any]:
    """Labels [Q, K] of Q route queries at K preferences -> per-Δ route fractions and route change.

    ``route_change_frac``: share of queries whose route at the lowest Δ differs from the highest Δ's;
    ``safe_to_risky_frac``: share going safe at the lowest and risky at the highest Δ (the intended switch).
    """
    labels = np.asarray(labels)
    lo, hi = int(np.argmin(deltas)), int(np.argmax(deltas))
    by_delta = {}
    for j, d in enumerate(deltas):
        by_delta[f"{d:.6g}"] = {name: float((labels[:, j] == name).mean()) for name in LABELS}
    return {
        "queries": int(labels.shape[0]),
        "safe_route_frac": {f"{d:.6g}": by_delta[f"{d:.6g}"]["safe"] for d in deltas},
        "risky_route_frac": {f"{d:.6g}": by_delta[f"{d:.6g}"]["risky"] for d in deltas},
        "other_route_frac": {f"{d:.6g}": by_delta[f"{d:.6g}"]["other"] for d in deltas},
        "route_change_frac": float((labels[:, lo] != labels[:, hi]).mean()),
        "route_by_query": {
            f"{deltas[lo]:.6g}": labels[:, lo].tolist(),
            f"{deltas[hi]:.6g}": labels[:, hi].tolist(),
        },
        "safe_to_risky_frac": float(((labels[:, lo] == "safe") & (labels[:, hi] == "risky")).mean()),
    }


def _in_box(points: np.ndarray, box: tuple[float, float, float, float]) -> np.ndarray:
    x, y = points[..., 0], points[..., 1]
    return (x > box[0]) & (x < box[2]) & (y > box[1]) & (y < box[3])


def route_demonstrations(positions: Any, starts: Any, lengths: Any, delta: Any, family: RouteFamily,
                         bins: int = 5) -> list[dict[str, Any]]:
    """How often a dataset demonstrates a route family, by the trajectories' Δ labels.

    A trajectory demonstrates the family when it enters the start box and later the goal box; its route
    is :func:`classify` of the stretch from its first start-box step to its last goal-box step. ``positions``
    [N, 2] are the steps' planning positions, ``starts`` / ``lengths`` [E] each trajectory's rows, ``delta``
    [E] its label. Returns one row per Δ bin (``bins`` equal bins of [0, 1], the last one closed):
    ``{"delta": [lo, hi], "trajectories", "demonstrations", "risky", "safe", "other"}``. A planner that
    only reproduces demonstrated behaviour can reach a route at a Δ only where this count is not zero;
    anything else it must stitch from pieces of other trajectories.
    """
    p = np.asarray(np.asarray(positions)[:, :2], dtype=np.float64)  # slice first: N may be millions
    starts, lengths = np.asarray(starts, dtype=np.int64), np.asarray(lengths, dtype=np.int64)
    delta = np.asarray(delta, dtype=np.float64).reshape(-1)
    if not (starts.shape == lengths.shape == delta.shape):
        raise ValueError(f"starts, lengths and delta need one entry per trajectory, got shapes "
                         f"{starts.shape}, {lengths.shape}, {delta.shape}")
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}")
    in_start, in_goal = _in_box(p, family.start_box), _in_box(p, family.goal_box)
    label = np.full(len(starts), "", dtype=object)
    for t, (s, n) in enumerate(zip(starts, lengths)):
        first = np.flatnonzero(in_start[s : s + n])
        last = np.flatnonzero(in_goal[s : s + n])
        if first.size and last.size and first[0] < last[-1]:
            label[t] = classify(p[s + first[0] : s + last[-1] + 1][None], family)[0]
    which = np.minimum((delta * bins).astype(np.int64), bins - 1)
    rows = []
    for b in range(bins):
        mine = label[which == b]
        row = {"delta": [b / bins, (b + 1) / bins], "trajectories": int(mine.size),
               "demonstrations": int((mine != "").sum())}
        row.update({name: int((mine == name).sum()) for name in LABELS})
        rows.append(row)
    return rows
