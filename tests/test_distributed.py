"""Distributed training (2 gloo processes on 127.0.0.1) against one process at the same global batch."""

from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from momo_rl.checkpoint import latest_checkpoint, load_checkpoint
from momo_rl.config import load_config
from momo_rl.data.dataset import write_dataset
from momo_rl.data.synthetic import random_walk_transitions

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))
import bench_ddp  # noqa: E402

TOL = 1e-6
F64 = torch.float64
CASES = [("momo", F64), ("ivi", F64), ("ivi_sa", F64), ("momo", F64, 4)]  # 4: negatives in groups of 4


@pytest.fixture(scope="module")
def ranks() -> dict[tuple, dict[str, object]]:
    torch.set_num_threads(1)
    return bench_ddp.run_ranks(2, CASES)


@pytest.mark.parametrize("case", CASES, ids=["momo", "ivi", "ivi_sa", "momo-groups"])
def test_two_ranks_give_the_single_process_loss_gradients_and_steps(ranks, case) -> None:
    diff = bench_ddp.differences(bench_ddp.one_process(*case), ranks[(*case, "grad")])
    assert diff["loss_max_abs_diff"] <= TOL
    assert diff["grad_max_rel_diff"] <= TOL
    assert diff["step_max_abs_diff"] <= TOL  # two clipped Adam steps, the dual's log λ included


@pytest.mark.parametrize("case", CASES[:3], ids=["momo", "ivi", "ivi_sa"])
def test_a_detached_gather_fails_the_same_check(ranks, case) -> None:
    diff = bench_ddp.differences(bench_ddp.one_process(*case), ranks[(*case, "detached")])
    assert diff["loss_max_abs_diff"] <= TOL  # the forward is the same ...
    assert diff["grad_max_rel_diff"] > 100 * TOL  # ... the other ranks' gradient terms are lost


def test_one_process_gathers_are_the_identity() -> None:
    from momo_rl.distributed import all_gather_detached, all_gather_with_grad, setup

    x = torch.randn(3, 2, requires_grad=True)
    assert all_gather_with_grad(x) is x and all_gather_detached(x) is x
    assert setup("cpu") is None or os.environ.get("WORLD_SIZE", "1") != "1"


# --- train_repr.py under torchrun ----------------------------------------------------------------------

_spec = importlib.util.spec_from_file_location("train_repr", ROOT / "train_repr.py")
train_repr = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("train_repr", train_repr)
_spec.loader.exec_module(train_repr)
ARGS = ["batch_size=16", "log_every=5", "checkpoint_every=5", "progress=false", "threads=1", "model.width=16",
        "model.n_blocks=2", "model.film_width=16", "model.film_layers=2", "model.lowrank_width=16"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    td, risk = random_walk_transitions(40, min_length=10, max_length=40, seed=0)
    return write_dataset(tmp_path_factory.mktemp("data") / "walk", td, risk, seed=0,
                         metadata={"map": "walk", "env": "synthetic/RandomWalk-v0"})


def torchrun(*args: str, wait: bool = True) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(ROOT / "train_repr.py"), *args]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    if wait:
        out, _ = proc.communicate(timeout=300)
        assert proc.returncode == 0, out[-3000:]
    return proc


def children(pid: int) -> list[int]:
    kids = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        kids += [int(k) for k in (task / "children").read_text().split()]
    return kids


def kill_tree(proc: subprocess.Popen) -> None:
    """SIGKILL torchrun and its ranks at once, as a crash would (the ranks run in their own sessions)."""
    pids = [proc.pid, *children(proc.pid)]
    for pid in pids:
        os.kill(pid, signal.SIGKILL)
    proc.wait()
    for pid in pids[1:]:  # reaped by nobody we know of: wait until they are gone (or zombies)
        while alive(pid):
            time.sleep(0.05)


def alive(pid: int) -> bool:
    try:
        return "zombie" not in Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False


def single_process(dataset: Path, out: Path, steps: int) -> dict[str, torch.Tensor]:
    overrides = [f"dataset={dataset}", f"out_dir={out}", f"steps={steps}", *ARGS]
    cfg = load_config(train_repr.Config, [], overrides)
    return load_checkpoint(train_repr.main(cfg)).state["model"]


def test_torchrun_is_killed_resumes_and_ends_with_the_single_process_weights(dataset, tmp_path) -> None:
    """Two ranks, SIGKILL mid-run, resume under torchrun: the weights of one process trained as long."""
    run = tmp_path / "ddp"
    proc = torchrun(f"dataset={dataset}", f"out_dir={run}", "steps=100000", *ARGS, wait=False)
    deadline = time.monotonic() + 240
    while not (run / "checkpoints").is_dir() or latest_checkpoint(run) is None:  # wait for a checkpoint
        assert proc.poll() is None and time.monotonic() < deadline, proc.stdout.read()[-3000:]
        time.sleep(0.5)
    kill_tree(proc)
    killed_at = load_checkpoint(latest_checkpoint(run)).step
    total = killed_at + 10
    torchrun(f"dataset={dataset}", f"out_dir={run}", f"steps={total}", "resume=true", *ARGS)
    resumed = load_checkpoint(latest_checkpoint(run))
    assert resumed.step == total
    reference = single_process(dataset, tmp_path / "one", total)
    for name, value in reference.items():
        # float32 sums in another order on two ranks: equal to rounding, not bit for bit
        torch.testing.assert_close(resumed.state["model"][name], value, rtol=1e-4, atol=1e-5, msg=name)
    with (run / "metrics.csv").open() as f:
        steps = [int(line.split(",")[0]) for line in f.readlines()[1:]]
    assert steps == list(range(5, total + 1, 5))  # rank 0 alone logs, rows after the kill dropped


def test_unsupported_kind_is_refused_in_one_line() -> None:
    from momo_rl.distributed import check_supported

    with pytest.raises(ValueError, match="supports model.kind in"):
        check_supported("vip_sa", 16, 2)
    with pytest.raises(ValueError, match="must be a multiple of WORLD_SIZE=3"):
        check_supported("momo", 16, 3)
