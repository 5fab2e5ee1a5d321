"""Sharded generation: one dataset's collection split into N deterministic parts, merged, then labelled.

    python datasets/generate.py --config C.yaml shard=0/2 out=data/x.part0     # any machine, any order
    python datasets/generate.py --config C.yaml shard=1/2 out=data/x.part1
    python datasets/generate.py --config C.yaml merge_shards=data/x.part0,data/x.part1 out=data/x

The Point collector cuts a run into chunks of ``collect.chunk_trajectories`` trajectories, chunk j seeded
by ``SeedSequence([seed, j])`` (``policies.collect``); shard i of N collects chunks j ≡ i (mod N) and
writes them *unlabelled* (raw transitions and risk levels). Labels cannot be made per shard: the Δ
scaler is fitted on the whole training split and the held-out split is drawn over all trajectories. The
merge puts the chunks back in order, rebuilds exactly what one process collects, and only then labels and
writes the dataset, so its content hashes equal the one-process run's. Shards are plain processes:
run them by hand, as SLURM array tasks (``shard=$SLURM_ARRAY_TASK_ID/$SLURM_ARRAY_TASK_COUNT``), or any
other way; a shard records the configuration it was made from and the merge refuses shards of another.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict

from momo_rl.config import to_dict
from momo_rl.envs.costs import risk_cost
from momo_rl.io import atomic_directory, atomic_write_json, mark_output

SHARD_FILE, SHARD_META = "shard.pt", "shard.json"
SHARD_FORMAT = 1
ARRAYS = ("observation", "action", "next_observation", "done", "episode")


def parse_shard(text: str) -> tuple[int, int]:
    """``"i/N"`` → (i, N) with 0 <= i < N."""
    match = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text)
    if not match or not int(match[1]) < int(match[2]):
        raise ValueError(f"shard must be i/N with 0 <= i < N (e.g. shard=0/4), got {text!r}")
    return int(match[1]), int(match[2])


def chunk_jobs(config: Any, seed: int) -> list[tuple[int, int, int]]:
    """(first trajectory, trajectories, seed) of every chunk, as ``policies.collect.collect`` cuts a run."""
    n, size = config.n_trajectories, config.chunk_trajectories
    bounds = list(range(0, n, size)) + [n]
    return [(lo, hi - lo, int(np.random.SeedSequence([seed, j]).generate_state(1)[0]))
            for j, (lo, hi) in enumerate(zip(bounds[:-1], bounds[1:]))]


def shard_chunks(n_chunks: int, index: int, count: int) -> list[int]:
    """The chunks shard ``index`` of ``count`` collects: j ≡ index (mod count)."""
    return list(range(index, n_chunks, count))


def collect_shard(grid_map: Any, config: Any, seed: int, index: int, count: int,
                  progress: Callable[[int], None] | None = None
                  ) -> dict[int, tuple[dict, np.ndarray, int, int]]:
    """{chunk: (arrays, risk levels, physics steps, truncated)} for this shard's chunks of the run."""
    from policies.collect import _collect_chunk
    from policies.grid_planner import GridPlanner

    config.validate()
    jobs = chunk_jobs(config, seed)
    mine = shard_chunks(len(jobs), index, count)
    if not mine:
        raise ValueError(f"shard {index}/{count} has no chunk: the run has {len(jobs)} chunk(s) of "
                         f"collect.chunk_trajectories={config.chunk_trajectories}; use at most {len(jobs)} "
                         f"shards or smaller chunks")
    planner = GridPlanner(grid_map, config.risk_weights, gamma=config.gamma)
    parts = {}
    for j in mine:
        out, levels, stats = _collect_chunk(planner, config, *jobs[j], progress=progress)
        parts[j] = (out, levels, stats.steps, stats.truncated)
    return parts


def shard_identity(cfg: Any) -> dict[str, Any]:
    """What every shard of one run shares: the map, the seed and the collector's config (the labelling
    settings, α, scaler, split, apply at the merge)."""
    return {"map": cfg.map, "seed": cfg.seed, "collect": to_dict(cfg.collect)}


def write_shard(path: str | Path, parts: dict[int, tuple[dict, np.ndarray, int, int]], cfg: Any,
                index: int, count: int, n_chunks: int, overwrite: bool = False) -> Path:
    """Write one shard's raw chunks (atomically) with the identity of the run it belongs to."""
    payload = {j: {**{k: torch.from_numpy(np.ascontiguousarray(out[k])) for k in ARRAYS},
                   "risk_level": torch.from_numpy(np.asarray(levels, dtype=np.int64)),
                   "steps": int(steps), "truncated": int(truncated)}
               for j, (out, levels, steps, truncated) in parts.items()}
    from momo_rl.data.dataset import DATASET_PROGRAM

    with atomic_directory(path, overwrite) as tmp:
        torch.save(payload, tmp / SHARD_FILE)
        atomic_write_json(tmp / SHARD_META, {"format": SHARD_FORMAT, "shard": [index, count],
                                             "chunks": sorted(parts), "n_chunks": n_chunks,
                                             "run": shard_identity(cfg)})
        mark_output(tmp, DATASET_PROGRAM)
    return Path(path)


def load_shards(paths: Sequence[str | Path], cfg: Any) -> list[dict[str, Any]]:
    """Every chunk of the run, in order, from shards made with ``cfg``'s run settings (refused otherwise)."""
    chunks: dict[int, dict[str, Any]] = {}
    expected, n_chunks = shard_identity(cfg), None
    for p in paths:
        meta_file = Path(p) / SHARD_META
        if not meta_file.is_file():
            raise FileNotFoundError(f"merge_shards: {p} is not a shard (no {SHARD_META})")
        meta = json.loads(meta_file.read_text())
        if meta.get("run") != expected:
            diff = sorted(k for k in {*expected, *meta.get("run", {})}
                          if expected.get(k) != meta.get("run", {}).get(k))
            raise ValueError(f"merge_shards: {p} was made with other settings ({', '.join(diff)} differ)")
        n_chunks = meta["n_chunks"] if n_chunks is None else n_chunks
        payload = torch.load(Path(p) / SHARD_FILE, weights_only=True)
        for j, part in payload.items():
            if j in chunks:
                raise ValueError(f"merge_shards: chunk {j} is in two shards (is one given twice?)")
            chunks[j] = part
    missing = sorted(set(range(n_chunks or 0)) - set(chunks))
    if missing or not chunks:
        raise ValueError(f"merge_shards: chunks {missing} of {n_chunks} are missing (a shard not given?)")
    return [chunks[j] for j in range(n_chunks)]


def assemble(chunks: Sequence[dict[str, Any]], grid_map: Any, device: str | torch.device = "cpu"
             ) -> tuple[TensorDict, torch.Tensor, dict[str, int]]:
    """(transitions [N], risk_level [E], counts) of the ordered chunks, as ``policies.collect.collect``
    builds them: episode ids offset chunk by chunk, the cost δ of each next position."""
    parts, offset = [], 0
    for c in chunks:
        parts.append({k: c[k].numpy() for k in ARRAYS})
        parts[-1]["episode"] = parts[-1]["episode"] + offset
        offset += c["risk_level"].numel()
    merged = {k: np.concatenate([p[k] for p in parts]) for k in ARRAYS}
    next_xy = merged["next_observation"][:, :2].astype(np.float64)
    cost = np.asarray(risk_cost(next_xy, grid_map), dtype=np.float32)
    td = TensorDict({
        "observation": torch.from_numpy(merged["observation"]),
        "action": torch.from_numpy(merged["action"]),
        "episode": torch.from_numpy(merged["episode"].astype(np.int64)),
        "next": {"observation": torch.from_numpy(merged["next_observation"]),
                 "cost": torch.from_numpy(cost).unsqueeze(-1),
                 "done": torch.from_numpy(merged["done"]).unsqueeze(-1)},
    }, batch_size=[len(merged["episode"])], device=device)
    risk_level = torch.cat([c["risk_level"] for c in chunks]).to(device)
    counts = {"steps": sum(c["steps"] for c in chunks), "truncated": sum(c["truncated"] for c in chunks)}
    return td, risk_level, counts


def check_shardable(spec: Any) -> None:
    """Sharding follows the Point collector's chunks; other environments' collectors are not cut so."""
    from momo_rl.envs.maps import GridMap
    from policies.collect import CollectConfig

    if not isinstance(spec.world, GridMap) or not isinstance(spec.make_collect_config(), CollectConfig):
        raise ValueError(f"shard= / merge_shards= support the Point maps' collector, not {spec.name!r}")


def generate_shard(cfg: Any, spec: Any) -> Path:
    """datasets/generate.py ``shard=i/N``: collect this shard's chunks and write them unlabelled."""
    check_shardable(spec)
    index, count = parse_shard(cfg.shard)
    n_chunks = len(chunk_jobs(cfg.collect, cfg.seed))
    parts = collect_shard(spec.world, cfg.collect, cfg.seed, index, count)
    path = write_shard(cfg.out, parts, cfg, index, count, n_chunks, cfg.overwrite)
    print(json.dumps({"path": str(path), "shard": f"{index}/{count}", "chunks": sorted(parts),
                      "trajectories": int(sum(len(p[1]) for p in parts.values()))}))
    return path


def merged_collection(cfg: Any, spec: Any) -> Callable[..., tuple[TensorDict, torch.Tensor, Any]]:
    """A stand-in for ``spec.collect`` that returns the merged shards named by ``cfg.merge_shards``."""
    from policies.collect import CollectStats

    check_shardable(spec)
    paths = [p for p in cfg.merge_shards.split(",") if p.strip()]

    def collect(config: Any, seed: int = 0, workers: int = 1, progress: Any = None) -> tuple:
        td, risk_level, counts = assemble(load_shards([p.strip() for p in paths], cfg), spec.world)
        if progress is not None:
            progress(int(risk_level.numel()))
        stats = CollectStats(steps=counts["steps"], transitions=td.shape[0], trajectories=risk_level.numel(),
                             truncated=counts["truncated"])
        return td, risk_level, stats

    return collect


# -- Ray (optional extra: pip install -e ".[ray]") ------------------------------------------------------


def _ray_shard_task(map_name: str, seed: int, collect: dict[str, Any], index: int, count: int, out: str,
                    overwrite: bool) -> str:
    """One shard as a Ray task: plain values in, the shard's path out (any node that sees ``out``)."""
    from types import SimpleNamespace

    import torch as _torch

    from momo_rl.config import from_dict
    from momo_rl.envs import spec_for_map
    from policies.collect import CollectConfig

    _torch.set_num_threads(1)
    config = from_dict(CollectConfig, collect)
    spec = spec_for_map(map_name)
    check_shardable(spec)
    run = SimpleNamespace(map=map_name, seed=seed, collect=config)
    parts = collect_shard(spec.world, config, seed, index, count)
    n_chunks = len(chunk_jobs(config, seed))
    return str(write_shard(out, parts, run, index, count, n_chunks, overwrite))


def ray_shards(cfg: Any, count: int, out_prefix: str | Path, num_cpus: int | None = None,
               address: str | None = None) -> list[Path]:
    """Run the ``count`` shards of ``cfg``'s run as Ray tasks (one CPU each) and return their paths
    ``<out_prefix>.part<i>``; merge them with ``datasets/generate.py merge_shards=...``.

    ``address`` joins a running cluster (None: a local one with ``num_cpus`` CPUs, usage stats off)."""
    import os

    n_chunks = len(chunk_jobs(cfg.collect, cfg.seed))
    if isinstance(count, bool) or not isinstance(count, int) or not 1 <= count <= n_chunks:
        raise ValueError(f"shards must be an int in [1, {n_chunks}] (the run's chunks), got {count!r}")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
    except ImportError as e:
        raise ImportError('ray_shards needs Ray: pip install -e ".[ray]"') from e
    started = not ray.is_initialized()
    if started:
        ray.init(address=address, num_cpus=None if address else num_cpus, include_dashboard=False,
                 configure_logging=False, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=1)(_ray_shard_task)
        outs = [f"{out_prefix}.part{i}" for i in range(count)]
        refs = [task.remote(cfg.map, cfg.seed, to_dict(cfg.collect), i, count, out, bool(cfg.overwrite))
                for i, out in enumerate(outs)]
        return [Path(p) for p in ray.get(refs)]
    finally:
        if started:
            ray.shutdown()
