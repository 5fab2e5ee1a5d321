"""train_repr.py end to end on tiny datasets: checkpoints, exact resume, compatibility, corruption."""

import csv
import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from momo_rl.checkpoint import (
    CheckpointError,
    capture_rng_state,
    check_compatible,
    export_checkpoint,
    latest_checkpoint,
    load_checkpoint,
    load_representation,
    restore_rng_state,
    save_checkpoint,
)
from momo_rl.config import ConfigError, load_config, to_dict
from momo_rl.data.dataset import write_dataset
from momo_rl.data.synthetic import random_walk_transitions
from momo_rl.io import ExistsError
from momo_rl.models import ModelConfig, make_representation

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("train_repr", ROOT / "train_repr.py")
train_repr = importlib.util.module_from_spec(_spec)
sys.modules["train_repr"] = train_repr  # dataclasses look their module up while the file executes
_spec.loader.exec_module(train_repr)

SMALL = ["model.width=16", "model.n_blocks=2", "model.film_width=16", "model.film_layers=2",
         "model.lowrank_width=16"]


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    paths = []
    for seed in (0, 1):
        td, risk = random_walk_transitions(40, min_length=10, max_length=40, seed=seed)
        paths.append(write_dataset(root / f"walk{seed}", td, risk, seed=seed,
                                   metadata={"map": "walk", "env": "synthetic/RandomWalk-v0"}))
    return paths


def _cfg(dataset, out, *overrides):
    return load_config(train_repr.Config, [], [f"dataset={dataset}", f"out_dir={out}", "batch_size=16",
                                               "log_every=5", "checkpoint_every=10", "progress=false",
                                               "threads=1", *SMALL, *overrides])


def _weights(run_dir):
    return load_checkpoint(run_dir).state["model"]


@pytest.mark.parametrize("kind", ["momo", "vip_sa"])
def test_killed_and_resumed_run_ends_with_identical_weights(datasets, tmp_path, kind):
    full = train_repr.main(_cfg(datasets[0], tmp_path / "full", f"model.kind={kind}", "steps=30"))
    part = _cfg(datasets[0], tmp_path / "part", f"model.kind={kind}", "steps=30")
    train_repr.main(part, stop_after=17)  # "killed" at step 17: the last checkpoint is step 10
    assert load_checkpoint(tmp_path / "part").step == 10
    with pytest.raises(ExistsError, match="resume=true"):
        train_repr.main(part)
    resumed = train_repr.main(_cfg(datasets[0], tmp_path / "part", f"model.kind={kind}", "steps=30",
                                   "resume=true"))
    a, b = _weights(full), _weights(resumed)
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert load_checkpoint(resumed).step == 30
    # the metrics log has one row per logging step, the killed run's rows after step 10 dropped
    with (resumed / "metrics.csv").open() as f:
        assert [int(r["step"]) for r in csv.DictReader(f)] == [5, 10, 15, 20, 25, 30]


def test_resume_refuses_other_dataset_and_incompatible_config(datasets, tmp_path):
    run = train_repr.main(_cfg(datasets[0], tmp_path / "run", "steps=10"))
    with pytest.raises(CheckpointError, match="content hash"):
        train_repr.main(_cfg(datasets[1], run, "steps=20", "resume=true"))
    with pytest.raises(CheckpointError, match="lr"):
        train_repr.main(_cfg(datasets[0], run, "steps=20", "resume=true", "lr=0.1"))
    with pytest.raises(CheckpointError, match="model.width"):
        train_repr.main(_cfg(datasets[0], run, "steps=20", "resume=true", "model.width=32"))
    # allowed changes: more steps
    train_repr.main(_cfg(datasets[0], run, "steps=15", "resume=true"))
    assert load_checkpoint(run).step == 15


def test_checkpoint_round_trip_gives_identical_encodings(datasets, tmp_path):
    for kind in ("momo", "ivi", "ivi_sa", "pca_sa", "vip_sa"):
        run = train_repr.main(_cfg(datasets[0], tmp_path / kind, f"model.kind={kind}", "steps=5"))
        model = load_representation(run)
        again = load_representation(latest_checkpoint(run))
        obs, delta = torch.randn(9, 4), torch.rand(9)
        assert torch.equal(model.encode(obs, delta), again.encode(obs, delta))
        assert model.kind == kind and model.delta_scaler is not None and model.dataset_hash
        assert model.dataset_env == {"env": "synthetic/RandomWalk-v0", "map": "walk", "obs_dim": 4}
    # the recorded environment: another dataset of the same map is accepted (a warning), another map not
    with pytest.warns(UserWarning, match="other data of map 'walk'"):
        load_representation(run, dataset=datasets[1])
    with pytest.raises(CheckpointError, match="map 'walk'.*map 'maze'"):
        load_representation(run, dataset={"map": "maze", "env": "synthetic/RandomWalk-v0", "obs_dim": 4})
    # a model saved by hand comes back bit-identical
    torch.manual_seed(0)
    m = make_representation(ModelConfig(kind="momo", width=16, n_blocks=2))
    torch.nn.init.normal_(m.film.net[-1].weight, std=0.2)
    path = save_checkpoint(tmp_path / "m.pt", kind="representation", step=0, config={"model": to_dict(m.cfg)},
                           state={"model": m})
    back = load_representation(path)
    obs, delta = torch.randn(5, 4), torch.rand(5, 1)
    assert torch.equal(m.encode(obs, delta), back.encode(obs, delta))
    assert torch.equal(m.transition(delta), back.transition(delta))


def test_weights_only_export_plans_the_same_and_refuses_to_resume(datasets, tmp_path):
    run = train_repr.main(_cfg(datasets[0], tmp_path / "run", "steps=5"))
    shipped = export_checkpoint(run, tmp_path / "momo.pt")
    assert shipped.stat().st_size < 0.6 * latest_checkpoint(run).stat().st_size  # no optimizer state
    obs, delta = torch.randn(9, 4), torch.rand(9)
    assert torch.equal(load_representation(run).encode(obs, delta),
                       load_representation(shipped).encode(obs, delta))
    assert load_checkpoint(shipped).extra["exported_from"]["dropped"] == ["optimizer"]
    with pytest.raises(FileExistsError, match="overwrite"):
        export_checkpoint(run, shipped)
    copy = tmp_path / "copy" / "checkpoints"
    copy.mkdir(parents=True)
    (copy / "step_000000005.pt").write_bytes(shipped.read_bytes())  # a user resumes from the export
    (copy.parent / "config.json").write_bytes((run / "config.json").read_bytes())
    with pytest.raises(CheckpointError, match="weights-only export"):
        train_repr.main(_cfg(datasets[0], copy.parent, "steps=10", "resume=true"))


def test_corrupt_truncated_and_foreign_checkpoints_are_clear_errors(tmp_path):
    m = make_representation(ModelConfig(kind="ivi", width=8, n_blocks=1))
    path = save_checkpoint(tmp_path / "c.pt", kind="representation", step=3, config={"model": to_dict(m.cfg)},
                           state={"model": m}, rng=capture_rng_state())
    data = path.read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    flipped = bytearray(data)
    flipped[-10] ^= 0xFF
    (tmp_path / "flip.pt").write_bytes(bytes(flipped))
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    for name, msg in (("trunc.pt", "corrupt or truncated"), ("flip.pt", "corrupt or truncated"),
                      ("junk.pt", "not a momo-rl checkpoint"), ("missing.pt", "not found")):
        with pytest.raises(CheckpointError, match=msg):
            load_checkpoint(tmp_path / name)
    sac = save_checkpoint(tmp_path / "sac.pt", kind="sac", step=1, config={}, state={"actor": m})
    with pytest.raises(CheckpointError, match="not a representation"):
        load_representation(sac)
    with pytest.raises(CheckpointError, match="expected 'representation'"):
        check_compatible(load_checkpoint(sac), kind="representation")
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(CheckpointError, match="no checkpoint"):
        load_checkpoint(tmp_path / "empty_dir")


def test_rng_state_round_trip():
    g = torch.Generator().manual_seed(5)
    state = capture_rng_state({"sampler": g})
    first = (torch.rand(3), torch.rand(2, generator=g))
    restore_rng_state(state, {"sampler": g})
    assert torch.equal(first[0], torch.rand(3)) and torch.equal(first[1], torch.rand(2, generator=g))
    with pytest.raises(CheckpointError, match="other"):
        restore_rng_state(state, {"other": g})


def test_overwrite_and_bad_config(datasets, tmp_path):
    run = train_repr.main(_cfg(datasets[0], tmp_path / "r", "model.kind=ivi", "steps=5"))
    train_repr.main(_cfg(datasets[0], run, "model.kind=ivi", "steps=5", "overwrite=true", "seed=1"))
    assert load_checkpoint(run).config["seed"] == 1
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "precious.txt").write_text("keep me")
    with pytest.raises(ExistsError, match="not a train_repr run"):
        train_repr.main(_cfg(datasets[0], tmp_path / "other", "steps=5", "overwrite=true"))
    with pytest.raises(ConfigError, match="nope"):
        _cfg(datasets[0], tmp_path / "x", "nope=1")
    with pytest.raises(ValueError, match="kind"):
        _cfg(datasets[0], tmp_path / "x", "model.kind=bogus")


def test_command_line_entry_point(datasets, tmp_path):
    out = tmp_path / "cli"
    recipe = ROOT / "configs" / "repr" / "four_obstacles.yaml"
    cmd = [sys.executable, str(ROOT / "train_repr.py"), "--config", str(recipe),
           f"dataset={datasets[0]}", f"out_dir={out}", "model.kind=ivi", "steps=3", "batch_size=8",
           "progress=false", "threads=1", "log_every=1"]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert load_checkpoint(out).step == 3
    assert load_checkpoint(out).config["batch_size"] == 8  # the override beat the recipe's 128


@pytest.mark.parametrize("override, named", [("querys=1", "'querys'"),
                                             ("steps=-1", "steps must be positive")])
def test_a_bad_command_line_is_answered_before_torch_is_imported(override, named):
    """The script checks its config before its heavy imports: a process that refuses it never loads torch."""
    code = ("import runpy, sys\n"
            f"sys.argv = ['train_repr.py', {override!r}]\n"
            "try:\n    runpy.run_path('train_repr.py', run_name='__main__')\n"
            "except SystemExit as e:\n    code = e.code\n"
            "assert code == 2 and 'torch' not in sys.modules, (code, 'torch' in sys.modules)\n")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert named in done.stderr and done.stderr.startswith("error: ")


@pytest.fixture(scope="module")
def point_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("point") / "four_obstacles_tiny"
    cmd = [sys.executable, str(ROOT / "datasets" / "generate.py"), "--config",
           str(ROOT / "configs" / "datasets" / "four_obstacles_tiny.yaml"), f"out={out}"]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-2000:]
    return out


def _metrics(run_dir):
    with (run_dir / "metrics.csv").open() as f:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]


def test_norm_constraint_on_a_point_dataset(point_dataset, tmp_path):
    """(1/d_z)E‖ψ‖² ends within ±25 % of c, and λ moves the right way on each side of the constraint.

    Short runs: the dual learns at loss.dual_lr = 0.03 (the paper's 3e-4 needs ~10⁴ steps to move λ by e)."""
    fast = ["loss.dual_lr=0.03", "lr=1e-3", "model.width=32", "model.film_width=32", "log_every=100"]
    run = train_repr.main(_cfg(point_dataset, tmp_path / "momo", "model.kind=momo", "steps=500",
                               "batch_size=32", *fast))
    rows = _metrics(run)
    c = 10.0
    assert abs(rows[-1]["l2"] - c) < 0.25 * c, rows[-1]
    assert max(r["l2"] for r in rows) > c  # the encoder's norm overshot the target ...
    assert rows[-1]["multiplier"] > 1e-3  # ... so λ rose from its initial value
    # a slack constraint (c far above what the encoder reaches) lowers λ at every logged step
    run = train_repr.main(_cfg(point_dataset, tmp_path / "slack", "model.kind=ivi", "steps=300",
                               "batch_size=32", "model.norm_target=1000", *fast))
    rows = _metrics(run)
    assert all(r["l2"] < 1000 for r in rows)
    lam = [r["multiplier"] for r in rows]
    assert lam[0] < 1e-3 and all(b < a for a, b in zip(lam, lam[1:]))


def test_sigterm_stops_at_a_step_boundary_with_an_exact_checkpoint(datasets, tmp_path):
    import os
    import signal
    import threading
    import time

    part = tmp_path / "part"

    def terminate_once_running():
        while not (part / "metrics.csv").exists() or (part / "metrics.csv").read_text().count("\n") < 2:
            time.sleep(0.01)
        os.kill(os.getpid(), signal.SIGTERM)

    before = signal.getsignal(signal.SIGTERM)
    killer = threading.Thread(target=terminate_once_running, daemon=True)
    killer.start()
    train_repr.main(_cfg(datasets[0], part, "model.kind=ivi", "steps=1000000", "checkpoint_every=100000"))
    killer.join(timeout=10)
    stopped = load_checkpoint(part).step
    assert 5 <= stopped < 1000000
    total = f"steps={stopped + 7}"
    resumed = train_repr.main(_cfg(datasets[0], part, "model.kind=ivi", total, "resume=true"))
    full = train_repr.main(_cfg(datasets[0], tmp_path / "full", "model.kind=ivi", total))
    a, b = _weights(full), _weights(resumed)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert signal.getsignal(signal.SIGTERM) is before  # handlers restored


def test_the_papers_summed_loss_logs_the_mean_and_trains_differently(datasets, tmp_path):
    mean = train_repr.main(_cfg(datasets[0], tmp_path / "mean", "model.kind=momo", "steps=5", "log_every=1"))
    summed = train_repr.main(_cfg(datasets[0], tmp_path / "sum", "model.kind=momo", "steps=5", "log_every=1",
                                  "loss.reduction=sum"))
    with (mean / "metrics.csv").open() as f, (summed / "metrics.csv").open() as g:
        first_mean, first_sum = next(csv.DictReader(f)), next(csv.DictReader(g))
    assert float(first_mean["loss"]) == pytest.approx(float(first_sum["loss"]), rel=1e-6)  # same batch, mean
    a, b = _weights(mean), _weights(summed)
    assert any(not torch.equal(a[k], b[k]) for k in a)  # the sum changes the clip's and the dual's bite
    with pytest.raises(ValueError, match="loss.reduction"):
        _cfg(datasets[0], tmp_path / "bad", "loss.reduction=max").validate()


def test_the_preference_term_trains_the_conditioning_differently_and_only_for_momo(datasets, tmp_path):
    base = train_repr.main(_cfg(datasets[0], tmp_path / "base", "model.kind=momo", "steps=5", "log_every=1"))
    pref = train_repr.main(_cfg(datasets[0], tmp_path / "pref", "model.kind=momo", "steps=5", "log_every=1",
                                "loss.preference_weight=1.0", "loss.preference_candidates=8"))
    with (base / "metrics.csv").open() as f, (pref / "metrics.csv").open() as g:
        first_base, first_pref = next(csv.DictReader(f)), next(csv.DictReader(g))
    assert float(first_base["loss"]) == pytest.approx(float(first_pref["loss"]), rel=1e-6)  # the log: InfoNCE
    a, b = _weights(base), _weights(pref)
    assert any(not torch.equal(a[k], b[k]) for k in a if k.startswith("film."))
    for bad, match in (("model.kind=ivi_sa", "momo only"), ("loss.preference_weight=-1", "preference_weight"),
                       ("loss.preference_candidates=0", "preference_candidates")):
        with pytest.raises(ValueError, match=match):
            _cfg(datasets[0], tmp_path / "bad", "loss.preference_weight=1", bad).validate()


def test_a_run_from_before_loss_reduction_resumes(datasets, tmp_path):
    import json

    from momo_rl.checkpoint import save_checkpoint

    run = train_repr.main(_cfg(datasets[0], tmp_path / "old", "steps=10"))
    ckpt = load_checkpoint(run)
    for key in ("reduction", "preference_weight", "preference_candidates"):
        del ckpt.config["loss"][key]  # as saved by an older version
    save_checkpoint(ckpt.path, kind=ckpt.kind, step=ckpt.step, config=ckpt.config, state=ckpt.state,
                    rng=ckpt.rng, dataset_hash=ckpt.dataset_hash, scaler=ckpt.scaler, extra=ckpt.extra)
    config = json.loads((run / "config.json").read_text())
    for key in ("reduction", "preference_weight", "preference_candidates"):
        del config["loss"][key]
    (run / "config.json").write_text(json.dumps(config))
    train_repr.main(_cfg(datasets[0], run, "steps=15", "resume=true"))
    assert load_checkpoint(run).step == 15
