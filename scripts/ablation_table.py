"""One ablation table from finished evaluations: each variant's MoMo row in the behaviour schema.

    python scripts/ablation_table.py --name decoding --map four_obstacles \
        --variants exact=runs/ablations/four_obstacles/decode-exact \
                   viterbi_k16_w1=runs/ablations/four_obstacles/decode-viterbi_k16_w1 \
        --out results/point/ablations.json

Each ``NAME=DIR`` is an ``evaluate`` output directory (its ``metrics.json``); the row is MoMo's entry of
``momo_rl.evaluation.behaviour`` (path-CVaR ρ of the seed-averaged curve with its CI, each seed's ρ, route
change, safe- and risky-route shares at Δ = 0 / 1, legs through obstacles, SSE / IvI, waypoint ρ and ΔC)
plus the evaluation's own command line and decoding options, so every number names what produced it. The
table is merged into ``--out`` under ``<name>/<map>`` as ``{"command", "variants": {NAME: row}}`` (other
tables and maps are kept) and printed as markdown.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

from momo_rl.cli_errors import run_cli  # noqa: E402
from momo_rl.config import flag_parser, list_flags, parse_command_line  # noqa: E402
from momo_rl.evaluation.behaviour import behaviour_from_metrics  # noqa: E402
from momo_rl.io import merge_json, read_json_to_merge  # noqa: E402

ROW_KEYS = ("path_cvar_rho", "path_cvar_rho_ci", "path_cvar_rho_seed_mean", "path_delta_c", "waypoint_rho",
            "waypoint_delta_c", "sse_ratio", "leg_collision_frac", "route_change_frac", "safe_route_frac",
            "risky_route_frac", "route_path_delta_c", "route_path_cvar_by_delta")


@dataclass
class AblationTableConfig:
    name: str = ""  # the table: decoding, fidelity, ...
    map: str = ""
    variants: list[str] = field(default_factory=list)  # NAME=DIR of evaluate outputs
    method: str = "momo"
    out: str = "results/point/ablations.json"

    def validate(self) -> None:
        if not (self.name and self.map and self.variants):
            raise ValueError("--name, --map and --variants NAME=DIR ... are required")
        for v in self.variants:
            if "=" not in v:
                raise ValueError(f"--variants takes NAME=DIR, got {v!r}")
            if not (Path(v.split("=", 1)[1]) / "metrics.json").is_file():
                raise ValueError(f"{v.split('=', 1)[1]}/metrics.json does not exist (run evaluate first)")


def variant_row(eval_dir: Path, method: str) -> dict[str, Any]:
    metrics = json.loads((eval_dir / "metrics.json").read_text())
    rows = behaviour_from_metrics(metrics, str(eval_dir / "metrics.json"))
    if method not in rows:
        raise ValueError(f"{eval_dir}/metrics.json has no {method!r} (methods: {', '.join(rows)})")
    row = rows[method]
    protocol = metrics.get("protocol", {})
    return {
        **{k: row.get(k) for k in ROW_KEYS},
        "seeds_path_cvar_rho": [s["path_cvar_rho"] for s in row["seeds"]],
        "checkpoints": [s["checkpoint"] for s in row["seeds"]],
        "decode": protocol.get("decode", "exact"), "knn": protocol.get("knn"),
        "viterbi_weight": protocol.get("viterbi_weight", 0.0),
        "planner": protocol.get("planner", "gauss_markov"), "queries": protocol.get("queries"),
        "graph_contrast": protocol.get("graph_contrast"),  # None: an evaluation that did not record it
        "graph_excess_power": protocol.get("graph_excess_power", 1.0),  # 1, "energy": before they existed
        "graph_edge_cost": protocol.get("graph_edge_cost", "energy"),
        "routes": (protocol.get("config") or {}).get("routes"), "eval_dir": str(eval_dir),
        "closed_loop": row.get("closed_loop") or {},
    }


def _f(v: Any) -> str:
    return "—" if v is None else f"{v:.2f}"


def _pct(v: Any) -> str:
    return "—" if v is None else f"{100 * v:.0f} %"


def markdown(table: dict[str, dict[str, Any]]) -> str:
    lines = ["| variant | path-CVaR ρ [CI] | per seed | route change | safe route Δ = 0 / 1 | risky route "
             "Δ = 0 / 1 | legs through obstacles | SSE / IvI | waypoint ρ |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, r in table.items():
        lo, hi = r["path_cvar_rho_ci"] or (None, None)
        safe, risky = r["safe_route_frac"] or {}, r["risky_route_frac"] or {}
        seeds = " / ".join(_f(x) for x in r["seeds_path_cvar_rho"])
        lines.append(f"| {name} | {_f(r['path_cvar_rho'])} [{_f(lo)}, {_f(hi)}] | {seeds} | "
                     f"{_pct(r['route_change_frac'])} | {_pct(safe.get('0'))} / {_pct(safe.get('1'))} | "
                     f"{_pct(risky.get('0'))} / {_pct(risky.get('1'))} | "
                     f"{100 * r['leg_collision_frac']:.1f} % | {_f(r['sse_ratio'])} | "
                     f"{_f(r['waypoint_rho'])} |")
    return "\n".join(lines + closed_loop_markdown(table))


CLOSED_HEADER = ("| variant | tracker / layer | ρ(Δ, CVaR) | min success | ρ(Δ, steps) | "
                 "executed safe Δ = 0 / risky Δ = 1 | executed route change | fixed-plan ρ |")


def closed_loop_markdown(table: dict[str, dict[str, Any]]) -> list[str]:
    """The closed-loop rows (tracker × layer) of the variants evaluated with ``--closed-loop``; [] if none."""
    closed = [(name, tracker, layer, c) for name, r in table.items()
              for tracker, layers in r.get("closed_loop", {}).items() for layer, c in layers.items()]
    lines = ["", CLOSED_HEADER, "|---|---|---:|---:|---:|---:|---:|---:|"] if closed else []
    for name, tracker, layer, c in closed:
        safe, risky = c.get("executed_safe_route_frac") or {}, c.get("executed_risky_route_frac") or {}
        lines.append(f"| {name} | {tracker} / {layer} | {_f(c.get('spearman_delta_cvar'))} | "
                     f"{_f(c.get('min_success'))} | {_f(c.get('spearman_delta_steps'))} | "
                     f"{_pct(safe.get('0'))} / {_pct(risky.get('1'))} | "
                     f"{_pct(c.get('executed_route_change_frac'))} | {_f(c.get('control_fixed_plan_rho'))} |")
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    parser = flag_parser(AblationTableConfig, __doc__, prog="ablation_table.py")
    parser.add_argument("--name")
    parser.add_argument("--map")
    parser.add_argument("--variants", nargs="+")
    parser.add_argument("--method")
    parser.add_argument("--out")
    cfg = parse_command_line(AblationTableConfig, parser, argv, list_flags(), "ablation_table")
    out = Path(cfg.out)
    read_json_to_merge(out)  # refuse a corrupt --out before the work, not after it
    table = {v.split("=", 1)[0]: variant_row(Path(v.split("=", 1)[1]), cfg.method) for v in cfg.variants}
    command = "python scripts/ablation_table.py " + " ".join(sys.argv[1:] if argv is None else argv)
    merge_json(out, (cfg.name, cfg.map), {"command": command, "variants": table})
    print(f"{cfg.name} / {cfg.map}\n{markdown(table)}\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main, user_errors=(ValueError,)))  # every ValueError: bad input
