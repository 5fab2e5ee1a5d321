"""Plan repair: legs through obstacles become demonstrated passages chosen at the plan's Δ."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from momo_rl.envs.costs import segment_clearance
from momo_rl.envs.maps import load_map
from momo_rl.planning.refine import Demonstrations, RefineConfig, refine_plans

# 6 m x 6 m, one 1 m x 1 m block at the centre (x, y in [-0.5, 0.5]).
ROOM = """\
name: refine_room
cell_size: 0.5
theta: 0.75
cost: proximity
grid:
  - "##############"
""" + '  - "#............#"\n' * 5 + '  - "#.....##.....#"\n' * 2 + '  - "#............#"\n' * 5 + """\
  - "##############"
"""


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    path = tmp_path_factory.mktemp("maps") / "refine_room.yaml"
    path.write_text(ROOM)
    return load_map(str(path))


def polyline(*corners: tuple[float, float], step: float = 0.05) -> torch.Tensor:
    """Dense states [x, y, 0, 0] along straight pieces through ``corners``."""
    pts = []
    for a, b in zip(corners[:-1], corners[1:]):
        a, b = np.asarray(a), np.asarray(b)
        n = max(int(np.ceil(np.linalg.norm(b - a) / step)), 1)
        pts.extend(a + (b - a) * t for t in np.arange(n) / n)
    pts.append(np.asarray(corners[-1]))
    xy = torch.tensor(np.stack(pts), dtype=torch.float32)
    return torch.cat([xy, torch.zeros_like(xy)], 1)


def demos(*trajectories: tuple[torch.Tensor, float]) -> Demonstrations:
    obs = torch.cat([t for t, _ in trajectories])
    delta = torch.cat([torch.full((len(t),), d) for t, d in trajectories])
    episode = torch.cat([torch.full((len(t),), i) for i, (t, _) in enumerate(trajectories)])
    return Demonstrations(obs, delta, episode)


def state(x: float, y: float) -> list[float]:
    return [x, y, 0.0, 0.0]


START, GOAL = state(-2.25, 0.0), state(2.25, 0.0)
THROUGH = [state(-1.0, 0.0), state(1.0, 0.0)]  # the leg between them crosses the block
CLOSE = polyline((-1.0, 0.0), (-0.8, 0.7), (0.8, 0.7), (1.0, 0.0))  # 0.2 m above the block
WIDE = polyline((-1.0, 0.0), (-1.0, 2.0), (1.0, 2.0), (1.0, 0.0))  # 1.5 m above it


def plans(b: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return torch.tensor([START] * b), torch.tensor([THROUGH] * b), torch.tensor([GOAL] * b)


def test_segment_clearance_is_zero_through_an_obstacle_and_exact_in_the_open(room):
    a = torch.tensor([[-1.0, 0.0], [-1.0, 1.5], [-2.0, -2.0]])
    b = torch.tensor([[1.0, 0.0], [1.0, 1.5], [-2.0, -2.0]])  # last: a point
    c = segment_clearance(a, b, room)
    assert c[0] == 0.0
    assert c[1] == pytest.approx(1.0, abs=1e-5)  # 1 m above the block's top face
    assert c[2] == pytest.approx(1.0, abs=1e-5)  # 1 m from the walls at x, y = -3
    with pytest.raises(ValueError, match="one shape"):
        segment_clearance(a, b[:2], room)


def test_blocked_leg_becomes_the_passage_at_the_plans_preference(room):
    start, waypoints, goal = plans(2)
    out = refine_plans(start, waypoints, goal, torch.tensor([0.9, 0.1]),
                       demos((CLOSE, 0.9), (WIDE, 0.1)), room)
    assert out.blocked_before.tolist() == [1, 1]
    assert out.blocked_after.tolist() == [0, 0]
    for b, top in ((0, 0.7), (1, 2.0)):  # risk-tolerant: the close passage; risk-averse: the wide one
        wps = out.waypoints[b, : int(out.lengths[b])]
        assert wps[:, 1].max() == pytest.approx(top, abs=0.06)
        seq = torch.cat([start[b : b + 1], wps, goal[b : b + 1]])[:, :2]
        assert (segment_clearance(seq[:-1], seq[1:], room) >= RefineConfig.clearance).all()
        assert (seq[1:] - seq[:-1]).norm(dim=-1).max() <= 1.5  # the passage is kept every 0.5 m of path
        assert torch.equal(wps[0], waypoints[b, 0]) and torch.equal(wps[-1], waypoints[b, -1])  # kept
    assert out.inserted.tolist() == (out.lengths - 2).tolist()
    short = int(out.lengths.min())  # the shorter plan is padded with its last waypoint
    assert torch.equal(out.waypoints[int(out.lengths.argmin()), short:], waypoints[0, -1].expand(
        out.waypoints.shape[1] - short, -1))


def test_passages_are_matched_to_the_preference_before_length(room):
    start, waypoints, goal = plans(3)
    trajectories = demos((CLOSE, 0.9), (WIDE, 0.5))
    out = refine_plans(start, waypoints, goal, torch.tensor([0.0, 0.5, 0.8]), trajectories, room)
    assert out.blocked_after.tolist() == [0, 0, 0]
    tops = out.waypoints[:, :, 1].amax(1)
    # Δ = 0: none within ±0.15, the best match (0.5) wins over the shorter, risk-tolerant passage;
    # Δ = 0.5: its own; Δ = 0.8: the close passage (0.9)
    torch.testing.assert_close(tops, torch.tensor([2.0, 2.0, 0.7]), atol=0.06, rtol=0)
    # equally good matches: the shorter passage
    tie = demos((CLOSE, 0.9), (WIDE, 0.1))
    out = refine_plans(start[:1], waypoints[:1], goal[:1], torch.tensor([0.5]), tie, room)
    assert out.waypoints[0, :, 1].max() == pytest.approx(0.7, abs=0.06)


def test_leg_without_a_passage_is_left_alone(room):
    start, waypoints, goal = plans(1)
    elsewhere = polyline((-2.0, -2.0), (2.0, -2.0))
    backwards = torch.flip(CLOSE, [0])  # from near b to near a: not a passage a → b
    out = refine_plans(start, waypoints, goal, torch.tensor([0.5]), demos((elsewhere, 0.5), (backwards, 0.5)),
                       room)
    assert out.blocked_after.item() == 1 and out.inserted.item() == 0
    torch.testing.assert_close(out.waypoints, waypoints)


def test_leg_with_only_a_farther_passage_is_repaired_at_a_wider_radius(room):
    start, waypoints, goal = plans(1)
    # starts and ends 0.8 m from the leg's ends: out of the 0.5 m radius, inside max_radius = 1 m
    farther = polyline((-1.0, 0.8), (-1.0, 2.0), (1.0, 2.0), (1.0, 0.8))
    d = demos((farther, 0.5))
    out = refine_plans(start, waypoints, goal, torch.tensor([0.5]), d, room, RefineConfig(max_radius=0.0))
    assert out.blocked_after.item() == 1 and out.inserted.item() == 0
    out = refine_plans(start, waypoints, goal, torch.tensor([0.5]), d, room)
    assert out.blocked_after.item() == 0
    assert out.waypoints[0, :, 1].max() == pytest.approx(2.0, abs=0.06)


def test_bad_inputs_are_refused(room):
    start, waypoints, goal = plans(1)
    d = demos((CLOSE, 0.9))
    with pytest.raises(ValueError, match="waypoints"):
        refine_plans(start, waypoints[0], goal, torch.tensor([0.5]), d, room)
    with pytest.raises(ValueError, match="preference"):
        refine_plans(start, waypoints, goal, torch.tensor([0.5, 0.5]), d, room)
    with pytest.raises(ValueError, match="contiguous"):
        Demonstrations(CLOSE[:3], torch.zeros(3), torch.tensor([0, 1, 0]))
    with pytest.raises(ValueError, match="clearance"):
        refine_plans(start, waypoints, goal, torch.tensor([0.5]), d, room, RefineConfig(clearance=-1.0))
    with pytest.raises(ValueError, match="max_radius"):
        refine_plans(start, waypoints, goal, torch.tensor([0.5]), d, room, RefineConfig(max_radius=-1.0))


def test_plan_repair_chains_after_a_planner_in_a_tensordict_pipeline(room):
    from tensordict import TensorDict
    from tensordict.nn import TensorDictModule, TensorDictSequential

    start, waypoints, goal = plans(2)
    fixed_planner = TensorDictModule(lambda obs, g: waypoints, in_keys=["observation", "goal"],
                                     out_keys=["waypoints"])
    from momo_rl.planning import PlanRepair

    pipeline = TensorDictSequential(fixed_planner, PlanRepair(demos((CLOSE, 0.9), (WIDE, 0.1)), room))
    td = TensorDict({"observation": start, "goal": goal, "preference": torch.tensor([[0.9], [0.1]])},
                    batch_size=[2])
    out = pipeline(td)
    direct = refine_plans(start, waypoints, goal, torch.tensor([0.9, 0.1]), demos((CLOSE, 0.9), (WIDE, 0.1)),
                          room)
    assert torch.equal(out["waypoints"], direct.waypoints)
    assert torch.equal(out["waypoints_length"], direct.lengths)
    with pytest.raises(ValueError, match="one batch dim"):
        PlanRepair(demos((CLOSE, 0.9)), room)(td.unsqueeze(0))
