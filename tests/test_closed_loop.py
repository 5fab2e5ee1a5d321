"""Closed-loop rollouts: the PD tracker follows hand-made plans through the real Point env."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torchrl.envs import TransformedEnv

from momo_rl.checkpoint import CheckpointError, save_checkpoint
from momo_rl.config import to_dict
from momo_rl.data.cvar import cvar
from momo_rl.envs.costs import risk_cost
from momo_rl.envs.maps import load_map
from momo_rl.evaluation.closed_loop import summarize_closed_loop
from momo_rl.evaluation.rollouts import (
    PDTracker,
    RolloutConfig,
    Rollouts,
    WaypointFollower,
    make_tracker,
    roll_out,
)
from policies.goal_env import GoalEnvConfig, make_goal_env
from policies.sac import TRACKER_KIND, SACConfig, TrackerConfig, make_actor

# A 6 m x 6 m room (cell 0.5 m) with one 1 m x 1 m block in the middle, centred on the origin.
ROOM = """\
name: test_room
cell_size: 0.5
theta: 0.75
cost: proximity
grid:
  - "##############"
  - "#............#"
  - "#............#"
  - "#............#"
  - "#............#"
  - "#............#"
  - "#.....##.....#"
  - "#.....##.....#"
  - "#............#"
  - "#............#"
  - "#............#"
  - "#............#"
  - "#............#"
  - "##############"
"""
START, GOAL = (-2.25, 0.0), (2.25, 0.0)
HUG = [(-1.0, 0.75), (0.0, 0.75), (1.0, 0.75)]  # 0.25 m above the block
CLEAR = [(-1.5, 1.75), (0.0, 2.0), (1.5, 1.75)]  # > 1 m from the block and from the walls


@pytest.fixture(scope="module")
def room(tmp_path_factory) -> GoalEnvConfig:
    path = tmp_path_factory.mktemp("maps") / "test_room.yaml"
    path.write_text(ROOM)
    return GoalEnvConfig(map=str(path))


def plans(*waypoints):
    b = len(waypoints)
    return (torch.tensor([START] * b), torch.tensor(waypoints, dtype=torch.float32), torch.tensor([GOAL] * b))


def test_pd_follows_waypoints_in_order_to_the_goal(room):
    cfg = RolloutConfig(switch_radius=0.2, goal_radius=0.2, max_steps=600)
    r = roll_out(PDTracker(), room, *plans(HUG, CLEAR), cfg=cfg)
    assert r.success.all()
    assert (r.steps < cfg.max_steps).all()
    for b in range(2):
        n = int(r.steps[b])
        idx = r.waypoint_index[b, :n]
        assert (idx[1:] >= idx[:-1]).all() and int(idx[-1]) == 3  # in order, then heading for the goal
        assert (r.positions[b, n] - torch.tensor(GOAL)).norm() <= cfg.goal_radius
        wps = torch.tensor([HUG, CLEAR][b])
        closest = (r.positions[b, : n + 1, None] - wps[None]).norm(dim=-1).min(0).values
        assert (closest <= cfg.switch_radius + 1e-6).all()  # every waypoint was visited (not skipped)


def test_costs_are_the_env_costs_and_hugging_costs_more(room):
    r = roll_out(PDTracker(), room, *plans(HUG, CLEAR), cfg=RolloutConfig(max_steps=600))
    grid_map = load_map(room.map)
    for b in range(2):
        n = int(r.steps[b])
        expect = risk_cost(r.positions[b, 1 : n + 1].double(), grid_map).float()
        torch.testing.assert_close(r.costs[b, :n], expect, atol=1e-5, rtol=1e-4)
        torch.testing.assert_close(r.cvar[b], cvar(r.costs[b, :n], 0.9))
        torch.testing.assert_close(r.total_cost[b], r.costs[b, :n].sum())
    assert r.cvar[0] > r.cvar[1] + 0.1  # the plan that hugs the block is riskier in the tail
    assert r.total_cost[0] > r.total_cost[1]


def test_step_budget_moves_past_an_unreachable_waypoint(room):
    # The second waypoint sits inside the block: only the step budget gets the agent past it.
    cfg = RolloutConfig(waypoint_steps=40, max_steps=600)
    r = roll_out(PDTracker(), room, *plans([(-1.0, 1.0), (0.0, 0.0), (1.0, 1.0)]), cfg=cfg)
    assert bool(r.success[0])
    stuck = (r.waypoint_index[0] == 1).sum()
    assert stuck == cfg.waypoint_steps


def test_waypoints_already_inside_the_radius_are_passed_in_one_step(room):
    # A padded plan (its last waypoint repeated) loses no steps on the copies.
    cfg = RolloutConfig(max_steps=600)
    r = roll_out(PDTracker(), room, *plans([CLEAR[0], CLEAR[0], CLEAR[0], CLEAR[1]]), cfg=cfg)
    idx = r.waypoint_index[0, : int(r.steps[0])]
    assert bool(r.success[0])
    assert set(idx.tolist()) == {0, 3, 4}  # 0 → 3 at once: the copies of waypoint 0 are skipped


def test_follower_composes_with_torchrl_rollout(room):
    start, waypoints, goal = plans(CLEAR)
    base = make_goal_env(room, 1, sample_goals=False)
    env = TransformedEnv(base, WaypointFollower(waypoints, goal, 0.25, 100, 0.25))
    from tensordict import TensorDict

    td = env.rollout(600, PDTracker(), break_when_any_done=True, auto_reset=False,
                     tensordict=env.reset(TensorDict({"start": start}, batch_size=[1])))
    assert bool(td[0, -1]["next", "terminated"])
    assert (td["next", "waypoint_index"][0, -1] == 3).all()


def test_summary_ranks_and_success_per_delta():
    q, deltas = 5, [0.0, 0.5, 1.0]
    k = len(deltas)
    d = torch.tensor(deltas).repeat(q)  # query-major layout
    noise = torch.rand(q * k) * 0.01
    n = q * k
    r = Rollouts(positions=torch.zeros(n, 2, 2), costs=torch.zeros(n, 1),
                 contact=torch.zeros(n, 1, dtype=torch.bool),
                 waypoint_index=torch.zeros(n, 1, dtype=torch.long), steps=(300 - 100 * d).long(),
                 success=d > 0.25, cvar=0.2 + 0.5 * d + noise, total_cost=10 * d,
                 contact_steps=torch.zeros(n), wall_s=0.0)
    s = summarize_closed_loop(r, q, deltas, n_boot=200)
    assert s["spearman_delta_cvar"] == pytest.approx(1.0)
    assert s["spearman_delta_steps_censored"] == pytest.approx(-1.0)
    # no query reached the goal at every Δ: nothing to rank arrival times on
    assert s["reached_all_queries"] == 0 and s["spearman_delta_steps"] is None
    assert s["success_by_delta"]["0"]["rate"] == 0.0 and s["success_by_delta"]["1"]["rate"] == 1.0
    assert s["min_success"] == 0.0
    lo, hi = s["realized_cvar"]["by_delta"]["0.5"]["mean_ci"]
    assert lo <= s["realized_cvar"]["by_delta"]["0.5"]["mean"] <= hi
    with pytest.raises(ValueError, match="queries"):
        summarize_closed_loop(r, q + 1, deltas)


def test_steps_are_ranked_on_queries_that_arrive_at_every_delta():
    # every arrival is faster at higher Δ, but one query fails at Δ = 1: counted as the 1000-step budget,
    # that failure makes the censored mean rise at Δ = 1; the paired arrival times still fall with Δ
    q, deltas = 4, [0.0, 0.5, 1.0]
    k, n = len(deltas), 4 * 3
    d = torch.tensor(deltas).repeat(q)
    success = torch.ones(n, dtype=torch.bool)
    success[k * 0 + 2] = False  # query 0 at Δ = 1
    steps = torch.where(success, 300 - 100 * d, torch.tensor(1000.0)).long()
    r = Rollouts(positions=torch.zeros(n, 2, 2), costs=torch.zeros(n, 1),
                 contact=torch.zeros(n, 1, dtype=torch.bool),
                 waypoint_index=torch.zeros(n, 1, dtype=torch.long), steps=steps, success=success,
                 cvar=d, total_cost=d, contact_steps=torch.zeros(n), wall_s=0.0)
    s = summarize_closed_loop(r, q, deltas, n_boot=100)
    assert s["reached_all_queries"] == 3
    assert s["spearman_delta_steps"] == pytest.approx(-1.0)
    assert s["steps_to_goal_reached"]["by_delta"]["1"]["mean"] == pytest.approx(200.0)
    assert s["spearman_delta_steps_censored"] == pytest.approx(0.5)  # 300, 250, 400: not monotone
    assert s["min_success"] == pytest.approx(0.75)


def test_tracker_for_another_env_is_refused(tmp_path):
    cfg = TrackerConfig(env=GoalEnvConfig(map="four_obstacles"), sac=SACConfig(hidden=16, depth=1))
    actor = make_actor(4, 2, cfg.env.goal_index, cfg.sac)
    path = save_checkpoint(tmp_path / "tracker.pt", kind=TRACKER_KIND, step=0, config=to_dict(cfg),
                           state={"actor": actor}, extra={"dims": {"obs_dim": 4, "action_dim": 2}})
    assert make_tracker(str(path), GoalEnvConfig(map="four_obstacles")) is not None
    with pytest.raises(CheckpointError, match="contour"):
        make_tracker(str(path), GoalEnvConfig(map="contour"))
    save_checkpoint(tmp_path / "other.pt", kind="representation", step=0, config={}, state={})
    with pytest.raises(CheckpointError, match="not a 'sac_tracker'"):
        make_tracker(str(tmp_path / "other.pt"), GoalEnvConfig())


def test_bad_plans_are_rejected(room):
    start, waypoints, goal = plans(CLEAR)
    with pytest.raises(ValueError, match="NaN"):
        roll_out(PDTracker(), room, start, waypoints * float("nan"), goal)
    with pytest.raises(ValueError, match="do not fit"):
        roll_out(PDTracker(), room, start, waypoints[0], goal)
    with pytest.raises(ValueError, match="free cell"):
        roll_out(PDTracker(), room, torch.tensor([[0.0, 0.0]]), waypoints, goal)
    assert np.isfinite(RolloutConfig().alpha)


class QueryPair(SimpleNamespace):
    def __len__(self) -> int:
        return len(self.start)




def _context(room_map, results, deltas, tmp_path, dataset=None, routes=None):
    from momo_rl.evaluation.closed_loop import ClosedLoopInputs

    obs = lambda xy: torch.tensor([[*xy, 0.0, 0.0]])  # noqa: E731
    setup = SimpleNamespace(grid_map=room_map, queries=QueryPair(start=obs(START), goal=obs(GOAL)),
                            deltas=deltas, plan_index=(0, 1), routes=routes, dataset=dataset,
                            support=None if dataset is None else torch.arange(len(dataset.td["delta"])))
    return ClosedLoopInputs(setup, results, tmp_path, "cpu")


def test_closed_loop_reports_each_layer_with_its_controls(room, tmp_path):
    from momo_rl.evaluation.closed_loop import ClosedLoopConfig, evaluate

    room_map = load_map(room.map)
    deltas = [0.0, 0.5, 1.0]
    clear_mid_hug = np.array([[CLEAR, CLEAR, HUG]], dtype=np.float32)  # [Q=1, K=3, n=3, 2]
    plans4 = np.concatenate([clear_mid_hug, np.zeros_like(clear_mid_hug)], -1)
    same = np.repeat(plans4[:, 1:2], 3, axis=1)  # an "IvI": the same plan at every Δ
    results = {"momo": [SimpleNamespace(plans=plans4, route_plans=None)],
               "ivi": [SimpleNamespace(plans=same, route_plans=None)]}
    cfg = ClosedLoopConfig(layers=("none", "grid_detour"), bootstrap=20,
                           rollout=RolloutConfig(max_steps=600))
    report = evaluate(_context(room_map, results, deltas, tmp_path), cfg)
    for layer in ("none", "grid_detour"):
        row = report["methods"]["momo"]["pd"][layer]
        assert row["min_success"] == 1.0
        assert row["spearman_delta_cvar"] > 0.5  # Δ = 1 got the plan hugging the block
        assert row["control_fixed_plan_rho"] == 0.0  # the Δ = 0.5 plan alone: identical at every Δ
        assert abs(report["methods"]["ivi"]["pd"][layer]["control_ivi_delta_c"]) < 1e-9
    assert report["diagnostics"]["delta_matched_repair_as_layer"] is None  # needs a dataset
    assert (tmp_path / "closed_loop_curves.png").exists()


def test_fixed_plan_control_fails_a_layer_that_reads_the_preference(room, tmp_path):
    """The Δ-matched repair (the earlier default) picks a demonstrated passage by Δ label: the fixed-plan
    control must expose it, while the grid detour keeps the executed route identical at every Δ."""
    from momo_rl.evaluation.closed_loop import ClosedLoopConfig, _Runner, fixed_plan_rho
    from momo_rl.planning.execution import DeltaMatchedRepair, GridDetour
    from momo_rl.planning.refine import Demonstrations

    room_map = load_map(room.map)
    deltas = [0.0, 0.5, 1.0]
    through = np.array([[[(-1.0, 0.0, 0, 0), (1.0, 0.0, 0, 0)]] * 3], dtype=np.float32)  # [1, 3, 2, 4]
    over_far = np.array([(-1.0, 0.0), (-1.0, 2.0), (1.0, 2.0), (1.0, 0.0)])  # wide berth: safe
    over_near = np.array([(-1.0, 0.0), (-0.6, 0.75), (0.6, 0.75), (1.0, 0.0)])  # hugging: risky
    demos = []
    for corners in (over_far, over_near):
        pieces = [np.linspace(a, b, 20, endpoint=False) for a, b in zip(corners[:-1], corners[1:])]
        demos.append(np.concatenate([*pieces, corners[-1:]]))
    xy = torch.tensor(np.concatenate(demos), dtype=torch.float32)
    labels = torch.cat([torch.zeros(len(demos[0])), torch.ones(len(demos[1]))])
    episode = torch.cat([torch.zeros(len(demos[0])), torch.ones(len(demos[1]))]).long()
    runner = _Runner(_context(room_map, {}, deltas, tmp_path), ClosedLoopConfig(bootstrap=20),
                     room)
    tracker = PDTracker()
    q = runner.setup.queries
    repair = DeltaMatchedRepair(Demonstrations(xy, labels, episode), room_map)
    reading = runner.summary(runner.execute(tracker, repair, q.start, through, q.goal), 1)
    agnostic = runner.summary(runner.execute(tracker, GridDetour(room_map), q.start, through, q.goal), 1)
    assert abs(fixed_plan_rho(reading, deltas)) > 0.3
    assert fixed_plan_rho(agnostic, deltas) == 0.0


def test_route_queries_report_steps_falling_with_delta_and_a_flat_fixed_plan(room, tmp_path):
    """Route queries are flown with their own steps trend: a wide detour at Δ = 0, a closer one at 0.5 and
    the short hug at 1 must take fewer steps as Δ rises, while each query's Δ = 0.5 plan flown at every Δ
    (the fixed-plan control) takes the same steps every time."""
    from momo_rl.evaluation.closed_loop import ClosedLoopConfig, evaluate
    from momo_rl.evaluation.routes import RouteFamily, RouteQueries

    room_map = load_map(room.map)
    deltas = [0.0, 0.5, 1.0]
    wide = [(-1.5, 2.25), (0.0, 2.5), (1.5, 2.25)]
    family = RouteFamily("over_the_block", (-2.5, -0.25, -2.0, 0.25), (2.0, -0.25, 2.5, 0.25), 1,
                         risky=np.array([[[0.0, 0.5], [0.0, 1.1]]]),
                         safe=np.array([[[0.0, 1.2], [0.0, 2.9]]]))
    routes = RouteQueries([family], np.array([START] * 2), np.array([GOAL] * 2), np.array([0, 0]))
    route_plans = np.array([[wide, CLEAR, HUG]] * 2, dtype=np.float32)  # two queries: steps are ranked
    route_plans = np.concatenate([route_plans, np.zeros_like(route_plans)], -1)  # [R=2, K=3, n=3, 4]
    clear = np.array([[CLEAR] * 3], dtype=np.float32)
    plans4 = np.concatenate([clear, np.zeros_like(clear)], -1)
    results = {"momo": [SimpleNamespace(plans=plans4, route_plans=route_plans)]}
    cfg = ClosedLoopConfig(layers=("none",), bootstrap=20, rollout=RolloutConfig(max_steps=600))
    report = evaluate(_context(room_map, results, deltas, tmp_path, routes=routes), cfg)
    row = report["methods"]["momo"]["pd"]["none"]
    assert row["routes"]["route_by_query"] == {"0": ["safe"] * 2, "1": ["risky"] * 2}
    loop = row["routes"]["closed_loop"]
    steps = list(loop["steps_by_delta"].values())
    assert steps[0] > steps[1] > steps[2] and loop["spearman_delta_steps"] == pytest.approx(-1.0)
    assert loop["control_fixed_plan_steps_rho"] == 0.0 and loop["control_fixed_plan_rho"] == 0.0
    assert report["table"]["momo"]["pd"]["none"]["route_spearman_delta_steps"] == pytest.approx(-1.0)
    from momo_rl.evaluation.behaviour import closed_loop_entry

    entry = closed_loop_entry(report, "momo")["pd"]["none"]  # the behaviour table's row
    assert entry["route_spearman_delta_steps"] == pytest.approx(-1.0)
    assert entry["route_steps_change_frac"] == pytest.approx(steps[-1] / steps[0] - 1)  # < 0: above
    assert entry["route_control_fixed_plan_steps_rho"] == 0.0 and entry["executed_route_change_frac"] == 1.0
    assert entry["steps_change_frac"] is None  # one evaluation query: no steps trend over queries that arrive


def test_steps_change_reads_the_ends_of_the_curve_not_its_ranks():
    from momo_rl.evaluation.behaviour import steps_change_frac

    assert steps_change_frac({"0": 167.0, "0.5": 170.0, "1": 163.0}) == pytest.approx(-4 / 167)
    assert steps_change_frac({"1": 86.0, "0": 142.0, "0.5": 152.0}) == pytest.approx(86 / 142 - 1)
    assert steps_change_frac({"0": 0.0, "1": 5.0}) is None and steps_change_frac(None) is None
