"""Reproduce the paper's Point rows: data → train MoMo, IvI, IvI-SA, PCA-SA, VIP-SA → evaluate → report.

    python scripts/reproduce_point.py                           # all three maps, all methods, seed 0
    python scripts/reproduce_point.py --maps four_obstacles --seeds 0,1,2
    python scripts/reproduce_point.py --dry-run                 # print the commands, run nothing
    python scripts/reproduce_point.py --from-checkpoints checkpoints/point   # closed loop, shipped models

For each map it runs the project's own command lines (each printed before it runs):

1. ``datasets/generate.py --config configs/datasets/<map>.yaml`` when ``<data-dir>/<map>`` has no dataset
   (``--dataset-size tiny``: ``<map>_tiny.yaml`` into ``<data-dir>/<map>_tiny``);
2. ``train_repr.py --config configs/repr/<map>.yaml model.kind=<method> seed=<s>`` (the committed CPU
   recipe; ``--repr-config`` adds files, e.g. ``configs/repr/gpu.yaml``, ``--set`` adds overrides) into
   ``<runs-dir>/<map>/<method>-s<seed>``. IvI is always trained: it is the waypoint-SSE reference;
3. ``evaluate`` (open loop; the same seeded queries and Δ grid for every method, ``--ivi`` the IvI runs)
   into ``<runs-dir>/<map>/eval``.

Resumable: a run whose latest checkpoint has reached its configured steps is not retrained (a partial one
is resumed with ``resume=true``), and an evaluation is not redone while ``<runs-dir>/<map>/eval.json``
records the same command, checkpoint files and git commit. Finally it writes, under ``--results``:

- ``summary.json``: exactly ``{env: {method: {delta_c, spearman_rho, r_norm, sse_ratio}}}``;
- ``provenance.json``: the commands, seeds, machine, steps and wall times (kept apart so the summary's
  schema stays exact);
- ``summary.md``: the table beside the paper's values (the paper's Point Habitat = apartment);
- ``<map>/metrics.json`` and ``<map>/*.png``: copies of evaluate's outputs;
- with ``--closed-loop``: ``closed_loop.json`` (``{env: {tracker: {spearman_delta_cvar, min_success,
  spearman_delta_steps}}}`` for MoMo's plans, trackers ``sac`` and ``pd``), ``closed_loop.md`` and
  ``<map>/closed_loop/``. The tracker is ``<trackers-dir>/<map>/tracker.pt``, trained by the committed
  recipe (``configs/tracker/point.yaml``) when missing.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from momo_rl.checkpoint import flatten_config, latest_checkpoint, list_checkpoints
from momo_rl.config import (
    CONFIG_DIR,
    REPO_ROOT,
    ConfigError,
    flag_parser,
    git_commit,
    load_config,
    parse_command_line,
    to_dict,
)
from momo_rl.evaluation.config import map_evaluate_config
from momo_rl.evaluation.report import (
    load_closed_loop_table,
    load_summary,
    write_closed_loop_report,
    write_report,
)
from momo_rl.io import atomic_write_json
from momo_rl.runs import describe_machine, load_script

MAPS = ("four_obstacles", "contour", "apartment")
METHODS = ("momo", "ivi", "ivi_sa", "pca_sa", "vip_sa")
REFERENCE = "ivi"
DATASET_SIZES = ("full", "tiny")


@dataclass
class ReproduceOptions:
    """The options ``reproduce_point.py`` and ``reproduce.py --env drone`` share (defaults: the Point's):
    the data, the training runs of every method × seed, the evaluation and the dry run. A ``--flag`` sets the
    key of its name with ``_`` (``--eval-seed``: ``eval_seed``); ``--no-progress`` is ``progress=false``."""

    methods: list[str] = field(default_factory=lambda: list(METHODS))  # --methods a,b (IvI always added)
    seeds: list[int] = field(default_factory=lambda: [0])  # --seeds 0,1,2: training seeds
    data_dir: str = "data"
    runs_dir: str = "runs/point"
    results: str = "results/point"
    dataset_size: str = "full"  # configs/datasets/<map>.yaml (full) or <map>_tiny.yaml (tiny)
    data_workers: int = 2  # processes generating a dataset (the data do not depend on it)
    repr_config: list[str] = field(default_factory=list)  # extra train_repr configs after the map's recipe
    set: list[str] = field(default_factory=list)  # extra train_repr overrides for every run
    delta: str = "0..1"  # evaluate's Δ grid (0..1: 11 values)
    queries: int = 100  # evaluation queries per map
    eval_seed: int = 0  # seed of the query set and bootstrap
    eval_args: str = ""  # extra evaluate arguments, one shell-quoted string
    progress: bool = True  # training progress bars (--no-progress: false)
    dry_run: bool = False  # print the commands, run nothing

    def validate(self) -> None:
        """Range checks; normalises ``methods`` (first occurrence order) and ``seeds`` (sorted, unique)."""
        self.methods = checked_choices(self.methods, METHODS, "methods")
        self.seeds = sorted(set(self.seeds))
        if not self.seeds:
            raise ValueError("--seeds needs at least one seed")
        if self.dataset_size not in DATASET_SIZES:
            raise ValueError(f"--dataset-size must be one of {', '.join(DATASET_SIZES)}, "
                             f"got {self.dataset_size!r}")
        for name in ("data_workers", "queries"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")


@dataclass
class PointConfig(ReproduceOptions):
    """``reproduce_point.py``'s options (``--config FILE``, ``key=value`` or the flags, which win over
    both)."""

    maps: list[str] = field(default_factory=lambda: list(MAPS))  # --maps a,b
    closed_loop: bool = False  # also a SAC tracker per map and evaluate --closed-loop on MoMo's plans
    trackers_dir: str = "runs/tracker"  # <trackers_dir>/<map>/tracker.pt
    tracker_set: list[str] = field(default_factory=list)  # extra train_tracker overrides
    from_checkpoints: str | None = None  # closed loop only, on DIR/<map>/{momo,tracker}.pt (implies it)

    def validate(self) -> None:
        super().validate()
        self.maps = checked_choices(self.maps, MAPS, "maps")
        if self.from_checkpoints:
            self.closed_loop = True


def checked_choices(items: Sequence[str], allowed: Sequence[str], key: str) -> list[str]:
    """``items`` without repeats, each one of ``allowed`` (else a ValueError naming ``key``)."""
    bad = [x for x in items if x not in allowed]
    if bad or not items:
        raise ValueError(f"{key}: unknown {bad or 'empty list'}; choose from {','.join(allowed)}")
    return list(dict.fromkeys(items))


def add_shared_arguments(p: argparse.ArgumentParser, defaults: ReproduceOptions, recipe: str) -> None:
    """The flags of :class:`ReproduceOptions` (``recipe``: the train_repr config they add to), each default
    shown from ``defaults``; the parser is a ``momo_rl.config.flag_parser`` (it has ``--config``)."""
    p.add_argument("--methods", help=f"comma-separated, from {','.join(METHODS)} (default: all)")
    p.add_argument("--seeds", help="training seeds, comma-separated (e.g. 0,1,2; default 0)")
    p.add_argument("--data-dir", help=f"default {defaults.data_dir}")
    p.add_argument("--runs-dir", help=f"default {defaults.runs_dir}")
    p.add_argument("--results", help=f"default {defaults.results}")
    p.add_argument("--data-workers", type=int,
                   help="processes generating a dataset (the data do not depend on it; default 2)")
    p.add_argument("--repr-config", action="append", metavar="YAML",
                   help=f"extra train_repr config after {recipe} (e.g. configs/repr/gpu.yaml)")
    p.add_argument("--set", nargs="+", action="extend", metavar="KEY=VALUE",
                   help="extra train_repr overrides for every run (e.g. steps=5000 device=cuda)")
    p.add_argument("--delta", help="evaluate's Δ grid (default 0..1: 11 values)")
    p.add_argument("--queries", type=int, help=f"evaluation queries (default {defaults.queries})")
    p.add_argument("--eval-seed", type=int, help="seed of the query set and bootstrap")
    p.add_argument("--eval-args", help="extra evaluate arguments, one shell-quoted string")
    p.add_argument("--no-progress", action="store_true", help="no training progress bars")
    p.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")


def shared_flag_values(flags: argparse.Namespace) -> dict[str, Any]:
    """The config keys the given flags set: comma lists as lists, ``--no-progress`` as ``progress``."""
    given = dict(vars(flags))
    for key in ("maps", "methods"):
        if key in given:
            given[key] = [x.strip() for x in given[key].split(",") if x.strip()]
    if "seeds" in given:
        try:
            given["seeds"] = [int(x) for x in given["seeds"].split(",") if x.strip()]
        except ValueError:
            raise ConfigError(f"--seeds must be comma-separated ints, got {given['seeds']!r}") from None
    if given.pop("no_progress", False):
        given["progress"] = False
    return given


def build_parser() -> argparse.ArgumentParser:
    """The flags: a thin layer over :class:`PointConfig` (only the flags given are set)."""
    p = flag_parser(PointConfig, __doc__)
    p.add_argument("--maps", help=f"comma-separated, from {','.join(MAPS)} (default: all)")
    add_shared_arguments(p, PointConfig(), "configs/repr/<map>.yaml")
    p.add_argument("--dataset-size", choices=DATASET_SIZES,
                   help="configs/datasets/<map>.yaml (full, default) or <map>_tiny.yaml")
    p.add_argument("--closed-loop", action="store_true",
                   help="also train (if missing) a SAC tracker per map and run evaluate --closed-loop on "
                        "MoMo's plans; writes <results>/closed_loop.json")
    p.add_argument("--trackers-dir", help="<dir>/<map>/tracker.pt (default runs/tracker)")
    p.add_argument("--tracker-set", nargs="+", action="extend", metavar="KEY=VALUE",
                   help="extra train_tracker overrides (e.g. steps=20000)")
    p.add_argument("--from-checkpoints", metavar="DIR",
                   help="closed loop only, on pretrained checkpoints DIR/<map>/{momo,tracker}.pt (the "
                        "shipped ones: checkpoints/point): no training, no open-loop table; implies "
                        "--closed-loop")
    return p


def parse_args(argv: Sequence[str] | None = None) -> PointConfig:
    """The command line (flags, ``--config FILE``, ``key=value``) as a validated :class:`PointConfig`; a bad
    key or value is a one-line ``UsageExit`` (status 2), missing shipped checkpoints an argparse error."""
    parser = build_parser()
    cfg = parse_command_line(PointConfig, parser, argv, shared_flag_values, "reproduce_point")
    if cfg.from_checkpoints:
        for map_name in cfg.maps:
            for name in ("momo.pt", "tracker.pt"):
                if not (path := Path(cfg.from_checkpoints) / map_name / name).is_file():
                    parser.error(f"--from-checkpoints: {path} does not exist")
    return cfg


def _rel(path: Path) -> str:
    """A path as short as it can be from the working directory (readable commands)."""
    return os.path.relpath(path) if Path(path).is_absolute() else str(path)


class Pipeline:
    """Runs (or, dry, prints) the commands and keeps the provenance."""

    def __init__(self, cfg: ReproduceOptions) -> None:
        self.cfg = cfg
        self.runs = Path(cfg.runs_dir)
        self.log: list[dict[str, Any]] = []
        self.timings_file = self.runs / "timings.json"
        self.timings: dict[str, float] = (json.loads(self.timings_file.read_text())
                                          if self.timings_file.exists() else {})

    def command(self, argv: list[str], key: str, skip: str | None = None, resume: bool = False) -> None:
        """Run ``argv``, or record it as skipped (``skip`` says why); ``key`` names it in timings.json."""
        text = shlex.join(argv)
        self.log.append({"command": text, "status": f"skipped: {skip}" if skip else
                         ("resumed" if resume else "run")})
        if skip:
            print(f"[skip: {skip}] {text}", flush=True)
            return
        print(f"{'[dry-run] ' if self.cfg.dry_run else '$ '}{text}", flush=True)
        if self.cfg.dry_run:
            return
        t0 = time.perf_counter()
        subprocess.run(argv, check=True)
        # Wall time of the step; a resumed run adds to the time its earlier part took.
        earlier = self.timings.get(key, 0.0) if resume else 0.0
        self.timings[key] = round(earlier + time.perf_counter() - t0, 1)
        # Several reproduction calls (one per map, in parallel) share this file: merge under a lock
        # instead of writing back what this process read at its start.
        self.timings_file.parent.mkdir(parents=True, exist_ok=True)
        with open(self.timings_file.with_suffix(".lock"), "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            on_disk = json.loads(self.timings_file.read_text()) if self.timings_file.exists() else {}
            atomic_write_json(self.timings_file, {**on_disk, key: self.timings[key]})

    # -- 1. data --------------------------------------------------------------------------------------
    def dataset(self, map_name: str) -> Path:
        suffix = "" if self.cfg.dataset_size == "full" else "_tiny"
        path = Path(self.cfg.data_dir) / f"{map_name}{suffix}"
        config = CONFIG_DIR / "datasets" / f"{map_name}{suffix}.yaml"
        argv = [sys.executable, _rel(REPO_ROOT / "datasets" / "generate.py"), "--config", _rel(config),
                f"out={path}", f"workers={self.cfg.data_workers}"]
        if (path / "meta.json").exists():
            self.command(argv, f"{map_name}/dataset", "dataset exists")
        elif path.exists() and any(path.iterdir()):
            raise SystemExit(f"{path} exists but holds no dataset (no meta.json): move it away or pass "
                             f"another --data-dir")
        else:
            self.command(argv, f"{map_name}/dataset")
        return path

    # -- 2. training ----------------------------------------------------------------------------------
    def train(self, map_name: str, method: str, seed: int, dataset: Path) -> Path:
        train_repr = load_script("train_repr.py")  # a repo-root script, not a package module
        run_dir = self.runs / map_name / f"{method}-s{seed}"
        files = [CONFIG_DIR / "repr" / f"{map_name}.yaml", *map(Path, self.cfg.repr_config)]
        overrides = [f"model.kind={method}", f"seed={seed}", f"dataset={dataset}", f"out_dir={run_dir}",
                     *baseline_overrides(train_repr.Config, files, method), *self.cfg.set]
        if not self.cfg.progress:
            overrides.append("progress=false")
        cfg = load_config(train_repr.Config, files, overrides)
        steps = cfg.steps
        argv = [sys.executable, _rel(REPO_ROOT / "train_repr.py")]
        for f in files:
            argv += ["--config", _rel(f)]
        argv += overrides
        if (run_dir / "config.json").exists():
            # train_repr fills obs_dim (and an empty repr_index) in from the dataset, and resumes a run from
            # before a key existed (LEGACY_DEFAULTS); the rest must be what we ask for now.
            stored = flatten_config(train_repr.with_legacy_defaults(
                json.loads((run_dir / "config.json").read_text())))
            wanted = flatten_config(to_dict(cfg))
            filled = {"model.obs_dim"} | ({"model.repr_index"} if not cfg.model.repr_index else set())
            differ = sorted(k for k in set(stored) | set(wanted) if stored.get(k) != wanted.get(k)
                            and k.split(".")[0] not in train_repr.RESUMABLE_KEYS and k not in filled)
            if differ:
                raise SystemExit(f"{run_dir} was trained with another config ({', '.join(differ)}): move it "
                                 f"away or pass another --runs-dir")
        found = list_checkpoints(run_dir) if run_dir.exists() else []
        last = found[-1][0] if found else None
        key = f"{map_name}/{method}-s{seed}"
        if last is not None and (last >= steps or method == "pca_sa"):
            self.command(argv, key, f"trained ({last} steps)")
        elif last is not None:
            self.command(argv + ["resume=true"], key, resume=True)
        elif (run_dir / "config.json").exists():  # killed before its first checkpoint
            self.command(argv + ["overwrite=true"], key)
        else:
            self.command(argv, key)
        return run_dir

    # -- 3. evaluation --------------------------------------------------------------------------------
    def evaluate(self, map_name: str, dataset: Path, runs: dict[str, list[Path]]) -> Path:
        out = self.runs / map_name / "eval"
        argv = [sys.executable, "-m", "momo_rl.evaluation.cli"]
        named = [f"{m}={_rel(r)}" for m, dirs in runs.items() if m != REFERENCE for r in dirs]
        if named:
            argv += ["--checkpoints", *named]
        for r in runs[REFERENCE]:
            argv += ["--ivi", _rel(r)]
        argv += ["--dataset", str(dataset), "--delta", self.cfg.delta, "--queries", str(self.cfg.queries),
                 "--seed", str(self.cfg.eval_seed), *map_config_flag(map_name),
                 *shlex.split(self.cfg.eval_args), "--out", str(out)]
        inputs = {"argv": argv[1:], "checkpoints": sorted(str(latest_checkpoint(r)) for d in runs.values()
                                                          for r in d if r.exists()),
                  "code": git_commit()}  # a new commit re-evaluates (committed code is what results cite)
        stamp = self.runs / map_name / "eval.json"
        return self.evaluate_once(argv, inputs, out, stamp, f"{map_name}/evaluate")

    def evaluate_once(self, argv: list[str], inputs: dict[str, Any], out: Path, stamp: Path, key: str
                      ) -> Path:
        """Run an ``evaluate`` command unless ``stamp`` records the same inputs for the metrics in ``out``."""
        if (out / "metrics.json").exists() and stamp.exists() and json.loads(stamp.read_text()) == inputs:
            self.command(argv, key, "evaluated with these checkpoints")
            return out
        self.command(argv + (["--overwrite"] if out.exists() else []), key)
        if not self.cfg.dry_run:
            atomic_write_json(stamp, inputs)
        return out


    # -- 4. closed loop (beyond the paper) -------------------------------------------------------------
    def tracker(self, map_name: str, trackers_dir: str, overrides: Sequence[str], recipe: str = "point"
                ) -> Path:
        """``<trackers_dir>/<map>/tracker.pt``, trained (with train_tracker ``overrides``) when missing, by
        ``configs/tracker/<recipe>.yaml`` (the Point recipe gets ``env.map=<map>``)."""
        out = Path(trackers_dir) / map_name
        env_keys = [f"env.map={map_name}"] if recipe == "point" else []
        argv = [sys.executable, _rel(REPO_ROOT / "train_tracker.py"), "--config",
                _rel(CONFIG_DIR / "tracker" / f"{recipe}.yaml"), *env_keys, "seed=0", f"out={out}",
                *overrides]
        if (out / "tracker.pt").exists():
            self.command(argv, f"{map_name}/tracker", "tracker trained")
        else:
            self.command(argv + (["resume=true"] if latest_checkpoint(out) else []), f"{map_name}/tracker")
        return out / "tracker.pt"

    def closed_loop(self, map_name: str, dataset: Path, momo: list[Path], tracker: Path) -> Path:
        out = self.runs / map_name / "eval_closed_loop"
        argv = [sys.executable, "-m", "momo_rl.evaluation.cli", "--checkpoints",
                *[f"momo={_rel(r)}" for r in momo], "--dataset", str(dataset), "--delta", self.cfg.delta,
                "--queries", str(self.cfg.queries), "--seed", str(self.cfg.eval_seed),
                *map_config_flag(map_name), *shlex.split(self.cfg.eval_args), "--closed-loop",
                "--tracker", str(tracker), "--out", str(out)]
        inputs = {"argv": argv[1:], "checkpoints": sorted(str(r if r.is_file() else latest_checkpoint(r))
                                                          for r in momo),
                  "tracker": str(tracker), "code": git_commit()}
        return self.evaluate_once(argv, inputs, out, self.runs / map_name / "eval_closed_loop.json",
                                  f"{map_name}/evaluate_closed_loop")


def baseline_overrides(schema: type, files: Sequence[Path], method: str) -> list[str]:
    """``loss.preference_weight=0`` for a method other than MoMo when the map's recipe sets the term: it
    contrasts the preferences of a Δ-conditioned encoder, which the baselines do not have (train_repr refuses
    it for them). Written into the printed command line, so nothing is changed out of sight."""
    recipe = load_config(schema, files, ["model.kind=momo"])  # as MoMo: load_config validates, and refuses
    # the term for any other kind
    return ["loss.preference_weight=0"] if method != "momo" and recipe.loss.preference_weight else []


def map_config_flag(map_name: str) -> list[str]:
    """``--config configs/evaluate/<map>.yaml`` when the map has evaluate settings (its graph cost)."""
    path = map_evaluate_config(map_name)
    return ["--config", _rel(path)] if path is not None else []


def machine() -> dict[str, Any]:
    return {**describe_machine(), "git_commit": git_commit()}


def dataset_facts(path: Path) -> dict[str, Any]:
    meta = json.loads((path / "meta.json").read_text())
    keys = ("content_hash", "counts", "seeds", "risk_weights", "alpha")
    scaler = (meta.get("scaler") or {}).get("kind")
    return {"path": str(path), **{k: meta.get(k) for k in keys}, "scaler": scaler}


def _command(argv: Sequence[str] | None) -> str:
    return shlex.join([sys.executable, *sys.argv]) if argv is None else shlex.join(["reproduce_point", *argv])


def write_closed_loop(results: Path, closed: dict[str, Path], provenance: dict[str, Any]) -> dict[str, Path]:
    """closed_loop.{json,md} and copies of each map's closed-loop metrics and plots under ``results``."""
    tables = {}
    for map_name, eval_dir in closed.items():
        tables[map_name] = load_closed_loop_table(eval_dir / "metrics.json")
        copy = results / map_name / "closed_loop"
        copy.mkdir(parents=True, exist_ok=True)
        for f in [eval_dir / "metrics.json", *sorted(eval_dir.glob("*.png"))]:
            shutil.copy2(f, copy / f.name)
    return write_closed_loop_report(results, tables, provenance)


def closed_loop_from_checkpoints(cfg: PointConfig, pipe: Pipeline, argv: Sequence[str] | None) -> int:
    """``--from-checkpoints``: each map's closed-loop evaluation of the shipped MoMo and tracker, reported."""
    assert cfg.from_checkpoints is not None
    closed: dict[str, Path] = {}
    for map_name in cfg.maps:
        ckpts = Path(cfg.from_checkpoints) / map_name
        closed[map_name] = pipe.closed_loop(map_name, pipe.dataset(map_name), [ckpts / "momo.pt"],
                                            ckpts / "tracker.pt")
    if cfg.dry_run:
        return 0
    provenance = {"command": _command(argv), "commands": pipe.log,
                  "from_checkpoints": cfg.from_checkpoints, "queries": cfg.queries,
                  "eval_seed": cfg.eval_seed, "delta_grid": cfg.delta, "wall_s": pipe.timings,
                  "machine": machine(), "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())}
    paths = write_closed_loop(Path(cfg.results), closed, provenance)
    print(paths["closed_loop_markdown"].read_text())
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


def summarise(evaluated: dict[str, Path], results: Path, methods: Sequence[str]) -> dict[str, Any]:
    """``{map: {method: row}}`` of the evaluations; each map's metrics.json and plots copied to
    ``results``."""
    summary: dict[str, Any] = {}
    for map_name, eval_dir in evaluated.items():
        summary[map_name] = {m: row for m, row in load_summary(eval_dir / "metrics.json").items()
                             if m in methods}
        copy = results / map_name
        copy.mkdir(parents=True, exist_ok=True)
        for f in [eval_dir / "metrics.json", *sorted(eval_dir.glob("*.png"))]:
            shutil.copy2(f, copy / f.name)
    return summary


def provenance_of(cfg: PointConfig, pipe: Pipeline, argv: Sequence[str] | None, evaluated: dict[str, Path],
                  datasets: dict[str, Path], trained: dict[str, dict[str, Path]], t0: float
                  ) -> dict[str, Any]:
    """What provenance.json records of a reproduction: commands, seeds, steps, datasets, wall times."""
    steps = {map_name: {name: (list_checkpoints(r)[-1][0] if list_checkpoints(r) else None)
                        for name, r in runs.items()} for map_name, runs in trained.items()}
    protocol = json.loads((next(iter(evaluated.values())) / "metrics.json").read_text())["protocol"]
    return {
        "command": _command(argv),
        "commands": pipe.log,
        "seeds": cfg.seeds,
        "eval_seed": cfg.eval_seed,
        "queries": cfg.queries,
        "delta_grid": f"{cfg.delta} ({len(protocol['deltas'])} values)",
        "dataset_size": cfg.dataset_size,
        "repr_configs": cfg.repr_config,
        "repr_overrides": cfg.set,
        "steps": steps,
        "datasets": {m: dataset_facts(d) for m, d in datasets.items()},
        "wall_s": pipe.timings,
        "this_call_wall_s": round(time.perf_counter() - t0, 1),
        "machine": machine(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()),
        "summary_schema": "{env: {method: {delta_c, spearman_rho, r_norm, sse_ratio}}}, seed means",
        "sse_reference": REFERENCE,
        "runs_dir": str(pipe.runs),
        "data_dir": cfg.data_dir,
    }


def reproduce_maps(cfg: PointConfig, pipe: Pipeline, argv: Sequence[str] | None) -> int:
    """Data, training and evaluation of every map (and its closed loop), then the reports."""
    methods = list(dict.fromkeys([*cfg.methods, REFERENCE]))  # IvI: the SSE reference
    results = Path(cfg.results)
    evaluated: dict[str, Path] = {}
    closed: dict[str, Path] = {}
    datasets: dict[str, Path] = {}
    trained: dict[str, dict[str, Path]] = {}
    t0 = time.perf_counter()
    for map_name in cfg.maps:
        dataset = datasets[map_name] = pipe.dataset(map_name)
        runs = {m: [pipe.train(map_name, m, s, dataset) for s in cfg.seeds] for m in methods}
        trained[map_name] = {f"{m}-s{s}": r for m, dirs in runs.items() for s, r in zip(cfg.seeds, dirs)}
        evaluated[map_name] = pipe.evaluate(map_name, dataset, runs)
        if cfg.closed_loop and "momo" in runs:
            tracker = pipe.tracker(map_name, cfg.trackers_dir, cfg.tracker_set)
            closed[map_name] = pipe.closed_loop(map_name, dataset, runs["momo"], tracker)
    if cfg.dry_run:
        return 0
    summary = summarise(evaluated, results, methods)
    provenance = provenance_of(cfg, pipe, argv, evaluated, datasets, trained, t0)
    paths = write_report(results, summary, provenance)
    if closed:
        paths.update(write_closed_loop(results, closed, provenance))
    print(paths["markdown"].read_text())
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    cfg = parse_args(argv)
    pipe = Pipeline(cfg)
    if cfg.from_checkpoints:
        return closed_loop_from_checkpoints(cfg, pipe, argv)
    return reproduce_maps(cfg, pipe, argv)


def run_steps(main: Callable[[], int], prog: str) -> int:
    """``main()``'s exit status; a failed step is one line naming its command (finished steps are kept), a
    bad ``--set`` / ``--repr-config`` (caught before anything runs) one line with status 2."""
    try:
        return main()
    except subprocess.CalledProcessError as e:
        print(f"{prog}: a step failed (exit status {e.returncode}): {shlex.join(e.cmd)}\n"
              "finished steps are kept: rerun the same command to resume", file=sys.stderr)
        return e.returncode or 1
    except ConfigError as e:
        print(f"{prog}: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(run_steps(main, "reproduce_point"))
