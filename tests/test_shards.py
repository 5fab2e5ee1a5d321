"""Sharded generation: parts collected apart, merged, labelled: the one-process dataset, hash for hash."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

from momo_rl.config import REPO_ROOT, load_config
from momo_rl.data.dataset import load_dataset
from momo_rl.data.shards import parse_shard, shard_chunks

_spec = importlib.util.spec_from_file_location("_datasets_generate_shards",
                                               REPO_ROOT / "datasets" / "generate.py")
generate_mod = importlib.util.module_from_spec(_spec)
sys.modules[_spec.name] = generate_mod
_spec.loader.exec_module(generate_mod)

# 3 chunks of 20 trajectories: shards of 2 hold chunks {0, 2} and {1}
SMALL = ["collect.n_trajectories=60", "collect.chunk_trajectories=20", "collect.n_agents=20"]


def run(out: Path, *overrides: str) -> Path:
    config = REPO_ROOT / "configs" / "datasets" / "four_obstacles_tiny.yaml"
    cfg = load_config(generate_mod.GenerateConfig, [config], [f"out={out}", *SMALL, *overrides])
    return generate_mod.generate(cfg, show_progress=False)


def hashes(path: Path) -> tuple[str, str]:
    return tuple(load_dataset(path, split).content_hash for split in ("train", "held"))


@pytest.fixture(scope="module")
def parts(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("shards")
    made = {"one": run(root / "one")}
    for i in range(2):
        made[f"part{i}"] = run(root / f"part{i}", f"shard={i}/2")
    return made


def test_merged_shards_are_the_one_process_dataset(parts, tmp_path) -> None:
    for order in ((0, 1), (1, 0)):  # the order the parts are named in does not matter
        named = ",".join(str(parts[f"part{i}"]) for i in order)
        merged = run(tmp_path / f"merged{order}", f"merge_shards={named}")
        assert hashes(merged) == hashes(parts["one"])
    one, again = load_dataset(parts["one"], "train"), load_dataset(merged, "train")
    assert one.scaler.state_dict() == again.scaler.state_dict()  # fitted on the whole training split


def test_a_missing_duplicated_or_foreign_shard_is_refused(parts, tmp_path) -> None:
    with pytest.raises(ValueError, match=r"chunks \[1\] of 3 are missing"):
        run(tmp_path / "a", f"merge_shards={parts['part0']}")
    with pytest.raises(ValueError, match="is in two shards"):
        run(tmp_path / "b", f"merge_shards={parts['part0']},{parts['part0']},{parts['part1']}")
    with pytest.raises(ValueError, match=r"other settings \(seed differ\)"):
        run(tmp_path / "c", "seed=1", f"merge_shards={parts['part0']},{parts['part1']}")
    with pytest.raises(FileNotFoundError, match="is not a shard"):
        run(tmp_path / "d", f"merge_shards={parts['one']}")


def test_shard_specs_and_chunk_assignment() -> None:
    assert parse_shard("1/4") == (1, 4) and parse_shard(" 0 / 1 ") == (0, 1)
    for bad in ("4/4", "-1/2", "1", "a/b", "1/0"):
        with pytest.raises(ValueError, match="shard must be i/N"):
            parse_shard(bad)
    assert [shard_chunks(5, i, 2) for i in range(2)] == [[0, 2, 4], [1, 3]]


def test_more_shards_than_chunks_is_refused(tmp_path) -> None:
    with pytest.raises(ValueError, match="has no chunk"):
        run(tmp_path / "x", "shard=3/4")


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="Ray not installed (extra: .[ray])")
def test_shards_as_ray_tasks_merge_into_the_one_process_dataset(parts, tmp_path) -> None:
    from momo_rl.data.shards import ray_shards

    config = REPO_ROOT / "configs" / "datasets" / "four_obstacles_tiny.yaml"
    cfg = load_config(generate_mod.GenerateConfig, [config], [f"out={tmp_path / 'unused'}", *SMALL])
    made = ray_shards(cfg, 2, tmp_path / "ray", num_cpus=2)  # a local Ray with 2 CPUs, usage stats off
    assert [p.name for p in made] == ["ray.part0", "ray.part1"]
    merged = run(tmp_path / "merged", "merge_shards=" + ",".join(map(str, made)))
    assert hashes(merged) == hashes(parts["one"])
    with pytest.raises(ValueError, match=r"shards must be an int in \[1, 3\]"):
        ray_shards(cfg, 4, tmp_path / "too_many")
