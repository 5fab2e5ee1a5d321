"""``evaluate``: open-loop planning metrics and plots for trained representations.

Examples::

    evaluate --checkpoints momo=runs/momo ivi_sa=runs/ivi_sa --ivi runs/ivi \\
             --dataset data/four_obstacles --delta 0..1 --queries 100 --seed 0 --out results/eval
    python -m momo_rl.evaluation.cli --checkpoint runs/momo/checkpoints/step_000020000.pt \\
             --dataset data/four_obstacles --delta 0,0.5,1 --out /tmp/eval --overwrite

A checkpoint is a file or a run directory (its latest ``step_*.pt``). ``--checkpoint PATH`` names the
method by the representation's kind; ``--checkpoints name=PATH`` names it explicitly; a name given more
than once is one method with several training seeds (metrics per seed plus their mean and a bootstrap
over seeds). ``--ivi`` checkpoints are the reference of the waypoint-SSE ratio (and are plotted as "ivi").

``--delta`` takes one value (``0.3``), a list (``0,0.5,1``) or a range: ``0..1`` is 11 values,
``0..1:21`` 21 values. Queries are a fixed seeded set of held-out trajectories (start τ[0], goal τ[−1]).
On a Point map MoMo and IvI are planned over the support graph unless ``--planner gauss_markov`` (or a
decoding flag: ``--decode``, ``--knn``, ``--viterbi-weight``, ``--max-support``) asks for the latent chain;
the other environments keep the latent chain. ``protocol.planner`` records which.

Writes, atomically, ``OUT/metrics.json`` (protocol, per-method per-seed metrics, the paper's table),
``OUT/plans.npz`` (every decoded plan) and the PNG plots. ``--closed-loop`` hands the same context to
``momo_rl.evaluation.closed_loop.evaluate`` (the tracker work) and stores its result under
``"closed_loop"``.

The flags are a thin layer over :class:`~momo_rl.evaluation.config.EvaluateConfig`, the project's config
convention: ``evaluate --config FILE key=value ...`` sets the same options (``queries=30``,
``closed_loop.enabled=true``), explicit flags win over both, and metrics.json records the resolved config
under ``protocol.config``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

# torch, the checkpoint loader and the simulator are imported where they are used, so that a bad flag is
# answered before seconds of imports
from momo_rl.config import ConfigError, config_help, parse_flags, to_dict
from momo_rl.evaluation.config import (
    ROLLOUT_FIELDS,
    ClosedLoopOptions,
    EvaluateConfig,
    EvaluationError,
    parse_deltas,
    parse_named,
    resolve_planner,
    split_list,
)
from momo_rl.io import ExistsError, LockError, atomic_directory, atomic_write_json, check_overwrite, hold_lock
from momo_rl.runs import configure_torch, describe_machine

PROGRAM = "evaluate"  # the name in the output folder's ownership marker


def build_parser() -> argparse.ArgumentParser:
    """The command's flags (open loop and closed loop): a thin layer over :class:`EvaluateConfig`.

    Only the flags given are set (``argument_default=SUPPRESS``), so they override ``--config`` files and
    ``key=value``; the defaults are :class:`EvaluateConfig`'s."""
    p = argparse.ArgumentParser(
        prog="evaluate",
        description="Open-loop planning metrics (ΔC, ρ, R_norm, waypoint SSE) and plots.",
        epilog=f"{__doc__}\n{CONFIG_USAGE}\n\n{config_help(EvaluateConfig)}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        argument_default=argparse.SUPPRESS,
    )
    p.add_argument("--config", action="append", metavar="FILE",
                   help="a YAML file of EvaluateConfig keys; repeatable (later files win)")
    p.add_argument("--checkpoint", action="append", metavar="PATH",
                   help="a representation checkpoint (file or run dir); named by its kind; repeatable")
    p.add_argument("--checkpoints", nargs="+", action="extend", metavar="NAME=PATH",
                   help="named checkpoints; a repeated name = several training seeds of one method")
    p.add_argument("--ivi", action="append", metavar="PATH",
                   help="IvI checkpoint(s): reference of the waypoint-SSE ratio; repeatable (seeds)")
    p.add_argument("--dataset", metavar="DIR",
                   help="required: dataset directory; its held-out split is the decoding support and query "
                        "source")
    p.add_argument("--map", help="map name or YAML path (default: the dataset's metadata)")
    p.add_argument("--delta", metavar="SPEC", help="0.3 | 0,0.5,1 | 0..1 | 0..1:21 (default 0..1)")
    p.add_argument("--queries", type=int, help="number of start-goal queries (default 100)")
    p.add_argument("--seed", type=int, help="seed of the query set and the bootstrap (default 0)")
    p.add_argument("--waypoints", type=int, help="waypoints per plan (default 12, as the paper)")
    p.add_argument("--knn", type=int, help="decode each waypoint to the mean of its k nearest (default 1); "
                   "with --decode viterbi: its k candidates")
    p.add_argument("--decode", help="exact (default: nearest neighbours) | viterbi (of each waypoint's knn "
                   "nearest, the chain most likely under the model's A_Δ; no Δ label is read)")
    p.add_argument("--planner", help="support_graph (default on Point maps; MoMo and IvI: the cheapest "
                   "chain of held-out states under the model at Δ; no Δ label is read) | gauss_markov (the "
                   "paper's latent chain, decoded; default elsewhere and with --decode, --knn, "
                   "--viterbi-weight or --max-support)")
    p.add_argument("--graph-contrast", type=float, metavar="C",
                   help="support graph: an edge costs E_Δ − C · (its least energy over Δ), C in [0, 1) "
                   "(default 0: the energy)")
    p.add_argument("--graph-excess-power", type=float, metavar="P",
                   help="support graph: above 1, the part of an edge's energy that Δ adds (over its least "
                   "over Δ) is raised to the power P (default 1: off)")
    p.add_argument("--graph-edge-cost", metavar="energy|softmax",
                   help="support graph: an edge costs its energy (default) or −log of its share of its "
                   "source's out-edges under exp(−energy) (softmax: a random walk's step)")
    p.add_argument("--viterbi-weight", type=float, metavar="W",
                   help="viterbi: pull of each choice towards its own latent waypoint (default 0)")
    p.add_argument("--bootstrap", type=int, help="bootstrap resamples for the CIs (default 1000)")
    p.add_argument("--max-support", type=int, metavar="N",
                   help="decode among a seeded random subset of N held-out states (default: all of them)")
    p.add_argument("--plot-queries", type=int, help="queries drawn in the plan plots (default 4)")
    p.add_argument("--routes", metavar="FILE|none",
                   help="route-choice queries (default: configs/routes/<map>.yaml when it exists; none: off)")
    p.add_argument("--device", help="torch device (default cpu)")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's choice)")
    p.add_argument("--no-verify", action="store_true", help="skip re-hashing the dataset files")
    p.add_argument("--out", metavar="DIR", help="required: output directory (refused if it exists)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out directory")
    p.add_argument("--closed-loop", action="store_true",
                   help="also execute the plans in the simulator (momo_rl.evaluation.closed_loop)")
    _closed_loop_arguments(p)
    return p


CONFIG_USAGE = """\
Every flag is also a config key (momo_rl/evaluation/config.py): its name with _ (--max-support:
max_support), except --no-verify (verify=false) and the closed-loop flags, which sit under closed_loop.
(--closed-loop: closed_loop.enabled, --closed-loop-methods: closed_loop.methods, --max-steps:
closed_loop.max_steps). Precedence: defaults < --config files (in order) < key=value < explicit flags; a
flag replaces a list key (--checkpoint x over checkpoint: [a, b]). As with any nargs="+" flag, the words
after --checkpoints NAME=PATH ... are more checkpoints until the next flag: give key=value before it."""


def _closed_loop_arguments(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("closed loop (--closed-loop)")
    g.add_argument("--tracker", action="append", metavar="[NAME=]PATH",
                   help="SAC tracker checkpoint (train_tracker.py run dir or tracker.pt); repeatable. "
                        "The PD controller is always evaluated too, as 'pd'")
    g.add_argument("--layers", metavar="LIST",
                   help="execution layers between planner and tracker, each reported with its controls: "
                        "none (as decoded), grid_detour (Point maps: the occupancy grid), geometry_detour "
                        "(an environment's own detour, e.g. the Drone's round the column); default: all, "
                        "each environment running those its world supports")
    g.add_argument("--closed-loop-methods", metavar="LIST",
                   help="methods whose plans are executed (those present; default momo,ivi,retrieval)")
    numeric = (
        ("--switch-radius", float, "metres: next waypoint inside this distance"),
        ("--waypoint-steps", int, "next waypoint after this many steps on one"),
        ("--goal-radius", float, "metres: success inside this distance of the goal"),
        ("--max-steps", int, "step budget per rollout"),
        ("--lookahead", float, "metres: feed the tracker a carrot at most this far towards its waypoint"),
    )
    for flag, kind, help_text in numeric:  # each flag's dest is the RolloutConfig field it sets; unset
        g.add_argument(flag, type=kind,  # keeps RolloutConfig's default (no torch import here)
                       help=f"{help_text} (default: RolloutConfig's)")


def flag_values(flags: argparse.Namespace) -> dict[str, Any]:
    """The config keys the given flags set (a nested dict for :func:`momo_rl.config.load_config`)."""
    given = dict(vars(flags))
    closed: dict[str, Any] = {name: given.pop(name) for name in ROLLOUT_FIELDS if name in given}
    if given.pop("closed_loop", False):
        closed["enabled"] = True
    if "tracker" in given:
        closed["tracker"] = given.pop("tracker")
    if "layers" in given:
        closed["layers"] = split_list(given.pop("layers"))
    if "closed_loop_methods" in given:
        closed["methods"] = split_list(given.pop("closed_loop_methods"))
    if given.pop("no_verify", False):
        given["verify"] = False
    return {**given, **({"closed_loop": closed} if closed else {})}


def parse_args(argv: Sequence[str]) -> EvaluateConfig:
    """The command line (flags, ``--config FILE``, ``key=value``) as a validated :class:`EvaluateConfig`;
    a bad value is an ``EvaluationError``, an unknown key or a mistyped value a ``ConfigError``."""
    return parse_flags(EvaluateConfig, build_parser(), argv, flag_values)


def closed_loop_config(cfg: EvaluateConfig, alpha: float) -> Any:
    """The typed closed-loop config (``momo_rl.evaluation.closed_loop``) of ``cfg.closed_loop``."""
    from momo_rl.evaluation.closed_loop import ClosedLoopConfig
    from momo_rl.evaluation.rollouts import RolloutConfig

    options: ClosedLoopOptions = cfg.closed_loop
    rollout = RolloutConfig(**options.rollout_values(), alpha=alpha)
    closed = ClosedLoopConfig(
        trackers=list(options.tracker), layers=tuple(options.layers), methods=tuple(options.methods),
        rollout=rollout, bootstrap=cfg.bootstrap, seed=cfg.seed, plot_queries=cfg.plot_queries)
    try:
        closed.validate()
    except ValueError as e:
        raise EvaluationError(f"closed loop: {e}") from None
    return closed


# -- loading and checking --------------------------------------------------------------------------------

def _route_queries(spec: str, grid_map: Any, seed: int) -> Any:
    """The route queries of a map name or route YAML (``configs/routes/``); None when there are none."""
    from momo_rl.evaluation.paths import map_geometry
    from momo_rl.evaluation.routes import load_routes, sample_route_queries

    if spec == "none":
        return None
    try:
        families = load_routes(spec)
    except (ValueError, KeyError, OSError) as e:
        raise EvaluationError(f"--routes {spec}: {e}") from None
    if not families:
        return None
    try:
        return sample_route_queries(families, map_geometry(grid_map).clearance, seed=seed)
    except ValueError as e:
        raise EvaluationError(f"route queries of {spec}: {e}") from None


def check_checkpoint_matches_dataset(ckpt: Any, dataset_meta: dict[str, Any], source: str,
                                     obs_dim: int | None = None) -> dict[str, Any]:
    """``momo_rl.checkpoint.check_dataset_env`` as an ``EvaluationError``: a checkpoint fits any dataset of
    its training environment (same env id, map, observation size), other data of it only warns; older
    checkpoints without that record keep the fallback by recorded names (see there)."""
    from momo_rl.checkpoint import CheckpointError, check_dataset_env

    try:
        return check_dataset_env(ckpt, dataset_meta, source, obs_dim)
    except CheckpointError as e:
        raise EvaluationError(str(e)) from None


def load_method(path: str, dataset: Any, device: str) -> tuple[Any, dict[str, Any]]:
    from momo_rl.checkpoint import CheckpointError, load_checkpoint, load_representation

    try:
        ckpt = load_checkpoint(path, map_location=device)
        rep = load_representation(ckpt.path, device=device)
    except CheckpointError as e:
        raise EvaluationError(str(e)) from None
    obs_dim = dataset.meta.get("obs_dim", dataset.td["observation"].shape[-1])
    info = check_checkpoint_matches_dataset(ckpt, dataset.meta, path, int(obs_dim))
    for message in info["warnings"]:
        print(f"evaluate: warning: {message}; its support and queries are this dataset's held-out split",
              file=sys.stderr)
    if int(rep.obs_dim) != int(obs_dim):
        raise EvaluationError(
            f"checkpoint {path} expects observations of size {rep.obs_dim}, the dataset has {obs_dim}"
        )
    scaler_match = ckpt.scaler is None or ckpt.scaler == dataset.meta.get("scaler")
    info.update({"path": str(ckpt.path), "kind": rep.kind, "step": ckpt.step, "scaler_match": scaler_match})
    if not scaler_match:
        print(
            f"evaluate: warning: {path} was trained with another Δ scaler than the dataset's; Δ means "
            "something else for it",
            file=sys.stderr,
        )
    return rep, info


def load_methods(cfg: EvaluateConfig, dataset: Any, device: str
                 ) -> tuple[dict[str, list[tuple[str, Any]]], list[tuple[str, Any]], dict[str, list[Any]]]:
    """(methods {name: [(path, representation)] per seed}, IvI references [(path, representation)], what
    was loaded {name: [info]}) of the command's checkpoint flags, each checked against the dataset."""
    checkpoints = [(None, p) for p in cfg.checkpoint] + list(parse_named(cfg.checkpoints))
    methods: dict[str, list[tuple[str, Any]]] = {}
    loaded: dict[str, list[dict[str, Any]]] = {}
    for name, path in checkpoints:
        rep, info = load_method(path, dataset, device)
        key = name or str(rep.kind)
        methods.setdefault(key, []).append((path, rep))
        loaded.setdefault(key, []).append(info)
    ivi = []
    for path in cfg.ivi:
        rep, info = load_method(path, dataset, device)
        if rep.kind != "ivi":
            raise EvaluationError(f"--ivi {path} holds a {rep.kind!r} representation, not 'ivi'")
        ivi.append((path, rep))
        if "ivi" not in methods:
            loaded.setdefault("ivi", []).append(info)
    return methods, ivi, loaded


def environment_spec(cfg: EvaluateConfig, dataset: Any) -> Any:
    """The dataset's environment spec (meta.json ``env_spec``) when it is not a Point map, else None (the
    grid-map path: ``--map`` or the map the dataset records)."""
    from momo_rl.envs.base import spec_of_dataset
    from momo_rl.envs.maps import GridMap

    name = dataset.meta.get("env_spec")
    if not isinstance(name, str) or cfg.map:
        return None
    try:
        spec = spec_of_dataset(dataset.meta)
    except ValueError:
        return None  # a Point map known only by its recorded map name: the grid-map path reports it
    return None if isinstance(spec.world, GridMap) else spec


def check_config(cfg: EvaluateConfig) -> None:
    """Every check that needs no heavy import: run before torch and the data are loaded."""
    cfg.validate()
    # refused before any work: `.`, a file, an existing folder without --overwrite, and a folder that
    # holds anything evaluate did not write (its marker lists what it wrote)
    check_overwrite(cfg.out, cfg.overwrite, PROGRAM, legacy=("metrics.json",))


def _check_device(name: str) -> None:
    import torch

    try:
        device = torch.device(name)
    except RuntimeError as e:
        raise EvaluationError(f"--device {name!r}: {e}") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise EvaluationError(f"--device {name}: CUDA is not available on this machine")


def run(cfg: EvaluateConfig) -> dict[str, Any]:
    """The whole command; raises ``EvaluationError`` (or the loaders' errors) on bad input."""
    from momo_rl.data.dataset import DatasetError, load_dataset
    from momo_rl.evaluation.open_loop import OpenLoopSetup, evaluate_open_loop, table
    from momo_rl.evaluation.queries import sample_queries

    check_config(cfg)
    _check_device(cfg.device)
    deltas = parse_deltas(cfg.delta)
    configure_torch(cfg.threads or 0, flush_denormal=True)  # subnormals take the CPU's slow path
    device = cfg.device
    try:
        dataset = load_dataset(cfg.dataset, split="held", verify=cfg.verify)
    except (DatasetError, FileNotFoundError) as e:
        raise EvaluationError(f"--dataset {cfg.dataset}: {e}") from None
    spec = environment_spec(cfg, dataset)
    cfg = dataclasses.replace(cfg, planner=resolve_planner(cfg, point_map=spec is None))
    if spec is not None:  # not a Point map: planned and scored through the spec (momo_rl.evaluation.spec)
        from momo_rl.evaluation.spec import run_spec

        return run_spec(cfg, dataset, spec, deltas)
    grid_map = _grid_map(cfg, dataset)
    methods, ivi, loaded = load_methods(cfg, dataset, device)
    queries = sample_queries(
        dataset, cfg.queries, seed=cfg.seed, min_length=cfg.waypoints + 1, grid_map=grid_map, device=device
    )
    setup = OpenLoopSetup(
        dataset, grid_map, queries, deltas, n_waypoints=cfg.waypoints, knn=cfg.knn, n_boot=cfg.bootstrap,
        seed=cfg.seed, max_support=cfg.max_support, device=device, decode=cfg.decode,
        viterbi_weight=cfg.viterbi_weight, planner=cfg.planner, graph=cfg.graph_options(),
        routes=_route_queries(cfg.routes or grid_map.name, grid_map, cfg.seed),
        alpha=float(dataset.meta.get("alpha", 0.9)),
    )
    report, results = evaluate_open_loop(methods, setup, ivi=ivi)
    for name, infos in loaded.items():
        if name in report:
            report[name]["loaded"] = infos

    metrics: dict[str, Any] = {
        "protocol": _protocol(cfg, dataset, grid_map, deltas, queries, setup, ivi),
        "methods": report,
        "table": table(report),
        "closed_loop": None,
    }
    with atomic_directory(cfg.out, overwrite=cfg.overwrite, program=PROGRAM,
                          legacy=("metrics.json",)) as tmp:
        write_outputs(tmp, metrics, results, queries, grid_map, deltas, cfg.plot_queries, setup.routes)
        if cfg.closed_loop.enabled:
            metrics["closed_loop"] = _run_closed_loop(cfg, setup, results, tmp)
            atomic_write_json(tmp / "metrics.json", _jsonable(metrics))
    return metrics


def _grid_map(cfg: EvaluateConfig, dataset: Any) -> Any:
    """The Point map: ``--map`` or the dataset's, which must agree when both are given."""
    from momo_rl.checkpoint import map_name as _normalise_map
    from momo_rl.envs.maps import load_map

    map_name = cfg.map or dataset.meta.get("map")
    if not map_name:
        raise EvaluationError(f"dataset {cfg.dataset} records no 'map' in meta.json; pass --map NAME")
    try:
        grid_map = load_map(map_name)
    except (FileNotFoundError, ValueError) as e:
        raise EvaluationError(f"map {map_name!r}: {e}") from None
    if (
        cfg.map
        and dataset.meta.get("map")
        and _normalise_map(cfg.map) != _normalise_map(dataset.meta["map"])
    ):
        raise EvaluationError(f"--map {cfg.map!r} is not the dataset's map {dataset.meta['map']!r}")
    return grid_map


def _protocol(cfg: EvaluateConfig, dataset: Any, grid_map: Any, deltas: list[float], queries: Any,
              setup: Any, ivi: list[Any]) -> dict[str, Any]:
    """metrics.json's ``protocol``: what was evaluated, how, and on which machine."""
    import torch

    device = cfg.device
    return {
        "dataset": str(cfg.dataset),
        "dataset_hash": {
            "held": dataset.content_hash,
            "train": dataset.meta.get("content_hash", {}).get("train"),
        },
        "map": grid_map.name,
        "deltas": deltas,
        "delta_spec": cfg.delta,
        "n_waypoints": cfg.waypoints,
        "knn": cfg.knn,
        "decode": cfg.decode,
        "viterbi_weight": cfg.viterbi_weight,
        "planner": cfg.planner,
        "graph_contrast": cfg.graph_contrast,
        "graph_excess_power": cfg.graph_excess_power,
        "graph_edge_cost": cfg.graph_edge_cost,
        "queries": len(queries),
        "queries_requested": cfg.queries,
        "query_candidates": queries.candidates,
        "query_trajectories": [int(i) for i in queries.trajectory],
        "query_source": "held-out trajectories: start τ[0], goal τ[-1]; SSE at each one's own Δ",
        "seed": cfg.seed,
        "plan_cost": "sum over the n decoded waypoints of the map's per-step cost δ(xy) (risk_cost)",
        "r_norm": f"Σ|second differences| / |ΔC| of the mean cost curve on {len(deltas)} Δ values",
        "sse": "IvI protocol: Σ over state dims of (waypoint k − τ[⌊k·len/(n+1)⌋])², mean over k",
        "path_risk": "polyline start → waypoints → goal resampled every ≤ 0.05 m, δ of the map at each "
                     "point (max δ inside an obstacle); path_cvar = CVaR_α of those points, path_cost "
                     "= line integral of δ; headline ρ on path_cvar (momo_rl.evaluation.paths)",
        "routes": None if setup.routes is None else {
            "families": [f.name for f in setup.routes.families], "queries": len(setup.routes),
            "labels": "risky: crosses a risky gate; safe: a safe gate and no risky one; other: neither",
        },
        "support": {
            "states": int(len(setup.support)),
            "held_out_states": len(dataset),
            "held_out_trajectories": dataset.num_trajectories,
            "excluded": "every row of the query trajectories (queries never sit in the decoding support)",
            "subset": f"seeded random subset (seed {cfg.seed})" if cfg.max_support else "all",
        },
        "sse_reference": [p for p, _ in ivi] or None,
        "bootstrap": {"resamples": cfg.bootstrap, "over": "queries (per seed), seeds (summary)"},
        "machine": describe_machine(str(device)),
        "torch": torch.__version__,
        "device": str(device),
        "config": to_dict(cfg),  # the resolved EvaluateConfig (flags, --config files and key=value)
    }


def _run_closed_loop(cfg: EvaluateConfig, setup: Any, results: dict[str, list[Any]], out: Path
                     ) -> dict[str, Any]:
    from momo_rl.checkpoint import CheckpointError
    from momo_rl.evaluation.closed_loop import ClosedLoopInputs, evaluate

    closed = closed_loop_config(cfg, setup.alpha)
    try:
        return evaluate(ClosedLoopInputs(setup, results, out, cfg.device), closed)
    except CheckpointError as e:
        raise EvaluationError(f"--tracker: {e}") from None


def print_closed_loop(report: dict[str, Any]) -> None:
    """One line per (method, tracker, layer): realised-CVaR trend, success, steps trend and the controls."""
    def fmt(v: Any) -> str:
        return "nan" if v is None else f"{v:.3g}"

    for method, per in report["table"].items():
        for tracker, per_layer in per.items():
            for layer, row in per_layer.items():
                print(f"closed loop {method} / {tracker} / layer {layer}: "
                      f"spearman(Δ, CVaR)={fmt(row['spearman_delta_cvar'])} "
                      f"min_success={fmt(row['min_success'])} "
                      f"spearman(Δ, steps)={fmt(row['spearman_delta_steps'])} "
                      f"(route queries {fmt(row.get('route_spearman_delta_steps'))}) | controls: fixed plan "
                      f"ρ={fmt(row['control_fixed_plan_rho'])} "
                      f"(route steps {fmt(row.get('route_control_fixed_plan_steps_rho'))}), "
                      f"IvI ΔC={fmt(row['control_ivi_delta_c'])}")
    diag = report.get("diagnostics", {}).get("delta_matched_repair_as_layer")
    if diag:
        print(f"diagnostic: Δ-matched repair as a layer, fixed-plan ρ={fmt(diag['control_fixed_plan_rho'])} "
              "(it reads Δ labels: not a valid layer)")


def _plot_behaviour(out: Path, metrics: dict[str, Any], results: dict[str, list[Any]], grid_map: Any,
                    deltas: list[float], routes: Any) -> None:
    """Path-CVaR vs Δ (seed-averaged curves) and, on maps with route queries, the routes by Δ."""
    from momo_rl.evaluation import plots

    if len(deltas) >= 2:
        curves = {}
        for name, m in metrics["methods"].items():
            rows = list(m["seed_averaged"]["path_cvar"]["cost_by_delta"].values())
            curves[name] = {"deltas": [r["delta"] for r in rows], "mean": [r["mean"] for r in rows],
                            "lo": [r["mean_ci"][0] for r in rows], "hi": [r["mean_ci"][1] for r in rows]}
        plots.plot_cost_curves(out / "path_cvar_vs_delta.png", curves, ylabel="path CVaR_0.9 of δ",
                               title=f"{grid_map.name}: plan risk along the path vs Δ",
                               band="95 % bootstrap CI over queries of the seed-averaged curve")
    if routes is None:
        return
    for name, seeds in results.items():
        r = seeds[0]
        if r.route_plans is not None:
            plots.plot_routes(out / f"routes_{name}.png", grid_map, routes, r.route_plans[..., :2],
                              r.route_labels, deltas,
                              title=f"{plots.method_label(name)} routes on {grid_map.name}")


def write_outputs(
    out: Path,
    metrics: dict[str, Any],
    results: dict[str, list[Any]],
    queries: Any,
    grid_map: Any,
    deltas: list[float],
    plot_queries: int,
    routes: Any = None,
) -> None:
    atomic_write_json(out / "metrics.json", _jsonable(metrics))
    _save_plans(out, results, queries, deltas)
    _plot_behaviour(out, metrics, results, grid_map, deltas, routes)
    _plot_open_loop(out, metrics, results, queries, grid_map, deltas, plot_queries)


def _save_plans(out: Path, results: dict[str, list[Any]], queries: Any, deltas: list[float]) -> None:
    """plans.npz: the queries and, per method and seed, plans, costs, SSE, path metrics, route plans."""
    arrays = {
        "deltas": np.asarray(deltas),
        "query_start": queries.start.cpu().numpy(),
        "query_goal": queries.goal.cpu().numpy(),
        "query_delta": queries.delta.cpu().numpy(),
    }
    for name, seeds in results.items():
        for i, r in enumerate(seeds):
            arrays[f"{name}/seed{i}/plans"] = r.plans
            arrays[f"{name}/seed{i}/costs"] = r.costs
            arrays[f"{name}/seed{i}/sse"] = r.sse
            for key, value in r.path.items():
                arrays[f"{name}/seed{i}/{key}"] = value
            if r.route_plans is not None:
                arrays[f"{name}/seed{i}/route_plans"] = r.route_plans
                arrays[f"{name}/seed{i}/route_labels"] = r.route_labels
            if r.route_path is not None:
                arrays[f"{name}/seed{i}/route_path_cvar"] = r.route_path["path_cvar"]
    np.savez_compressed(out / "plans.npz", **arrays)


def _plot_open_loop(out: Path, metrics: dict[str, Any], results: dict[str, list[Any]], queries: Any,
                    grid_map: Any, deltas: list[float], plot_queries: int) -> None:
    """plans_<method>.png (the first queries' plans), cost_vs_delta.png, sse_ratio.png."""
    from momo_rl.evaluation import plots

    k = min(plot_queries, len(queries))
    starts, goals = queries.start.cpu().numpy(), queries.goal.cpu().numpy()
    labels = [
        f"trajectory {int(t)} (own Δ = {float(d):.2f})"
        for t, d in zip(queries.trajectory[:k], queries.delta[:k].tolist())
    ]
    if k > 0:
        for name, seeds in results.items():
            plots.plot_plans(
                out / f"plans_{name}.png",
                grid_map,
                seeds[0].plans[:k],
                starts[:k],
                goals[:k],
                deltas,
                title=f"{plots.method_label(name)} plans on {grid_map.name}",
                query_labels=labels,
            )
    if len(deltas) >= 2:
        plots.plot_cost_curves(
            out / "cost_vs_delta.png",
            _plan_cost_curves(metrics, deltas),
            title=f"{grid_map.name}: plan cost vs Δ ({len(queries)} queries)",
            band="95 % bootstrap CI of the mean (several seeds: range of the seed means)",
        )
    ratios = {
        name: (
            m["summary"].get("sse_ratio"),
            m["seeds"][0].get("sse_ratio_ci") if len(m["seeds"]) == 1 else m["summary"].get("sse_ratio_ci"),
        )
        for name, m in metrics["methods"].items()
        if m["summary"].get("sse_ratio") is not None
    }
    if ratios:
        plots.plot_sse_ratio(
            out / "sse_ratio.png", ratios, title=f"{grid_map.name}: waypoint SSE relative to IvI"
        )


def _plan_cost_curves(metrics: dict[str, Any], deltas: list[float]) -> dict[str, dict[str, Any]]:
    """Per method, the plan cost's mean curve over Δ and its band: the bootstrap CI for one seed, the
    range of the seed means for several."""
    curves = {}
    for name, m in metrics["methods"].items():
        by_delta = m["seeds"][0]["cost_by_delta"].values() if len(m["seeds"]) == 1 else None
        if by_delta is not None:
            rows = list(by_delta)
            curves[name] = {
                "deltas": [r["delta"] for r in rows],
                "mean": [r["mean"] for r in rows],
                "lo": [r["mean_ci"][0] for r in rows],
                "hi": [r["mean_ci"][1] for r in rows],
            }
        else:  # several seeds: mean over seeds, band = spread of the seed means
            seed_means = np.array([[r["mean"] for r in s["cost_by_delta"].values()] for s in m["seeds"]])
            curves[name] = {
                "deltas": deltas,
                "mean": seed_means.mean(0),
                "lo": seed_means.min(0),
                "hi": seed_means.max(0),
            }
    return curves


def _jsonable(obj: Any) -> Any:
    """NaN/inf → None, numpy scalars/arrays → Python, so metrics.json is strict JSON."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        cfg = parse_args(argv)  # bad flags and keys answered at once, before the heavy imports
        check_config(cfg)
        with hold_lock(cfg.out):  # a second evaluate into the same --out is refused at once
            metrics = run(cfg)
    except (ConfigError, ExistsError, LockError) as e:  # EvaluationError is a ConfigError
        print(f"evaluate: error: {e}", file=sys.stderr)
        return 2
    for name, row in metrics["table"].items():
        shown = ", ".join(f"{k}={'nan' if v is None else f'{v:.3g}'}" for k, v in row.items())
        print(f"{name}: {shown}")
    if metrics.get("closed_loop"):
        print_closed_loop(metrics["closed_loop"])
    print(f"wrote {Path(cfg.out) / 'metrics.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
