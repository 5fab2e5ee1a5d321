"""Distributed training (momo_rl.distributed) against one process: equal loss, gradients and steps; speed.

    python benchmarks/bench_ddp.py                # 2 gloo ranks on 127.0.0.1 -> results/benchmarks/ddp.json
    python benchmarks/bench_ddp.py --device cuda  # says so and measures nothing: this one is gloo on CPU

* loss_max_abs_diff, grad_max_rel_diff, step_max_abs_diff: MoMo (and IvI) at the same global batch
  (B = 16, a small model, float64) split over ``--world-size`` ranks against one process: |Δ loss|,
  max over parameters of max |Δ grad| / max |grad|, and max |Δ parameter| after two Adam steps with the
  norm dual (the dual's log λ included). ``detached_gather`` is the same with a gather that drops the
  other ranks' gradients: it must fail the 1e-6 bar. ``float32`` repeats the check in float32.
* steps_per_s: train steps per second (objective, backward, gradient all-reduce, clip, Adam) of the paper's
  MoMo (width 64 × 5 blocks, B = ``--batch``) on synthetic pairs, one process against ``--world-size``
  processes, each with one torch thread. On a shared 2-core VM the machine's load is recorded beside them.
"""

from __future__ import annotations

import argparse
import os
import socket
import tempfile
import time
from pathlib import Path

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from momo_rl import distributed
from momo_rl.models import ModelConfig, make_representation
from momo_rl.models.losses import NormConstraint, contrastive_loss

REPO = Path(__file__).resolve().parent.parent
SMALL = {"width": 16, "n_blocks": 2, "film_width": 16, "film_layers": 2, "lowrank_width": 16}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def problem(kind: str, dtype: torch.dtype, batch: int = 16, small: bool = True, device: str = "cpu"
            ) -> tuple[torch.nn.Module, NormConstraint, dict[str, torch.Tensor]]:
    """The same model, dual and global batch in every process (seeded)."""
    torch.manual_seed(0)
    cfg = ModelConfig(kind=kind, obs_dim=4, latent_dim=4, **(SMALL if small else {}))
    model = make_representation(cfg, device=device).to(dtype)
    dual = NormConstraint(cfg.norm_target, 0.5, device=device).to(dtype)  # a sizeable λ: its term matters
    g = torch.Generator().manual_seed(1)
    anchor = torch.randn(batch, 4, generator=g, dtype=dtype)
    future = anchor + 0.3 * torch.randn(batch, 4, generator=g, dtype=dtype)
    pairs = {"anchor": anchor, "future": future, "delta": torch.rand(batch, 1, generator=g, dtype=dtype)}
    return model, dual, {k: v.to(device) for k, v in pairs.items()}


def optimizer_for(model: torch.nn.Module, dual: NormConstraint) -> torch.optim.Adam:
    """train_repr's optimiser: Adam, the dual in its own group."""
    return torch.optim.Adam([{"params": list(model.parameters())}, {"params": list(dual.parameters())}],
                            lr=1e-2)


def one_process(kind: str, dtype: torch.dtype, group: int = 0) -> dict[str, object]:
    """Loss, gradients and the parameters after two clipped Adam steps, in one process."""
    model, dual, batch = problem(kind, dtype)
    opt = optimizer_for(model, dual)
    out: dict[str, object] = {}
    for step in range(2):
        loss, _, l2 = contrastive_loss(model, batch["anchor"], batch["future"], batch["delta"], "softmax",
                                       group)
        opt.zero_grad()
        (loss + dual(l2)).backward()
        if step == 0:
            out["loss"] = loss.item()
            out["grads"] = [p.grad.clone() for p in [*model.parameters(), *dual.parameters()]]
        torch.nn.utils.clip_grad_norm_(list(model.parameters()), 1.0)
        opt.step()
    out["params"] = [p.detach().clone() for p in [*model.parameters(), *dual.parameters()]]
    return out


def rank_case(ctx: distributed.DistributedContext, kind: str, dtype: torch.dtype, group: int = 0
              ) -> dict[str, object]:
    """:func:`one_process` on this rank's share of the same batch, through momo_rl.distributed."""
    model, dual, batch = problem(kind, dtype)
    opt = optimizer_for(model, dual)
    params = [*model.parameters(), *dual.parameters()]
    out: dict[str, object] = {}
    for step in range(2):
        objective, logged = distributed.distributed_objective(model, dual, batch, ctx, "softmax", group)
        opt.zero_grad()
        objective.backward()
        ctx.all_reduce_gradients(params)
        if step == 0:
            out["loss"] = logged[0].item()
            out["grads"] = [p.grad.clone() for p in params]
        torch.nn.utils.clip_grad_norm_(list(model.parameters()), 1.0)
        opt.step()
    out["params"] = [p.detach().clone() for p in params]
    return out


def worker(rank: int, world: int, port: int, cases: list[tuple], out_path: str) -> None:
    """One gloo rank: every case with the gradient-carrying gather and with the detached one."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=world)
    try:
        results = {}
        for case in cases:
            for name, gather in (("grad", distributed.all_gather_with_grad),
                                 ("detached", distributed.all_gather_detached)):
                ctx = distributed.DistributedContext(rank, world, torch.device("cpu"), gather=gather)
                results[(*case, name)] = rank_case(ctx, *case)
        if rank == 0:
            torch.save(results, out_path)
    finally:
        dist.destroy_process_group()


def run_ranks(world: int, cases: list[tuple]) -> dict[tuple, dict[str, object]]:
    """Rank 0's results for every case, from ``world`` spawned gloo processes on 127.0.0.1."""
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "ranks.pt")
        mp.spawn(worker, args=(world, free_port(), cases, out), nprocs=world, join=True)
        return torch.load(out)


def differences(single: dict[str, object], ranks: dict[str, object]) -> dict[str, float]:
    grad_rel = max(float((a - b).abs().max() / a.abs().max().clamp_min(1e-30))
                   for a, b in zip(single["grads"], ranks["grads"]))
    step = max(float((a - b).abs().max()) for a, b in zip(single["params"], ranks["params"]))
    return {"loss_max_abs_diff": abs(single["loss"] - ranks["loss"]), "grad_max_rel_diff": grad_rel,
            "step_max_abs_diff": step}


def steps_per_second(rank: int, world: int, port: int, batch: int, steps: int, out_path: str) -> None:
    """Time ``steps`` full training steps of the paper's MoMo; rank 0 writes steps/s."""
    torch.set_num_threads(1)
    ctx = None
    if world > 1:
        os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
        dist.init_process_group("gloo", rank=rank, world_size=world)
        ctx = distributed.DistributedContext(rank, world, torch.device("cpu"))
    model, dual, pairs = problem("momo", torch.float32, batch, small=False)
    opt = optimizer_for(model, dual)
    params = [*model.parameters(), *dual.parameters()]
    for i in range(steps + 2):  # two warm-up steps
        if i == 2:
            start = time.perf_counter()
        if ctx is None:
            loss, _, l2 = contrastive_loss(model, pairs["anchor"], pairs["future"], pairs["delta"])
            objective = loss + dual(l2)
        else:
            objective, _ = distributed.distributed_objective(model, dual, pairs, ctx)
        opt.zero_grad()
        objective.backward()
        if ctx is not None:
            ctx.all_reduce_gradients(params)
        torch.nn.utils.clip_grad_norm_(list(model.parameters()), 1.0)
        opt.step()
    rate = steps / (time.perf_counter() - start)
    if rank == 0:
        Path(out_path).write_text(str(rate))
    if ctx is not None:
        dist.destroy_process_group()


def measure_rate(world: int, batch: int, steps: int) -> float:
    with tempfile.TemporaryDirectory() as tmp:
        out = str(Path(tmp) / "rate.txt")
        mp.spawn(steps_per_second, args=(world, free_port(), batch, steps, out), nprocs=world, join=True)
        return float(Path(out).read_text())


def main() -> None:
    # a sibling module: on sys.path as this script's folder (python benchmarks/bench_ddp.py)
    from bench_planning import publish

    from momo_rl.runs import describe_machine

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--world-size", type=int, default=2)
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--out", default=str(REPO / "results" / "benchmarks" / "ddp.json"))
    args = p.parse_args()
    if args.device.startswith("cuda"):
        print("bench_ddp: the CUDA (nccl) path needs one GPU per rank; this benchmark measures gloo on CPU")
        return
    torch.set_num_threads(1)
    load_before = os.getloadavg()[0]
    cases = [("momo", torch.float64), ("ivi", torch.float64), ("momo", torch.float32)]
    ranks = run_ranks(args.world_size, cases)
    checks = {}
    for kind, dtype in cases:
        single = one_process(kind, dtype)
        name = f"{kind}_{str(dtype).removeprefix('torch.')}"
        checks[name] = differences(single, ranks[(kind, dtype, "grad")])
        checks[name]["detached_gather"] = differences(single, ranks[(kind, dtype, "detached")])
    headline = checks["momo_float64"]
    rates = {"1": measure_rate(1, args.batch, args.steps), str(args.world_size):
             measure_rate(args.world_size, args.batch, args.steps)}
    result = {
        "world_size": args.world_size, "backend": "gloo", "device": "cpu", **{k: headline[k] for k in (
            "loss_max_abs_diff", "grad_max_rel_diff", "step_max_abs_diff")},
        "checks": checks,
        "steps_per_s": {k: round(v, 3) for k, v in rates.items()},
        "steps_per_s_setup": f"momo, paper architecture, B = {args.batch}, {args.steps} steps, "
                             "1 torch thread per process, synthetic pairs",
        "machine": describe_machine("cpu"), "load_average_1min_before_after": [round(load_before, 2),
                                                                      round(os.getloadavg()[0], 2)],
    }
    publish(result, args.out)


if __name__ == "__main__":
    main()
