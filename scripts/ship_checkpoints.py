"""Copy the reproduction's MoMo representation and SAC tracker of each Point map into ``checkpoints/``.

    python scripts/ship_checkpoints.py --maps four_obstacles,contour,apartment [--overwrite]

Reads ``runs/point/<map>/momo-s0`` (its latest checkpoint, made by ``scripts/reproduce_point.py`` with the
committed CPU recipe) and ``runs/tracker/<map>/tracker.pt`` (``configs/tracker/point.yaml``), and writes
``checkpoints/point/<map>/momo.pt`` as a weights-only export (no optimizer or RNG state:
``momo_rl.checkpoint.export_checkpoint``), ``tracker.pt`` as is, and ``source.json`` saying where they came
from (step, config, dataset hash, git commit). An existing shipped file is kept unless ``--overwrite``.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent

from momo_rl.checkpoint import export_checkpoint, latest_checkpoint, load_checkpoint  # noqa: E402
from momo_rl.config import flag_parser, git_commit, list_flags, parse_command_line  # noqa: E402
from momo_rl.io import atomic_write_bytes, atomic_write_json  # noqa: E402

MAPS = ("four_obstacles", "contour", "apartment")


def rel(path: Path) -> str:
    path = path.resolve()
    return str(path.relative_to(REPO_ROOT) if path.is_relative_to(REPO_ROOT) else path)


def ship(map_name: str, runs: Path, trackers: Path, dest: Path, overwrite: bool) -> Path:
    run = runs / map_name / "momo-s0"
    src = latest_checkpoint(run)
    tracker_src = trackers / map_name / "tracker.pt"
    if src is None:
        raise SystemExit(f"no MoMo checkpoint in {run}: run scripts/reproduce_point.py --maps {map_name}")
    if not tracker_src.exists():
        raise SystemExit(f"no tracker at {tracker_src}: run scripts/reproduce_point.py --maps {map_name} "
                         "--closed-loop")
    out = dest / map_name
    targets = [out / "momo.pt", out / "tracker.pt", out / "source.json"]
    if not overwrite and any(t.exists() for t in targets):
        raise SystemExit(f"{out} already holds shipped checkpoints: pass --overwrite to replace them")
    out.mkdir(parents=True, exist_ok=True)
    export_checkpoint(src, out / "momo.pt", overwrite=True)
    tracker = load_checkpoint(tracker_src)  # verifies the checksum before it is copied
    atomic_write_bytes(out / "tracker.pt", tracker_src.read_bytes())
    rep = load_checkpoint(out / "momo.pt")
    atomic_write_json(out / "source.json", {
        "momo": {"from": rel(src),
                 "step": rep.step, "dataset_hash": rep.dataset_hash, "config": rep.config},
        "tracker": {"from": rel(tracker_src), "step": tracker.step, "config": tracker.config},
        "git_commit": git_commit(),
        "made_by": f"python scripts/reproduce_point.py --maps {map_name} --closed-loop; "
                   f"python scripts/ship_checkpoints.py --maps {map_name}",
    })
    return out


@dataclass
class ShipConfig:
    """The script's options (``--config FILE``, ``key=value`` or the flags, which win over both)."""

    maps: list[str] = field(default_factory=lambda: list(MAPS))  # --maps a,b,c
    runs_dir: str = str(REPO_ROOT / "runs" / "point")  # <runs_dir>/<map>/momo-s0
    trackers_dir: str = str(REPO_ROOT / "runs" / "tracker")  # <trackers_dir>/<map>/tracker.pt
    out: str = str(REPO_ROOT / "checkpoints" / "point")  # <out>/<map>/{momo,tracker}.pt, source.json
    overwrite: bool = False  # replace shipped files


def build_parser() -> argparse.ArgumentParser:
    """The flags: a thin layer over :class:`ShipConfig` (only the flags given are set)."""
    p = flag_parser(ShipConfig, __doc__)
    p.add_argument("--maps", help=f"comma-separated (default {','.join(MAPS)})")
    p.add_argument("--runs-dir", help="default runs/point")
    p.add_argument("--trackers-dir", help="default runs/tracker")
    p.add_argument("--out", help="default checkpoints/point")
    p.add_argument("--overwrite", action="store_true")
    return p


flag_values = list_flags("maps")  # the flags as config keys, --maps a,b as a list


def parse_args(argv: Sequence[str] | None = None) -> ShipConfig:
    """The command line (flags, ``--config FILE``, ``key=value``) as a validated :class:`ShipConfig`."""
    return parse_command_line(ShipConfig, build_parser(), argv, flag_values, "ship_checkpoints")


def main(argv: Sequence[str] | None = None) -> int:
    cfg = parse_args(argv)
    for name in cfg.maps:
        out = ship(name, Path(cfg.runs_dir), Path(cfg.trackers_dir), Path(cfg.out), cfg.overwrite)
        sizes = ", ".join(f"{f.name} {f.stat().st_size / 1e6:.2f} MB" for f in sorted(out.iterdir()))
        print(f"{name}: {out} ({sizes})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
