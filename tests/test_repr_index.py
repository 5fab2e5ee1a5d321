"""The representation sees only its config's ``repr_index`` (the env spec's: the Drone's 6 of 18 dims);
callers pass full observations. Point models (every dim) are unchanged: the shipped checkpoints give the
plans they gave before the index existed (tests/data/point_reference_plans.npz, made by that code; the
apartment's entries were remade when its recipe changed and a new checkpoint was shipped, so they pin that
checkpoint's plans against later code)."""

import importlib.util
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from momo_rl import load_representation
from momo_rl.checkpoint import save_checkpoint
from momo_rl.config import ConfigError
from momo_rl.models import ModelConfig, make_representation
from momo_rl.planning import MoMoPlanner

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = ROOT / "tests" / "data" / "point_reference_plans.npz"
KINDS = ("momo", "ivi", "ivi_sa", "vip_sa", "pca_sa")


def _train_repr():
    spec = importlib.util.spec_from_file_location("train_repr", ROOT / "train_repr.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["train_repr"] = module  # dataclasses look their module up while the file executes
    spec.loader.exec_module(module)
    return module


def _reference_inputs() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The support, its Δ and 8 start-goal queries the reference plans were made with."""
    rng = np.random.default_rng(0)
    obs = torch.as_tensor(np.concatenate([rng.uniform(-3, 3, (3000, 2)), rng.normal(0, 0.5, (3000, 2))], 1),
                          dtype=torch.float32)
    delta = torch.as_tensor(np.repeat(rng.uniform(0, 1, 12), 250), dtype=torch.float32)
    q = rng.choice(3000, 16, replace=False)
    return obs, delta, obs[q[:8]], obs[q[8:]]


@pytest.mark.parametrize("name", ["four_obstacles", "contour", "apartment"])
def test_shipped_point_checkpoints_plan_as_before(name: str) -> None:
    reference = np.load(REFERENCE)
    rep = load_representation(ROOT / "checkpoints" / "point" / name / "momo.pt")
    assert rep.cfg.repr_index == [] and rep.repr_index == (0, 1, 2, 3)
    obs, delta, start, goal = _reference_inputs()
    planner = MoMoPlanner(rep, obs, delta, 12)
    for d in (0.0, 0.5, 1.0):
        waypoints, _ = planner.plan(start, goal, d)
        np.testing.assert_array_equal(waypoints.numpy(), reference[f"{name}/plans_{d}"])
    with torch.no_grad():
        psi = rep.encode(obs[:64], delta[:64]).numpy()
    np.testing.assert_allclose(psi, reference[f"{name}/psi"], rtol=0, atol=1e-6)


def _small(kind: str, index: list[int], obs_dim: int = 18) -> torch.nn.Module:
    cfg = ModelConfig(kind=kind, obs_dim=obs_dim, repr_index=index, latent_dim=6, width=16, n_blocks=2,
                      film_width=16, film_layers=2, lowrank_width=16)
    torch.manual_seed(0)
    rep = make_representation(cfg)
    if kind == "pca_sa":
        rep.fit(torch.randn(200, obs_dim), torch.rand(200))
    return rep.eval()


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("index", [[0, 1, 2, 3, 4, 5], [5, 0, 9]])
def test_only_the_indexed_dims_reach_the_encoder(kind: str, index: list[int]) -> None:
    rep = _small(kind, index)
    obs, delta = torch.randn(32, 18), torch.rand(32)
    other = obs.clone()
    hidden = [i for i in range(18) if i not in index]
    other[:, hidden] = torch.randn(32, len(hidden)) * 10
    with torch.no_grad():
        psi = rep.encode(obs, delta)
        torch.testing.assert_close(rep.encode(other, delta), psi, rtol=0, atol=0)
        moved = obs.clone()
        moved[:, index[-1]] += 1.0
        assert not torch.allclose(rep.encode(moved, delta), psi)
        frozen = rep.encoder_at(0.3)
        torch.testing.assert_close(frozen(other), rep.encode(obs, torch.tensor(0.3)), rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match=r"\[\.\.\., 18\]"):
        rep.encode(obs[:, index], delta)  # callers pass full observations, never the subset


@pytest.mark.parametrize("kind", ["momo", "ivi", "ivi_sa"])
def test_contrastive_logits_ignore_the_hidden_dims(kind: str) -> None:
    rep = _small(kind, [0, 1, 2, 3, 4, 5])
    anchor, future, delta = torch.randn(8, 18), torch.randn(8, 18), torch.rand(8, 1)
    noisy_a, noisy_f = anchor.clone(), future.clone()
    noisy_a[:, 6:] += 5.0
    noisy_f[:, 6:] -= 5.0
    with torch.no_grad():
        logits = rep.contrastive_logits(anchor, future, delta)[0]
        torch.testing.assert_close(rep.contrastive_logits(noisy_a, noisy_f, delta)[0], logits, rtol=0, atol=0)


def test_the_index_survives_a_checkpoint(tmp_path: Path) -> None:
    from momo_rl.config import to_dict

    rep = _small("momo", [0, 1, 2, 3, 4, 5])
    path = save_checkpoint(tmp_path / "step_000000001.pt", kind="representation", step=1,
                           config={"model": to_dict(rep.cfg)}, state={"model": rep})
    back = load_representation(path)
    assert back.cfg.repr_index == [0, 1, 2, 3, 4, 5] and back.encoder.in_dim == 6
    obs, delta = torch.randn(16, 18), torch.rand(16)
    with torch.no_grad():
        torch.testing.assert_close(back.encode(obs, delta), rep.encode(obs, delta), rtol=0, atol=0)


def test_bad_indices_are_refused() -> None:
    for index in ([0, 0], [18], [-1]):
        with pytest.raises(ValueError, match="repr_index"):
            ModelConfig(obs_dim=18, repr_index=index).validate()


def test_train_repr_takes_the_index_from_the_dataset_spec() -> None:
    train_repr = _train_repr()

    def dataset(obs_dim: int, meta: dict) -> SimpleNamespace:
        return SimpleNamespace(td={"observation": torch.zeros(3, obs_dim)}, meta=meta)

    cfg = train_repr.Config()
    drone = train_repr.with_dataset_inputs(cfg, dataset(18, {"env_spec": "drone", "map": "drone"}))
    assert (drone.model.obs_dim, drone.model.repr_index) == (18, [0, 1, 2, 3, 4, 5])
    point = train_repr.with_dataset_inputs(cfg, dataset(4, {"env_spec": "four_obstacles"}))
    assert (point.model.obs_dim, point.model.repr_index) == (4, [])  # every dim, as before
    legacy = train_repr.with_dataset_inputs(cfg, dataset(4, {"map": "contour"}))  # no env_spec recorded
    assert legacy.model.repr_index == []
    chosen = train_repr.Config(model=ModelConfig(repr_index=[0, 1, 2]))
    kept = train_repr.with_dataset_inputs(chosen, dataset(18, {"env_spec": "drone"}))
    assert kept.model.repr_index == [0, 1, 2]
    with pytest.raises(ConfigError, match="repr_index"):
        train_repr.with_dataset_inputs(train_repr.Config(model=ModelConfig(repr_index=[7])),
                                       dataset(4, {"env_spec": "four_obstacles"}))
