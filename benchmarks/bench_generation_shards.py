"""Sharded generation through the real CLI: N shard processes at once, a merge, against one process.

    python benchmarks/bench_generation_shards.py           # -> results/benchmarks/generation_shards.json
    python benchmarks/bench_generation_shards.py --shards 4 --trajectories 960

Runs ``datasets/generate.py`` (configs/datasets/four_obstacles_tiny.yaml, ``--trajectories`` in chunks of
``--chunk``) once as one process, then as ``--shards`` plain processes started together
(``shard=i/N``) and one ``merge_shards=`` process, and records both datasets' content hashes (train and
held-out splits), which must be equal, with the wall times. ``--device`` is accepted for symmetry with
the other benchmarks; generation runs on the CPU (MuJoCo).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def generate(*overrides: str) -> subprocess.Popen:
    cmd = [sys.executable, str(REPO / "datasets" / "generate.py"), "--config",
           str(REPO / "configs" / "datasets" / "four_obstacles_tiny.yaml"), *overrides]
    return subprocess.Popen(cmd, cwd=REPO, env={**os.environ, "OMP_NUM_THREADS": "1"},
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def finish(*procs: subprocess.Popen) -> None:
    for p in procs:
        out, _ = p.communicate()
        if p.returncode != 0:
            raise RuntimeError(f"{' '.join(p.args)} failed:\n{out[-2000:]}")


def main() -> None:
    from bench_planning import publish

    from momo_rl.data.dataset import load_dataset
    from momo_rl.runs import describe_machine

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--shards", type=int, default=2)
    p.add_argument("--trajectories", type=int, default=480)
    p.add_argument("--chunk", type=int, default=120)
    p.add_argument("--device", default="cpu")
    p.add_argument("--out", default=str(REPO / "results" / "benchmarks" / "generation_shards.json"))
    args = p.parse_args()
    common = [f"collect.n_trajectories={args.trajectories}", f"collect.chunk_trajectories={args.chunk}",
              f"collect.n_agents={min(args.chunk, 120)}"]
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        t0 = time.perf_counter()
        finish(generate(f"out={root / 'one'}", *common))
        one_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        finish(*(generate(f"out={root / f'part{i}'}", f"shard={i}/{args.shards}", *common)
                 for i in range(args.shards)))
        shards_s = time.perf_counter() - t1
        t2 = time.perf_counter()
        parts = ",".join(str(root / f"part{i}") for i in range(args.shards))
        finish(generate(f"out={root / 'merged'}", f"merge_shards={parts}", *common))
        merge_s = time.perf_counter() - t2
        hashes = {name: {split: load_dataset(root / name, split).content_hash for split in ("train", "held")}
                  for name in ("one", "merged")}
        counts = load_dataset(root / "one", "train").meta["counts"]
    result = {
        "one_process_hash": hashes["one"], "merged_shards_hash": hashes["merged"],
        "equal": hashes["one"] == hashes["merged"], "shards": args.shards,
        "trajectories": args.trajectories, "chunk_trajectories": args.chunk, "counts": counts,
        "one_process_s": round(one_s, 2), "shards_parallel_s": round(shards_s, 2),
        "merge_s": round(merge_s, 2),
        "setup": "configs/datasets/four_obstacles_tiny.yaml, shards as plain processes started together",
        "machine": describe_machine("cpu"), "load_average_1min_before_after": [round(load_before, 2),
                                                                      round(os.getloadavg()[0], 2)],
    }
    publish(result, args.out)
    if not result["equal"]:
        sys.exit("merged shards differ from the one-process dataset")


if __name__ == "__main__":
    main()
