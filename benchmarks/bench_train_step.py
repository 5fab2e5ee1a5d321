"""ms per training step (forward + backward + Adam) of MoMo's conditioned InfoNCE and IvI's InfoNCE.

    python benchmarks/bench_train_step.py                      # CPU, B ∈ {64, 128, 256}
    python benchmarks/bench_train_step.py --device cuda        # the same on a GPU
    python benchmarks/bench_train_step.py --compile            # torch.compile the loss (measure it)

Paper architecture (d_in 4, d_z 4). "reference" is the slow loop-over-anchors conditioned loss of
``momo_rl.models.losses``: the same FLOPs as "momo", evaluated one anchor at a time. GFLOP/s counts the
executed linear-layer multiply-adds (forward ×3 for forward + backward). Besides wall-clock ms it records
the process CPU ms per step, which is less sensitive to other processes on a shared machine.
Writes results/benchmarks/train_step.json.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import torch

from momo_rl.io import atomic_write_json
from momo_rl.models import LossConfig, ModelConfig, make_representation
from momo_rl.models.losses import NormConstraint, conditioned_info_nce_reference, contrastive_loss
from momo_rl.runs import describe_machine

ROOT = Path(__file__).resolve().parent.parent


def linear_flops(cfg: ModelConfig, kind: str, batch: int) -> float:
    """Executed forward multiply-add FLOPs (×2) of one loss evaluation's linear layers.

    A residual block applies its W2·W1 product (``ResidualMLP.trunk``): one w×w matmul per block, half the
    paper architecture's nominal count (≈ 16 GFLOP per step at B = 256 for the two-layer form)."""
    w, d_in, d_z = cfg.width, cfg.obs_dim, cfg.latent_dim
    trunk = cfg.n_blocks * w * w + w * d_z  # after the input layer
    encoder = d_in * w + trunk
    if kind == "ivi":
        return 2.0 * (2 * batch * encoder + batch * batch * d_z)
    sites = 1 + cfg.n_blocks * (2 if cfg.film_inner else 1)
    film = cfg.embed_dim * cfg.film_width + (cfg.film_layers - 1) * cfg.film_width ** 2 \
        + cfg.film_width * 2 * sites * w
    per_anchor = encoder + film + 2 * (cfg.embed_dim * cfg.lowrank_width + cfg.lowrank_width ** 2
                                       + cfg.lowrank_width * d_z * cfg.rank)
    return 2.0 * (batch * batch * trunk + batch * (per_anchor + d_in * w))


def time_steps(step, n_warmup: int, n_timed: int, device: torch.device) -> tuple[float, float]:
    """Median (wall ms, process CPU ms) per step."""
    for _ in range(n_warmup):
        step()
    wall, cpu = [], []
    for _ in range(n_timed):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t, c = time.perf_counter(), time.process_time()
        step()
        if device.type == "cuda":
            torch.cuda.synchronize()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return 1000 * statistics.median(wall), 1000 * statistics.median(cpu)


def make_step(kind: str, batch: int, device: torch.device, compile_loss: bool, loss_cfg: LossConfig,
              compile_mode: str = "default"):
    cfg = ModelConfig(kind="ivi" if kind == "ivi" else "momo")
    model = make_representation(cfg, device=device)
    dual = NormConstraint(cfg.norm_target, loss_cfg.dual_init, device=device)
    opt = torch.optim.Adam([*model.parameters(), *dual.parameters()], lr=3e-4, fused=device.type == "cuda")
    g = torch.Generator(device="cpu").manual_seed(0)
    anchor = torch.randn(batch, cfg.obs_dim, generator=g).to(device)
    future = (anchor + 0.1 * torch.randn(batch, cfg.obs_dim, generator=g)).to(device)
    delta = torch.rand(batch, 1, generator=g).to(device)

    def loss_fn(a, f, d):
        if kind == "reference":
            l2 = 0.5 * (model.encode(a, d).pow(2).mean() + model.encode(f, d).pow(2).mean())
            return conditioned_info_nce_reference(model, a, f, d) + dual(l2)
        loss, _, l2 = contrastive_loss(model, a, f, d, loss_cfg.convention, loss_cfg.negatives_group,
                                       loss_cfg.bf16)
        return loss + dual(l2)

    fn = torch.compile(loss_fn, mode=compile_mode) if (compile_loss and kind != "reference") else loss_fn

    def step():
        opt.zero_grad(set_to_none=True)
        loss = fn(anchor, future, delta)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()

    return step, cfg


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--batch", type=int, nargs="+", default=[64, 128, 256])
    ap.add_argument("--kinds", nargs="+", default=["momo", "ivi", "reference"])
    ap.add_argument("--steps", type=int, default=10, help="timed steps per point (median reported)")
    ap.add_argument("--reference-steps", type=int, default=2)
    ap.add_argument("--threads", type=int, default=0, help="torch.set_num_threads (0: leave as is)")
    ap.add_argument("--compile", action="store_true", help="torch.compile the loss of momo and ivi")
    ap.add_argument("--compile-mode", default="default", help="torch.compile mode (e.g. reduce-overhead)")
    ap.add_argument("--bf16", action="store_true", help="the bf16 approximation of the pairwise encoding")
    ap.add_argument("--negatives-group", type=int, default=0)
    ap.add_argument("--out", default=str(ROOT / "results" / "benchmarks" / "train_step.json"))
    args = ap.parse_args()
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print("bench_train_step: --device cuda but no CUDA device here; nothing measured")
        return
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    loss_cfg = LossConfig(bf16=args.bf16, negatives_group=args.negatives_group)
    ms: dict[str, dict[str, float]] = {}
    gflops: dict[str, dict[str, float]] = {}
    cpu_ms: dict[str, dict[str, float]] = {}
    for kind in args.kinds:
        for batch in args.batch:
            torch.manual_seed(0)
            step, cfg = make_step(kind, batch, device, args.compile, loss_cfg, args.compile_mode)
            n = args.reference_steps if kind == "reference" else args.steps
            t, cpu_t = time_steps(step, n_warmup=1 if kind == "reference" else 3, n_timed=n, device=device)
            flops = 3 * linear_flops(cfg, "ivi" if kind == "ivi" else "momo", batch)
            ms.setdefault(kind, {})[str(batch)] = round(t, 3)
            cpu_ms.setdefault(kind, {})[str(batch)] = round(cpu_t, 3)
            gflops.setdefault(kind, {})[str(batch)] = round(flops / (t / 1000) / 1e9, 2)
            print(f"{kind:>9}  B={batch:<4d} {t:9.2f} ms/step  (CPU {cpu_t:9.2f} ms)  "
                  f"{flops / 1e9:6.2f} GFLOP  {flops / (t / 1000) / 1e9:7.1f} GFLOP/s", flush=True)
    machine = {**describe_machine(str(device)),
               "load_average_1min_at_end": round(os.getloadavg()[0], 2)}  # > cores: timings are disturbed
    result = {"machine": machine, "device": str(device), "ms_per_step": ms, "gflop_per_s": gflops,
              "cpu_ms_per_step": cpu_ms,
              "options": {"compile": args.compile, "compile_mode": args.compile_mode, "bf16": args.bf16,
                          "negatives_group": args.negatives_group,
                          "timed_steps": args.steps, "statistic": "median"},
              "command": "python benchmarks/bench_train_step.py " + " ".join(
                  sys.argv[1:])}
    atomic_write_json(args.out, result)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
