"""Goal-reaching env, goal-conditioned SAC, and train_tracker.py (learning, checkpoints, resume)."""

from __future__ import annotations

import csv
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from momo_rl.checkpoint import CheckpointError, list_checkpoints, load_checkpoint
from momo_rl.config import ConfigError
from momo_rl.envs.maps import load_map
from momo_rl.io import ExistsError
from policies.goal_env import GoalEnvConfig, GridGoalSampler, evaluate_goal_reaching, make_goal_env
from policies.sac import DeterministicPolicy, SACAgent, SACConfig, load_tracker, make_her_buffer

ROOT = Path(__file__).resolve().parent.parent
spec = importlib.util.spec_from_file_location("train_tracker", ROOT / "train_tracker.py")
train_tracker = importlib.util.module_from_spec(spec)
sys.modules["train_tracker"] = train_tracker
spec.loader.exec_module(train_tracker)

# Goals one grid move away with a generous radius: a task SAC + HER learns in a few thousand updates.
SHORT = ["env.min_cells=1", "env.max_cells=1", "env.success_radius=0.25", "env.max_steps=30",
         "sac.hidden=64", "sac.batch_size=128", "sac.lr=1e-3", "sac.gamma=0.9", "num_envs=8",
         "frames_per_batch=240", "utd=1.0",
         "init_random_frames=480", "eval_episodes=128", "log_every=480", "threads=1"]


def test_goal_env_specs_rewards_and_exact_starts():
    env = make_goal_env(GoalEnvConfig(max_steps=20), 6, seed=1)
    check_env_specs(env)
    import numpy as np

    start = torch.as_tensor(env.sampler.starts(6, np.random.default_rng(5)), dtype=torch.float32)
    td = env.reset(TensorDict({"start": start}, batch_size=[6]))
    torch.testing.assert_close(td["observation"][:, :2], start)
    assert (td["observation"][:, 2:] == 0).all()
    ro = env.rollout(20, break_when_any_done=False, auto_reset=False, tensordict=td)
    dist = (ro["next", "achieved_goal"] - ro["goal"]).norm(dim=-1, keepdim=True)
    assert torch.equal(ro["next", "is_success"], dist <= env.success_radius)
    assert torch.equal(ro["next", "reward"], ro["next", "is_success"].float() - 1)
    assert ro["next", "truncated"][:, -1].all() and not ro["next", "truncated"][:, :-1].any()
    with pytest.raises(ValueError, match="free cell"):
        env.reset(TensorDict({"start": torch.zeros(6, 2) + 100.0}, batch_size=[6]))


def test_goals_are_a_few_moves_away():
    env = make_goal_env(GoalEnvConfig(min_cells=2, max_cells=3), 256, seed=0)
    td = env.reset()
    gap = (td["goal"] - td["achieved_goal"]).norm(dim=-1)
    cell = 0.5
    assert (gap > 0.5 * cell).all() and (gap < 3 * 1.5 * cell).all()
    assert env.sampler.grid_map.is_free(td["goal"].numpy()).all()


def test_hidden_goals_are_behind_a_wall_and_evaluation_stays_uniform(monkeypatch):
    import numpy as np

    from momo_rl.envs.costs import segment_clearance
    from policies import goal_env as goal_env_module

    def line_of_sight(sampler, starts, goals):
        centre = sampler.grid_map.cell_centers()
        a = centre[tuple(sampler.grid_map.xy_to_cell(starts).T)]
        b = centre[tuple(sampler.grid_map.xy_to_cell(goals).T)]
        return segment_clearance(torch.as_tensor(a), torch.as_tensor(b), sampler.grid_map).numpy() >= 0.1

    uniform = goal_env_module.GridGoalSampler(load_map("apartment"), 1, 5)
    hidden = goal_env_module.GridGoalSampler(load_map("apartment"), 1, 5, hidden_fraction=1.0)
    starts = uniform.starts(400, np.random.default_rng(0))
    seen_uniform = line_of_sight(uniform, starts, uniform.goals(starts, np.random.default_rng(1)))
    seen_hidden = line_of_sight(hidden, starts, hidden.goals(starts, np.random.default_rng(1)))
    assert 0.5 < seen_uniform.mean() < 0.9  # a floor plan: some goals round a corner
    has_hidden = np.array([len(hidden.hidden[i]) > 0 for i in
                           hidden.cell_index[tuple(hidden.grid_map.xy_to_cell(starts).T)]])
    assert not seen_hidden[has_hidden].any()  # every start that has a hidden goal got one
    with pytest.raises(ValueError, match="hidden_goal_fraction"):
        GoalEnvConfig(hidden_goal_fraction=1.5).validate()
    made = []
    real = goal_env_module.make_goal_env
    monkeypatch.setattr(goal_env_module, "make_goal_env",
                        lambda cfg, *a, **k: made.append(cfg) or real(cfg, *a, **k))
    evaluate_goal_reaching(lambda td: td.set("action", torch.zeros(td.batch_size[0], 2)),
                           GoalEnvConfig(map="apartment", max_steps=2, hidden_goal_fraction=0.7), 4)
    assert made[0].hidden_goal_fraction == 0.0 and not made[0].chain_goals


def test_her_relabels_with_future_achieved_goals():
    cfg = SACConfig(batch_size=64, her_ratio=1.0)
    env = make_goal_env(GoalEnvConfig(max_steps=10), 4, seed=0)
    ro = env.rollout(10, break_when_any_done=False)
    from policies.sac import prepare_for_replay

    buffer = make_her_buffer(cfg, 0.15)
    flat = prepare_for_replay(ro)
    buffer.extend(flat)
    batch = buffer.sample()
    # every relabelled goal is a position the same agent reached at or after this step (rows of 10)
    achieved = flat["next", "achieved_goal"]
    for i, goal in zip(batch["index"].tolist(), batch["goal"]):
        row_end = (i // 10 + 1) * 10
        assert ((achieved[i:row_end] - goal).norm(dim=-1) < 1e-6).any()
    dist = (batch["next", "achieved_goal"] - batch["goal"]).norm(dim=-1, keepdim=True)
    assert torch.equal(batch["next", "reward"], (dist <= 0.15).float() - 1)


def test_sac_learns_short_goals(tmp_path):
    untrained = SACAgent(4, 2, [0, 1], SACConfig(hidden=64))
    env_cfg = GoalEnvConfig(min_cells=1, max_cells=1, success_radius=0.25, max_steps=30)
    before = evaluate_goal_reaching(DeterministicPolicy(untrained.actor), env_cfg, 128, seed=1_000_003)
    summary = train_tracker.main(["--config", str(ROOT / "configs/tracker/point.yaml"), *SHORT,
                                  "steps=2400", "eval_every=2400", f"out={tmp_path / 'run'}"])
    assert summary["frames"] == 2400
    # measured: success 0.01 -> 0.67 in 2160 updates (seed 0); the bound leaves room for other machines
    assert summary["success"] >= before["success"] + 0.25, (before, summary)
    assert summary["final_distance"] < before["final_distance"]


def test_checkpoint_roundtrip_resume_and_refusals(tmp_path):
    out = tmp_path / "run"
    base = ["--config", str(ROOT / "configs/tracker/point.yaml"), *SHORT, "sac.hidden=16", "eval_episodes=16",
            "utd=0.1", "eval_every=480", "checkpoint_every=480", f"out={out}"]
    first = train_tracker.main([*base, "steps=960"])
    assert first["frames"] == 960
    assert [s for s, _ in list_checkpoints(out)] == [480, 960]
    ckpt = load_checkpoint(out)
    assert ckpt.config["env"]["map"] == "four_obstacles" and ckpt.config["sac"]["hidden"] == 16

    # the small tracker file acts exactly like the trained actor, deterministically
    policy = load_tracker(out / "tracker.pt", "four_obstacles")
    agent = SACAgent(4, 2, [0, 1], SACConfig(hidden=16))
    agent.load_state_dict(ckpt.state["agent"])
    td = make_goal_env(GoalEnvConfig(), 32, seed=3).reset()
    expected = DeterministicPolicy(agent.actor)(td.clone())["action"]
    torch.testing.assert_close(policy(td.clone())["action"], expected)

    with pytest.raises(ExistsError):
        train_tracker.main([*base, "steps=960"])
    with pytest.raises(CheckpointError, match="sac.hidden"):
        train_tracker.main([*base, "steps=1440", "resume=true", "sac.hidden=32"])
    resumed = train_tracker.main([*base, "steps=1440", "resume=true"])
    assert resumed["frames"] == 1440 and resumed["updates"] > first["updates"]
    assert load_checkpoint(out).step == 1440
    with (out / "metrics.csv").open() as f:
        frames = [int(row["frames"]) for row in csv.DictReader(f)]
    assert frames == sorted(frames) and frames[-1] == 1440 and 960 in frames
    with pytest.raises(ConfigError):
        train_tracker.main([*base, "steps=960", "env.no_such_key=1"])


def test_batched_simulator_matches_the_gymnasium_env():
    """K agents in one model move exactly like the single-agent Gymnasium env (same info signals)."""
    import numpy as np

    from momo_rl.envs import make_point_env
    from policies.goal_env import PointSimulator

    gym_env = make_point_env("four_obstacles")
    sim = PointSimulator(gym_env.grid_map, 3)
    rng = np.random.default_rng(0)
    free_centers = gym_env.grid_map.cell_centers()[~gym_env.grid_map.occupancy]
    starts = np.random.default_rng(1).permutation(free_centers)[:3]
    sim.reset(np.arange(3), starts)
    obs, _ = gym_env.reset(options={"start": starts[1]})
    for _ in range(60):
        actions = rng.uniform(-1, 1, size=(3, 2))
        sim.step(actions)
        obs, _, _, _, info = gym_env.step(actions[1])
        np.testing.assert_allclose(sim.observation()[1], obs, atol=1e-5)
        cost, dist, contact = sim.safety()
        assert cost[1] == pytest.approx(info["cost"], abs=1e-6) and contact[1] == info["contact"]
        assert dist[1] == pytest.approx(info["obstacle_distance"], abs=1e-6)


def test_success_is_broken_down_by_grid_moves_to_the_goal():
    """``moves`` is the BFS distance of start and goal cells; the evaluation reports success per distance,
    and the per-distance rates recombine into the overall one."""
    sampler = GridGoalSampler(load_map("four_obstacles"), 2, 4)
    rng = np.random.default_rng(0)
    starts = sampler.starts(300, rng)
    moves = sampler.moves(starts, sampler.goals(starts, rng))
    assert set(np.unique(moves)) == {2.0, 3.0, 4.0}
    assert (sampler.moves(starts, starts) == 0).all()
    # standing still with a 0.6 m radius: only the nearest goals count as reached
    cfg = GoalEnvConfig(min_cells=1, max_cells=3, max_steps=2, success_radius=0.6)
    still = evaluate_goal_reaching(lambda td: td.set("action", torch.zeros(td.batch_size[0], 2)), cfg, 200)
    by_moves = {m: still[f"success_{m}_moves"] for m in (1, 2, 3)}
    assert by_moves[1] > by_moves[3] == 0.0
    env = make_goal_env(cfg, 200, seed=0)  # the evaluation's own goals: same config, same seed
    td = env.reset()
    counts = np.bincount(env.sampler.moves(td["achieved_goal"].numpy(), td["goal"].numpy()).astype(int))
    assert [still[f"goals_{m}_moves"] for m in (1, 2, 3)] == counts[1:].tolist()
    overall = sum(counts[m] * by_moves[m] for m in by_moves) / counts.sum()
    assert overall == pytest.approx(still["success"])
