"""Grid planning, the PD follower and batched collection."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from momo_rl.envs import load_map, risk_cost
from momo_rl.envs.maps import GridMap
from policies.collect import CollectConfig, collect
from policies.grid_planner import MOVES, GridPlanner, build_graph, detour_penalty, q_iteration
from policies.pd import PDConfig, WaypointFollower, pd_action


def _grid(rows: list[str], cell_size: float = 1.0, theta: float = 1.5) -> GridMap:
    return GridMap("test", np.array([[ch == "#" for ch in r] for r in rows]), cell_size, theta)


# A wall with a one-cell gap near the top (short, risky) and an open passage at the bottom (long, safe).
GAP_MAP = [
    "###########",
    "#.........#",
    "#....#....#",
    "#....#....#",
    "#.........#",
    "#....#....#",
    "#....#....#",
    "#....#....#",
    "#....#....#",
    "#.........#",
    "#.........#",
    "#.........#",
    "###########",
]


def test_bfs_distances_and_no_corner_cutting() -> None:
    m = _grid(["#####", "#..##", "#.#.#", "##..#", "#####"])
    g = build_graph(m)
    s = {tuple(rc): i for i, rc in enumerate(g.cells.tolist())}
    # (1,1) -> (2,3): the diagonal (1,2)->(2,3) is allowed only if (1,3) and (2,2) are free: (2,2) is not.
    assert g.distance[s[(1, 1)], s[(1, 2)]] == 1
    assert not np.isfinite(g.distance[s[(1, 1)], s[(2, 3)]]), "only reachable by cutting corners"
    assert g.distance[s[(2, 3)], s[(3, 2)]] == 2, "the diagonal would clip the block at (2, 2)"
    for i, (r, c) in enumerate(g.cells):
        for k, (dr, dc) in enumerate(MOVES):
            j = g.successors[i, k]
            if j != i and dr != 0 and dc != 0:
                assert not m.occupancy[r + dr, c] and not m.occupancy[r, c + dc]


def test_bfs_matches_manual_count_on_open_grid() -> None:
    m = _grid(["#######", "#.....#", "#.....#", "#.....#", "#######"])
    g = build_graph(m)
    rc = g.cells
    cheb = np.abs(rc[:, None] - rc[None]).max(-1)  # 8-connected open grid: Chebyshev distance
    np.testing.assert_array_equal(g.distance, cheb)


def test_q_iteration_converges_to_the_bellman_fixed_point() -> None:
    g = build_graph(_grid(GAP_MAP))
    pen = detour_penalty(g)
    for w in (0.0, 5.0):
        v, sweeps = q_iteration(g, w, penalty=pen)
        assert sweeps > 5
        blocked = (g.successors == np.arange(g.n_states)[:, None])[:, :, None]
        q = np.where(blocked, -np.inf, 0.99 * v[g.successors] - pen) - (1 + w * g.risk)[:, None, None]
        target = q.max(1)
        np.fill_diagonal(target, 0.0)
        np.testing.assert_allclose(v, target, atol=1e-3)


def test_risk_weight_changes_the_route() -> None:
    m = _grid(GAP_MAP)
    planner = GridPlanner(m, [0.0, 20.0])
    start, goal = np.array([[2, 2]]), np.array([[2, 8]])
    rng = np.random.default_rng(0)
    fast = planner.paths(start, goal, np.array([0]), rng)[0]
    safe = planner.paths(start, goal, np.array([1]), rng)[0]
    g = planner.graph
    assert len(fast) - 1 == g.distance[g.state_of(start)[0], g.state_of(goal)[0]], "w = 0: a shortest path"
    assert len(safe) > len(fast)
    risk = dict(zip(map(tuple, g.cells.tolist()), g.risk))
    assert max(risk[tuple(c)] for c in safe) < max(risk[tuple(c)] for c in fast)
    assert not any(tuple(c) == (4, 5) for c in safe), "the risk-averse route avoids the gap"
    for path in (fast, safe):  # consecutive cells are 8-neighbours
        assert np.abs(np.diff(path, axis=0)).max() == 1


def test_planner_errors() -> None:
    m = _grid(["#######", "#..#..#", "#######"])
    planner = GridPlanner(m, [0.0])
    with pytest.raises(ValueError, match="unreachable"):
        planner.paths(np.array([[1, 1]]), np.array([[1, 5]]), np.array([0]), np.random.default_rng(0))
    with pytest.raises(ValueError, match="not a free cell"):
        planner.paths(np.array([[0, 0]]), np.array([[1, 2]]), np.array([0]), np.random.default_rng(0))
    with pytest.raises(ValueError, match="no free cell"):
        GridPlanner(GridMap("full", np.ones((3, 3), bool), 1.0, 1.0), [0.0])
    with pytest.raises(ValueError, match="risk weight"):
        q_iteration(build_graph(m), -1.0)


def test_pd_action_and_follower() -> None:
    a = pd_action(np.array([[1.0, 0.0]]), np.zeros((1, 2)), np.array([[0.0, 5.0]]))
    np.testing.assert_allclose(a, [[1.0, -1.0]])
    f = WaypointFollower(2, cell_size=1.0, config=PDConfig(noise=0.0, jitter=0.0), seed=0)
    f.assign([0, 1], [np.array([[1.0, 0.0], [2.0, 0.0]]), np.array([[0.0, 3.0]])])
    pos = np.array([[0.95, 0.0], [0.0, 0.0]])  # agent 0 is inside the switch radius of waypoint 0
    act = f(pos, np.zeros((2, 2)))
    assert f.index.tolist() == [1, 0]
    np.testing.assert_allclose(act, [[1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(ValueError, match="jitter"):
        WaypointFollower(1, 1.0, PDConfig(jitter=2.0))


def _check_layout(td, risk_level, grid_map: GridMap) -> None:
    n = td.batch_size[0]
    ep = td["episode"]
    assert td["observation"].shape == (n, 4) and td["observation"].dtype == torch.float32
    assert td["action"].shape == (n, 2) and td["action"].abs().max() <= 1
    assert td["next", "cost"].shape == (n, 1) and td["next", "done"].shape == (n, 1)
    assert ep.dtype == torch.int64 and ep[0] == 0 and set(torch.diff(ep).tolist()) <= {0, 1}
    lengths = torch.bincount(ep)
    last = torch.cumsum(lengths, 0) - 1
    done = td["next", "done"].reshape(-1)
    assert done[last].all() and done.sum() == len(lengths)
    inner = ~done[:-1]
    assert torch.equal(td["next", "observation"][:-1][inner], td["observation"][1:][inner])
    xy = td["next", "observation"][:, :2].double().numpy()
    np.testing.assert_allclose(td["next", "cost"].reshape(-1).numpy(), risk_cost(xy, grid_map), atol=1e-6)
    assert risk_level.shape == (len(lengths),)
    assert grid_map.is_free(td["observation"][:, :2].numpy()).mean() > 0.99


def test_collect_layout_goal_reaching_and_reproducibility() -> None:
    m = load_map("four_obstacles")
    cfg = CollectConfig(risk_weights=[0.0, 4.0], n_trajectories=48, n_agents=16, chunk_trajectories=20)
    td, level, stats = collect(m, cfg, seed=3)
    _check_layout(td, level, m)
    assert stats.trajectories == 48 and stats.truncated == 0
    assert torch.bincount(level).tolist() == [24, 24], "risk levels are balanced"
    assert (torch.bincount(td["episode"]) > 10).all(), "start and goal are >= 4 cells apart"
    td2, level2, _ = collect(m, cfg, seed=3)
    assert torch.equal(td["observation"], td2["observation"]) and torch.equal(level, level2)
    td3, _, _ = collect(m, cfg, seed=3, workers=2)
    assert torch.equal(td["observation"], td3["observation"]), "data must not depend on the worker count"
    td4, _, _ = collect(m, cfg, seed=4)
    assert td4.batch_size != td.batch_size or not torch.equal(td["observation"], td4["observation"])


def test_collect_starts_in_safe_cells_and_rejects_bad_config() -> None:
    m = load_map("four_obstacles")
    cfg = CollectConfig(risk_weights=[0.0], n_trajectories=20, n_agents=20, task_max_risk=0.0)
    td, _, _ = collect(m, cfg, seed=0)
    lengths = torch.bincount(td["episode"])
    first = torch.cumsum(lengths, 0) - lengths
    start_xy = td["observation"][first, :2].double().numpy()
    cells = m.cell_centers()[tuple(m.xy_to_cell(start_xy).T)]
    assert np.all(risk_cost(cells, m) == 0)
    for bad in (dict(risk_weights=[]), dict(risk_weights=[-1.0]), dict(n_agents=0), dict(task_max_risk=2.0)):
        with pytest.raises(ValueError):
            collect(m, CollectConfig(**bad), seed=0)


@pytest.mark.parametrize(
    ("name", "weights"),
    [("four_obstacles", [0, 1, 4]), ("contour", [0, 2, 5, 12]), ("apartment", [0, 2, 10])],
)
def test_routes_differ_between_risk_levels_on_the_maps(name: str, weights: list[float]) -> None:
    """On a symmetric layout all levels took the same routes. Here a higher w_Δ must give
    cell paths of lower summed risk for most start-goal pairs, and never higher."""
    m = load_map(name)
    planner = GridPlanner(m, weights)
    g = planner.graph
    rng = np.random.default_rng(0)
    pool = np.flatnonzero(g.risk <= 0.0) if m.cost == "proximity" else np.arange(g.n_states)
    s, t = rng.choice(pool, 200), rng.choice(pool, 200)
    keep = g.distance[s, t] >= 4
    s, t = s[keep], t[keep]
    risk_of = dict(zip(map(tuple, g.cells.tolist()), g.risk.tolist()))
    totals = []
    for level in range(len(weights)):
        paths = planner.paths(g.cells[s], g.cells[t], np.full(len(s), level), rng)
        totals.append(np.array([sum(risk_of[tuple(c)] for c in p[:-1]) for p in paths]))
    means = [x.mean() for x in totals]
    assert all(a > b for a, b in zip(means, means[1:])), f"mean path risk per level: {means}"
    assert (totals[-1] < totals[0] - 1e-6).mean() > 0.8
    assert not (totals[-1] > totals[0] + 1e-6).any()
