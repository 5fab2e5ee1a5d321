"""The Drone end to end: drone_tiny → train_repr (MoMo, 50 steps, d_z = 6, γ = 0.8) → evaluate, open and
closed loop, asked of the env spec (no grid map); and the Drone rollout on hand-made plans."""

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import momo_rl.envs as envs
from momo_rl import load_representation
from momo_rl.config import parse_config
from momo_rl.evaluation import cli
from momo_rl.evaluation.rollouts import RolloutConfig
from momo_rl.evaluation.spec_rollouts import roll_out_drone, rollout_function

ROOT = Path(__file__).resolve().parent.parent


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"_pipeline_{Path(name).stem}", ROOT / name)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the file executes
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> tuple[Path, Path]:
    torch.set_num_threads(1)
    base = tmp_path_factory.mktemp("drone_pipeline")
    data, run = base / "drone_tiny", base / "momo"
    config = str(ROOT / "configs" / "datasets" / "drone_tiny.yaml")
    assert _script("datasets/generate.py").main(["--config", config, f"out={data}"]) == 0
    train_repr = _script("train_repr.py")
    cfg = parse_config(train_repr.Config, [f"dataset={data}", f"out_dir={run}", "model.kind=momo", "steps=50",
                                           "model.latent_dim=6", "gamma=0.8", "batch_size=64", "threads=1",
                                           "progress=false", "log_every=25"])
    train_repr.main(cfg)
    return data, run


def test_the_model_sees_position_and_velocity_only(trained: tuple[Path, Path]) -> None:
    data, run = trained
    rep = load_representation(run, dataset=data)
    assert (rep.obs_dim, rep.cfg.repr_index, rep.latent_dim) == (18, [0, 1, 2, 3, 4, 5], 6)
    assert rep.encoder.in_dim == 6
    obs = torch.randn(5, 18)
    other = obs.clone()
    other[:, 6:] = 0.0
    with torch.no_grad():
        torch.testing.assert_close(rep.encode(obs, 0.4), rep.encode(other, 0.4), rtol=0, atol=0)


def test_evaluate_open_and_closed_loop_on_the_drone(trained: tuple[Path, Path], tmp_path: Path) -> None:
    data, run = trained
    out = tmp_path / "eval"
    argv = ["--checkpoint", str(run), "--dataset", str(data), "--delta", "0,0.5,1", "--queries", "4",
            "--bootstrap", "50", "--plot-queries", "2", "--threads", "1", "--out", str(out), "--closed-loop"]
    assert cli.main(argv) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    protocol = metrics["protocol"]
    assert protocol["env_spec"] == "drone" and protocol["plan_index"] == [0, 1, 2]
    assert set(protocol["skipped"]) == {"routes", "retrieval", "grid_detour"}
    assert protocol["queries"] == 4 and protocol["support"]["states"] < protocol["support"]["held_out_states"]
    momo = metrics["methods"]["momo"]["seeds"][0]
    assert set(momo["path"]["clearance_by_delta"]) == {"0", "0.5", "1"} and "routes" not in momo
    assert "retrieval" not in metrics["methods"]
    plans = np.load(out / "plans.npz")
    assert plans["momo/seed0/plans"].shape == (4, 3, 12, 18)
    path_cvar = plans["momo/seed0/path_cvar"]
    assert path_cvar.shape == (4, 3) and np.all((path_cvar >= 0) & (path_cvar <= 1))
    positions = plans["momo/seed0/plans"][..., :3]  # waypoint cost = Σ of the spec's δ of the positions
    expected = envs.get("drone").cost(positions.astype(np.float64)).sum(-1)
    np.testing.assert_allclose(plans["momo/seed0/costs"], expected, rtol=1e-6)
    row = metrics["closed_loop"]["table"]["momo"]["geometric"]["none"]
    assert row["min_success"] is not None and 0.0 <= row["min_success"] <= 1.0
    assert row["control_fixed_plan_rho"] == 0.0  # the same plan at every Δ flies the same way
    assert (out / "plans_momo.png").is_file() and (out / "path_cvar_vs_delta.png").is_file()
    assert cli.main([*argv[:-3], "--out", str(tmp_path / "x"), "--closed-loop", "--tracker", "a.pt"]) == 2


def test_the_drone_rollout_flies_hand_made_plans() -> None:
    spec = envs.get("drone")
    assert rollout_function(spec) is roll_out_drone
    starts = np.array([[1.0, 0.0, 1.0], [2.2, 0.0, 1.0], [1.5, 0.0, 1.0]])
    # the third plan's first leg runs straight through the column
    waypoints = np.array([[[0.0, 1.0, 1.0]], [[0.0, 2.2, 1.0]], [[-1.5, 0.0, 1.0]]])
    goals = np.array([[-1.0, 0.0, 1.0], [-2.2, 0.0, 1.0], [0.0, -1.5, 1.0]])
    r = roll_out_drone(spec, starts, waypoints, goals, RolloutConfig(max_steps=200, waypoint_steps=60))
    assert r.success.tolist() == [True, True, True]  # the blocked waypoint is left after 60 steps
    assert r.cvar[1] > r.cvar[0]  # the wider orbit costs more
    assert r.contact_steps[2] > 0 and r.contact_steps[:2].tolist() == [0, 0]
    assert r.positions.shape[-1] == 3 and int(r.steps.max()) <= 200
    with pytest.raises(ValueError, match="no closed-loop rollout"):
        rollout_function(envs.get("four_obstacles"))


def _tiny_tracker(recipe: str, out: Path) -> Path:
    _script("train_tracker.py").main([
        "--config", str(ROOT / "configs" / "tracker" / f"{recipe}.yaml"), "steps=240", "num_envs=8",
        "frames_per_batch=240", "init_random_frames=240", "sac.hidden=16", "eval_every=240",
        "eval_episodes=8", "threads=1", "progress=false", f"out={out}"])
    return out


def test_evaluate_flies_the_drone_plans_with_a_sac_tracker_too(trained: tuple[Path, Path], tmp_path: Path
                                                               ) -> None:
    data, run = trained
    tracker = _tiny_tracker("drone", tmp_path / "tracker")
    base = ["--checkpoint", str(run), "--dataset", str(data), "--delta", "0,1", "--queries", "2",
            "--bootstrap", "20", "--plot-queries", "0", "--threads", "1", "--closed-loop", "--layers", "none",
            "--max-steps", "150"]
    assert cli.main([*base, "--tracker", f"sac={tracker}", "--out", str(tmp_path / "eval")]) == 0
    closed = json.loads((tmp_path / "eval" / "metrics.json").read_text())["closed_loop"]
    assert set(closed["protocol"]["trackers"]) == {"geometric", "sac"}
    row = closed["table"]["momo"]["sac"]["none"]
    assert row["control_fixed_plan_rho"] == 0.0 and 0.0 <= row["min_success"] <= 1.0
    # a Point tracker is refused before any work
    point = _tiny_tracker("point", tmp_path / "point_tracker")
    assert cli.main([*base, "--tracker", str(point), "--out", str(tmp_path / "y")]) == 2
    assert not (tmp_path / "y").exists()
