"""The behaviour table: path risk, route choice and the closed loop with its controls, per map and method.

    python scripts/behaviour_report.py --maps four_obstacles,contour,apartment,two_routes,bypass
    python scripts/behaviour_report.py --collect-only          # rebuild the JSON from finished evaluations

For each map it runs ``evaluate --closed-loop`` on every trained checkpoint it finds (the shipped
``checkpoints/point/<map>/momo.pt`` as MoMo's seed 0, ``<runs>/<map>/<method>-s<seed>`` for the rest, a
run counted only once its ``DONE`` marker exists), with the PD tracker and the shipped SAC tracker where
there is one, both execution layers (``none``: as decoded; ``grid_detour``) and their controls, into
``<runs>/<map>/behaviour_eval``. Then it writes ``<out>/behaviour.json``::

    {map: {method: {"path_cvar_rho", "path_delta_c", "waypoint_rho", "leg_collision_frac",
                    "route_change_frac", "safe_route_frac": {"0": .., "1": ..}, "seeds": [..],
                    "closed_loop": {tracker: {layer: {"spearman_delta_cvar", "min_success",
                    "spearman_delta_steps", "control_fixed_plan_rho", "control_ivi_delta_c"}}}}}}

(``path_cvar_rho`` / ``path_delta_c``: of the seed-averaged path-CVaR curve; ``seeds``: each seed's own),
``<out>/behaviour.md`` and, per map, the figures under ``<out>/<map>/behaviour/``. Each row records its
``planner`` (evaluate's default: the support graph for MoMo and IvI on Point maps; ``--planner`` passes
one on). A map with no evaluation under ``<runs>`` now keeps its committed rows and provenance (listed in
the provenance's ``kept_from_earlier_runs``), so a rebuild on a machine without a map's runs drops nothing.
The rows and the markdown come from ``momo_rl.evaluation.behaviour`` (which the Drone's
``scripts/reproduce.py`` uses too).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from momo_rl.config import flag_parser, list_flags, parse_command_line
from momo_rl.evaluation.behaviour import behaviour_from_metrics, behaviour_markdown
from momo_rl.evaluation.config import map_evaluate_config
from momo_rl.evaluation.report import ReportError, read_json

REPO = Path(__file__).resolve().parents[1]
METHODS = ("momo", "ivi_sa", "pca_sa", "vip_sa")
MAPS = ("four_obstacles", "contour", "apartment", "two_routes", "bypass")
FIGURES = (
    "path_cvar_vs_delta.png",
    "cost_vs_delta.png",
    "closed_loop_curves.png",
    "routes_momo.png",
    "routes_ivi_sa.png",
    "routes_retrieval.png",
    "routes_ivi.png",
)


@dataclass
class BehaviourConfig:
    """The script's options (``--config FILE``, ``key=value`` or the flags, which win over both)."""

    maps: list[str] = field(default_factory=lambda: list(MAPS))  # --maps a,b,c: the maps to evaluate
    runs: str = str(REPO / "runs")  # <runs>/<map>/<method>-s<seed>, <runs>/<map>/behaviour_eval
    out: str = str(REPO / "results" / "point")  # behaviour.json, behaviour.md, summary.json, figures
    delta: str = "0..1"  # evaluate's Δ grid
    queries: int = 100
    bootstrap: int = 1000
    planner: str | None = None  # evaluate's --planner (None: its default, the support graph on Point maps)
    # evaluate's --graph-contrast, --graph-excess-power, --graph-edge-cost (GraphConfig's fields); None: the
    # map's configs/evaluate/<map>.yaml when it has one, else evaluate's defaults (0, 1, energy)
    graph_contrast: float | None = None
    graph_excess_power: float | None = None
    graph_edge_cost: str | None = None
    collect_only: bool = False  # only rebuild the JSON from finished runs

    def validate(self) -> None:
        for name in ("queries", "bootstrap"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name} must be >= 1, got {getattr(self, name)}")


def checkpoints(map_name: str, runs: Path) -> dict[str, list[Path]]:
    """{method: [checkpoint or run dir per seed]} of the finished runs of a map (and its shipped MoMo)."""
    found: dict[str, list[Path]] = {m: [] for m in (*METHODS, "ivi")}
    shipped = REPO / "checkpoints" / "point" / map_name / "momo.pt"
    if shipped.exists():
        found["momo"].append(shipped)
    for method in found:
        for seed in range(10):
            run = runs / map_name / f"{method}-s{seed}"
            if (run / "DONE").exists() and not (method == "momo" and seed == 0 and shipped.exists()):
                found[method].append(run)
    return {m: paths for m, paths in found.items() if paths}


def evaluate_argv(
    map_name: str, found: dict[str, list[Path]], out: Path, cfg: BehaviourConfig
) -> list[str]:
    argv = [
        sys.executable,
        "-m",
        "momo_rl.evaluation.cli",
        "--dataset",
        str(REPO / "data" / map_name),
        "--delta",
        cfg.delta,
        "--queries",
        str(cfg.queries),
        "--seed",
        "0",
        "--bootstrap",
        str(cfg.bootstrap),
        "--threads",
        "1",
        "--closed-loop",
        "--out",
        str(out),
        "--overwrite",
    ]
    map_config = map_evaluate_config(map_name)
    if map_config is not None:  # before the flags below, which win over it
        argv += ["--config", str(map_config)]
    if cfg.planner:
        argv += ["--planner", cfg.planner]
    graph = {"--graph-contrast": cfg.graph_contrast, "--graph-excess-power": cfg.graph_excess_power,
             "--graph-edge-cost": cfg.graph_edge_cost}
    for flag, value in graph.items():
        if value is not None:
            argv += [flag, str(value)]
    named = [f"{m}={p}" for m, paths in found.items() if m != "ivi" for p in paths]
    if named:
        argv += ["--checkpoints", *named]
    for p in found.get("ivi", []):
        argv += ["--ivi", str(p)]
    tracker = REPO / "checkpoints" / "point" / map_name / "tracker.pt"
    if tracker.exists():
        argv += ["--tracker", f"sac={tracker}"]
    return argv


def run_map(map_name: str, cfg: BehaviourConfig) -> None:
    found = checkpoints(map_name, Path(cfg.runs))
    if "momo" not in found:
        print(f"[behaviour] {map_name}: no MoMo checkpoint yet, skipped", flush=True)
        return
    out = Path(cfg.runs) / map_name / "behaviour_eval"
    argv = evaluate_argv(map_name, found, out, cfg)
    print("[behaviour] " + " ".join(argv[1:]), flush=True)
    tic = time.perf_counter()
    subprocess.run(argv, check=True, cwd=REPO)
    stamp = {"argv": argv[1:], "wall_s": round(time.perf_counter() - tic, 1)}
    (Path(cfg.runs) / map_name / "behaviour_eval.json").write_text(json.dumps(stamp, indent=2))


def collect(maps: Sequence[str], cfg: BehaviourConfig) -> dict[str, Any]:
    table: dict[str, Any] = {}
    provenance: dict[str, Any] = {}
    for map_name in maps:
        metrics_path = Path(cfg.runs) / map_name / "behaviour_eval" / "metrics.json"
        if not metrics_path.exists():
            continue
        metrics = json.loads(metrics_path.read_text())
        closed = metrics.get("closed_loop")
        table[map_name] = behaviour_from_metrics(metrics, str(metrics_path))
        stamp = Path(cfg.runs) / map_name / "behaviour_eval.json"
        provenance[map_name] = {
            "run": json.loads(stamp.read_text()) if stamp.exists() else None,
            "closed_loop_diagnostics": (closed or {}).get("diagnostics"),
            "protocol": {
                k: metrics["protocol"].get(k)
                for k in (
                    "dataset_hash",
                    "queries",
                    "deltas",
                    "support",
                    "routes",
                    "path_risk",
                    "machine",
                    "torch",
                )
            },
        }
        figures = Path(cfg.out) / map_name / "behaviour"
        figures.mkdir(parents=True, exist_ok=True)
        for name in FIGURES:
            src = metrics_path.parent / name
            if src.exists():
                shutil.copy2(src, figures / name)
        shutil.copy2(metrics_path, figures / "metrics.json")
    return {"table": table, "provenance": provenance}


def committed(out: Path, name: str, fresh: Sequence[str]) -> dict[str, Any]:
    """The entries of ``out/name`` (a ``{map: ...}`` JSON, or its provenance's ``by_map``) of the maps with
    no evaluation under ``runs`` now, kept as they were so that a rebuild never drops a map's rows."""
    try:
        data = read_json(out / name)
    except ReportError as e:
        raise SystemExit(str(e)) from None  # nothing is written: the corrupt table stays as it is
    data = data.get("by_map", {}) if name == "behaviour_provenance.json" else data
    return {m: v for m, v in data.items() if m not in fresh}


def write_paper_table(maps: Sequence[str], cfg: BehaviourConfig) -> None:
    """The paper's waypoint-sum table (``summary.json`` / ``summary.md``) from the same evaluations."""
    from momo_rl.evaluation.report import markdown_report, summary_from_metrics

    summary = committed(Path(cfg.out), "summary.json", maps)
    for map_name in maps:
        path = Path(cfg.runs) / map_name / "behaviour_eval" / "metrics.json"
        summary[map_name] = summary_from_metrics(json.loads(path.read_text()), str(path))
    summary = dict(sorted(summary.items()))
    (Path(cfg.out) / "summary.json").write_text(json.dumps(summary, indent=2, sort_keys=True))
    title = ("Point open-loop planning metrics, the paper's protocol (queries outside the decoding support; "
             "MoMo and IvI by the planner behaviour.json records per row)")
    (Path(cfg.out) / "summary.md").write_text(markdown_report(summary, title=title))


def build_parser() -> argparse.ArgumentParser:
    """The flags: a thin layer over :class:`BehaviourConfig` (only the flags given are set)."""
    p = flag_parser(BehaviourConfig, __doc__)
    p.add_argument("--maps", help=f"comma-separated (default {','.join(MAPS)})")
    p.add_argument("--runs", help="default runs")
    p.add_argument("--out", help="default results/point")
    p.add_argument("--delta", help="default 0..1")
    p.add_argument("--queries", type=int, help="default 100")
    p.add_argument("--bootstrap", type=int, help="default 1000")
    p.add_argument("--planner", help="evaluate's --planner (default: evaluate's own, per map)")
    p.add_argument("--graph-contrast", type=float,
                   help="evaluate's --graph-contrast (default: configs/evaluate/<map>.yaml, else 0)")
    p.add_argument("--graph-excess-power", type=float,
                   help="evaluate's --graph-excess-power (default: configs/evaluate/<map>.yaml, else 1)")
    p.add_argument("--graph-edge-cost",
                   help="evaluate's --graph-edge-cost (default: configs/evaluate/<map>.yaml, else energy)")
    p.add_argument("--collect-only", action="store_true", help="only rebuild the JSON from finished runs")
    return p


flag_values = list_flags("maps")  # the flags as config keys, --maps a,b as a list


def parse_args(argv: Sequence[str] | None = None) -> BehaviourConfig:
    """The command line (flags, ``--config FILE``, ``key=value``) as a validated :class:`BehaviourConfig`."""
    return parse_command_line(BehaviourConfig, build_parser(), argv, flag_values, "behaviour_report")


def main(argv: Sequence[str] | None = None) -> int:
    cfg = parse_args(argv)
    runs, out = Path(cfg.runs), Path(cfg.out)
    if not cfg.collect_only:
        for map_name in cfg.maps:
            run_map(map_name, cfg)
    all_maps = [
        d.name for d in sorted(runs.iterdir()) if (d / "behaviour_eval" / "metrics.json").exists()
    ]
    kept = committed(out, "behaviour.json", all_maps)  # read before anything is rewritten
    kept_provenance = committed(out, "behaviour_provenance.json", all_maps)
    report = collect(all_maps, cfg)
    table = dict(sorted({**kept, **report["table"]}.items()))
    provenance = dict(sorted({**kept_provenance, **report["provenance"]}.items()))
    out.mkdir(parents=True, exist_ok=True)
    command = "python scripts/behaviour_report.py " + " ".join(sys.argv[1:] if argv is None else argv)
    write_paper_table(all_maps, cfg)
    (out / "behaviour.json").write_text(json.dumps(table, indent=1))
    (out / "behaviour_provenance.json").write_text(json.dumps(
        {"command": command, "kept_from_earlier_runs": sorted(kept), "by_map": provenance}, indent=1))
    if kept:
        print(f"[behaviour] kept the committed rows of {', '.join(sorted(kept))} (no evaluation under "
              f"{runs} now)", flush=True)
    (out / "behaviour.md").write_text(behaviour_markdown(table))
    print((out / "behaviour.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
