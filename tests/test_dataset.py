"""Dataset format: labelling, trajectory split, memmap storage, metadata, hash checks, atomic writes."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict

from momo_rl.data import dataset as dataset_module
from momo_rl.data.cvar import cvar
from momo_rl.data.dataset import DatasetError, load_dataset, write_dataset
from momo_rl.data.scaler import DeltaScaler
from momo_rl.data.synthetic import random_walk_transitions
from momo_rl.io import ExistsError


@pytest.fixture(scope="module")
def source():
    return random_walk_transitions(60, min_length=3, max_length=40, seed=7)


@pytest.fixture(scope="module")
def written(source, tmp_path_factory):
    transitions, risk = source
    path = tmp_path_factory.mktemp("ds") / "tiny"
    write_dataset(path, transitions, risk, metadata={"map": "synthetic", "risk_weights": [0.0, 3.0, 15.0]})
    return path


def test_round_trip_labels_and_split(source, written):
    transitions, risk = source
    train, held = load_dataset(written, "train"), load_dataset(written, "held")
    assert len(train) + len(held) == transitions.batch_size[0]
    source_ids = torch.cat([train.traj["source_episode"], held.traj["source_episode"]])
    assert sorted(source_ids.tolist()) == list(range(60))
    assert 3 <= held.num_trajectories <= 9  # ≈ 10 % of 60, per risk level
    assert set(held.traj["risk_level"].tolist()) == {0.0, 1.0, 2.0}  # stratified: every level is held out
    for ds in (train, held):
        assert ds.td["delta"].shape == (len(ds), 1) and ds.td["episode"].dtype == torch.int64
        for e in range(ds.num_trajectories):
            start, length = int(ds.traj["start"][e]), int(ds.traj["length"][e])
            src = int(ds.traj["source_episode"][e])
            src_steps = transitions[transitions["episode"] == src]
            steps = ds.td[start : start + length]
            assert (steps["episode"] == e).all()
            assert torch.equal(steps["observation"], src_steps["observation"])
            assert torch.equal(steps["next", "observation"], src_steps["next", "observation"])
            assert (steps["delta"] == ds.traj["delta"][e]).all()
            expected_cvar = cvar(src_steps["next", "cost"].reshape(-1), 0.9)
            assert ds.traj["cvar"][e].item() == pytest.approx(expected_cvar.item(), rel=1e-6)
            assert ds.traj["risk_level"][e] == risk[src]
    # The scaler is fitted on the training trajectories only and stored with the data.
    refit = DeltaScaler("quantile").fit(train.traj["cvar"])
    torch.testing.assert_close(refit.transform(held.traj["cvar"]), held.traj["delta"].clone())
    torch.testing.assert_close(train.scaler.transform(train.traj["cvar"]), train.traj["delta"].clone())
    assert train.traj["delta"].min() == 0.0 and train.traj["delta"].max() == 1.0
    # Costs grow with the synthetic risk level, so Δ does too on average.
    mean_delta = [train.traj["delta"][train.traj["risk_level"] == lvl].mean() for lvl in (0.0, 1.0, 2.0)]
    assert mean_delta[0] < mean_delta[1] < mean_delta[2]


def test_metadata(written):
    ds = load_dataset(written)
    meta = ds.meta
    assert meta["map"] == "synthetic" and meta["risk_weights"] == [0.0, 3.0, 15.0]
    assert meta["format_version"] == dataset_module.FORMAT_VERSION and meta["alpha"] == 0.9
    assert meta["scaler"]["kind"] == "quantile" and ds.scaler.kind == "quantile"
    assert meta["counts"]["train"] == {"trajectories": ds.num_trajectories, "transitions": len(ds)}
    assert ds.content_hash == meta["content_hash"]["train"] != meta["content_hash"]["held"]
    assert meta["obs_dim"] == 4 and meta["action_dim"] == 2 and meta["zero_risk"] == "lowest"
    json.dumps(meta)


def test_a_fitted_scaler_labels_on_its_own_scale(source, written, tmp_path):
    transitions, risk = source
    other = DeltaScaler("minmax").fit(torch.tensor([0.0, 100.0]))  # fitted elsewhere: kept as it is
    path = write_dataset(tmp_path / "rescaled", transitions, risk, scaler=other)
    ds = load_dataset(path)
    assert ds.meta["scaler"] == other.state_dict()
    torch.testing.assert_close(ds.traj["delta"].clone(), (ds.traj["cvar"] / 100.0).clamp(0, 1))
    assert ds.traj["delta"].max() < 1.0  # not refitted to this data's own range


def test_split_is_seeded_and_hash_tracks_content(source, tmp_path):
    transitions, risk = source
    a = load_dataset(write_dataset(tmp_path / "a", transitions, risk, seed=3))
    b = load_dataset(write_dataset(tmp_path / "b", transitions, risk, seed=3))
    c = load_dataset(write_dataset(tmp_path / "c", transitions, risk, seed=4, scaler="minmax"))
    assert a.content_hash == b.content_hash
    assert torch.equal(a.traj["source_episode"], b.traj["source_episode"])
    assert a.content_hash != c.content_hash
    assert c.scaler.kind == "minmax"


def test_existing_dataset_is_refused_unless_overwrite(source, tmp_path):
    transitions, risk = source
    path = write_dataset(tmp_path / "d", transitions, risk, seed=0)
    first = load_dataset(path).content_hash
    with pytest.raises(ExistsError, match="overwrite"):
        write_dataset(path, transitions, risk, seed=1)
    write_dataset(path, transitions, risk, seed=1, overwrite=True)
    assert load_dataset(path).content_hash != first


def test_crash_midway_leaves_no_dataset(source, tmp_path, monkeypatch):
    transitions, risk = source
    calls = []
    real_save = dataset_module._save_split

    def save_then_crash(directory, steps, traj):
        calls.append(directory)
        if len(calls) == 2:
            raise KeyboardInterrupt("simulated crash while writing the held split")
        return real_save(directory, steps, traj)

    monkeypatch.setattr(dataset_module, "_save_split", save_then_crash)
    with pytest.raises(KeyboardInterrupt):
        write_dataset(tmp_path / "e", transitions, risk)
    assert list(tmp_path.iterdir()) == []  # neither the final name nor a partial folder


def _with_nan(t):
    return t.index_fill(0, torch.tensor([5]), torch.nan)


def _corrupt(td, key, value):
    bad = td.clone()
    bad[key] = value
    return bad


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda td: td.exclude("action"), "lack the keys"),
        (lambda td: _corrupt(td, "observation", _with_nan(td["observation"])),
         "observation contains NaN"),
        (lambda td: _corrupt(td, ("next", "cost"), -td["next", "cost"] - 1), "non-negative"),
        (lambda td: _corrupt(td, ("next", "cost"), td["next", "cost"][:, 0]), r"cost must be float \[N, 1"),
        (lambda td: _corrupt(td, "episode", td["episode"].flip(0)), "contiguous and sorted"),
        (lambda td: _corrupt(td, "episode", td["episode"] + 1), "contiguous and sorted"),
        (lambda td: _corrupt(td, "episode", td["episode"].int()), "int64"),
        (lambda td: _corrupt(td, ("next", "done"), torch.zeros_like(td["next", "done"])), "last step"),
        (lambda td: _corrupt(td, ("next", "done"), torch.ones_like(td["next", "done"])), "inside episode"),
        (lambda td: _corrupt(td, ("next", "observation"), td["observation"]), "differs from observation"),
        (lambda td: td.set("delta", torch.zeros(td.batch_size[0], 1)), "already carry 'delta'"),
    ],
)
def test_bad_transitions_are_rejected_and_nothing_is_written(source, tmp_path, mutate, message):
    transitions, risk = source
    with pytest.raises(ValueError, match=message):
        write_dataset(tmp_path / "bad", mutate(transitions.clone()), risk)
    assert not (tmp_path / "bad").exists()


def test_bad_arguments_are_rejected(source, tmp_path):
    transitions, risk = source
    with pytest.raises(ValueError, match="alpha"):
        write_dataset(tmp_path / "x", transitions, risk, alpha=1.5)
    with pytest.raises(ValueError, match="held_fraction"):
        write_dataset(tmp_path / "x", transitions, risk, held_fraction=0.0)
    with pytest.raises(ValueError, match="risk_level"):
        write_dataset(tmp_path / "x", transitions, risk[:-1])
    with pytest.raises(ValueError, match="NaN"):
        write_dataset(tmp_path / "x", transitions, torch.full_like(risk, float("nan")))
    with pytest.raises(ValueError, match="JSON"):
        write_dataset(tmp_path / "x", transitions, risk, metadata={"map": object()})
    with pytest.raises(ValueError, match="reserved"):
        write_dataset(tmp_path / "x", transitions, risk, metadata={"alpha": 0.5})
    with pytest.raises(ValueError, match="kind"):
        write_dataset(tmp_path / "x", transitions, risk, scaler="zscore")
    assert not (tmp_path / "x").exists()


@pytest.fixture()
def copy_of(written, tmp_path):
    import shutil

    path = tmp_path / "copy"
    shutil.copytree(written, path)
    return path


def test_missing_and_truncated_files_are_named(copy_of):
    obs_file = copy_of / "train" / "steps" / "observation.memmap"
    with open(obs_file, "r+b") as f:
        f.truncate(obs_file.stat().st_size - 8)
    with pytest.raises(DatasetError, match=r"observation\.memmap.*truncated"):
        load_dataset(copy_of, verify=False)
    obs_file.unlink()
    with pytest.raises(DatasetError, match=r"missing: .*observation\.memmap"):
        load_dataset(copy_of)
    load_dataset(copy_of, "held")  # the other split is intact
    (copy_of / "meta.json").unlink()
    with pytest.raises(DatasetError, match="meta.json"):
        load_dataset(copy_of, "held")
    with pytest.raises(DatasetError, match="no dataset"):
        load_dataset(copy_of / "nowhere")


def test_corrupted_bytes_are_caught_by_the_hash(copy_of):
    cost_file = copy_of / "held" / "steps" / "next" / "cost.memmap"
    data = bytearray(cost_file.read_bytes())
    data[5] ^= 0xFF
    cost_file.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match=r"cost\.memmap is corrupted"):
        load_dataset(copy_of, "held")
    load_dataset(copy_of, "held", verify=False)  # sizes, shapes and dtypes still match


def test_wrong_format_version_and_bad_split(copy_of):
    meta = json.loads((copy_of / "meta.json").read_text())
    (copy_of / "meta.json").write_text(json.dumps({**meta, "format_version": 99}))
    with pytest.raises(DatasetError, match="format version 99"):
        load_dataset(copy_of)
    with pytest.raises(ValueError, match="split"):
        load_dataset(copy_of, "test")


def test_loaded_tables_are_copy_on_write_and_torchrl_readable(copy_of):
    ds = load_dataset(copy_of)
    original = ds.td["observation"][0].clone()
    ds.td["observation"][0] += 1000.0  # e.g. a careless in-place normalisation
    ds.traj["delta"].zero_()
    again = load_dataset(copy_of)  # the hash check passes: nothing reached the files
    assert torch.equal(again.td["observation"][0], original)
    assert ds.td.device == torch.device("cpu")
    steps = TensorDict.load_memmap(copy_of / "train" / "steps")  # plain td.memmap folders
    assert (steps == again.td).all()


def test_to_device_copies(written):
    ds = load_dataset(written, "held")
    moved = ds.to("cpu")
    assert len(moved) == len(ds) and moved.content_hash == ds.content_hash


def test_cost_free_trajectories_are_labelled_lowest_or_uniformly_at_random() -> None:
    from momo_rl.data.scaler import preference_labels

    cvar = torch.cat([torch.zeros(400), torch.linspace(0.1, 2.0, 100)])
    train = torch.ones(500, dtype=torch.bool)
    train[::10] = False
    lowest = preference_labels(cvar, train, DeltaScaler("quantile"))
    assert (lowest[:400] == 0).all()  # the paper's labels: Δ = 0 is the cost-free point mass
    uniform = preference_labels(cvar, train, DeltaScaler("quantile"), "uniform", seed=3)
    free = uniform[:400]
    assert 0.0 <= float(free.min()) and float(free.max()) <= 1.0 and 0.4 < float(free.mean()) < 0.6
    assert float((free < 0.1).float().mean()) < 0.2  # no point mass left at 0
    assert torch.equal(uniform, preference_labels(cvar, train, DeltaScaler("quantile"), "uniform", seed=3))
    other_seed = preference_labels(cvar, train, DeltaScaler("quantile"), "uniform", seed=4)
    assert not torch.equal(uniform, other_seed)
    # the others keep their order and span [0, 1] on their own: the least costly is the lowest Δ
    assert float(uniform[400]) == 0.0 and float(uniform[-1]) == 1.0 and (uniform[400:].diff() >= 0).all()
    with pytest.raises(ValueError, match="zero_risk must be one of"):
        preference_labels(cvar, train, DeltaScaler("quantile"), "random")
    with pytest.raises(ValueError, match="positive CVaR"):
        preference_labels(torch.zeros(10), torch.ones(10, dtype=torch.bool), DeltaScaler(), "uniform")


def test_write_dataset_records_its_zero_risk_labels(source, tmp_path) -> None:
    transitions, risk = source
    transitions = transitions.clone()
    costs = transitions["next", "cost"]
    episode = transitions["episode"].reshape(-1)
    costs[episode % 4 == 0] = 0.0  # every fourth trajectory is cost-free
    path = write_dataset(tmp_path / "zu", transitions, risk, zero_risk="uniform")
    ds = load_dataset(path)
    assert ds.meta["zero_risk"] == "uniform"
    free = ds.traj["cvar"].reshape(-1) <= 0
    assert free.any() and (ds.traj["delta"].reshape(-1)[free] > 0).any()
    with pytest.raises(ValueError, match="zero_risk"):
        write_dataset(tmp_path / "bad", transitions, risk, zero_risk="sometimes")
    assert not (tmp_path / "bad").exists()
