"""Planning latency: one query cold / warm, 1000 queries at one Δ, and the Gauss-Markov solve vs n.

    python benchmarks/bench_planning.py            # CPU, 1 thread -> results/benchmarks/planning.json
    python benchmarks/bench_planning.py --threads 2 --out /tmp/planning.json
    python benchmarks/bench_planning.py --device cuda

Setup (issue 4): a randomly initialised MoMo representation with the paper's architecture
(``momo_rl.models``: residual MLP width 64 × 5 blocks with FiLM, d_z = 4), 50,000 held-out states
(positions uniform over the free cells of four_obstacles, Gaussian velocities, Δ per 250-step trajectory),
n = 12 waypoints.

* cold: a query at a Δ never seen before: embed the 50k support under ψ_Δ, A_Δ and its solve, plan,
  decode (median over 41 fresh Δ, quartiles beside it); ``cold_encode_support_ms`` is ψ_Δ(support) and
  its search index alone.
* cold_encode_matmul_swish_floor_ms: that encode's matmuls and swishes alone (the same kernels and
  shapes on buffers in place, nothing else): what those float32 kernels cost of a cold query.
* warm: the same query again at a cached Δ (median).
* batch1000: 1000 queries at one (cached) Δ in one call; ``batch1000_cold_ms`` with an empty cache.
* solve_ms_by_n: ``gauss_markov_waypoints`` alone, one query, n = 10, 100, 1000 (should grow linearly).
* gemm_gflops_before_after: the encoder's [8192, 64] × [64, 64] matmul rate at the start and the end,
  the machine's speed at the time (a shared VM's drifts by ±20 %).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from momo_rl.config import git_commit
from momo_rl.envs.maps import load_map
from momo_rl.io import atomic_write_json
from momo_rl.models.config import ModelConfig
from momo_rl.models.representation import make_representation
from momo_rl.planning import MoMoPlanner, gauss_markov_waypoints

REPO = Path(__file__).resolve().parent.parent


def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine(device: str) -> str:
    if device.startswith("cuda"):
        return f"{torch.cuda.get_device_name(device)} (torch {torch.__version__})"
    threads = torch.get_num_threads()
    return f"{cpu_name()}, {os.cpu_count()} logical CPUs, {threads} torch threads (torch {torch.__version__})"


def timed(fn: Callable[[], object], device: str) -> float:
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    t = time.perf_counter()
    fn()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    return (time.perf_counter() - t) * 1e3


def median_ms(fn: Callable[[], object], device: str, repeats: int, warmup: int = 2) -> float:
    for _ in range(warmup):
        fn()
    return statistics.median(timed(fn, device) for _ in range(repeats))


def gemm_gflops(device: str) -> float:
    """This machine's speed right now: the encoder's own [8192, 64] × [64, 64] matmul, in GFLOP/s.

    About a third of a cold query is such matmuls (5 blocks × 50k rows; the profiler: 9 of 25 ms, swish
    8.5); on a shared VM the rate drifts by ±20 %, so it is recorded beside the timings it explains."""
    a = torch.randn(8192, 64, device=device)
    w = torch.randn(64, 64, device=device)
    out = torch.empty(8192, 64, device=device)
    reps = 50
    ms = median_ms(lambda: [torch.mm(a, w, out=out) for _ in range(reps)], device, 5)
    return 2 * 8192 * 64 * 64 * reps / (ms * 1e-3) / 1e9


def encode_floor(rep: torch.nn.Module, n_rows: int, device: str) -> Callable[[], None]:
    """The support encode's [rows, w] × [w, w] matmuls and swishes alone, on buffers already in place
    (returned as a function to time).

    The same kernels on the same shapes as the frozen encoder's chunks and nothing else (no FiLM, no input
    or output layer, no allocation): what these float32 kernels alone cost in a cold query; the FiLM
    passes, the input and output layers and the FiLM generator come on top (``cold_encode_support_ms``
    minus this: 3.8 ms in the committed run)."""
    enc = rep.encoder
    rows = enc.cpu_inference_rows if device == "cpu" else n_rows
    width, blocks = enc.width, enc.n_blocks
    sizes = [min(rows, n_rows - s) for s in range(0, n_rows, rows)]
    h, a = torch.randn(rows, width, device=device), torch.zeros(rows, width, device=device)
    # zero weights keep h fixed (h += silu(h)·0): repeated in-place sums with random weights grow to inf
    # and NaN, whose arithmetic is not the encoder's; the kernels do not look at the values
    w = torch.zeros(width, width, device=device)
    swishes = 1 + blocks * 2

    def kernels() -> None:
        for n in sizes:
            for _ in range(blocks):
                h[:n].addmm_(a[:n], w)
            for _ in range(swishes):
                torch.ops.aten.silu.out(h[:n], out=a[:n])

    return kernels


def publish(result: dict[str, object], out: str) -> None:
    """Print ``result`` with the command that ran and the git commit, and write it to ``out`` as JSON."""
    script = Path(sys.argv[0]).name
    # tracked files changed since the commit: the numbers are not that commit's, and the JSON says so
    changed = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                             capture_output=True, text=True).stdout.strip()
    result = {**result, "command": f"python benchmarks/{script} " + " ".join(sys.argv[1:]),
              "git_commit": git_commit(), "git_uncommitted_changes": bool(changed)}
    for k, v in result.items():
        print(f"{k}: {v}")
    atomic_write_json(out, result)
    print(f"wrote {out}")


def support_states(n: int, seed: int, device: str) -> tuple[torch.Tensor, torch.Tensor]:
    grid = load_map("four_obstacles")
    rng = np.random.default_rng(seed)
    free = grid.cell_centers()[~grid.occupancy]
    xy = free[rng.integers(0, len(free), n)] + rng.uniform(-0.5, 0.5, (n, 2)) * grid.cell_size
    vel = rng.normal(0, 0.5, (n, 2))
    obs = torch.as_tensor(np.concatenate([xy, vel], 1), dtype=torch.float32, device=device)
    delta = torch.as_tensor(
        np.repeat(rng.uniform(0, 1, n // 250 + 1), 250)[:n], dtype=torch.float32, device=device
    )
    return obs, delta


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--support", type=int, default=50_000)
    p.add_argument("--waypoints", type=int, default=12)
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--out", default=str(REPO / "results" / "benchmarks" / "planning.json"))
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = args.device

    gemm_before = gemm_gflops(device)
    rep = make_representation(ModelConfig(kind="momo", latent_dim=4), device=device).eval()
    obs, delta = support_states(args.support, 0, device)
    planner = MoMoPlanner(rep, obs, delta, args.waypoints, device=device)
    start, goal = obs[:1], obs[-1:]
    queries = torch.randint(0, args.support, (2, 1000), generator=torch.Generator().manual_seed(1))
    starts, goals = obs[queries[0]], obs[queries[1]]

    # cold: every measurement at a Δ never queried before (nothing cached for it)
    fresh = iter(np.linspace(0.005, 0.995, 199).tolist())
    planner.plan(start, goal, next(fresh))  # first-call overheads (allocator, lazy init) are not "cold cache"
    # Many fresh Δ, and the cold query interleaved with its ψ_Δ(support) share: this VM's speed drifts by
    # ±20 % from minute to minute, which would otherwise land on one of the two and not the other.
    cold_runs, encode_runs, floor_runs = [], [], []
    floor_kernels = encode_floor(rep, args.support, device)
    floor_kernels()
    for _ in range(41):
        cold_runs.append(timed(lambda: planner.plan(start, goal, next(fresh)), device))
        encode_runs.append(timed(lambda: planner.planner.support_index(next(fresh)), device))
        floor_runs.append(timed(floor_kernels, device))
    cold, encode, floor = (statistics.median(r) for r in (cold_runs, encode_runs, floor_runs))
    warm = median_ms(lambda: planner.plan(start, goal, 0.5), device, args.repeats)
    batch = median_ms(lambda: planner.plan(starts, goals, 0.5), device, max(5, args.repeats // 5))
    batch_cold = statistics.median(
        timed(lambda: planner.plan(starts, goals, next(fresh)), device) for _ in range(3)
    )

    A = rep.transition(torch.tensor(0.5, device=device)).detach().double()
    z0 = rep.encode(start, torch.tensor([0.5], device=device)).detach().double()[0]
    zg = rep.encode(goal, torch.tensor([0.5], device=device)).detach().double()[0]
    solve = {
        str(n): median_ms(
            lambda n=n: gauss_markov_waypoints(A, z0, zg, n, rep.norm_target), device, 7 if n < 1000 else 3
        )
        for n in (10, 100, 1000)
    }

    result = {
        "machine": machine(device),
        "device": device,
        "threads": torch.get_num_threads(),
        "support_states": args.support,
        "n_waypoints": args.waypoints,
        "latent_dim": rep.latent_dim,
        "representation": "momo, random init, paper architecture (momo_rl.models)",
        "decoding_backend": planner.planner.support_index(0.5).backend,
        "cold_ms": round(cold, 3),
        "cold_ms_quartiles": [round(q, 3) for q in statistics.quantiles(cold_runs, n=4)],
        "cold_encode_support_ms": round(encode, 3),
        "cold_encode_matmul_swish_floor_ms": round(floor, 3),
        "warm_ms": round(warm, 3),
        "batch1000_ms": round(batch, 3),
        "batch1000_cold_ms": round(batch_cold, 3),
        "solve_ms_by_n": {k: round(v, 3) for k, v in solve.items()},
        "solve_ms_per_waypoint": {k: round(v / int(k), 4) for k, v in solve.items()},
        "load_average_1min_at_end": round(os.getloadavg()[0], 2),  # > cores: timings are disturbed
        "gemm_gflops_before_after": [round(gemm_before, 1), round(gemm_gflops(device), 1)],
    }
    publish(result, args.out)


if __name__ == "__main__":
    main()
