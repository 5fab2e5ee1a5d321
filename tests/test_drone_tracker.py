"""The Drone's goal-reaching task and SAC tracker: goal sampler, TorchRL env, exact resume state,
config checks, checkpoint refusals across envs, and the policy-driven waypoint follower."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs.utils import check_env_specs

import momo_rl.envs as envs
from momo_rl.checkpoint import CheckpointError
from momo_rl.envs.drone import DRONE
from momo_rl.evaluation.rollouts import RolloutConfig
from momo_rl.evaluation.spec_rollouts import load_spec_trackers, roll_out_drone
from policies.drone_goals import REGION_HEIGHT, REGION_RADIUS, DroneGoalSampler, leg_column_distance
from policies.goal_env import GoalEnvConfig, make_goal_env
from policies.sac import load_tracker

ROOT = Path(__file__).resolve().parent.parent
DRONE_ENV = GoalEnvConfig(kind="drone", goal_index=[0, 1, 2], max_steps=20)


def _train_tracker():
    spec = importlib.util.spec_from_file_location("_drone_train_tracker", ROOT / "train_tracker.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_goals_are_short_column_free_legs_inside_the_flown_region() -> None:
    sampler = DroneGoalSampler(0.3, 1.0)
    rng = np.random.default_rng(0)
    starts = sampler.starts(2000, rng)
    goals = sampler.goals(starts, rng)
    dist = np.linalg.norm(goals - starts, axis=1)
    assert np.all((dist >= 0.3) & (dist <= 1.0))
    r = np.hypot(goals[:, 0], goals[:, 1])
    assert np.all((r >= REGION_RADIUS[0]) & (r <= REGION_RADIUS[1]))
    assert np.all((goals[:, 2] >= REGION_HEIGHT[0]) & (goals[:, 2] <= REGION_HEIGHT[1]))
    assert leg_column_distance(starts, goals).min() >= DRONE.theta + DRONE.vehicle_radius
    strata = sampler.strata(starts, goals)
    assert list(strata) == ["0.3-0.5m", "0.5-0.8m", "0.8-1.0m"]
    assert np.array_equal(sum(m.astype(int) for m in strata.values()), np.ones(2000, dtype=int))
    # a leg through the column is measured as one
    assert leg_column_distance(np.array([[2.0, 0.0, 1.0]]), np.array([[-2.0, 0.0, 1.0]]))[0] == 0.0


def test_the_drone_goal_env_rewards_reaching_and_restores_exactly() -> None:
    env = make_goal_env(DRONE_ENV, 4, seed=1)
    check_env_specs(env)
    td = env.reset()
    assert td["observation"].shape == (4, 18) and td["goal"].shape == (4, 3)
    # hold position: no agent is at its goal (>= 0.2 m away), so the reward is -1
    hold = TensorDict({"action": torch.zeros(4, 6), "goal": td["goal"]}, batch_size=[4])
    out = env.step(td.update(hold))["next"]
    assert torch.equal(out["reward"], torch.full((4, 1), -1.0))
    snapshot = env.snapshot()
    actions = torch.rand(5, 4, 6) * 2 - 1
    first = [env.step(out.clone().update({"action": a}))["next"]["observation"] for a in actions]
    env.restore(snapshot)
    second = [env.step(out.clone().update({"action": a}))["next"]["observation"] for a in actions]
    for a, b in zip(first, second, strict=True):
        assert torch.equal(a, b)
    # a hovering agent holding its position reaches a goal set where it is
    td = env.reset()
    here = env.step(td.update({"action": torch.zeros(4, 6), "goal": td["achieved_goal"]}))["next"]
    assert here["is_success"].all() and torch.equal(here["reward"], torch.zeros(4, 1))


@pytest.mark.parametrize("changes, match", [
    ({"kind": "ant"}, "env.kind"),
    ({"goal_index": [0, 1]}, "goal_index must be"),
    ({"min_distance": 1.5}, "min_distance"),
])
def test_bad_drone_task_configs_are_refused(changes: dict, match: str) -> None:
    cfg = GoalEnvConfig(**{**vars(DRONE_ENV), **changes})
    with pytest.raises(ValueError, match=match):
        cfg.validate()


def _scripted_policy() -> TensorDictModule:
    """Fly straight at the goal at up to 1 m/s (the geometric follower's command, without slowing)."""

    def act(observation: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        to_goal = goal - observation[:, :3]
        dist = to_goal.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        velocity = to_goal / dist * dist.clamp(max=1.0)
        offset = torch.where(dist > 0.1, velocity * 0.1, to_goal)
        return torch.cat([offset / DRONE.max_offset, velocity / DRONE.max_speed], -1).clamp(-1, 1)

    return TensorDictModule(act, in_keys=["observation", "goal"], out_keys=["action"])


def test_a_policy_flies_plans_through_the_same_waypoint_switching() -> None:
    spec = envs.get("drone")
    starts = np.array([[1.0, 0.0, 1.0], [2.2, 0.0, 1.0]])
    waypoints = np.array([[[0.0, 1.0, 1.0], [-0.9, 0.5, 1.2]], [[0.0, 2.2, 1.0], [-1.6, 1.6, 1.0]]])
    goals = np.array([[-1.0, 0.0, 1.0], [-2.2, 0.0, 1.0]])
    cfg = RolloutConfig(max_steps=300, lookahead=0.5)
    r = roll_out_drone(spec, starts, waypoints, goals, cfg, policy=_scripted_policy())
    assert r.success.tolist() == [True, True] and r.contact_steps.tolist() == [0, 0]
    index = r.waypoint_index.numpy()
    assert np.all(np.diff(index, axis=1) >= 0) and index[:, -1].tolist() == [2, 2]  # in order, to the goal
    assert r.cvar[1] > r.cvar[0]  # the wider route costs more, flown by the policy too


@pytest.fixture(scope="module")
def tiny_drone_tracker(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("drone_tracker") / "run"
    summary = _train_tracker().main([
        "--config", str(ROOT / "configs/tracker/drone.yaml"), "steps=480", "num_envs=8",
        "frames_per_batch=240", "init_random_frames=240", "utd=0.1", "sac.hidden=16", "sac.batch_size=64",
        "eval_every=480", "eval_episodes=16", "checkpoint_every=480", "log_every=240", "threads=1",
        "progress=false", f"out={out}"])
    assert summary["frames"] == 480 and any(k.startswith("success_0.2-") for k in summary)
    return out


def test_trackers_are_refused_outside_the_env_they_were_trained_for(tiny_drone_tracker: Path) -> None:
    policy = load_tracker(tiny_drone_tracker, DRONE_ENV)
    assert policy.env_config.kind == "drone" and policy.trained_frames == 480
    with pytest.raises(CheckpointError, match="tracker for env drone, but it is asked to act in point/four_"):
        load_tracker(tiny_drone_tracker, "four_obstacles")
    trackers, sources = load_spec_trackers(envs.get("drone"), [f"sac={tiny_drone_tracker}"])
    assert list(trackers) == ["geometric", "sac"] and "480 frames" in sources["sac"]
    with pytest.raises(ValueError, match="used twice"):
        load_spec_trackers(envs.get("drone"), [f"geometric={tiny_drone_tracker}"])


def test_the_shipped_drone_tracker_reaches_fresh_goals() -> None:
    from policies.goal_env import evaluate_goal_reaching

    shipped = ROOT / "checkpoints" / "drone" / "tracker.pt"
    policy = load_tracker(shipped, DRONE_ENV)
    result = evaluate_goal_reaching(policy, policy.env_config, 64, seed=11)
    assert result["success"] >= 0.95, result  # measured: 1.00 on 2 × 512 fresh goals (source.json)
