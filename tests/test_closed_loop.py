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
from momo_rl.evaluation.closed_loop import (
    ClosedLoopConfig,
    PDTracker,
    Rollouts,
    WaypointFollower,
    make_tracker,
    roll_out,
    summarize_closed_loop,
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
    cfg = ClosedLoopConfig(switch_radius=0.2, goal_radius=0.2, max_steps=600)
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
    r = roll_out(PDTracker(), room, *plans(HUG, CLEAR), cfg=ClosedLoopConfig(max_steps=600))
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
    cfg = ClosedLoopConfig(waypoint_steps=40, max_steps=600)
    r = roll_out(PDTracker(), room, *plans([(-1.0, 1.0), (0.0, 0.0), (1.0, 1.0)]), cfg=cfg)
    assert bool(r.success[0])
    stuck = (r.waypoint_index[0] == 1).sum()
    assert stuck == cfg.waypoint_steps


def test_waypoints_already_inside_the_radius_are_passed_in_one_step(room):
    # A padded plan (its last waypoint repeated) loses no steps on the copies.
    cfg = ClosedLoopConfig(max_steps=600)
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
    assert np.isfinite(ClosedLoopConfig().alpha)


class QueryPair(SimpleNamespace):
    def __len__(self) -> int:
        return len(self.start)


def test_evaluate_hook_reports_every_method_and_tracker(room, tmp_path):
    from argparse import Namespace

    from momo_rl.evaluation.cli import EvaluationError
    from momo_rl.evaluation.closed_loop import evaluate

    deltas = [0.0, 1.0]
    hug_then_clear = np.array([[HUG, CLEAR]] * 2, dtype=np.float32)  # [Q=2, K=2, n=3, 2]
    plans = np.concatenate([hug_then_clear, np.zeros_like(hug_then_clear)], -1)  # observations [x, y, 0, 0]
    obs = lambda xy: torch.tensor([[*xy, 0.0, 0.0]] * 2)  # noqa: E731
    args = Namespace(tracker=[], bootstrap=50, seed=0, plot_queries=1, switch_radius=0.25, waypoint_steps=100,
                     goal_radius=0.25, max_steps=600, refine=False)
    context = SimpleNamespace(
        args=args, dataset=SimpleNamespace(meta={"alpha": 0.9}), grid_map=load_map(room.map),
        queries=QueryPair(start=obs(START), goal=obs(GOAL)), deltas=deltas,
        results={"momo": [SimpleNamespace(plans=plans)]}, out_dir=tmp_path, device="cpu")
    report = evaluate(context)
    pd = report["methods"]["momo"]["pd"]
    assert pd["min_success"] == 1.0
    assert pd["spearman_delta_cvar"] == pytest.approx(-1.0)  # Δ = 0 got the hugging plan here
    assert report["table"]["momo"]["pd"]["min_success"] == 1.0
    assert report["protocol"]["alpha"] == 0.9
    assert (tmp_path / "closed_loop.npz").exists() and (tmp_path / "closed_loop_curves.png").exists()
    with np.load(tmp_path / "closed_loop.npz") as f:
        assert f["momo/pd/positions"].shape[0] == 4
    args.tracker = [str(tmp_path / "missing.pt")]
    with pytest.raises(EvaluationError, match="missing.pt"):
        evaluate(context)


def test_evaluate_hook_repairs_a_plan_through_the_block(room, tmp_path):
    from argparse import Namespace

    from momo_rl.evaluation.cli import EvaluationError
    from momo_rl.evaluation.closed_loop import evaluate

    through = np.array([[[(-1.0, 0.0, 0, 0), (1.0, 0.0, 0, 0)]]], dtype=np.float32)  # [Q=1, K=1, n=2, 4]
    over = np.array([(-1.0, 0.0), (-1.0, 1.25), (1.0, 1.25), (1.0, 0.0)])  # a demonstration over the block
    pieces = [np.linspace(a, b, 20, endpoint=False) for a, b in zip(over[:-1], over[1:])]
    xy = np.concatenate([*pieces, over[-1:]])
    demo = torch.tensor(np.concatenate([xy, np.zeros_like(xy)], 1), dtype=torch.float32)
    td = {"observation": demo, "delta": torch.full((len(demo), 1), 0.5),
          "episode": torch.zeros(len(demo), dtype=torch.long)}
    dataset = SimpleNamespace(meta={"alpha": 0.9}, td=td)
    args = Namespace(tracker=[], bootstrap=20, seed=0, plot_queries=0, switch_radius=0.25, waypoint_steps=100,
                     goal_radius=0.25, max_steps=400)
    obs = lambda xy: torch.tensor([[*xy, 0.0, 0.0]])  # noqa: E731
    context = SimpleNamespace(
        args=args, dataset=dataset, grid_map=load_map(room.map), queries=QueryPair(start=obs(START),
        goal=obs(GOAL)), deltas=[0.5], results={"momo": [SimpleNamespace(plans=through)]}, out_dir=tmp_path,
        device="cpu")
    report = evaluate(context)
    assert report["refine"]["momo"]["plans_blocked_before"] == {"0.5": 1.0}
    assert report["refine"]["momo"]["plans_blocked_after"] == {"0.5": 0.0}
    assert report["methods"]["momo"]["pd"]["min_success"] == 1.0
    with np.load(tmp_path / "closed_loop.npz") as f:
        assert f["momo/pd/positions"][0, :, 1].max() > 1.0  # it went over the block, as demonstrated
        assert f["momo/pd/contact_steps"][0] == 0
    assert report["protocol"]["refine"]["radius"] == 0.5 and report["protocol"]["refine"]["max_radius"] == 1.0
    # the repair's settings come from the flags: with no clearance asked for, no leg needs repair
    args.refine_clearance, args.refine_radius, args.refine_max_radius = 0.0, 0.3, 0.0
    report = evaluate(context)
    assert report["protocol"]["refine"]["radius"] == 0.3 and report["protocol"]["refine"]["max_radius"] == 0
    assert report["refine"]["momo"]["plans_blocked_before"] == {"0.5": 0.0}
    args.refine_radius = -1.0
    with pytest.raises(EvaluationError, match="radius"):
        evaluate(context)
