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
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

REPO_ROOT = Path(__file__).resolve().parent.parent

from momo_rl.checkpoint import load_checkpoint  # noqa: E402
from momo_rl.config import flag_parser, from_dict, git_commit, list_flags, parse_command_line  # noqa: E402
from momo_rl.io import atomic_write_json  # noqa: E402
from policies.goal_env import evaluate_goal_reaching  # noqa: E402
from policies.sac import TrackerConfig, load_tracker  # noqa: E402

MAPS = ("four_obstacles", "contour", "apartment")


def evaluate_map(checkpoint: Path, map_name: str, episodes: int, seed: int) -> dict[str, float]:
    env = from_dict(TrackerConfig, load_checkpoint(checkpoint).config).env
    policy = load_tracker(checkpoint, map_name)
    result = evaluate_goal_reaching(policy, env, episodes, seed=seed)
    return {k: int(v) if k.startswith("goals_") else round(v, 4) for k, v in result.items()}


@dataclass
class TrackersConfig:
    """The script's options (``--config FILE``, ``key=value`` or the flags, which win over both)."""

    maps: list[str] = field(default_factory=lambda: list(MAPS))  # --maps a,b,c
    checkpoints: str = str(REPO_ROOT / "checkpoints" / "point")  # <checkpoints>/<map>/tracker.pt
    episodes: int = 2048
    seed: int = 7
    threads: int = 2
    out: str = str(REPO_ROOT / "results" / "point" / "tracker_by_moves.json")

    def validate(self) -> None:
        if self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")


def build_parser() -> argparse.ArgumentParser:
    """The flags: a thin layer over :class:`TrackersConfig` (only the flags given are set)."""
    p = flag_parser(TrackersConfig, __doc__)
    p.add_argument("--maps", help=f"comma-separated (default {','.join(MAPS)})")
    p.add_argument("--checkpoints", help="folder of <map>/tracker.pt (default checkpoints/point)")
    p.add_argument("--episodes", type=int, help="random goals per map (default 2048)")
    p.add_argument("--seed", type=int, help="default 7")
    p.add_argument("--threads", type=int, help="default 2")
    p.add_argument("--out", help="default results/point/tracker_by_moves.json")
    return p


flag_values = list_flags("maps")  # the flags as config keys, --maps a,b as a list


def parse_args(argv: Sequence[str] | None = None) -> TrackersConfig:
    """The command line (flags, ``--config FILE``, ``key=value``) as a validated :class:`TrackersConfig`."""
    return parse_command_line(TrackersConfig, build_parser(), argv, flag_values, "evaluate_trackers")


def main(argv: list[str] | None = None) -> int:
    cfg = parse_args(argv)
    torch.set_num_threads(cfg.threads)
    results: dict[str, object] = {}
    for map_name in cfg.maps:
        checkpoint = Path(cfg.checkpoints) / map_name / "tracker.pt"
        if not checkpoint.exists():
            build_parser().error(f"no tracker at {checkpoint}")
        results[map_name] = evaluate_map(checkpoint, map_name, cfg.episodes, cfg.seed)
        print(map_name, results[map_name], flush=True)
    flags = argv if argv is not None else sys.argv[1:]
    atomic_write_json(cfg.out, {
        "trackers": results,
        "episodes": cfg.episodes,
        "seed": cfg.seed,
        "command": " ".join(["python scripts/evaluate_trackers.py", *flags]),
        "git_commit": git_commit(),
    })
    print(f"wrote {cfg.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
