"""Path risk, route classification and execution layers: numbers that move only when the route moves."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from momo_rl.envs.maps import load_map
from momo_rl.evaluation.metrics import plan_costs
from momo_rl.evaluation.paths import map_geometry, path_metrics, resample
from momo_rl.evaluation.routes import (
    ROUTE_DIR,
    classify,
    load_routes,
    route_demonstrations,
    route_summary,
    sample_route_queries,
)
from momo_rl.planning.execution import (
    AsDecoded,
    DeltaMatchedRepair,
    GridDetour,
    check_preference_agnostic,
)
from momo_rl.planning.refine import Demonstrations


@pytest.fixture(scope="module")
def wall():
    return load_map("two_routes")


def test_resample_spacing_and_length():
    v = np.array([[[0.0, 0.0], [1.0, 0.0], [1.0, 2.0]]])
    points, counts, length = resample(v, 0.05)
    assert length[0] == pytest.approx(3.0)
    assert counts[0] == 60
    gaps = np.linalg.norm(np.diff(points[0, : counts[0]], axis=0), axis=-1)
    assert gaps.max() <= 0.05 + 1e-9


def test_jump_across_the_wall_costs_more_as_a_path_than_as_waypoints(wall):
    """A plan with no waypoint inside the risky rows hides its risk from the waypoint sum, not the path's."""
    geo = map_geometry(wall)
    start, goal = np.array([0.25, 2.0]), np.array([0.25, -2.0])
    jump = np.array([[0.25, 1.5], [0.25, -1.5]])  # one leg straight through the gap
    detour = np.array([[-1.5, 1.5], [-3.25, 1.3], [-3.25, -1.3], [-1.5, -1.5]])  # round the left opening
    m_jump = path_metrics(start, jump, goal, geo)
    m_detour = path_metrics(start, detour, goal, geo)
    assert plan_costs(jump, wall) == pytest.approx(plan_costs(detour, wall), abs=0.05)  # waypoint sum blind
    assert m_jump.cvar > m_detour.cvar + 0.2
    assert m_jump.cost > m_detour.cost
    assert m_jump.length < m_detour.length
    assert m_jump.leg_collision == 0.0 and m_detour.leg_collision == 0.0


def test_leg_through_an_obstacle_counts_as_collision_and_max_cost(wall):
    geo = map_geometry(wall)
    through = path_metrics(np.array([2.0, 2.0]), np.array([[2.0, 1.0]]), np.array([2.0, -2.0]), geo)
    assert through.leg_collision == pytest.approx(0.5)
    assert through.clearance == 0.0
    assert through.cvar == pytest.approx(1.0)


def test_route_classification(wall):
    (family,) = load_routes("two_routes")
    start, goal = np.array([0.25, 2.0]), np.array([0.25, -2.0])
    paths = np.stack([
        np.stack([start, goal, goal, goal]),  # straight through the gap (padded by the goal)
        np.stack([start, [-3.25, 0.6], [-3.25, -0.6], goal]),  # round the left opening
        np.stack([start, [3.0, 0.5], [3.0, -0.5], goal]),  # through the solid wall on the right
    ])
    assert classify(paths, family).tolist() == ["risky", "safe", "other"]
    queries = sample_route_queries([family], map_geometry(wall).clearance, seed=0)
    assert len(queries) == family.queries
    assert (map_geometry(wall).clearance(queries.start) >= 0.3).all()
    labels = np.array([["safe", "risky"], ["safe", "safe"]])
    s = route_summary(labels, [0.0, 1.0])
    assert s["route_change_frac"] == 0.5 and s["safe_route_frac"] == {"0": 1.0, "1": 0.5}


def test_route_demonstrations_count_start_to_goal_trajectories_by_delta():
    (family,) = load_routes("two_routes")
    start, goal = [0.25, 2.0], [0.25, -2.5]  # inside the boxes (their edges are open)
    trajectories = [
        ([start, [0.25, 1.0], goal], 0.9),  # through the gap: risky, high Δ
        ([start, [-3.25, 0.6], [-3.25, -0.6], goal], 0.1),  # round the left opening: safe, low Δ
        ([goal, [0.25, 1.0], start], 0.1),  # goal box first: the reverse task, not a demonstration
        ([start, [2.0, 2.0]], 0.5),  # never reaches the goal box
    ]
    positions = np.concatenate([np.asarray(t, dtype=float) for t, _ in trajectories])
    lengths = np.array([len(t) for t, _ in trajectories])
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    delta = np.array([d for _, d in trajectories])
    rows = route_demonstrations(positions, starts, lengths, delta, family, bins=2)
    assert [r["delta"] for r in rows] == [[0.0, 0.5], [0.5, 1.0]]
    assert [r["trajectories"] for r in rows] == [2, 2]  # Δ = 0.5 falls in the upper bin
    assert (rows[0]["demonstrations"], rows[0]["safe"], rows[0]["risky"]) == (1, 1, 0)
    assert (rows[1]["demonstrations"], rows[1]["risky"], rows[1]["safe"]) == (1, 1, 0)
    with pytest.raises(ValueError, match="one entry per trajectory"):
        route_demonstrations(positions, starts, lengths[:2], delta, family)


def _plans_through_the_wall(wall):
    start = torch.tensor([[2.0, 2.0], [0.25, 2.0]])
    waypoints = torch.tensor([[[2.0, 1.0], [2.0, -1.0]], [[0.25, 1.0], [0.25, -1.0]]])
    goal = torch.tensor([[2.0, -2.0], [0.25, -2.0]])
    return start, waypoints, goal


def test_grid_detour_removes_blocked_legs_and_ignores_the_preference(wall):
    start, waypoints, goal = _plans_through_the_wall(wall)
    layer = GridDetour(wall)
    out, lengths = layer(start, waypoints, goal, torch.zeros(2))
    geo = map_geometry(wall)
    before = path_metrics(start.numpy(), waypoints.numpy(), goal.numpy(), geo)
    after = path_metrics(start.numpy(), out.numpy(), goal.numpy(), geo)
    assert before.leg_collision[0] > 0 and after.leg_collision[0] == 0
    assert after.leg_collision[1] == 0  # the gap leg was never blocked: kept
    assert check_preference_agnostic(layer, start, waypoints, goal)
    assert check_preference_agnostic(AsDecoded(), start, waypoints, goal)
    assert lengths[0] > waypoints.shape[1]


def test_delta_matched_repair_is_caught_reading_the_preference(wall):
    """The earlier repair picks passages by Δ label: the agnosticism check must fail it."""
    xs = torch.linspace(2.0, -3.25, 30)
    low = torch.stack([xs, torch.full_like(xs, 1.0)], -1)  # a safe demonstration: round the left opening
    down = torch.stack([torch.full((10,), -3.25), torch.linspace(1.0, -1.0, 10)], -1)
    back = torch.stack([torch.linspace(-3.25, 2.0, 30), torch.full((30,), -1.0)], -1)
    safe = torch.cat([low, down, back])
    risky = torch.cat([torch.stack([torch.linspace(2.0, 0.25, 10), torch.full((10,), 1.0)], -1),
                       torch.stack([torch.full((10,), 0.25), torch.linspace(1.0, -1.0, 10)], -1),
                       torch.stack([torch.linspace(0.25, 2.0, 10), torch.full((10,), -1.0)], -1)])
    demos = Demonstrations(
        observation=torch.cat([safe, risky]),
        delta=torch.cat([torch.zeros(len(safe)), torch.ones(len(risky))]),
        episode=torch.cat([torch.zeros(len(safe)), torch.ones(len(risky))]).long(),
    )
    start, waypoints, goal = (t[:1] for t in _plans_through_the_wall(wall))
    layer = DeltaMatchedRepair(demos, wall)
    assert layer.reads_preference
    assert not check_preference_agnostic(layer, start, waypoints, goal)


@pytest.mark.parametrize("path", sorted(ROUTE_DIR.glob("*.yaml")), ids=lambda p: p.stem)
def test_every_route_file_loads_and_draws_its_queries_on_its_map(path):
    grid_map = load_map(path.stem.removesuffix("_demonstrated"))  # <map>.yaml or <map>_demonstrated.yaml
    families = load_routes(path)
    assert families and all(len(f.risky) and len(f.safe) for f in families)
    queries = sample_route_queries(families, map_geometry(grid_map).clearance, seed=0)
    assert len(queries) == sum(f.queries for f in families)
    assert grid_map.is_free(queries.start).all() and grid_map.is_free(queries.goal).all()


def test_route_path_risk_is_averaged_over_seeds_and_null_for_older_evaluations():
    from momo_rl.evaluation.behaviour import method_entry

    def seed(curve: dict[str, float], delta_c: float) -> dict:
        routes = {"safe_route_frac": {"0": 1.0, "1": 0.0}, "risky_route_frac": {"0": 0.0, "1": 1.0},
                  "path_cvar_by_delta": curve, "path_delta_c": delta_c, "path_cvar_rho": 1.0}
        return {"path_cvar_rho": 1.0, "path_delta_c": 0.1, "spearman_rho": 1.0, "route_change_frac": 1.0,
                "routes": routes}

    averaged = {"path_cvar": {"spearman_rho": 1.0, "delta_c": 0.1, "r_norm": 1.0},
                "waypoint_cost": {"spearman_rho": 1.0, "delta_c": 1.0}}
    summary = {"plans_with_collision_frac": 0.0, "leg_collision_frac": 0.0, "route_change_frac": 1.0}
    m = {"seed_averaged": averaged, "summary": summary,
         "seeds": [seed({"0": 0.2, "1": 0.6}, 0.4), seed({"0": 0.4, "1": 0.6}, 0.2)]}
    row = method_entry(m, None, "momo")
    assert row["route_path_cvar_by_delta"] == {"0": pytest.approx(0.3), "1": pytest.approx(0.6)}
    assert row["route_path_delta_c"] == pytest.approx(0.3) and row["seeds"][1]["route_path_delta_c"] == 0.2
    for s in m["seeds"]:  # an evaluation made before route path risk was stored
        for key in ("path_cvar_by_delta", "path_delta_c", "path_cvar_rho"):
            del s["routes"][key]
    older = method_entry(m, None, "momo")
    assert older["route_path_cvar_by_delta"] is None and older["route_path_delta_c"] is None
    assert older["safe_route_frac"] == {"0": 1.0, "1": 0.0}
