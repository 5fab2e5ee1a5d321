"""Deformation analysis of a trained representation on held-out states (``momo_rl.analysis``).

    python scripts/analyze.py --checkpoint checkpoints/point/four_obstacles/momo.pt \\
        --dataset data/four_obstacles --out results/point/four_obstacles

writes ``OUT/analysis.json`` (deltas, knn_overlap, distance_spearman, procrustes, film_norm_by_delta,
transition_fro_by_delta, protocol, command) and ``OUT/analysis.png``. An existing analysis.json is kept
unless ``--overwrite``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

REPO_ROOT = Path(__file__).resolve().parent.parent

from momo_rl.analysis import AnalysisProtocol, analyze, plot_analysis  # noqa: E402
from momo_rl.checkpoint import CheckpointError, load_representation  # noqa: E402
from momo_rl.config import git_commit  # noqa: E402
from momo_rl.data.dataset import load_dataset  # noqa: E402
from momo_rl.evaluation.cli import parse_deltas  # noqa: E402
from momo_rl.io import atomic_write_json  # noqa: E402


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", required=True, help="representation checkpoint (file or run directory)")
    p.add_argument("--dataset", required=True, help="dataset directory (its held-out split is analysed)")
    p.add_argument("--out", required=True, help="output directory for analysis.json and analysis.png")
    p.add_argument("--split", default="held", choices=("held", "train"))
    p.add_argument("--delta", default="0..1", metavar="SPEC", help="0,0.5,1 | 0..1 | 0..1:21 (default 0..1)")
    p.add_argument("--states", type=int, default=2000, help="size of the seeded state subset")
    p.add_argument("--k", type=int, default=10, help="neighbours per state for the kNN overlap")
    p.add_argument("--pairs", type=int, default=200_000, help="state pairs for the distance Spearman ρ")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--overwrite", action="store_true")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    if (out / "analysis.json").exists() and not args.overwrite:
        print(f"error: {out / 'analysis.json'} exists (pass --overwrite to replace it)", file=sys.stderr)
        return 2
    try:
        protocol = AnalysisProtocol(n_states=args.states, k=args.k, n_pairs=args.pairs, seed=args.seed,
                                    deltas=tuple(parse_deltas(args.delta)))
        data = load_dataset(args.dataset, split=args.split)
        representation = load_representation(args.checkpoint, dataset=data)
        start = time.perf_counter()
        result = analyze(representation, data.td["observation"].float(), protocol)
    except (ValueError, OSError, CheckpointError) as e:  # bad arguments, data or checkpoint: one line
        print(f"error: {e}", file=sys.stderr)
        return 2
    result.protocol.update(checkpoint=args.checkpoint, dataset=args.dataset, split=args.split,
                           split_content_hash=data.content_hash, git_commit=git_commit(),
                           seconds=round(time.perf_counter() - start, 2))
    flags = argv if argv is not None else sys.argv[1:]
    command = " ".join(["python scripts/analyze.py", *flags])
    atomic_write_json(out / "analysis.json", result.to_json(command))
    plot_analysis(result, out / "analysis.png", title=f"{representation.kind}: {args.checkpoint}")
    far = len(result.deltas) - 1
    print(f"{representation.kind}: kNN overlap Δ0↔Δ{result.deltas[far]:g} {result.knn_overlap[0, far]:.3f}, "
          f"Spearman {result.distance_spearman[0, far]:.3f}, Procrustes {result.procrustes[0, far]:.3f}")
    print(f"wrote {out / 'analysis.json'} and {out / 'analysis.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
