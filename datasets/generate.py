"""Generate a preference-labelled Point dataset by the paper's recipe.

    python datasets/generate.py --config configs/datasets/four_obstacles.yaml out=data/four_obstacles seed=0
    python datasets/generate.py --config configs/datasets/four_obstacles_tiny.yaml out=/tmp/fo overwrite=true

Grid Q-iteration per risk weight w_Δ, a stochastic PD controller tracking the cell waypoints in MuJoCo
(``policies/collect.py``), then ``momo_rl.data.dataset.write_dataset``: RU CVaR_α labels, the Δ scaler
fitted on the training split, a stratified held-out split, memmap storage, hashes, written atomically.
Any bad input (unknown map, α outside (0, 1), an existing ``out`` without ``overwrite=true``) fails before
anything is written.

``scaler_from=PATH`` (a ``train_repr.py`` checkpoint or a dataset folder) labels Δ with that fitted scaler
instead of fitting one here: a new support or query set for a trained model then means by Δ what the
model was trained on (the demo does this for the shipped checkpoint).
"""

from __future__ import annotations

import functools
import json
import sys
import time
from dataclasses import dataclass, field, make_dataclass
from pathlib import Path
from typing import Any

import torch
import yaml
from tensordict import TensorDictBase
from tqdm import tqdm

from momo_rl.checkpoint import CheckpointError, load_checkpoint
from momo_rl.cli_errors import run_cli
from momo_rl.config import parse_config, split_argv, to_dict
from momo_rl.data import shards
from momo_rl.data.dataset import DATASET_FILES, DATASET_PROGRAM, load_dataset, write_dataset
from momo_rl.data.scaler import DeltaScaler, check_zero_risk
from momo_rl.envs import ENV_IDS, EnvSpec, spec_for_map
from momo_rl.io import ExistsError, check_output_path, check_overwrite, hold_lock, remove_stale_partials
from momo_rl.runs import describe_machine
from policies.collect import CollectConfig, CollectStats


@dataclass
class GenerateConfig:
    map: str = "four_obstacles"  # a name in configs/maps/ or a path to a map YAML
    out: str = "data/four_obstacles"
    seed: int = 0
    overwrite: bool = False
    workers: int = 1  # processes for the collection (the data do not depend on it)
    alpha: float = 0.9  # CVaR level
    scaler: str = "quantile"  # Δ scaler: "quantile" | "minmax" | "clipped" (see momo_rl/data/scaler.py)
    held_fraction: float = 0.1  # held-out trajectories per risk level (the planner's decoding support)
    scaler_from: str | None = None  # a checkpoint or dataset whose fitted Δ scaler labels this dataset
    # label of a cost-free trajectory: "lowest" (0, the paper's) | "uniform" (a seeded draw from [0, 1]: it
    # reveals no preference; momo_rl.data.scaler.preference_labels)
    zero_risk: str = "lowest"
    collect: CollectConfig = field(default_factory=CollectConfig)
    # sharded generation (momo_rl/data/shards.py): "i/N" collects part i of N, unlabelled, into out;
    # merge_shards="a,b,..." labels the merged parts into the dataset the one-process run writes
    shard: str = ""
    merge_shards: str = ""

    def validate(self) -> None:
        if not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha must lie in (0, 1), got {self.alpha}")
        if not 0.0 < self.held_fraction < 1.0:
            raise ValueError(f"held_fraction must lie in (0, 1), got {self.held_fraction}")
        if self.workers < 1:
            raise ValueError(f"workers must be >= 1, got {self.workers}")
        check_zero_risk(self.zero_risk)
        self.collect.validate()
        if self.shard:
            shards.parse_shard(self.shard)
            if self.merge_shards:
                raise ValueError("shard= and merge_shards= exclude each other: make the parts, then merge")


def fitted_scaler(source: str, alpha: float) -> DeltaScaler:
    """The fitted Δ scaler of a train_repr checkpoint (a file) or of a dataset (a folder)."""
    path = Path(source)
    if not path.exists():
        raise FileNotFoundError(f"scaler_from={source}: no such checkpoint or dataset")
    if path.is_dir():
        meta = load_dataset(path, "train", verify=False).meta
        state, source_alpha = meta.get("scaler"), meta.get("alpha")
    else:
        try:
            ckpt = load_checkpoint(path)
        except CheckpointError as e:
            raise ValueError(f"scaler_from={source}: {e}") from None
        state, source_alpha = ckpt.scaler, None  # a checkpoint carries the scaler, not α
    if not state:
        raise ValueError(f"scaler_from={source} holds no fitted Δ scaler")
    if source_alpha is not None and abs(float(source_alpha) - alpha) > 1e-12:
        raise ValueError(f"scaler_from={source} was fitted on CVaR at alpha={source_alpha}, this dataset "
                         f"uses alpha={alpha}: the raw values it maps are not comparable")
    return DeltaScaler.from_state_dict(state)


def env_id_of(map_name: str) -> str | None:
    return next((env_id for env_id, m in ENV_IDS.items() if m == map_name), None)


def _one_writer(make):
    """Run ``make(cfg, ...)`` as the only writer of ``cfg.out`` (a second one is refused at once), after
    refusing an output it may not replace and removing the temporaries its own killed runs left."""

    @functools.wraps(make)
    def locked(cfg: GenerateConfig, *args, **kwargs) -> Path:
        cfg.validate()
        out = Path(cfg.out)
        check_output_path(out)
        with hold_lock(out):
            check_overwrite(out, cfg.overwrite, DATASET_PROGRAM, owns=DATASET_FILES, legacy=("meta.json",))
            remove_stale_partials(out)
            return make(cfg, *args, **kwargs)

    return locked


@_one_writer
def generate(cfg: GenerateConfig, show_progress: bool = True) -> Path:
    """Collect, label and write the dataset described by ``cfg``; returns its path."""
    cfg.validate()
    out = Path(cfg.out)
    if out.exists() and not cfg.overwrite:
        raise ExistsError(f"{out} already exists; pass overwrite=true to replace it")
    spec = spec_for_map(cfg.map)  # fails early on an unknown environment or a malformed map
    if cfg.shard:  # one deterministic part of the collection, labelled only after the merge
        return shards.generate_shard(cfg, spec)
    scaler = fitted_scaler(cfg.scaler_from, cfg.alpha) if cfg.scaler_from else cfg.scaler
    torch.set_num_threads(1)  # the collector is numpy/MuJoCo; keep torch from competing for the cores

    t0 = time.perf_counter()
    transitions, risk_level, stats = _collect(cfg, spec, show_progress)
    collect_s = time.perf_counter() - t0
    if stats.trajectories < 2:
        raise RuntimeError(f"only {stats.trajectories} trajectories reached their goal; nothing written")
    t1 = time.perf_counter()
    path = write_dataset(
        out,
        transitions,
        risk_level,
        alpha=cfg.alpha,
        scaler=scaler,
        held_fraction=cfg.held_fraction,
        seed=cfg.seed,
        metadata=_dataset_metadata(cfg, spec, stats, collect_s),
        overwrite=cfg.overwrite,
        zero_risk=cfg.zero_risk,
    )
    write_s = time.perf_counter() - t1
    summary = {
        "path": str(path),
        "trajectories": stats.trajectories,
        "transitions": stats.transitions,
        "mean_length": round(stats.transitions / stats.trajectories, 1),
        "truncated_dropped": stats.truncated,
        "collect_s": round(collect_s, 1),
        "write_s": round(write_s, 1),
        "transitions_per_s": round(stats.transitions / max(collect_s, 1e-9)),
    }
    print(json.dumps(summary))
    return path


def _collect(cfg: GenerateConfig, spec: EnvSpec,
             show_progress: bool) -> tuple[TensorDictBase, torch.Tensor, CollectStats]:
    """The spec's collection (or the merge of its shards) under a progress bar in trajectories."""
    with tqdm(total=cfg.collect.n_trajectories, desc=f"collect {spec.name}", unit="traj",
              disable=not show_progress, file=sys.stderr) as bar:
        collect = shards.merged_collection(cfg, spec) if cfg.merge_shards else spec.collect
        return collect(cfg.collect, seed=cfg.seed, workers=cfg.workers, progress=bar.update)


def _dataset_metadata(cfg: GenerateConfig, spec: EnvSpec, stats: CollectStats,
                      collect_s: float) -> dict[str, Any]:
    """What meta.json records about the environment, the generator and the collection run."""
    return {
        "env": spec.gym_id or env_id_of(spec.name),
        "env_spec": spec.name,  # momo_rl.envs.get(name) / spec_for_map(map_file) finds the environment
        **spec.dataset_metadata(cfg.collect),  # map (or world) facts, risk levels and what they mean
        "seeds": {"collection": cfg.seed, "split": cfg.seed},
        "generator": to_dict(cfg),
        "collection": {
            "physics_steps": stats.steps,
            "truncated_dropped": stats.truncated,
            "seconds": round(collect_s, 2),
            "transitions_per_s": round(stats.transitions / max(collect_s, 1e-9), 1),
        },
        "machine": describe_machine("cpu"),
    }


def config_schema(spec: EnvSpec) -> type[GenerateConfig]:
    """GenerateConfig with ``collect`` typed as the spec's collector config (Point: CollectConfig)."""
    collect_type = type(spec.make_collect_config())
    if collect_type is CollectConfig:
        return GenerateConfig
    collect_field = ("collect", collect_type, field(default_factory=collect_type))
    return make_dataclass(f"GenerateConfig_{spec.name}", [collect_field], bases=(GenerateConfig,))


def env_of_argv(argv: list[str]) -> str:
    """The ``map`` named by ``--config`` files and ``key=value`` overrides (later wins), before parsing."""
    name = GenerateConfig.map
    if "-h" in argv or "--help" in argv:
        return name  # parse_config prints the help
    files, overrides = split_argv(argv)
    for f in files:
        data = yaml.safe_load(Path(f).read_text()) if Path(f).is_file() else None
        if isinstance(data, dict) and data.get("map") is not None:
            name = str(data["map"])
    for o in overrides:
        if o.startswith("map="):
            name = o.split("=", 1)[1]
    return name


def main(argv: list[str] | None = None) -> int:
    def run(args: list[str]) -> None:
        generate(parse_config(config_schema(spec_for_map(env_of_argv(args))), args))

    # bad input (every ValueError here is validation): one line, exit 2, nothing written
    return run_cli(run, argv, user_errors=(ValueError, FileNotFoundError, FileExistsError))


if __name__ == "__main__":
    sys.exit(main())
