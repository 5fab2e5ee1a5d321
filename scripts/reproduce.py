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
   ``--ivi``), open loop and ``--closed-loop --layers none,geometry_detour``, into ``<runs-dir>/drone/eval``
   (not redone while ``<runs-dir>/drone/eval.json`` records the same command, checkpoints and commit);
4. under ``--results`` (default results/drone): ``summary.json`` (exactly ``{env: {method: {delta_c,
   spearman_rho, r_norm, sse_ratio}}}``), ``summary.md`` (beside the paper's Drone row), ``provenance.json``
   (commands, wall times, machine), ``behaviour.json`` / ``behaviour.md`` (the Point behaviour schema,
   route fields null), ``eval/`` (evaluate's metrics.json and plots) and ``figures/plans_3d.png``,
   ``figures/rollouts_3d.png`` (``scripts/drone_figures.py``).
"""

from __future__ import annotations

import argparse
import json
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from momo_rl.checkpoint import list_checkpoints
from momo_rl.config import REPO_ROOT, ConfigError
from momo_rl.evaluation.behaviour import write_env_report
from momo_rl.runs import load_script

ENVS = ("drone", "point")
ENV = "drone"
METHODS = ("momo", "ivi", "ivi_sa", "pca_sa", "vip_sa")
REFERENCE = "ivi"
CLOSED_LOOP = ("--closed-loop", "--layers", "none,geometry_detour")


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


def drone_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="reproduce.py --env drone", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--methods", default=",".join(METHODS), help=f"comma-separated, from {','.join(METHODS)}")
    p.add_argument("--seeds", default="0", help="training seeds, comma-separated (e.g. 0,1,2)")
    p.add_argument("--data-dir", default="data")
    p.add_argument("--runs-dir", default="runs", help="runs go to <runs-dir>/drone/<method>-s<seed>")
    p.add_argument("--results", default="results/drone")
    p.add_argument("--data-workers", type=int, default=2, help="processes generating the dataset")
    p.add_argument("--repr-config", action="append", default=[], metavar="YAML",
                   help="extra train_repr config after configs/repr/drone.yaml (e.g. configs/repr/gpu.yaml)")
    p.add_argument("--set", nargs="+", action="extend", default=[], metavar="KEY=VALUE",
                   help="extra train_repr overrides for every run (e.g. steps=5000 device=cuda)")
    p.add_argument("--delta", default="0..1", help="evaluate's Δ grid (default 0..1: 11 values)")
    p.add_argument("--queries", type=int, default=50, help="evaluation queries (default 50)")
    p.add_argument("--eval-seed", type=int, default=0, help="seed of the query set and bootstrap")
    p.add_argument("--eval-args", default="", help="extra evaluate arguments, one shell-quoted string")
    p.add_argument("--figure-queries", type=int, default=4, help="queries in the 3-D figures (default 4)")
    p.add_argument("--no-figures", action="store_true", help="no 3-D figures")
    p.add_argument("--no-progress", action="store_true", help="no training progress bars")
    p.add_argument("--collect-only", metavar="DIR", type=Path,
                   help="only write the reports (and figures) from the finished evaluation in DIR")
    p.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    return p


def parse_drone(argv: Sequence[str]) -> argparse.Namespace:
    p = drone_parser()
    args = p.parse_args(argv)
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    if not methods or set(methods) - set(METHODS):
        p.error(f"--methods: unknown {sorted(set(methods) - set(METHODS)) or 'empty list'}; "
                f"choose from {','.join(METHODS)}")
    args.methods = list(dict.fromkeys([*methods, REFERENCE]))  # IvI: the SSE reference
    try:
        args.seeds = sorted({int(s) for s in args.seeds.split(",") if s.strip()})
    except ValueError:
        p.error(f"--seeds must be comma-separated ints, got {args.seeds!r}")
    if not args.seeds:
        p.error("--seeds needs at least one seed")
    for flag, value in (("--queries", args.queries), ("--figure-queries", args.figure_queries),
                        ("--data-workers", args.data_workers)):
        if value < 1:
            p.error(f"{flag} must be >= 1, got {value}")
    if args.collect_only is not None and not (args.collect_only / "metrics.json").is_file():
        p.error(f"--collect-only: {args.collect_only / 'metrics.json'} does not exist")
    return args


def hand_over_point(rest: Sequence[str]) -> int:
    """``scripts/reproduce_point.py`` with the other arguments (its own flags: --maps, --seeds, ...)."""
    argv = [sys.executable, str(REPO_ROOT / "scripts" / "reproduce_point.py"), *rest]
    print(f"$ {shlex.join(argv)}", flush=True)
    return subprocess.run(argv).returncode


def point_pipeline(args: argparse.Namespace) -> Any:
    """reproduce_point's Pipeline (run or print a command, resume, timings), set up for the Drone."""
    reproduce_point = load_script("scripts/reproduce_point.py")
    eval_args = shlex.join([*CLOSED_LOOP, *shlex.split(args.eval_args)])
    settings = argparse.Namespace(
        dry_run=args.dry_run, runs_dir=args.runs_dir, data_dir=args.data_dir, dataset_size="full",
        data_workers=args.data_workers, repr_config=args.repr_config, set=args.set,
        no_progress=args.no_progress, delta=args.delta, queries=args.queries, eval_seed=args.eval_seed,
        eval_args=eval_args)
    return reproduce_point.Pipeline(settings)


def train(pipe: Any, method: str, seed: int, dataset: Path) -> Path:
    """One run; skipped once its DONE marker exists, which is written after it finishes."""
    run_dir = Path(pipe.runs) / ENV / f"{method}-s{seed}"
    if (run_dir / "DONE").exists():
        text = f"train_repr {ENV} model.kind={method} seed={seed} out_dir={run_dir}"
        print(f"[skip: DONE] {text}", flush=True)
        pipe.log.append({"command": text, "status": "skipped: DONE marker"})
        return run_dir
    pipe.train(ENV, method, seed, dataset)
    if not pipe.args.dry_run:
        (run_dir / "DONE").touch()
    return run_dir


def figures(eval_dir: Path, results: Path, args: argparse.Namespace) -> dict[str, Any]:
    """results/figures/plans_3d.png and rollouts_3d.png from the evaluation's plans.npz (MoMo, seed 0)."""
    out = results / "figures"
    if args.no_figures:
        return {"skipped": "--no-figures"}
    if args.dry_run:
        print(f"[dry-run] figures: {eval_dir / 'plans.npz'} -> {out}/plans_3d.png, rollouts_3d.png",
              flush=True)
        return {}
    drone_figures = load_script("scripts/drone_figures.py")
    npz = eval_dir / "plans.npz"
    plans = drone_figures.plans_figure(npz, out, queries=args.figure_queries)
    rollouts, facts = drone_figures.rollouts_figure(npz, out, queries=args.figure_queries)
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


def collect_only(args: argparse.Namespace, argv: Sequence[str] | None) -> int:
    """Reports (and figures) of an evaluation made elsewhere: its metrics.json's protocol as provenance."""
    reproduce_point = load_script("scripts/reproduce_point.py")
    eval_dir, results = args.collect_only, Path(args.results)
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
    if args.dry_run:
        print(f"[dry-run] reports of {eval_dir} -> {results}", flush=True)
        return 0
    provenance["figures"] = figures(eval_dir, results, args)
    write_results(eval_dir, results, provenance)
    return 0


def reproduce_drone(args: argparse.Namespace, argv: Sequence[str] | None) -> int:
    t0 = time.perf_counter()
    pipe = point_pipeline(args)
    dataset = pipe.dataset(ENV)
    runs = {m: [train(pipe, m, s, dataset) for s in args.seeds] for m in args.methods}
    eval_dir = pipe.evaluate(ENV, dataset, runs)
    results = Path(args.results)
    figure_facts = figures(eval_dir, results, args)
    if args.dry_run:
        return 0
    reproduce_point = load_script("scripts/reproduce_point.py")
    protocol = json.loads((eval_dir / "metrics.json").read_text())["protocol"]
    provenance = {
        "command": _command(argv),
        "commands": pipe.log,
        "seeds": args.seeds,
        "eval_seed": args.eval_seed,
        "queries": args.queries,
        "delta_grid": f"{args.delta} ({len(protocol['deltas'])} values)",
        "repr_configs": args.repr_config,
        "repr_overrides": args.set,
        "steps": {f"{m}-s{s}": (list_checkpoints(r)[-1][0] if list_checkpoints(r) else None)
                  for m, dirs in runs.items() for s, r in zip(args.seeds, dirs)},
        "dataset": reproduce_point.dataset_facts(dataset),
        "wall_s": {k: v for k, v in pipe.timings.items() if k.startswith(f"{ENV}/")},
        "this_call_wall_s": round(time.perf_counter() - t0, 1),
        "machine": reproduce_point.machine(),
        "date": _now(),
        "summary_schema": "{env: {method: {delta_c, spearman_rho, r_norm, sse_ratio}}}, seed means",
        "sse_reference": REFERENCE,
        "figures": figure_facts,
        "runs_dir": str(Path(args.runs_dir) / ENV),
        "data_dir": args.data_dir,
    }
    write_results(eval_dir, results, provenance)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    env, rest = split_env(argv)
    if env == "point":
        return hand_over_point(rest)
    args = parse_drone(rest)
    if args.collect_only is not None:
        return collect_only(args, argv)
    return reproduce_drone(args, argv)


if __name__ == "__main__":
    try:
        sys.exit(main())
    except subprocess.CalledProcessError as e:
        print(f"reproduce: a step failed (exit status {e.returncode}): {shlex.join(e.cmd)}\n"
              "finished steps are kept: rerun the same command to resume", file=sys.stderr)
        sys.exit(e.returncode or 1)
    except ConfigError as e:  # a bad --set / --repr-config, caught before anything runs
        sys.exit(f"reproduce: {e}")
