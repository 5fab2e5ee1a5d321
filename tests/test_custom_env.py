"""A test-defined environment end to end, with no edit under ``momo_rl/``: a 3-D point mass (observation
[x, y, z, vx, vy, vz], action an acceleration in [−1, 1]³, pure numpy) whose cost δ rises towards a hot
region, registered from here as an EnvSpec, then generate → train_repr (MoMo, 40 steps) → evaluate, open
and closed loop. The closed loop flies plans with this file's rollout, which the test adds to the library's
rollout registry (``spec_rollouts.SPEC_ROLLOUTS``, keyed by spec name)."""

import dataclasses
import importlib.util
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from tensordict import TensorDict

import momo_rl.envs as envs
from momo_rl import load_representation
from momo_rl.config import parse_config
from momo_rl.data.cvar import cvar
from momo_rl.data.dataset import load_dataset
from momo_rl.evaluation import cli, spec_rollouts
from momo_rl.evaluation.rollouts import RolloutConfig, Rollouts
from policies.collect import CollectStats

ROOT = Path(__file__).resolve().parent.parent
NAME = "point3d_test"
DT, MAX_ACCEL = 0.1, 2.0  # s per step, m/s² at |action| = 1
HOT_RADIUS, CORE_RADIUS, HALF_WIDTH = 1.5, 0.2, 2.0  # δ = 0 beyond HOT_RADIUS; a solid core; the box


def point_cost(p: Any) -> Any:
    """δ rises linearly from 0 at HOT_RADIUS to 1 at the origin (the hot region's centre)."""
    r = p.norm(dim=-1) if isinstance(p, torch.Tensor) else np.linalg.norm(p, axis=-1)
    return (1.0 - r / HOT_RADIUS).clip(0.0, 1.0)


def clearance(p: Any) -> Any:
    """Distance to the core's surface or the box's walls, whichever is nearer (<= 0 inside either)."""
    if isinstance(p, torch.Tensor):
        return torch.minimum(p.norm(dim=-1) - CORE_RADIUS, HALF_WIDTH - p.abs().amax(dim=-1))
    return np.minimum(np.linalg.norm(p, axis=-1) - CORE_RADIUS, HALF_WIDTH - np.abs(p).max(axis=-1))


@dataclasses.dataclass
class Collect3DConfig:
    miss_distances: list[float] = dataclasses.field(default_factory=lambda: [0.4, 1.3])  # level i: m
    n_trajectories: int = 64
    steps: int = 50
    noise: float = 0.15  # std of the action noise

    def validate(self) -> None:
        if not self.miss_distances or min(self.n_trajectories, self.steps) < 1:
            raise ValueError("miss_distances must be non-empty, n_trajectories and steps >= 1")


class Simulator:
    """n point masses: v += a·MAX_ACCEL·dt, x += v·dt (semi-implicit Euler)."""

    def __init__(self, n: int) -> None:
        self.obs = np.zeros((n, 6))

    def reset(self, starts: np.ndarray) -> None:
        self.obs[:, :3], self.obs[:, 3:] = starts, 0.0

    def step(self, action: np.ndarray) -> np.ndarray:
        self.obs[:, 3:] += np.clip(action, -1.0, 1.0) * MAX_ACCEL * DT
        self.obs[:, :3] += self.obs[:, 3:] * DT
        return self.obs.copy()


def track(obs: np.ndarray, target: np.ndarray) -> np.ndarray:
    """The reference tracker: a PD law on position towards ``target``, as an action in [−1, 1]³."""
    return np.clip((2.0 * (target - obs[:, :3]) - 2.5 * obs[:, 3:]) / MAX_ACCEL, -1.0, 1.0)


def _by_trajectory(x: np.ndarray) -> torch.Tensor:
    """[T, E, d] time-major -> [E·T, d] float32, trajectories contiguous (the dataset's layout)."""
    return torch.as_tensor(x.transpose(1, 0, 2).reshape(-1, x.shape[-1]), dtype=torch.float32)


def collect(config: Collect3DConfig, seed: int = 0, workers: int = 1, progress: Any = None) -> Any:
    """Scripted flights from x = −1.6 to x = +1.6 through a waypoint at the level's miss distance from the
    hot centre (a random direction in the y-z plane), tracked by ``track`` with noisy actions."""
    config.validate()
    rng = np.random.default_rng(seed)
    e, steps = config.n_trajectories, config.steps
    level = np.arange(e) % len(config.miss_distances)
    angle = rng.uniform(0, 2 * np.pi, e)
    miss = np.asarray(config.miss_distances)[level, None]
    mid = np.stack([np.zeros(e), np.cos(angle), np.sin(angle)], 1) * miss
    start = np.column_stack([np.full(e, -1.6), rng.uniform(-0.3, 0.3, (e, 2))])
    goal = np.column_stack([np.full(e, 1.6), rng.uniform(-0.3, 0.3, (e, 2))])
    sim, on_goal = Simulator(e), np.zeros(e, dtype=bool)
    sim.reset(start)
    obs, act = np.zeros((steps + 1, e, 6)), np.zeros((steps, e, 3))
    obs[0] = sim.obs
    for t in range(steps):
        on_goal |= np.linalg.norm(sim.obs[:, :3] - mid, axis=-1) < 0.3
        target = np.where(on_goal[:, None], goal, mid)
        act[t] = np.clip(track(sim.obs, target) + config.noise * rng.standard_normal((e, 3)), -1, 1)
        obs[t + 1] = sim.step(act[t])
    if progress is not None:
        progress(e)
    done = torch.zeros(e * steps, 1, dtype=torch.bool)
    done[steps - 1 :: steps] = True
    next_obs = _by_trajectory(obs[1:])
    td = TensorDict({"observation": _by_trajectory(obs[:-1]), "action": _by_trajectory(act),
                     "episode": torch.arange(e).repeat_interleave(steps),
                     "next": {"observation": next_obs, "cost": point_cost(next_obs[:, :3])[:, None],
                              "done": done}}, batch_size=[e * steps])
    stats = CollectStats(steps=e * steps, transitions=e * steps, trajectories=e, truncated=0)
    return td, torch.as_tensor(level, dtype=torch.int64), stats


def roll_out(spec: Any, starts: np.ndarray, waypoints: np.ndarray, goals: np.ndarray,
             cfg: RolloutConfig | None = None) -> Rollouts:
    """B rollouts of the spec's tracker in its simulator: each plan's waypoints then the goal (the next one
    inside ``switch_radius`` or after ``waypoint_steps``); success within ``goal_radius`` of the goal."""
    cfg = cfg or RolloutConfig()
    targets = np.concatenate([waypoints, goals[:, None]], 1)
    b, last, t_max = len(starts), targets.shape[1] - 1, cfg.max_steps
    sim, rows, tic = spec.make_simulator(b), np.arange(b), time.perf_counter()
    sim.reset(starts)
    positions, costs = np.zeros((b, t_max + 1, 3)), np.zeros((b, t_max))
    contact, index = np.zeros((b, t_max), dtype=bool), np.zeros((b, t_max), dtype=np.int64)
    i, on, steps, done = np.zeros(b, dtype=np.int64), np.zeros(b, dtype=np.int64), np.full(b, t_max), \
        np.zeros(b, dtype=bool)
    positions[:, 0], obs, t = starts, sim.obs.copy(), 0
    for t in range(t_max):
        obs = sim.step(spec.make_tracker(b)(obs, targets[rows, i]))
        positions[:, t + 1], costs[:, t] = obs[:, :3], spec.cost(obs[:, :3])
        contact[:, t], index[:, t] = spec.clearance(obs[:, :3]) <= 0, i
        arrived = (i == last) & (np.linalg.norm(obs[:, :3] - goals, axis=-1) <= cfg.goal_radius) & ~done
        steps[arrived], done = t + 1, done | arrived
        if done.all():
            break
        on += 1
        move = (i < last) & ((np.linalg.norm(obs[:, :3] - targets[rows, i], axis=-1) <= cfg.switch_radius)
                             | (on >= cfg.waypoint_steps))
        i, on = i + move, np.where(move, 0, on)
    used, steps_t = t + 1, torch.as_tensor(steps)
    cost_t, contact_t = torch.as_tensor(costs[:, :used]), torch.as_tensor(contact[:, :used])
    valid = torch.arange(used) < steps_t[:, None]
    return Rollouts(positions=torch.as_tensor(positions[:, : used + 1], dtype=torch.float32),
                    costs=cost_t.float(), contact=contact_t, waypoint_index=torch.as_tensor(index[:, :used]),
                    steps=steps_t, success=torch.as_tensor(done),
                    cvar=cvar(cost_t, cfg.alpha, lengths=steps_t.clamp(max=used)).float(),
                    total_cost=(cost_t * valid).sum(1).float(), contact_steps=(contact_t & valid).sum(1),
                    wall_s=time.perf_counter() - tic)


def draw(ax: Any) -> None:
    import matplotlib.patches as patches

    ax.add_patch(patches.Circle((0, 0), HOT_RADIUS, fill=False, ls=":", color="0.5"))
    ax.add_patch(patches.Circle((0, 0), CORE_RADIUS, color="0.2"))
    ax.set_xlim(-HALF_WIDTH, HALF_WIDTH)
    ax.set_ylim(-HALF_WIDTH, HALF_WIDTH)


SPEC = envs.EnvSpec(
    name=NAME, obs_dim=6, action_dim=3, plan_index=(0, 1, 2), repr_index=(0, 1, 2, 3, 4, 5),
    point_cost=point_cost, is_valid=lambda p: clearance(p) > 0, clearance=clearance,
    make_simulator=Simulator, collect=collect, make_collect_config=Collect3DConfig,
    make_tracker=lambda n: track, draw=draw,
    dataset_metadata=lambda c: {"map": NAME, "miss_distances": list(c.miss_distances),
                                "risk_level_meaning": "index into miss_distances (m from the hot centre)"},
    world=(HOT_RADIUS, CORE_RADIUS, HALF_WIDTH), description="3-D point mass near a hot region (test)",
    extras={"max_cost": 1.0},
)


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"_custom_env_{Path(name).stem}", ROOT / name)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while the file executes
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def registered():
    envs.register(SPEC, overwrite=True)
    spec_rollouts.SPEC_ROLLOUTS[NAME] = roll_out
    yield SPEC
    spec_rollouts.SPEC_ROLLOUTS.pop(NAME, None)
    envs.base._REGISTRY.pop(NAME, None)  # leave the registry as the other tests expect it


@pytest.fixture(scope="module")
def trained(registered, tmp_path_factory) -> tuple[Path, Path]:
    torch.set_num_threads(1)
    base = tmp_path_factory.mktemp("custom_env")
    data, run = base / "point3d", base / "momo"
    argv = [f"map={NAME}", f"out={data}", "held_fraction=0.2", "collect.n_trajectories=80"]
    assert _script("datasets/generate.py").main(argv) == 0
    train_repr = _script("train_repr.py")
    cfg = parse_config(train_repr.Config, [f"dataset={data}", f"out_dir={run}", "model.kind=momo", "steps=40",
                                           "model.latent_dim=4", "gamma=0.8", "batch_size=64", "threads=1",
                                           "progress=false", "log_every=20"])
    train_repr.main(cfg)
    return data, run


def test_the_dataset_is_labelled_by_the_library(trained: tuple[Path, Path]) -> None:
    data, run = trained
    train = load_dataset(data, "train")
    assert train.meta["env_spec"] == NAME and train.meta["miss_distances"] == [0.4, 1.3]
    assert train.td["observation"].shape[-1] == 6
    traj = train.traj
    near, far = traj["delta"][traj["risk_level"] == 0], traj["delta"][traj["risk_level"] == 1]
    assert near.min() > far.max()  # passing close to the hot centre is the riskier level: higher Δ
    rep = load_representation(run, dataset=data)
    assert rep.obs_dim == 6 and rep.encoder.in_dim == 6 and rep.latent_dim == 4


def test_evaluate_open_and_closed_loop_on_the_custom_env(trained: tuple[Path, Path], tmp_path: Path,
                                                         capsys: pytest.CaptureFixture) -> None:
    data, run = trained
    out = tmp_path / "eval"
    argv = ["--checkpoint", str(run), "--dataset", str(data), "--delta", "0,0.5,1", "--queries", "4",
            "--bootstrap", "50", "--plot-queries", "2", "--threads", "1", "--out", str(out), "--closed-loop",
            "--max-steps", "200", "--waypoint-steps", "15"]
    assert cli.main(argv) == 0
    metrics = json.loads((out / "metrics.json").read_text())
    protocol = metrics["protocol"]
    assert protocol["env_spec"] == NAME and protocol["plan_index"] == [0, 1, 2] and protocol["queries"] == 4
    momo = metrics["methods"]["momo"]["seeds"][0]
    assert set(momo["path"]["clearance_by_delta"]) == {"0", "0.5", "1"}
    plans = np.load(out / "plans.npz")
    assert plans["momo/seed0/plans"].shape == (4, 3, 12, 6)
    positions = plans["momo/seed0/plans"][..., :3]  # waypoint cost = Σ of the spec's δ of the positions
    np.testing.assert_allclose(plans["momo/seed0/costs"], SPEC.cost(positions.astype(np.float64)).sum(-1),
                               rtol=1e-6)
    closed = metrics["closed_loop"]
    assert closed["protocol"]["env"] == NAME and closed["protocol"]["max_steps"] == 200
    row = closed["table"]["momo"]["geometric"]["none"]
    assert row["min_success"] == 1.0  # the PD tracker reaches every goal within 200 steps
    assert row["control_fixed_plan_rho"] == 0.0  # the same plan at every Δ flies the same way
    assert (out / "plans_momo.png").is_file()
    # its rollout takes no policy=, so a learned tracker is refused before any work
    refused = [*argv[:-11], "--out", str(tmp_path / "x"), "--closed-loop", "--tracker", "t.pt"]
    capsys.readouterr()
    assert cli.main(refused) == 2 and not (tmp_path / "x").exists()
    assert "flies its reference tracker only" in capsys.readouterr().err


def test_the_rollout_flies_hand_made_plans(registered) -> None:
    assert spec_rollouts.rollout_function(SPEC) is roll_out
    starts = np.array([[-1.6, 0.0, 0.0], [-1.6, 0.0, 0.0]])
    goals = np.array([[1.6, 0.0, 0.0], [1.6, 0.0, 0.0]])
    waypoints = np.array([[[0.0, 0.4, 0.0]], [[0.0, 0.0, 1.3]]])  # near the hot centre / far from it
    r = roll_out(SPEC, starts, waypoints, goals, RolloutConfig(max_steps=200, waypoint_steps=40))
    assert r.success.tolist() == [True, True] and int(r.steps.max()) < 200
    assert r.cvar[0] > r.cvar[1] + 0.2
    assert r.positions.shape[-1] == 3 and r.contact_steps.tolist() == [0, 0]
