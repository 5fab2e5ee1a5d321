"""Faults a new user meets, held as regressions (the case table is docs/reliability.md).

Every user error is one line ``error: <what> (<how to fix>)`` on stderr with exit code 2; kill -9 during
training (representation, tracker) or dataset generation loses nothing and resumes exactly; two writers
of one output never both run; ``overwrite`` deletes only what the program wrote.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import signal
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import pytest
import torch

from momo_rl.checkpoint import list_checkpoints, load_checkpoint
from momo_rl.cli_errors import run_cli
from momo_rl.config import parse_config
from momo_rl.data.dataset import DatasetError, load_dataset, write_dataset
from momo_rl.data.synthetic import random_walk_transitions
from momo_rl.evaluation.cli import EvaluationError, parse_deltas
from momo_rl.io import (
    OUTPUT_MARKER,
    ExistsError,
    LockError,
    OutputError,
    atomic_directory,
    check_overwrite,
    hold_lock,
    mark_output,
    merge_json,
    read_json_to_merge,
)
from momo_rl.runs import load_script

ROOT = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}


def _script(name: str, path: str):
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # dataclasses look their module up while the file executes
    spec.loader.exec_module(module)
    return module


train_repr = _script("train_repr", "train_repr.py")
train_tracker = _script("train_tracker", "train_tracker.py")
generate = _script("generate_dataset", "datasets/generate.py")

SMALL = ["model.width=16", "model.n_blocks=2", "model.film_width=16", "model.film_layers=2",
         "model.lowrank_width=16", "batch_size=16", "log_every=5", "checkpoint_every=10", "progress=false",
         "threads=1"]
TRACKER = ["--config", str(ROOT / "configs/tracker/point.yaml"), "env.min_cells=1", "env.max_cells=1",
           "env.max_steps=30", "sac.hidden=16", "sac.batch_size=64", "sac.buffer_size=3000", "num_envs=8",
           "frames_per_batch=240", "init_random_frames=480", "eval_episodes=8", "log_every=480", "threads=1",
           "utd=0.1", "eval_every=480", "checkpoint_every=480", "progress=false"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    td, risk = random_walk_transitions(40, min_length=10, max_length=40, seed=0)
    return write_dataset(tmp_path_factory.mktemp("data") / "walk", td, risk,
                         metadata={"map": "walk", "env": "synthetic/RandomWalk-v0"})


def repr_cli(argv: list[str]) -> int:
    """train_repr.py's command line, in this process."""
    return run_cli(lambda args: train_repr.main(parse_config(train_repr.Config, args)), argv)


def one_error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: ") and err[0].endswith(")"), err
    return err[0]


# ------------------------------------------------------------------------------- one line, exit 2


@pytest.mark.parametrize("override, named", [
    ("foo=1", "foo"), ("steps=ten", "steps"), ("batch_size=-4", "batch_size"), ("lr=-1", "lr"),
    ("gamma=2", "gamma"), ("model.kind=bogus", "model.kind"),
])
def test_bad_config_values_are_one_line_exit_2(dataset, tmp_path, capsys, override, named):
    out = tmp_path / "run"
    assert repr_cli([f"dataset={dataset}", f"out_dir={out}", *SMALL, override]) == 2
    assert named in one_error_line(capsys)
    assert not out.exists()  # a refused run leaves no run directory behind


def test_config_files_missing_malformed_or_a_directory(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("steps: [1, 2\nlr: 0.1\n")
    cases = ((["--config", str(tmp_path / "nope.yaml")], "not found"),
             (["--config", str(bad)], "not valid YAML"), (["--config", str(tmp_path)], "directory"))
    for argv, named in cases:
        assert repr_cli(argv) == 2
        assert named in one_error_line(capsys)


def test_debug_shows_the_traceback(monkeypatch):
    with pytest.raises(ValueError, match="foo"):
        repr_cli(["foo=1", "--debug"])
    monkeypatch.setenv("MOMO_DEBUG", "1")
    with pytest.raises(ValueError, match="foo"):
        repr_cli(["foo=1"])


def test_no_arguments_names_the_command_that_makes_the_default_dataset(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # no data/four_obstacles here
    assert repr_cli([]) == 2
    line = one_error_line(capsys)
    assert "python datasets/generate.py --config configs/datasets/four_obstacles.yaml" in line


def test_missing_and_corrupt_datasets(dataset, tmp_path, capsys):
    assert repr_cli([f"dataset={tmp_path / 'none'}", f"out_dir={tmp_path / 'r'}", *SMALL]) == 2
    assert "no dataset directory" in one_error_line(capsys)
    copy = tmp_path / "copy"
    subprocess.run(["cp", "-r", str(dataset), str(copy)], check=True)
    cost = copy / "train" / "steps" / "next" / "cost.memmap"
    data = bytearray(cost.read_bytes())
    data[8] ^= 0xFF
    cost.write_bytes(bytes(data))
    assert repr_cli([f"dataset={copy}", f"out_dir={tmp_path / 'r'}", *SMALL]) == 2
    assert "corrupted" in one_error_line(capsys)
    assert not (tmp_path / "r").exists()


def _rehash(path: Path) -> None:
    """Rewrite meta.json's hashes to match the files, as a careless edit of the data would."""
    meta = json.loads((path / "meta.json").read_text())
    for split, files in meta["files"].items():
        for rel, entry in files.items():
            entry["sha256"] = hashlib.sha256((path / split / rel).read_bytes()).hexdigest()
        listing = json.dumps({n: e["sha256"] for n, e in sorted(files.items())}, sort_keys=True)
        meta["content_hash"][split] = hashlib.sha256(listing.encode()).hexdigest()
    (path / "meta.json").write_text(json.dumps(meta))


@pytest.mark.parametrize("file, value, message", [
    ("steps/next/cost.memmap", float("nan"), "cost holds NaN"),
    ("traj/cvar.memmap", float("nan"), "cvar holds NaN"),
    ("traj/delta.memmap", 1.5, "outside \\[0, 1\\]"),
])
def test_bad_values_with_matching_hashes_are_refused(dataset, tmp_path, file, value, message):
    copy = tmp_path / "copy"
    subprocess.run(["cp", "-r", str(dataset), str(copy)], check=True)
    path = copy / "train" / file
    t = torch.from_file(str(path), shared=True, size=path.stat().st_size // 4, dtype=torch.float32)
    t[3] = value
    del t
    _rehash(copy)
    with pytest.raises(DatasetError, match=message):
        load_dataset(copy)


def test_lengths_that_do_not_tile_the_steps_are_refused(dataset, tmp_path):
    copy = tmp_path / "copy"
    subprocess.run(["cp", "-r", str(dataset), str(copy)], check=True)
    path = copy / "train" / "traj" / "length.memmap"
    t = torch.from_file(str(path), shared=True, size=path.stat().st_size // 8, dtype=torch.int64)
    t[0] += 1
    del t
    _rehash(copy)
    with pytest.raises(DatasetError, match="tile"):
        load_dataset(copy, verify=False)  # the trajectory table is checked even without verify


def test_batch_larger_than_the_data_or_the_memory_is_refused_before_any_directory(dataset, tmp_path, capsys):
    out = tmp_path / "run"
    anchors = len(load_dataset(dataset))
    assert repr_cli([f"dataset={dataset}", f"out_dir={out}", *SMALL, f"batch_size={anchors + 1}"]) == 2
    assert f"batch_size <= {anchors}" in one_error_line(capsys)
    td, risk = random_walk_transitions(4000, min_length=50, max_length=50, seed=1)  # 200k transitions
    big = write_dataset(tmp_path / "big", td, risk, metadata={"map": "walk"})
    argv = [f"dataset={big}", f"out_dir={out}", *SMALL, "batch_size=150000", "verify_dataset=false"]
    assert repr_cli(argv) == 2
    assert "available" in one_error_line(capsys)  # 150000² MoMo pairs: terabytes
    assert not out.exists()


def test_rerun_into_an_existing_run_is_one_line(dataset, tmp_path, capsys):
    out = tmp_path / "run"
    args = [f"dataset={dataset}", f"out_dir={out}", *SMALL, "model.kind=ivi", "steps=5"]
    assert repr_cli(args) == 0
    capsys.readouterr()
    assert repr_cli(args) == 2
    assert "resume=true" in one_error_line(capsys)
    (out / "notes.txt").write_text("mine")  # foreign content: overwrite refuses it
    assert repr_cli([*args, "overwrite=true"]) == 2
    assert "notes.txt" in one_error_line(capsys) and (out / "notes.txt").exists()


def test_tracker_errors_are_one_line_and_answered_before_torch(tmp_path, capsys):
    out = tmp_path / "trk"
    assert run_cli(train_tracker.main, [*TRACKER, f"out={out}", "sac.gamma=2"]) == 2
    assert "sac.gamma" in one_error_line(capsys)
    out.mkdir()
    mark_output(out, "train_tracker")
    (out / "metrics.csv").write_text("frames\n")
    assert run_cli(train_tracker.main, [*TRACKER, f"out={out}", "steps=480"]) == 2
    assert "already holds a run" in one_error_line(capsys)
    code = ("import sys, train_tracker; code = train_tracker.run_cli(train_tracker.main, ['foo=1']); "
            "print('torch' in sys.modules); sys.exit(code)")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=ENV, capture_output=True, text=True)
    assert done.returncode == 2 and done.stderr.startswith("error: config key 'foo'"), done.stderr
    assert done.stdout.strip() == "False"  # answered before torch was imported


def test_duplicate_delta_values_are_an_error():
    with pytest.raises(EvaluationError, match="repeated"):
        parse_deltas("0.5,0.5")
    assert parse_deltas("0.5,0.25") == [0.25, 0.5]


# ------------------------------------------------------------------------------- outputs


def test_overwrite_replaces_only_this_programs_output(tmp_path, monkeypatch):
    out = tmp_path / "out"
    with atomic_directory(out, program="prog") as tmp:
        (tmp / "sub").mkdir()
        (tmp / "sub" / "a.json").write_text("{}")
    assert json.loads((out / OUTPUT_MARKER).read_text())["files"] == ["sub/a.json"]
    with pytest.raises(ExistsError, match="overwrite"):
        check_overwrite(out, False, "prog")
    check_overwrite(out, True, "prog")  # its own output: fine
    with pytest.raises(OutputError, match="made by 'prog'"):
        check_overwrite(out, True, "other")
    (out / "sub" / "precious.txt").write_text("keep me")
    with pytest.raises(OutputError, match="sub/precious.txt"):
        with atomic_directory(out, overwrite=True, program="prog"):
            raise AssertionError("refused before the block runs")
    assert (out / "sub" / "precious.txt").read_text() == "keep me"
    (tmp_path / "file").write_text("x")
    with pytest.raises(OutputError, match="is a file"):
        check_overwrite(tmp_path / "file", True, "prog")
    monkeypatch.chdir(out / "sub")
    for path in (".", "..", str(tmp_path)):
        with pytest.raises(OutputError, match="working directory"):
            check_overwrite(path, True, "prog")


def _hold_in_child(path: Path) -> subprocess.Popen:
    code = textwrap.dedent(f"""
        import sys, time
        from momo_rl.io import hold_lock
        with hold_lock({str(path)!r}):
            print("held", flush=True)
            time.sleep(60)
    """)
    child = subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, env=ENV, stdout=subprocess.PIPE,
                             text=True)
    assert child.stdout.readline().strip() == "held"
    return child


def test_a_second_writer_is_refused_naming_the_holder_and_kill_9_releases(dataset, tmp_path, capsys):
    out = tmp_path / "run"
    child = _hold_in_child(out)
    try:
        with pytest.raises(LockError, match=f"PID {child.pid}"):
            with hold_lock(out):
                pass
        args = [f"dataset={dataset}", f"out_dir={out}", *SMALL, "model.kind=ivi", "steps=5", "resume=true"]
        assert repr_cli(args) == 2
        assert f"being written by PID {child.pid}" in one_error_line(capsys)
        assert not out.exists()
    finally:
        child.kill()  # SIGKILL: the kernel drops the lock with the process
        child.wait()
    assert repr_cli(args) == 0
    with hold_lock(out):  # released again after a normal exit
        pass


# ------------------------------------------------------------------------------- kill -9


def _kill_when(cmd: list[str], ready, timeout: float = 120.0) -> None:
    child = subprocess.Popen(cmd, cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + timeout
        while not ready():
            assert child.poll() is None, child.stderr.read().decode()[-2000:]
            assert time.monotonic() < deadline, "the child never got there"
            time.sleep(0.02)
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()


def _same_tensors(a: dict, b: dict, prefix: str = "") -> list[str]:
    differ = []
    for k, v in a.items():
        if isinstance(v, dict):
            differ += _same_tensors(v, b[k], f"{prefix}{k}.")
        elif isinstance(v, torch.Tensor) and not torch.equal(v, b[k]):
            differ.append(f"{prefix}{k}")
    return differ


def test_train_repr_killed_by_sigkill_resumes_bitwise(dataset, tmp_path):
    part, full = tmp_path / "part", tmp_path / "full"
    args = [f"dataset={dataset}", *SMALL, "model.kind=momo"]
    cmd = [sys.executable, str(ROOT / "train_repr.py"), *args, f"out_dir={part}", "steps=100000"]
    _kill_when(cmd, lambda: bool(list_checkpoints(part)))
    total = f"steps={list_checkpoints(part)[-1][0] + 17}"  # on past wherever the kill landed
    (part / "checkpoints" / ".step_000099999.pt.x1.tmp").write_bytes(b"half")  # a kill mid-write leaves it
    assert repr_cli([*args, f"out_dir={part}", total, "resume=true"]) == 0
    assert not list((part / "checkpoints").glob(".*.tmp"))
    assert repr_cli([*args, f"out_dir={full}", total]) == 0
    a, b = load_checkpoint(full), load_checkpoint(part)
    assert a.step == b.step and _same_tensors(a.state, b.state) == []


def test_train_tracker_killed_by_sigkill_resumes_bitwise(tmp_path, capsys):
    part, full = tmp_path / "part", tmp_path / "full"
    cmd = [sys.executable, str(ROOT / "train_tracker.py"), *TRACKER, f"out={part}", "steps=1440"]
    _kill_when(cmd, lambda: bool(list_checkpoints(part)))
    killed_at = list_checkpoints(part)[-1][0]
    (part / "checkpoints" / ".step_000009999.pt.x1.tmp").write_bytes(b"half")  # as a kill mid-write leaves
    (part / "replay" / ".step_000009999.1-x2.partial").mkdir()
    assert run_cli(train_tracker.main, [*TRACKER, f"out={part}", "steps=1440", "resume=true"]) == 0
    assert run_cli(train_tracker.main, [*TRACKER, f"out={full}", "steps=1440"]) == 0
    a, b = load_checkpoint(full), load_checkpoint(part)
    assert killed_at < 1440 and a.step == b.step == 1440
    assert _same_tensors(a.state, b.state) == [] and a.rng["torch"].equal(b.rng["torch"])
    assert len(list((part / "replay").iterdir())) == 1  # one buffer on disk, the latest checkpoint's
    assert not list((part / "checkpoints").glob(".*.tmp"))  # the killed writer's temporaries are gone
    capsys.readouterr()
    assert run_cli(train_tracker.main, [*TRACKER, f"out={part}", "steps=1440", "resume=true"]) == 2
    assert "already at 1440 >= steps=1440" in one_error_line(capsys)  # a finished run: raise steps


def test_train_tracker_resumed_after_a_clean_finish_matches_one_long_run(tmp_path):
    part, full = tmp_path / "part", tmp_path / "full"
    assert run_cli(train_tracker.main, [*TRACKER, f"out={part}", "steps=480"]) == 0  # evaluates, tracker.pt
    assert run_cli(train_tracker.main, [*TRACKER, f"out={part}", "steps=960", "resume=true"]) == 0
    assert run_cli(train_tracker.main, [*TRACKER, f"out={full}", "steps=960"]) == 0
    a, b = load_checkpoint(full), load_checkpoint(part)
    assert a.step == b.step == 960 and _same_tensors(a.state, b.state) == []


def test_generation_killed_mid_write_leaves_no_dataset_and_its_partial_is_removed(tmp_path):
    out = tmp_path / "tiny"
    code = textwrap.dedent(f"""
        import os, signal
        from momo_rl.io import atomic_directory
        with atomic_directory({str(out)!r}) as tmp:
            (tmp / "meta.json").write_text("half")
            os.kill(os.getpid(), signal.SIGKILL)
    """)
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=ENV, check=False)
    stale = list(tmp_path.glob(".tiny.*.partial"))
    assert len(stale) == 1 and not out.exists()
    cfg = parse_config(generate.GenerateConfig, [
        "--config", str(ROOT / "configs/datasets/four_obstacles_tiny.yaml"), f"out={out}",
        "collect.n_trajectories=20", "collect.n_agents=20"])
    generate.generate(cfg, show_progress=False)
    assert not any(tmp_path.glob(".tiny.*.partial")) and load_dataset(out).num_trajectories > 0


@pytest.mark.parametrize("content", ["{not json", "[1, 2]", b"\xff\xfe"])
def test_a_corrupt_merge_target_is_refused_and_left_as_it_was(tmp_path, content):
    out = tmp_path / "ablations.json"
    out.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(OutputError, match="ablations.json"):
        merge_json(out, ("table", "map"), {"row": 1})
    assert out.read_bytes() == (content if isinstance(content, bytes) else content.encode())


def test_merge_json_keeps_every_other_entry(tmp_path):
    out = tmp_path / "curves.json"
    assert read_json_to_merge(out) == {}
    merge_json(out, ("contour", "momo_s0"), {"points": [1]})
    merge_json(out, ("apartment", "momo_s0"), {"points": [2]})
    merge_json(out, ("contour", "pref_s0"), {"points": [3]})
    contour = {"momo_s0": {"points": [1]}, "pref_s0": {"points": [3]}}
    assert json.loads(out.read_text()) == {"contour": contour, "apartment": {"momo_s0": {"points": [2]}}}


def test_ablation_table_refuses_a_corrupt_out_in_one_line_before_reading_variants(tmp_path, capsys):
    table = load_script("scripts/ablation_table.py")
    (tmp_path / "eval").mkdir()
    (tmp_path / "eval" / "metrics.json").write_text("{}")  # would fail later, were --out not refused first
    out = tmp_path / "ablations.json"
    out.write_text('{"kept": tru')
    argv = ["--name", "t", "--map", "m", "--variants", f"a={tmp_path / 'eval'}", "--out", str(out)]
    assert run_cli(table.main, argv, user_errors=(ValueError,)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "ablations.json exists and is not readable JSON" in err[0]
    assert out.read_text() == '{"kept": tru'


def test_merge_json_waits_for_a_holder_of_its_file_instead_of_refusing(tmp_path):
    out = tmp_path / "curves.json"
    out.write_text('{"kept": 1}')
    child = _hold_in_child(out)
    try:
        with pytest.raises(LockError, match=f"PID {child.pid}"):  # the refusing writers still refuse
            with hold_lock(out):
                pass
        threading.Timer(1.0, child.kill).start()  # the holder dies a second later: the merge goes on then
        began = time.monotonic()
        merge_json(out, ("contour", "momo_s0"), {"points": [1]})
        assert time.monotonic() - began >= 0.9
    finally:
        child.kill()
        child.wait()
    assert json.loads(out.read_text()) == {"kept": 1, "contour": {"momo_s0": {"points": [1]}}}
