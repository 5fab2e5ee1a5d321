"""The main job, small, end to end on the four-obstacle map: data → representation → tracker → evaluation.

    python -m momo_rl.demo                 # pretrained checkpoints when shipped, else trains small ones
    python -m momo_rl.demo --retrain       # everything from scratch (the small recipe: ≤ 15 min on 2 cores)
    python -m momo_rl.demo --overwrite     # replace an earlier runs/demo
    python -m momo_rl.demo recipe=tiny out=/tmp/demo progress=false   # the same options as config keys

Steps, each by the project's own entry point (the same code as the command lines):

1. dataset: ``datasets/generate.py`` with ``configs/datasets/four_obstacles_tiny.yaml`` (+ the recipe's
   overrides) into ``runs/demo/data`` (seconds);
2. representation: ``train_repr.py`` (MoMo, ``configs/repr/four_obstacles.yaml`` + overrides) into
   ``runs/demo/repr/momo``;
3. tracker: ``train_tracker.py`` (goal-conditioned SAC, ``configs/tracker/point.yaml`` + overrides) into
   ``runs/demo/tracker``;
4. ``evaluate --closed-loop`` (MoMo planned over the support graph, evaluate's default on Point maps, with
   the map's ``configs/evaluate/four_obstacles.yaml``) into
   ``runs/demo/eval``: ``metrics.json``, ``plans.npz``, the PNG plots; then ``runs/demo/summary.json``.

Pretrained checkpoints live in ``checkpoints/point/four_obstacles/``: ``momo.pt`` (a train_repr
checkpoint made by the committed CPU recipe on the full dataset) and ``tracker.pt`` (a train_tracker
``tracker.pt``). ``momo.pt`` is used when it is a MoMo checkpoint of this map (the demo's small dataset is
its decoding support and query set); otherwise, or when a file is missing, the demo says so and trains a
small one. Nothing is written outside the output folder. Running the demo again on a
finished output folder (same recipe and flags) only prints its summary; any other existing folder is
refused unless ``--overwrite``, and only a folder this demo made (it holds ``demo.json``) is replaced.

To ship checkpoints made by the committed recipes (full dataset, CPU MoMo recipe, tracker recipe)::

    python scripts/reproduce_point.py --maps four_obstacles --closed-loop
    python scripts/ship_checkpoints.py --maps four_obstacles      # weights-only momo.pt, tracker.pt
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

from momo_rl.config import (
    CONFIG_DIR,
    REPO_ROOT,
    ConfigError,
    flag_parser,
    git_commit,
    load_config,
    parse_flags,
)
from momo_rl.io import ExistsError, atomic_write_json
from momo_rl.runs import load_script

MAP = "four_obstacles"
DEFAULT_OUT = REPO_ROOT / "runs" / "demo"
PRETRAINED_DIR = REPO_ROOT / "checkpoints" / "point" / MAP
MARKER = "demo.json"
DATASET_CONFIG = CONFIG_DIR / "datasets" / f"{MAP}_tiny.yaml"
REPR_CONFIG = CONFIG_DIR / "repr" / f"{MAP}.yaml"
TRACKER_CONFIG = CONFIG_DIR / "tracker" / "point.yaml"


@dataclass(frozen=True)
class DemoRecipe:
    """Overrides (``key=value``, as on the command lines) on the committed configs, and evaluation sizes."""

    dataset: tuple[str, ...]
    representation: tuple[str, ...]
    tracker: tuple[str, ...]
    queries: int
    deltas: str
    bootstrap: int
    plot_queries: int


RECIPES: dict[str, DemoRecipe] = {
    # ≤ 15 min on 2 quiet cores, by measurement: 2.5k MoMo steps on 1,500 trajectories took 5.0 min in
    # all (2.2 min of training at ~19 steps/s) but did not modulate (ΔC 0.02); hence 4,000 trajectories
    # (~1M transitions, ~7 s) and 10k steps (~9 min), a SAC tracker of ≤ 20k frames stopped at 95 %
    # success (~2.5 min), 30 queries × 11 Δ open and closed loop (~30 s).
    "small": DemoRecipe(
        dataset=("collect.n_trajectories=4000", "collect.n_agents=256"),
        representation=("steps=10000", "batch_size=128", "checkpoint_every=1000", "threads=2"),
        tracker=("steps=20000", "target_success=0.95", "eval_every=4000", "eval_episodes=128", "threads=2"),
        queries=30,
        deltas="0..1",
        bootstrap=1000,
        plot_queries=4,
    ),
    # Seconds: exercises every step (the tests); the numbers it prints mean nothing.
    "tiny": DemoRecipe(
        dataset=("collect.n_trajectories=120", "collect.n_agents=120"),
        representation=("steps=50", "batch_size=64", "model.width=32", "model.n_blocks=1",
                        "model.film_width=32", "model.film_layers=1", "model.lowrank_width=16",
                        "checkpoint_every=50", "log_every=25", "threads=1"),
        tracker=("steps=400", "num_envs=8", "frames_per_batch=200", "init_random_frames=200",
                 "eval_every=400", "eval_episodes=8", "checkpoint_every=400", "log_every=200",
                 "sac.hidden=32", "sac.batch_size=64", "threads=1"),
        queries=3,
        deltas="0..1:3",
        bootstrap=50,
        plot_queries=1,
    ),
}


@dataclass
class DemoConfig:
    """The demo's options (``--config FILE``, ``key=value`` or the flags, which win over both)."""

    out: str = str(DEFAULT_OUT)  # --out: output folder
    recipe: str = "small"  # --recipe: small (≤ 15 min on 2 cores) or tiny (seconds, for tests)
    retrain: bool = False  # --retrain: train everything from scratch
    overwrite: bool = False  # --overwrite: replace an earlier demo output folder
    pretrained: str = str(PRETRAINED_DIR)  # --pretrained: folder of shipped checkpoints
    threads: int | None = None  # --threads: torch CPU threads for the evaluation (None: torch's choice)
    progress: bool = True  # progress bars (--no-progress: false)

    def validate(self) -> None:
        if self.recipe not in RECIPES:
            raise ValueError(f"unknown recipe {self.recipe!r}: choose one of {sorted(RECIPES)}")


class DemoError(RuntimeError):
    """A demo step that cannot go on (refused output folder, a failing evaluation)."""


def _script(relative: str) -> ModuleType:
    """Import a repo-root script (train_repr.py, train_tracker.py, datasets/generate.py) as a module."""
    try:
        return load_script(relative)
    except FileNotFoundError as e:
        raise DemoError(f"{e} (the demo runs the project's own entry points)") from None


def finished_demo(out: Path, recipe: str, retrain: bool) -> dict[str, Any] | None:
    """The summary of a complete earlier demo in ``out`` made with the same recipe and flags, else None."""
    try:
        marker = json.loads((out / MARKER).read_text())
        summary = json.loads((out / "summary.json").read_text())
    except (FileNotFoundError, json.JSONDecodeError):
        return None
    same = marker.get("recipe") == recipe and marker.get("retrain") == retrain
    return summary if same and summary.get("recipe") == recipe else None


def prepare_out_dir(out: Path, overwrite: bool) -> None:
    """Refuse an existing folder unless ``overwrite``; even then replace only a folder the demo made."""
    if out.exists() and any(out.iterdir()):
        if not overwrite:
            raise ExistsError(f"{out} already exists and holds no finished demo of this recipe: pass "
                              f"--overwrite to replace it")
        if not (out / MARKER).exists():
            raise ExistsError(f"{out} was not made by the demo (no {MARKER}); refusing to delete it")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)


def make_dataset(out: Path, config: Path, overrides: Sequence[str], progress: bool) -> Path:
    generate = _script("datasets/generate.py")
    cfg = load_config(generate.GenerateConfig, [config], [*overrides, f"out={out}"])
    return generate.generate(cfg, show_progress=progress)


def train_representation(dataset: Path, out: Path, overrides: Sequence[str], progress: bool) -> Path:
    train_repr = _script("train_repr.py")
    cfg = load_config(train_repr.Config, [REPR_CONFIG],
                      ["model.kind=momo", *overrides, f"dataset={dataset}", f"out_dir={out}",
                       f"progress={str(progress).lower()}"])
    return train_repr.main(cfg)


def train_tracker(out: Path, overrides: Sequence[str]) -> Path:
    trainer = _script("train_tracker.py")
    trainer.main(["--config", str(TRACKER_CONFIG), f"env.map={MAP}", *overrides, f"out={out}"])
    return out / "tracker.pt"


def pretrained_representation(dataset: Path, pretrained: Path) -> tuple[Path | None, str]:
    """``(checkpoint, why)``: the shipped MoMo checkpoint when it was trained on this demo's map.

    It was trained on the full dataset; the demo's small dataset of the same map serves as the decoding
    support and the query set (``momo_rl.checkpoint.check_dataset_env`` decides what "same map" means).
    """
    from momo_rl.checkpoint import CheckpointError, check_dataset_env, load_checkpoint
    from momo_rl.data.dataset import load_dataset

    path = pretrained / "momo.pt"
    if not path.exists():
        return None, f"no pretrained representation at {path}"
    try:
        ckpt = load_checkpoint(path)
        kind = (ckpt.config.get("model") or {}).get("kind")
        if kind != "momo":
            return None, f"{path} holds a {kind!r} representation, not 'momo'"
        check_dataset_env(ckpt, load_dataset(dataset, "held", verify=False).meta, source=path)
    except CheckpointError as e:
        return None, f"the pretrained representation cannot be used: {e}"
    return path, f"using the pretrained representation {path} (step {ckpt.step})"


def pretrained_scaler(pretrained: Path) -> Path | None:
    """The shipped MoMo checkpoint when it carries a fitted Δ scaler (it labels the demo's dataset)."""
    from momo_rl.checkpoint import CheckpointError, load_checkpoint

    path = pretrained / "momo.pt"
    try:
        return path if path.exists() and load_checkpoint(path).scaler else None
    except CheckpointError:
        return None  # pretrained_representation says why it is not used


def pretrained_tracker(pretrained: Path) -> tuple[Path | None, str]:
    """``(checkpoint, why)``: the shipped tracker when it is a readable tracker for this demo's map."""
    from momo_rl.checkpoint import CheckpointError, load_checkpoint

    path = pretrained / "tracker.pt"
    if not path.exists():
        return None, f"no pretrained tracker at {path}"
    try:
        ckpt = load_checkpoint(path)
    except CheckpointError as e:
        return None, f"the pretrained tracker cannot be used: {e}"
    tracker_map = (ckpt.config.get("env") or {}).get("map")
    if tracker_map != MAP:
        return None, f"{path} was trained on map {tracker_map!r}, not {MAP!r}"
    return path, f"using the pretrained tracker {path}"


def run_evaluation(out: Path, dataset: Path, momo: Path, tracker: Path | None, recipe: DemoRecipe,
                   threads: int | None) -> dict[str, Any]:
    from momo_rl.evaluation import cli
    from momo_rl.evaluation.config import map_evaluate_config

    argv = ["--checkpoints", f"momo={momo}", "--dataset", str(dataset), "--delta", recipe.deltas,
            "--queries", str(recipe.queries), "--seed", "0", "--bootstrap", str(recipe.bootstrap),
            "--plot-queries", str(recipe.plot_queries), "--out", str(out)]
    map_config = map_evaluate_config(MAP)  # the map's evaluate settings (its support-graph edge cost)
    if map_config is not None:
        argv += ["--config", str(map_config)]
    if threads:
        argv += ["--threads", str(threads)]
    if tracker is not None:
        argv += ["--closed-loop", "--tracker", f"sac={tracker}"]
    print("evaluate " + " ".join(argv))
    if cli.main(argv) != 0:
        raise DemoError(f"evaluate failed (see above); arguments: {' '.join(argv)}")
    return json.loads((out / "metrics.json").read_text())


def summarize(metrics: dict[str, Any], method: str = "momo") -> dict[str, Any]:
    """The demo's headline numbers: open-loop path-CVaR ρ and ΔC, route choice per Δ, the paper's ΔC, ρ,
    R_norm; closed-loop realised CVaR and success per Δ with the fixed-plan control, per tracker and
    execution layer."""
    entry = metrics["methods"][method]
    seed = entry["seeds"][0]
    out: dict[str, Any] = {
        "open_loop": {
            "path_cvar_rho": entry["seed_averaged"]["path_cvar"]["spearman_rho"],
            "path_delta_c": entry["seed_averaged"]["path_cvar"]["delta_c"],
            **{k: entry["summary"].get(k) for k in ("delta_c", "spearman_rho", "r_norm")},
            "path_cvar_by_delta": {k: v["mean"] for k, v in seed["path"]["cvar"]["cost_by_delta"].items()},
            "safe_route_by_delta": (seed.get("routes") or {}).get("safe_route_frac"),
        },
        "closed_loop": None,
    }
    closed = (metrics.get("closed_loop") or {}).get("methods", {}).get(method)
    if closed:
        out["closed_loop"] = {
            f"{tracker}/{layer}": {
                "realized_cvar_by_delta": {k: v["mean"] for k, v in s["realized_cvar"]["by_delta"].items()},
                "success_by_delta": {k: v["rate"] for k, v in s["success_by_delta"].items()},
                **{k: s.get(k) for k in ("spearman_delta_cvar", "spearman_delta_steps", "min_success",
                                         "control_fixed_plan_rho")},
                **_flown_routes(s.get("routes")),
            }
            for tracker, per_layer in closed.items() for layer, s in per_layer.items()
        }
    return out


def _flown_routes(routes: dict[str, Any] | None) -> dict[str, Any]:
    """The route queries as flown: safe share and mean steps per Δ, Spearman(Δ, steps) over them."""
    loop = (routes or {}).get("closed_loop")
    if not loop:
        return {}
    return {"route_safe_by_delta": routes["safe_route_frac"], "route_steps_by_delta": loop["steps_by_delta"],
            "route_spearman_delta_steps": loop["spearman_delta_steps"]}


def _f(x: float | None) -> str:
    return "nan" if x is None else f"{x:.3g}"


def format_summary(summary: dict[str, Any]) -> str:
    ol = summary["open_loop"]
    lines = [
        f"open loop (MoMo): path-CVaR ρ={_f(ol['path_cvar_rho'])}  path ΔC={_f(ol['path_delta_c'])}  "
        f"(paper's waypoint sum: ΔC={_f(ol['delta_c'])} ρ={_f(ol['spearman_rho'])} "
        f"R_norm={_f(ol['r_norm'])})",
        "  path CVaR by Δ: " + "  ".join(f"{k}:{_f(v)}" for k, v in ol["path_cvar_by_delta"].items()),
    ]
    if ol.get("safe_route_by_delta"):
        lines.append("  route queries on the safe route, by Δ: "
                     + "  ".join(f"{k}:{v:.0%}" for k, v in ol["safe_route_by_delta"].items()))
    if summary["closed_loop"] is None:
        lines.append("closed loop: not run")
        return "\n".join(lines)
    for name, s in summary["closed_loop"].items():
        lines.append(f"closed loop, tracker/layer {name}: "
                     f"Spearman(Δ, realised CVaR)={_f(s['spearman_delta_cvar'])}  "
                     f"Spearman(Δ, steps)={_f(s['spearman_delta_steps'])}  "
                     f"min success={_f(s['min_success'])}  "
                     f"fixed-plan control ρ={_f(s['control_fixed_plan_rho'])}")
        per_delta = (f"{k}: {_f(c)}/{_f(s['success_by_delta'].get(k))}"
                     for k, c in s["realized_cvar_by_delta"].items())
        lines.append("  Δ: realised CVaR / success  " + "  ".join(per_delta))
        if s.get("route_steps_by_delta"):
            safe = s["route_safe_by_delta"]
            flown = (f"{k}: {safe[k]:.0%}/{v:.0f}" for k, v in s["route_steps_by_delta"].items())
            lines.append(f"  route queries flown, Δ: safe route / steps  {'  '.join(flown)}  "
                         f"(Spearman(Δ, steps)={_f(s['route_spearman_delta_steps'])})")
    return "\n".join(lines)


class _Progress:
    """The demo's log: each step said on stdout and appended to ``out/demo.json``, and its wall time."""

    def __init__(self, out: Path, recipe_name: str, retrain: bool) -> None:
        self.out, self.t0 = out, time.perf_counter()
        self.timings: dict[str, float] = {}
        self.log: dict[str, Any] = {"recipe": recipe_name, "retrain": retrain, "steps": [],
                                    "started": time.time()}
        atomic_write_json(out / MARKER, self.log)

    def note(self, message: str) -> None:
        print(f"[demo] {message}", flush=True)
        self.log["steps"].append(message)
        atomic_write_json(self.out / MARKER, self.log)

    def lap(self, name: str, since: float) -> None:
        self.timings[name] = round(time.perf_counter() - since, 1)


def _report_finished(out: Path, done: dict[str, Any], recipe_name: str) -> dict[str, Any]:
    """Idempotent: a second run reports the first one instead of failing (saying when other code made it)."""
    made_at, now = done.get("git_commit"), git_commit()
    if now and made_at != now:  # the results are kept, but say they are another code's
        by = f"commit {made_at[:10]}" if made_at else "a version that did not record its commit"
        print(f"[demo] {out} holds a finished demo ({recipe_name}) made by {by}, not by this checkout "
              f"({now[:10]}): its numbers below are that code's; --overwrite redoes it")
    else:
        print(f"[demo] {out} already holds a finished demo ({recipe_name}); --overwrite redoes it")
    print(format_summary(done))
    return done


def _dataset_and_representation(out: Path, recipe: DemoRecipe, retrain: bool, pretrained: Path,
                                progress: bool, log: _Progress) -> tuple[Path, Path]:
    """Steps 1 and 2: the dataset (the support and queries) and the MoMo representation planning on it."""
    # A shipped representation was trained on the full dataset, so the small one is labelled with that
    # checkpoint's Δ scaler: Δ then means what the model learnt.
    t = time.perf_counter()
    scaler_from = None if retrain else pretrained_scaler(pretrained)
    dataset_overrides = [*recipe.dataset, *([f"scaler_from={scaler_from}"] if scaler_from else [])]
    config = DATASET_CONFIG.relative_to(REPO_ROOT)
    log.note(f"dataset: {config} {' '.join(dataset_overrides)} → {out / 'data'}")
    dataset = make_dataset(out / "data", DATASET_CONFIG, dataset_overrides, progress)
    log.lap("dataset_s", t)

    t = time.perf_counter()
    momo, why = (None, "--retrain") if retrain else pretrained_representation(dataset, pretrained)
    if momo is None and scaler_from is not None:  # trained here: its own dataset's scale, not the shipped one
        log.note(f"dataset: relabelling with its own Δ scaler ({why})")
        dataset = make_dataset(out / "data", DATASET_CONFIG, [*recipe.dataset, "overwrite=true"], progress)
    if momo is None:
        log.note(f"representation: training a small MoMo ({why}): {' '.join(recipe.representation)}")
        momo = train_representation(dataset, out / "repr" / "momo", recipe.representation, progress)
    else:
        log.note(why)
    log.lap("representation_s", t)
    return dataset, Path(momo)


def _tracker(out: Path, recipe: DemoRecipe, retrain: bool, pretrained: Path, log: _Progress) -> Path:
    """Step 3: the shipped SAC tracker, else a small one trained here."""
    t = time.perf_counter()
    tracker, why = (None, "--retrain") if retrain else pretrained_tracker(pretrained)
    if tracker is None:
        log.note(f"tracker: training a small SAC tracker ({why}): {' '.join(recipe.tracker)}")
        tracker = train_tracker(out / "tracker", recipe.tracker)
    else:
        log.note(why)
    log.lap("tracker_s", t)
    return tracker


def run_demo(out: str | Path = DEFAULT_OUT, recipe: str | DemoRecipe = "small", retrain: bool = False,
             overwrite: bool = False, pretrained: str | Path = PRETRAINED_DIR, progress: bool = True,
             threads: int | None = None) -> dict[str, Any]:
    """Run the whole demo into ``out``; returns the summary (also written to ``out/summary.json``)."""
    recipe_name = recipe if isinstance(recipe, str) else "custom"
    if isinstance(recipe, str):
        if recipe not in RECIPES:
            raise ValueError(f"unknown recipe {recipe!r}: choose one of {sorted(RECIPES)}")
        recipe = RECIPES[recipe]
    out, pretrained = Path(out), Path(pretrained)
    done = None if overwrite else finished_demo(out, recipe_name, retrain)
    if done is not None:
        return _report_finished(out, done, recipe_name)
    prepare_out_dir(out, overwrite)
    log = _Progress(out, recipe_name, retrain)
    dataset, momo = _dataset_and_representation(out, recipe, retrain, pretrained, progress, log)
    tracker = _tracker(out, recipe, retrain, pretrained, log)

    t = time.perf_counter()
    log.note("evaluation: closed loop (SAC and PD trackers) and open loop")
    metrics = run_evaluation(out / "eval", dataset, momo, tracker, recipe, threads)
    log.lap("evaluation_s", t)
    timings = log.timings
    timings["total_s"] = round(time.perf_counter() - log.t0, 1)

    summary = {**summarize(metrics), "recipe": recipe_name, "representation": str(momo),
               "tracker": str(tracker), "dataset": str(dataset),
               "metrics": str(out / "eval" / "metrics.json"), "timings": timings, "git_commit": git_commit()}
    atomic_write_json(out / "summary.json", summary)
    log.note(f"done in {timings['total_s']} s; metrics and plots in {out / 'eval'}")
    print(format_summary(summary))
    return summary


def build_parser() -> argparse.ArgumentParser:
    """The demo's flags: a thin layer over :class:`DemoConfig` (only the flags given are set)."""
    p = flag_parser(DemoConfig, __doc__, prog="python -m momo_rl.demo")
    p.add_argument("--out", help="output folder (default runs/demo)")
    p.add_argument("--retrain", action="store_true", help="train everything from scratch (small recipe)")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier demo output folder")
    p.add_argument("--recipe", choices=sorted(RECIPES),
                   help="small (default, ≤ 15 min on 2 cores) or tiny (seconds, for tests)")
    p.add_argument("--pretrained", help="folder of shipped checkpoints")
    p.add_argument("--threads", type=int, help="torch CPU threads for the evaluation")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def flag_values(flags: argparse.Namespace) -> dict[str, Any]:
    """The :class:`DemoConfig` keys the given flags set."""
    given = dict(vars(flags))
    if given.pop("no_progress", False):
        given["progress"] = False
    return given


def parse_args(argv: Sequence[str]) -> DemoConfig:
    """The command line (flags, ``--config FILE``, ``key=value``) as a validated :class:`DemoConfig`."""
    return parse_flags(DemoConfig, build_parser(), argv, flag_values)


def run(cfg: DemoConfig) -> dict[str, Any]:
    """:func:`run_demo` with the options of ``cfg``."""
    return run_demo(cfg.out, cfg.recipe, retrain=cfg.retrain, overwrite=cfg.overwrite,
                    pretrained=cfg.pretrained, progress=cfg.progress, threads=cfg.threads)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        run(parse_args(argv))
    except (ConfigError, ExistsError, DemoError) as e:
        print(f"demo: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
