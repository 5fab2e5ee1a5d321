"""Redo a row of the paper's table with one command: data → train every method × seed → evaluate → report.

    python scripts/reproduce.py --env drone                      # MoMo, IvI, IvI-SA, PCA-SA, VIP-SA, seed 0
    python scripts/reproduce.py --env drone --seeds 0,1,2 --dry-run   # print the commands, run nothing
    python scripts/reproduce.py --env drone --collect-only runs/drone/eval     # reports of an evaluation
    python scripts/reproduce.py --env point --maps four_obstacles       # hands over to reproduce_point.py

``--env point`` runs ``scripts/reproduce_point.py`` with the other arguments. ``--env drone`` runs, each
command printed before it runs:

1. ``datasets/generate.py --config configs/datasets/drone.yaml`` when ``<data-dir>/drone`` holds no dataset;
2. ``train_repr.py --config configs/repr/drone.yaml model.kind=<method> seed=<s>`` (the committed CPU
   recipe) into ``<runs-dir>/drone/<method>-s<seed>``, then a ``DONE`` marker there; a run with ``DONE``
   is skipped, a partial one resumed. IvI is always trained: it is the waypoint-SSE reference;
3. one ``evaluate`` of every run (each method's seeds as repeated ``--checkpoints name=PATH``, IvI as
   ``--ivi``), open loop and ``--closed-loop --layers none,geometry_detour``, decoded by Viterbi over each
   waypoint's 64 nearest held-out states (``--decode exact --knn 1``: nearest neighbour), into
   ``<runs-dir>/drone/eval``
   (not redone while ``<runs-dir>/drone/eval.json`` records the same command, checkpoints and commit),
   the closed loop flown by the geometric controller and by a SAC tracker
   (``<trackers-dir>/drone/tracker.pt``),
   trained first by ``train_tracker.py --config configs/tracker/drone.yaml`` when missing (``--no-tracker``:
   the geometric controller only);
4. under ``--results`` (default results/drone): ``summary.json`` (exactly ``{env: {method: {delta_c,
   spearman_rho, r_norm, sse_ratio}}}``), ``summary.md`` (beside the paper's Drone row), ``provenance.json``
   (commands, wall times, machine), ``behaviour.json`` / ``behaviour.md`` (the Point behaviour schema,
   route fields null), ``eval/`` (evaluate's metrics.json and plots) and ``figures/plans_3d.png``,
   ``figures/rollouts_3d.png`` (``scripts/drone_figures.py``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from momo_rl.checkpoint import list_checkpoints
from momo_rl.config import REPO_ROOT, flag_parser, parse_command_line
from momo_rl.evaluation.behaviour import write_env_report
from momo_rl.evaluation.config import check_decoding
from momo_rl.runs import load_script

ENVS = ("drone", "point")
ENV = "drone"
REFERENCE = "ivi"
CLOSED_LOOP = ("--closed-loop", "--layers", "none,geometry_detour")

# the shared options, Pipeline and provenance helpers (a repo script, not a package module)
reproduce_point = load_script("scripts/reproduce_point.py")


def split_env(argv: Sequence[str] | None) -> tuple[str, list[str]]:
    """(--env, the other arguments)."""
    first = argparse.ArgumentParser(add_help=False)
    first.add_argument("--env", choices=ENVS)
    known, rest = first.parse_known_args(argv)
    if known.env is None:
        if {"-h", "--help"} & set(rest):
            drone_parser().print_help()
            raise SystemExit(0)
        raise SystemExit(f"reproduce: --env is required ({' | '.join(ENVS)})")
    return known.env, rest


@dataclass
class DroneConfig(reproduce_point.ReproduceOptions):
    """``reproduce.py --env drone``'s options (``--config FILE``, ``key=value`` or the flags, which win over
    both): reproduce_point's shared options with the Drone's defaults, and the figures."""

    runs_dir: str = "runs"  # runs go to <runs_dir>/drone/<method>-s<seed>
    results: str = "results/drone"
    queries: int = 50
    figure_queries: int = 4  # queries in the 3-D figures
    figures: bool = True  # the 3-D figures (--no-figures: false)
    # evaluate's decoding: the Drone's default is Viterbi over each waypoint's 64 nearest held-out states
    # (docs/experiments.md, "Viterbi decoding on the Drone"); decode=exact knn=1 is nearest neighbour
    decode: str = "viterbi"
    knn: int = 64
    viterbi_weight: float = 0.1
    tracker: bool = True  # also a SAC tracker (trained when missing) in the closed loop (--no-tracker: false)
    trackers_dir: str = "runs/tracker"  # <trackers_dir>/drone/tracker.pt
    tracker_set: list[str] = field(default_factory=list)  # extra train_tracker overrides
    collect_only: str | None = None  # only write the reports (and figures) from the finished evaluation here

    def validate(self) -> None:
        super().validate()
        if self.figure_queries < 1:
            raise ValueError(f"--figure-queries must be >= 1, got {self.figure_queries}")
        check_decoding(self.decode, self.knn, self.viterbi_weight)

    def decoding_args(self) -> list[str]:
        """evaluate's decoding flags (``eval_args`` comes after them, so a flag there wins)."""
        args = ["--decode", self.decode, "--knn", str(self.knn)]
        return args + (["--viterbi-weight", str(self.viterbi_weight)] if self.decode == "viterbi" else [])


def drone_parser() -> argparse.ArgumentParser:
    """The Drone's flags: a thin layer over :class:`DroneConfig` (only the flags given are set)."""
    p = flag_parser(DroneConfig, __doc__, prog="reproduce.py --env drone")
    reproduce_point.add_shared_arguments(p, DroneConfig(), "configs/repr/drone.yaml")
    p.add_argument("--figure-queries", type=int, help="queries in the 3-D figures (default 4)")
    p.add_argument("--decode", help="evaluate's decoding: viterbi (default) | exact (nearest neighbours)")
    p.add_argument("--knn", type=int, help="viterbi: candidates per waypoint (default 64); exact: k nearest")
    p.add_argument("--viterbi-weight", type=float,
                   help="viterbi: pull towards each latent waypoint (default 0.1)")
    p.add_argument("--no-figures", action="store_true", help="no 3-D figures")
    p.add_argument("--no-tracker", action="store_true",
                   help="no SAC tracker: the closed loop flies the geometric controller only")
    p.add_argument("--trackers-dir", help="<dir>/drone/tracker.pt (default runs/tracker)")
    p.add_argument("--tracker-set", nargs="+", action="extend", metavar="KEY=VALUE",
                   help="extra train_tracker overrides (e.g. steps=10000)")
    p.add_argument("--collect-only", metavar="DIR",
                   help="only write the reports (and figures) from the finished evaluation in DIR")
    return p


def drone_flag_values(flags: argparse.Namespace) -> dict[str, Any]:
    """The :class:`DroneConfig` keys the given flags set."""
    given = reproduce_point.shared_flag_values(flags)
    for flag in ("figures", "tracker"):
        if given.pop(f"no_{flag}", False):
            given[flag] = False
    return given


def parse_drone(argv: Sequence[str]) -> DroneConfig:
    """The Drone's command line (flags, ``--config FILE``, ``key=value``) as a validated :class:`DroneConfig`;
    a bad key or value is a one-line ``UsageExit`` (status 2)."""
    p = drone_parser()
    cfg = parse_command_line(DroneConfig, p, argv, drone_flag_values, "reproduce")
    if cfg.collect_only is not None and not (Path(cfg.collect_only) / "metrics.json").is_file():
        p.error(f"--collect-only: {Path(cfg.collect_only) / 'metrics.json'} does not exist")
    return cfg


def hand_over_point(rest: Sequence[str]) -> int:
    """``scripts/reproduce_point.py`` with the other arguments (its own flags: --maps, --seeds, ...)."""
    argv = [sys.executable, str(REPO_ROOT / "scripts" / "reproduce_point.py"), *rest]
    print(f"$ {shlex.join(argv)}", flush=True)
    return subprocess.run(argv).returncode


def tracker_path(cfg: DroneConfig) -> Path:
    return Path(cfg.trackers_dir) / ENV / "tracker.pt"


def point_pipeline(cfg: DroneConfig) -> Any:
    """reproduce_point's Pipeline (run or print a command, resume, timings), set up for the Drone: its
    evaluation adds the closed loop, with the SAC tracker unless ``--no-tracker``, and the decoding."""
    sac = ["--tracker", f"sac={tracker_path(cfg)}"] if cfg.tracker else []
    eval_args = shlex.join([*CLOSED_LOOP, *sac, *cfg.decoding_args(), *shlex.split(cfg.eval_args)])
    return reproduce_point.Pipeline(dataclasses.replace(cfg, eval_args=eval_args))


def train(pipe: Any, method: str, seed: int, dataset: Path) -> Path:
    """One run; skipped once its DONE marker exists, which is written after it finishes."""
    run_dir = Path(pipe.runs) / ENV / f"{method}-s{seed}"
    if (run_dir / "DONE").exists():
        text = f"train_repr {ENV} model.kind={method} seed={seed} out_dir={run_dir}"
        print(f"[skip: DONE] {text}", flush=True)
        pipe.log.append({"command": text, "status": "skipped: DONE marker"})
        return run_dir
    pipe.train(ENV, method, seed, dataset)
    if not pipe.cfg.dry_run:
        (run_dir / "DONE").touch()
    return run_dir


def figures(eval_dir: Path, results: Path, cfg: DroneConfig) -> dict[str, Any]:
    """results/figures/plans_3d.png and rollouts_3d.png from the evaluation's plans.npz (MoMo, seed 0)."""
    out = results / "figures"
    if not cfg.figures:
        return {"skipped": "--no-figures"}
    if cfg.dry_run:
        print(f"[dry-run] figures: {eval_dir / 'plans.npz'} -> {out}/plans_3d.png, rollouts_3d.png",
              flush=True)
        return {}
    drone_figures = load_script("scripts/drone_figures.py")
    npz = eval_dir / "plans.npz"
    plans = drone_figures.plans_figure(npz, out, queries=cfg.figure_queries)
    rollouts, facts = drone_figures.rollouts_figure(npz, out, queries=cfg.figure_queries)
    print(f"wrote {plans}, {rollouts}", flush=True)
    return {"plans_3d": str(plans), "rollouts_3d": str(rollouts), "flights": facts}


def write_results(eval_dir: Path, results: Path, provenance: dict[str, Any]) -> dict[str, Path]:
    """The reports, and copies of evaluate's metrics.json and plots under ``results/eval``."""
    copy = results / "eval"
    if copy.resolve() != eval_dir.resolve():
        copy.mkdir(parents=True, exist_ok=True)
        for f in [eval_dir / "metrics.json", *sorted(eval_dir.glob("*.png"))]:
            shutil.copy2(f, copy / f.name)
    paths = write_env_report(results, ENV, eval_dir / "metrics.json", provenance,
                             title="Drone reproduction: open-loop planning metrics")
    print(paths["markdown"].read_text())
    print(paths["behaviour_markdown"].read_text())
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return paths


def _command(argv: Sequence[str] | None) -> str:
    return shlex.join([sys.executable, *sys.argv]) if argv is None else shlex.join(["reproduce.py", *argv])


def _now() -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())


def collect_only(cfg: DroneConfig, argv: Sequence[str] | None) -> int:
    """Reports (and figures) of an evaluation made elsewhere: its metrics.json's protocol as provenance."""
    assert cfg.collect_only is not None
    eval_dir, results = Path(cfg.collect_only), Path(cfg.results)
    metrics = json.loads((eval_dir / "metrics.json").read_text())
    protocol = metrics.get("protocol") or {}
    provenance = {
        "command": _command(argv),
        "collected_from": str(eval_dir),
        "seeds": {name: len(m.get("seeds") or []) for name, m in metrics["methods"].items()},
        "queries": protocol.get("queries"),
        "delta_grid": f"{protocol.get('delta_spec')} ({len(protocol.get('deltas') or [])} values)",
        "evaluation": {k: protocol.get(k) for k in ("dataset", "dataset_hash", "seed", "machine", "torch")},
        "closed_loop": {k: (metrics.get("closed_loop") or {}).get("protocol", {}).get(k)
                        for k in ("layers", "trackers", "skipped")},
        "machine": reproduce_point.machine(),
        "date": _now(),
    }
    if cfg.dry_run:
        print(f"[dry-run] reports of {eval_dir} -> {results}", flush=True)
        return 0
    provenance["figures"] = figures(eval_dir, results, cfg)
    write_results(eval_dir, results, provenance)
    return 0


def reproduce_drone(cfg: DroneConfig, argv: Sequence[str] | None) -> int:
    t0 = time.perf_counter()
    pipe = point_pipeline(cfg)
    dataset = pipe.dataset(ENV)
    methods = list(dict.fromkeys([*cfg.methods, REFERENCE]))  # IvI: the SSE reference
    runs = {m: [train(pipe, m, s, dataset) for s in cfg.seeds] for m in methods}
    if cfg.tracker:
        pipe.tracker(ENV, cfg.trackers_dir, cfg.tracker_set, recipe="drone")
    eval_dir = pipe.evaluate(ENV, dataset, runs)
    results = Path(cfg.results)
    figure_facts = figures(eval_dir, results, cfg)
    if cfg.dry_run:
        return 0
    protocol = json.loads((eval_dir / "metrics.json").read_text())["protocol"]
    provenance = {
        "command": _command(argv),
        "commands": pipe.log,
        "seeds": cfg.seeds,
        "eval_seed": cfg.eval_seed,
        "queries": cfg.queries,
        "delta_grid": f"{cfg.delta} ({len(protocol['deltas'])} values)",
        "repr_configs": cfg.repr_config,
        "repr_overrides": cfg.set,
        "steps": {f"{m}-s{s}": (list_checkpoints(r)[-1][0] if list_checkpoints(r) else None)
                  for m, dirs in runs.items() for s, r in zip(cfg.seeds, dirs)},
        "dataset": reproduce_point.dataset_facts(dataset),
        "wall_s": {k: v for k, v in pipe.timings.items() if k.startswith(f"{ENV}/")},
        "this_call_wall_s": round(time.perf_counter() - t0, 1),
        "machine": reproduce_point.machine(),
        "date": _now(),
        "summary_schema": "{env: {method: {delta_c, spearman_rho, r_norm, sse_ratio}}}, seed means",
        "sse_reference": REFERENCE,
        "figures": figure_facts,
        "runs_dir": str(Path(cfg.runs_dir) / ENV),
        "data_dir": cfg.data_dir,
    }
    write_results(eval_dir, results, provenance)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    env, rest = split_env(argv)
    if env == "point":
        return hand_over_point(rest)
    cfg = parse_drone(rest)
    if cfg.collect_only is not None:
        return collect_only(cfg, argv)
    return reproduce_drone(cfg, argv)


if __name__ == "__main__":
    sys.exit(reproduce_point.run_steps(main, "reproduce"))
