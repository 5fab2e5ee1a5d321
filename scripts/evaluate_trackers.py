"""Success of the shipped SAC trackers on random goals, broken down by grid moves to the goal.

    python scripts/evaluate_trackers.py            # -> results/point/tracker_by_moves.json
    python scripts/evaluate_trackers.py --episodes 512 --out /tmp/trackers.json

For each map, ``checkpoints/point/<map>/tracker.pt`` on ``--episodes`` fixed random goals (the tracker's own
training task: 1–5 grid moves, uniform over those cells, seeded) through
``policies.goal_env.evaluate_goal_reaching``. ``success_<m>_moves`` (over ``goals_<m>_moves`` goals)
separates tracking at a plan's scale (its legs are 1–2 moves) from detours round walls that only random
goals ask for.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

REPO_ROOT = Path(__file__).resolve().parent.parent

from momo_rl.checkpoint import load_checkpoint  # noqa: E402
from momo_rl.config import from_dict, git_commit  # noqa: E402
from momo_rl.io import atomic_write_json  # noqa: E402
from policies.goal_env import evaluate_goal_reaching  # noqa: E402
from policies.sac import TrackerConfig, load_tracker  # noqa: E402

MAPS = ("four_obstacles", "contour", "apartment")


def evaluate_map(checkpoint: Path, map_name: str, episodes: int, seed: int) -> dict[str, float]:
    env = from_dict(TrackerConfig, load_checkpoint(checkpoint).config).env
    policy = load_tracker(checkpoint, map_name)
    result = evaluate_goal_reaching(policy, env, episodes, seed=seed)
    return {k: int(v) if k.startswith("goals_") else round(v, 4) for k, v in result.items()}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--maps", default=",".join(MAPS))
    p.add_argument("--checkpoints", default=str(REPO_ROOT / "checkpoints" / "point"))
    p.add_argument("--episodes", type=int, default=2048)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--out", default=str(REPO_ROOT / "results" / "point" / "tracker_by_moves.json"))
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    torch.set_num_threads(args.threads)
    results: dict[str, object] = {}
    for map_name in args.maps.split(","):
        checkpoint = Path(args.checkpoints) / map_name / "tracker.pt"
        if not checkpoint.exists():
            p.error(f"no tracker at {checkpoint}")
        results[map_name] = evaluate_map(checkpoint, map_name, args.episodes, args.seed)
        print(map_name, results[map_name], flush=True)
    flags = argv if argv is not None else sys.argv[1:]
    atomic_write_json(args.out, {
        "trackers": results,
        "episodes": args.episodes,
        "seed": args.seed,
        "command": " ".join(["python scripts/evaluate_trackers.py", *flags]),
        "git_commit": git_commit(),
    })
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
