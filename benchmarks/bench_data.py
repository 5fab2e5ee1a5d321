"""Data-pipeline benchmark: Point data generation speed and (anchor, future) pair-sampler throughput.

    python benchmarks/bench_data.py                       # all of it (~2-3 min on 2 cores)
    python benchmarks/bench_data.py full_generation=false dataset=data/four_obstacles
    python benchmarks/bench_data.py device=cuda           # the sampler on a GPU (generation stays on CPU)

1. Generation: for each Point map, ``n_trajectories`` trajectories with the map's full dataset config
   (configs/datasets/<map>.yaml), once per worker count; the grid Q-iteration is timed apart (it runs once
   per dataset), the collection rate is transitions per second of simulation + control + costs.
2. Full four-obstacle generation (``full_generation``): ``datasets/generate.py`` end to end (plan, collect,
   label, split, write) into a temporary directory, timed.
3. Sampler: batch-256 pairs per second from a >= 3M-transition dataset (``dataset``, else the one just
   generated), through ``make_pair_buffer`` + ``sample_pairs`` (the TorchRL buffer) and the fast path.

Prints every number and writes ``results/benchmarks/data.json``.
"""

from __future__ import annotations

import importlib.util
import json
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from bench_sampler import sampler_throughput  # the sibling benchmark (this folder is on sys.path)

from momo_rl.config import REPO_ROOT, load_config, parse_config
from momo_rl.data.dataset import load_dataset
from momo_rl.envs import load_map
from momo_rl.io import atomic_write_json
from momo_rl.runs import describe_machine
from policies.collect import collect
from policies.grid_planner import GridPlanner


def _generate_module():
    spec = importlib.util.spec_from_file_location(
        "_datasets_generate", REPO_ROOT / "datasets" / "generate.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up there
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    return module


@dataclass
class BenchConfig:
    maps: list[str] = field(default_factory=lambda: ["four_obstacles", "contour", "apartment"])
    n_trajectories: int = 4096  # per map and worker count
    workers: list[int] = field(default_factory=lambda: [1, 2])
    full_generation: bool = True
    dataset: str = ""  # an existing >= 3M-transition dataset for the sampler; default: the full generation
    batch_size: int = 256
    sampler_seconds: float = 3.0
    out: str = "results/benchmarks/data.json"
    # the sampler's device (generation is MuJoCo on CPU either way); "cuda" without a GPU measures nothing
    device: str = "cpu"


def bench_generation(cfg: BenchConfig, gen: Any) -> dict[str, Any]:
    per_map: dict[str, Any] = {}
    best_total_n, best_total_s = 0, 0.0
    for name in cfg.maps:
        gcfg = load_config(gen.GenerateConfig, [REPO_ROOT / "configs" / "datasets" / f"{name}.yaml"])
        ccfg = gcfg.collect
        ccfg.n_trajectories = cfg.n_trajectories
        # Chunks are the unit of parallelism: give every worker one (the rate per chunk is unchanged).
        ccfg.chunk_trajectories = max(1, cfg.n_trajectories // max(cfg.workers))
        grid_map = load_map(gcfg.map)
        t0 = time.perf_counter()
        planner = GridPlanner(grid_map, ccfg.risk_weights, gamma=ccfg.gamma)
        plan_s = time.perf_counter() - t0
        row: dict[str, Any] = {"q_iteration_s": round(plan_s, 2), "risk_weights": ccfg.risk_weights}
        best = (0.0, 0, 0.0)
        for w in cfg.workers:
            t0 = time.perf_counter()
            _, _, stats = collect(grid_map, ccfg, seed=0, workers=w, planner=planner)
            dt = time.perf_counter() - t0
            rate = stats.transitions / dt
            row[f"workers_{w}"] = {
                "transitions": stats.transitions,
                "seconds": round(dt, 2),
                "transitions_per_s": round(rate),
                "mean_length": round(stats.transitions / stats.trajectories, 1),
            }
            print(
                f"generation {name:15s} workers={w}: {stats.transitions:>9,d} transitions in {dt:6.2f} s "
                f"= {rate:>9,.0f} transitions/s (mean length {stats.transitions / stats.trajectories:.0f})"
            )
            if rate > best[0]:
                best = (rate, stats.transitions, dt)
        print(f"generation {name:15s} Q-iteration ({len(ccfg.risk_weights)} levels): {plan_s:.2f} s")
        row["best_transitions_per_s"] = round(best[0])
        best_total_n += best[1]
        best_total_s += best[2]
        per_map[name] = row
    return {"per_map": per_map, "transitions_per_s": round(best_total_n / best_total_s)}


def bench_full_generation(gen: Any, out_dir: Path, workers: int) -> dict[str, Any]:
    gcfg = load_config(
        gen.GenerateConfig,
        [REPO_ROOT / "configs" / "datasets" / "four_obstacles.yaml"],
        [f"out={out_dir}", f"workers={workers}"],
    )
    t0 = time.perf_counter()
    gen.generate(gcfg, show_progress=False)
    total = time.perf_counter() - t0
    meta = json.loads((out_dir / "meta.json").read_text())
    n = sum(c["transitions"] for c in meta["counts"].values())
    e = sum(c["trajectories"] for c in meta["counts"].values())
    print(
        f"full four_obstacles generation (workers={workers}): {e:,d} trajectories, {n:,d} transitions "
        f"in {total:.1f} s end to end"
    )
    return {"seconds": round(total, 1), "trajectories": e, "transitions": n, "workers": workers}


def main(argv: list[str] | None = None) -> int:
    cfg = parse_config(BenchConfig, argv)
    if cfg.device.startswith("cuda") and not torch.cuda.is_available():
        print(f"device={cfg.device}: CUDA is not available on this machine; nothing measured")
        return 0
    torch.set_num_threads(1)
    gen = _generate_module()
    result: dict[str, Any] = {
        "machine": describe_machine(cfg.device),
        # above the core count, other work shared the CPU and the timings are disturbed
        "load_average_1min": {"start": round(os.getloadavg()[0], 2)},
        "command": "python benchmarks/bench_data.py " + " ".join(sys.argv[1:] if argv is None else argv),
    }
    generation = bench_generation(cfg, gen)
    result["generation_transitions_per_s"] = generation["transitions_per_s"]
    result["generation"] = generation["per_map"]
    with tempfile.TemporaryDirectory(prefix="bench_data_") as tmp:
        dataset_path = Path(cfg.dataset) if cfg.dataset else None
        if cfg.full_generation:
            full_dir = Path(tmp) / "four_obstacles"
            result["full_four_obstacles_generation"] = bench_full_generation(gen, full_dir, max(cfg.workers))
            dataset_path = dataset_path or full_dir
        if dataset_path is not None:
            ds = load_dataset(dataset_path, split="train")
            if len(ds) < 3_000_000:
                print(
                    f"note: {dataset_path} has {len(ds):,d} transitions (< 3M, the sampler benchmark's size)"
                )
            rates = sampler_throughput(ds, batch_size=cfg.batch_size, duration_s=cfg.sampler_seconds,
                                       device=cfg.device)
            result["sampler_pairs_per_s"] = round(rates["buffer_pairs_per_s"])
            result["sampler"] = {
                "dataset_transitions": len(ds),
                "batch_size": cfg.batch_size,
                "torchrl_buffer_pairs_per_s": round(rates["buffer_pairs_per_s"]),
                "fast_path_pairs_per_s": round(rates["fast_pairs_per_s"]),
            }
            print(
                f"sampler: {len(ds):,d} transitions, batch {cfg.batch_size}: "
                f"{rates['buffer_pairs_per_s']:,.0f} pairs/s (make_pair_buffer + sample_pairs), "
                f"{rates['fast_pairs_per_s']:,.0f} pairs/s (PairSampler fast path)"
            )
    result["load_average_1min"]["end"] = round(os.getloadavg()[0], 2)
    out = REPO_ROOT / cfg.out if not Path(cfg.out).is_absolute() else Path(cfg.out)
    atomic_write_json(out, result)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
