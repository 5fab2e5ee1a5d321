"""Risk-weighted grid planning by the paper's recipe (appendix "Dataset Generation").

States are the free cells of the occupancy grid, 8 actions (cardinal and intercardinal; a diagonal move
needs both adjacent orthogonal cells free, so paths never cut an obstacle corner), deterministic moves
(a blocked move stays put). With d_b the BFS hop distance between cells and δ(s) the map's per-state
risk at the cell centre (obstacle proximity (1 − d_o/θ)·1(d_o < θ), or the cost field's value),

    R(s, a, g; w) = −[1 + max(0, d_b(s′, g) − d_b(s, g)) + w · δ(s)].

Q-iteration (γ = 0.99) runs for all goals at once on a [F, G] value table and stops when the largest
change is below ``tol`` (D4RL's fixed 50 sweeps only propagate ≈ 50 cells). The greedy rollout
of the converged values gives the cell waypoints; ties are broken at random so that equally good routes
all appear in the data. Memory is O(8·F²) for F free cells (≈ 5 MB at F = 400; 3 GB at F = 10,000).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import shortest_path

from momo_rl.envs.costs import risk_cost
from momo_rl.envs.maps import GridMap

# (drow, dcol): E, NE, N, NW, W, SW, S, SE
MOVES = np.array([(0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1), (1, 0), (1, 1)], dtype=np.int64)


@dataclass
class GridGraph:
    """Free cells of a map, their 8-connected moves and all-pairs BFS distances."""

    cells: np.ndarray  # [F, 2] (row, col)
    index: np.ndarray  # [H, W] int: state index of a free cell, -1 for obstacles
    successors: np.ndarray  # [F, 8] state after each move (itself when the move is blocked)
    distance: np.ndarray  # [F, F] float32 BFS hop distance d_b; inf between disconnected cells
    risk: np.ndarray  # [F] δ at each cell centre

    @property
    def n_states(self) -> int:
        return len(self.cells)

    def state_of(self, rc: np.ndarray) -> np.ndarray:
        """[..., 2] (row, col) -> [...] state index; ValueError for a blocked or outside cell."""
        rc = np.asarray(rc, dtype=np.int64)
        h, w = self.index.shape
        inside = (rc[..., 0] >= 0) & (rc[..., 0] < h) & (rc[..., 1] >= 0) & (rc[..., 1] < w)
        s = np.where(inside, self.index[np.clip(rc[..., 0], 0, h - 1), np.clip(rc[..., 1], 0, w - 1)], -1)
        if np.any(s < 0):
            bad = rc[s < 0].reshape(-1, 2)[0].tolist()
            raise ValueError(f"cell {bad} is not a free cell of the map")
        return s


def build_graph(grid_map: GridMap) -> GridGraph:
    occ = grid_map.occupancy
    free = ~occ
    if not free.any():
        raise ValueError(f"map {grid_map.name!r} has no free cell")
    cells = np.argwhere(free)
    h, w = occ.shape
    index = -np.ones((h, w), dtype=np.int64)
    index[cells[:, 0], cells[:, 1]] = np.arange(len(cells))

    def is_free(r: np.ndarray, c: np.ndarray) -> np.ndarray:
        ok = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        return ok & free[np.clip(r, 0, h - 1), np.clip(c, 0, w - 1)]

    r, c = cells[:, 0:1], cells[:, 1:2]
    nr, nc = r + MOVES[None, :, 0], c + MOVES[None, :, 1]
    valid = is_free(nr, nc) & is_free(nr, c) & is_free(r, nc)  # diagonal: both orthogonal cells free
    own = np.arange(len(cells))[:, None]
    successors = np.where(valid, index[np.clip(nr, 0, h - 1), np.clip(nc, 0, w - 1)], own)

    src = np.broadcast_to(own, valid.shape)[valid]
    adjacency = coo_matrix((np.ones(len(src)), (src, successors[valid])), shape=(len(cells),) * 2).tocsr()
    distance = shortest_path(adjacency, method="D", unweighted=True).astype(np.float32)  # BFS per source

    centers = grid_map.cell_centers()[cells[:, 0], cells[:, 1]]
    risk = np.asarray(risk_cost(centers, grid_map), dtype=np.float32)
    return GridGraph(cells=cells, index=index, successors=successors, distance=distance, risk=risk)


def detour_penalty(graph: GridGraph) -> np.ndarray:
    """[F, 8, G] max(0, d_b(s′, g) − d_b(s, g)); disconnected pairs get 0 (they are never planned)."""
    d = np.where(np.isfinite(graph.distance), graph.distance, 0.0).astype(np.float32)
    return np.maximum(d[graph.successors] - d[:, None, :], 0.0)


def q_iteration(
    graph: GridGraph,
    risk_weight: float,
    gamma: float = 0.99,
    tol: float = 1e-4,
    max_iters: int | None = None,
    penalty: np.ndarray | None = None,
) -> tuple[np.ndarray, int]:
    """Converged values V [F, G] (V(g, g) = 0, the goal absorbs) and the number of sweeps taken.

    ``penalty`` (from :func:`detour_penalty`) may be passed to share it across risk levels.
    """
    if not (np.isfinite(risk_weight) and risk_weight >= 0):
        raise ValueError(f"risk weight must be a finite number >= 0, got {risk_weight}")
    if not 0 < gamma < 1:
        raise ValueError(f"gamma must be in (0, 1), got {gamma}")
    f = graph.n_states
    pen = detour_penalty(graph) if penalty is None else penalty
    # A blocked move would let the agent stand still forever at a bounded discounted cost, which beats
    # reaching the goal once w·δ is large: moves must change the cell.
    blocked = (graph.successors == np.arange(f)[:, None])[:, :, None]
    pen = np.where(blocked, np.float32(np.inf), pen)
    step_cost = (1.0 + risk_weight * graph.risk).astype(np.float32)[:, None]  # action-independent part
    reachable = np.isfinite(graph.distance)
    goal = np.eye(f, dtype=np.bool_)
    values = np.zeros((f, f), dtype=np.float32)
    max_iters = max_iters or 20 * f
    for sweep in range(1, max_iters + 1):
        q = gamma * values[graph.successors] - pen  # [F, 8, G]
        new = q.max(axis=1) - step_cost
        new[goal] = 0.0
        change = np.abs(new - values)[reachable].max()
        values = new
        if change < tol:
            return values, sweep
    raise RuntimeError(f"Q-iteration did not converge in {max_iters} sweeps (last change {change:.2e})")


class GridPlanner:
    """Greedy cell paths of the converged risk-weighted Q-iteration, one value table per risk weight."""

    def __init__(self, grid_map: GridMap, risk_weights: list[float] | tuple[float, ...], gamma: float = 0.99):
        if len(risk_weights) == 0:
            raise ValueError("at least one risk weight is needed")
        self.grid_map = grid_map
        self.graph = build_graph(grid_map)
        self.gamma = gamma
        self.risk_weights = [float(w) for w in risk_weights]
        self._penalty = detour_penalty(self.graph)
        self.values = [q_iteration(self.graph, w, gamma, penalty=self._penalty)[0] for w in self.risk_weights]

    def paths(
        self, start_cells: np.ndarray, goal_cells: np.ndarray, level: np.ndarray, rng: np.random.Generator
    ) -> list[np.ndarray]:
        """Greedy cell paths [(L_i, 2) (row, col)] from each start to each goal under its risk level."""
        g = self.graph
        s = g.state_of(start_cells)
        goal = g.state_of(goal_cells)
        level = np.asarray(level, dtype=np.int64)
        if np.any((level < 0) | (level >= len(self.values))):
            raise ValueError(f"risk level indices must be in [0, {len(self.values)}), got {np.unique(level)}")
        unreachable = ~np.isfinite(g.distance[s, goal])
        if np.any(unreachable):
            i = int(np.argmax(unreachable))
            raise ValueError(
                f"goal cell {g.cells[goal[i]].tolist()} is unreachable from {g.cells[s[i]].tolist()}"
            )
        n = len(s)
        trace = [s.copy()]
        active = s != goal
        while active.any():
            if len(trace) > g.n_states:  # an optimal path visits each cell at most once
                raise ValueError(
                    "greedy rollout loops instead of reaching the goal: with discount "
                    f"{self.gamma} a risk weight in {self.risk_weights} makes wandering in safe cells "
                    "cheaper than reaching a risky goal; lower the weight or raise gamma"
                )
            a_idx = np.flatnonzero(active)
            succ = g.successors[s[a_idx]]  # [A, 8]
            q = np.empty((len(a_idx), 8), dtype=np.float32)
            for lv, values in enumerate(self.values):
                m = level[a_idx] == lv
                if m.any():
                    gm = goal[a_idx][m]
                    q[m] = self.gamma * values[succ[m], gm[:, None]] - self._penalty[s[a_idx][m], :, gm]
            q[succ == s[a_idx, None]] = -np.inf  # blocked moves
            ties = q >= q.max(axis=1, keepdims=True) - 1e-5
            choice = np.argmax(ties * rng.random(ties.shape), axis=1)
            s = s.copy()
            s[a_idx] = succ[np.arange(len(a_idx)), choice]
            trace.append(s.copy())
            active = s != goal
        states = np.stack(trace, axis=1)  # [n, T]
        out = []
        for i in range(n):
            stop = int(np.argmax(states[i] == goal[i]))
            out.append(g.cells[states[i, : stop + 1]])
        return out
