"""Planning latency: one query cold / warm, 1000 queries at one Δ, and the Gauss-Markov solve vs n.

    python benchmarks/bench_planning.py            # CPU, 1 thread -> results/benchmarks/planning.json
    python benchmarks/bench_planning.py --threads 2 --out /tmp/planning.json
    python benchmarks/bench_planning.py --device cuda

Setup: a randomly initialised MoMo representation with the paper's architecture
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
* indexed: the same planner with ``decode="indexed"`` (``DeltaGridIndex``: the support embedded once at
  a refined grid of Δ, candidates at the nearest grid value, ψ_Δ on the candidates only), at the
  ``--support`` size and at ``--support-large`` (1M synthetic states): index ``build_s``, ``memory_mb``,
  ``cold_ms`` (median over fresh Δ, quartiles beside it), ``warm_ms``, and ``recall``: the fraction of
  waypoints decoded to the same held-out state as the exact planner over ``--recall-queries`` queries at
  ``--recall-deltas`` fresh Δ; ``recall_trained`` the same for the shipped four-obstacle MoMo (a random
  init barely moves with Δ, a trained ψ_Δ does). The exact planner's numbers at that size sit beside.
  ``load_average_1min_before_after`` is the machine's load around the run (> cores: contended).
"""

from __future__ import annotations

import argparse
import os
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
from momo_rl.planning import GridIndexConfig, MoMoPlanner, gauss_markov_waypoints
from momo_rl.runs import describe_machine

REPO = Path(__file__).resolve().parent.parent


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


def fresh_deltas(count: int, seed: int) -> list[float]:
    """``count`` distinct Δ in (0, 1), float32-exact, drawn at random (so none sits on an index grid)."""
    values = np.unique(np.random.default_rng(seed).uniform(0, 1, 4 * count).astype(np.float32))
    return np.random.default_rng(seed + 1).permutation(values)[:count].tolist()


def plan_pairs(obs: torch.Tensor, n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    idx = torch.randint(0, obs.shape[0], (2, n), generator=torch.Generator().manual_seed(seed))
    return obs[idx[0].to(obs.device)], obs[idx[1].to(obs.device)]


def decoded_states(planner: MoMoPlanner, pairs: tuple[torch.Tensor, torch.Tensor], deltas: list[float]
                   ) -> list[torch.Tensor]:
    """The waypoints [Q, n, obs_dim] of the query pairs at each Δ."""
    return [planner.plan(pairs[0], pairs[1], d)[0] for d in deltas]


def recall(reference: list[torch.Tensor], decoded: list[torch.Tensor]) -> float:
    """Fraction of waypoints decoded to the same held-out state as in ``reference``."""
    same = sum(int((a == b).all(-1).sum()) for a, b in zip(reference, decoded))
    return same / sum(a.shape[0] * a.shape[1] for a in reference)


def indexed_timings(planner: MoMoPlanner, start: torch.Tensor, goal: torch.Tensor, args: argparse.Namespace,
                    seed: int) -> dict[str, object]:
    """Index build (once), then cold queries at fresh Δ and warm ones at a cached Δ."""
    device = args.device
    build_ms = timed(planner.planner.build_index, device)
    index = planner.planner.grid_index
    fresh = iter(fresh_deltas(args.cold_runs + 1, seed))
    planner.plan(start, goal, next(fresh))  # first-call overheads, as for the exact path
    cold = [timed(lambda: planner.plan(start, goal, next(fresh)), device) for _ in range(args.cold_runs)]
    warm = median_ms(lambda: planner.plan(start, goal, 0.537), device, args.repeats)  # not a grid value
    return {
        "backend": index._point(index.grid[0]).backend,
        "grid_size": len(index.grid),
        "candidates": index.config.candidates,
        "build_s": round(build_ms / 1e3, 2),
        "memory_mb": round(index.memory_bytes() / 2**20, 1),
        "cold_ms": round(statistics.median(cold), 3),
        "cold_ms_quartiles": [round(q, 3) for q in statistics.quantiles(cold, n=4)],
        "warm_ms": round(warm, 3),
    }


def exact_reference(rep: torch.nn.Module, obs: torch.Tensor, delta: torch.Tensor, args: argparse.Namespace,
                    cold_runs: int) -> tuple[dict[str, object], list[torch.Tensor]]:
    """The exact path on this support (cold at fresh Δ, warm) and its decoded recall queries."""
    device, start, goal = args.device, obs[:1], obs[-1:]
    # the exact path's cache holds a full embedding and tree per Δ: two entries are enough here
    exact = MoMoPlanner(rep, obs, delta, args.waypoints, device=device, cache_size=2)
    fresh = iter(fresh_deltas(cold_runs + 1, 11))
    exact.plan(start, goal, next(fresh))
    cold = [timed(lambda: exact.plan(start, goal, next(fresh)), device) for _ in range(cold_runs)]
    warm = median_ms(lambda: exact.plan(start, goal, 0.5), device, 9)
    pairs = plan_pairs(obs, args.recall_queries // args.recall_deltas, 5)
    deltas = fresh_deltas(args.recall_deltas, 23)
    numbers = {"support_states": obs.shape[0], "exact_cold_ms": round(statistics.median(cold), 3),
               "exact_warm_ms": round(warm, 3), "recall_queries": pairs[0].shape[0] * len(deltas),
               "recall_deltas": len(deltas)}
    return numbers, decoded_states(exact, pairs, deltas)


def indexed_section(rep: torch.nn.Module, obs: torch.Tensor, delta: torch.Tensor, args: argparse.Namespace,
                    backends: tuple[str, ...], exact_cold_runs: int) -> dict[str, object]:
    """decode="indexed" beside the exact path on one support: timings, memory, recall against exact."""
    out, reference = exact_reference(rep, obs, delta, args, exact_cold_runs)
    pairs = plan_pairs(obs, args.recall_queries // args.recall_deltas, 5)
    deltas = fresh_deltas(args.recall_deltas, 23)
    for backend in backends:
        config = GridIndexConfig(backend=backend)  # type: ignore[arg-type]
        planner = MoMoPlanner(rep, obs, delta, args.waypoints, device=args.device, decode="indexed",
                              index_config=config)
        entry = indexed_timings(planner, obs[:1], obs[-1:], args, 3)
        entry["recall"] = round(recall(reference, decoded_states(planner, pairs, deltas)), 5)
        out[backend] = entry
        del planner
    return out


def trained_recall(obs: torch.Tensor, delta: torch.Tensor, args: argparse.Namespace) -> dict[str, object]:
    """Recall of decode="indexed" against exact for the shipped four-obstacle MoMo on the same support."""
    from momo_rl import load_representation

    path = REPO / "checkpoints" / "point" / "four_obstacles" / "momo.pt"
    rep = load_representation(path, device=args.device).eval()
    n = args.waypoints
    exact = MoMoPlanner(rep, obs, delta, n, device=args.device, cache_size=2)
    indexed = MoMoPlanner(rep, obs, delta, n, device=args.device, decode="indexed")
    pairs = plan_pairs(obs, args.recall_queries // args.recall_deltas, 6)
    deltas = fresh_deltas(args.recall_deltas, 29)
    value = recall(decoded_states(exact, pairs, deltas), decoded_states(indexed, pairs, deltas))
    return {"checkpoint": str(path.relative_to(REPO)), "recall": round(value, 5),
            "grid_size": len(indexed.planner.grid_index.grid),
            "recall_queries": pairs[0].shape[0] * len(deltas)}


def indexed_results(rep: torch.nn.Module, obs: torch.Tensor, delta: torch.Tensor,
                    args: argparse.Namespace) -> dict[str, object]:
    """The "indexed" entry: at the benchmark's support, the trained model's recall, and at 1M states."""
    import importlib.util

    large = ("kdtree", "faiss") if importlib.util.find_spec("faiss") and args.device == "cpu" else ("auto",)
    result: dict[str, object] = {"at_support": indexed_section(rep, obs, delta, args, ("auto",), 41)}
    result["trained_model"] = trained_recall(obs, delta, args)
    if args.support_large > 0:
        big_obs, big_delta = support_states(args.support_large, 2, args.device)
        result["at_support_large"] = indexed_section(rep, big_obs, big_delta, args, large, 5)
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--support", type=int, default=50_000)
    p.add_argument("--waypoints", type=int, default=12)
    p.add_argument("--repeats", type=int, default=30)
    p.add_argument("--support-large", type=int, default=1_000_000, help="indexed decoding's large support "
                   "(synthetic states; 0 skips it)")
    p.add_argument("--recall-queries", type=int, default=1000)
    p.add_argument("--recall-deltas", type=int, default=25)
    p.add_argument("--cold-runs", type=int, default=41, help="fresh Δ timed cold for decode=indexed")
    p.add_argument("--out", default=str(REPO / "results" / "benchmarks" / "planning.json"))
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    device = args.device
    if device.startswith("cuda") and not torch.cuda.is_available():
        print("bench_planning: --device cuda but no CUDA device here; nothing measured")
        return
    try:
        import faiss  # its own thread pool: as many threads as torch's, for a fair comparison

        faiss.omp_set_num_threads(args.threads)
    except ImportError:
        pass
    load_before = os.getloadavg()[0]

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
        "machine": describe_machine(device),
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
        "gemm_gflops_before_after": [round(gemm_before, 1), round(gemm_gflops(device), 1)],
    }
    result["indexed"] = indexed_results(rep, obs, delta, args)
    result["load_average_1min_before_after"] = [round(load_before, 2), round(os.getloadavg()[0], 2)]
    result["load_average_1min_at_end"] = result["load_average_1min_before_after"][1]  # > cores: disturbed
    publish(result, args.out)


if __name__ == "__main__":
    main()
