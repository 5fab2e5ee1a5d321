"""One map's passage table: what the critic says of each passage, and where the plans' waypoints fall.

    python scripts/passage_table.py --map apartment \
        --variants default_s0=runs/passages/apartment/default-s0:runs/ablations/apartment/default-s0-eval \
                   ivi=runs/passages/apartment/ivi-s0 \
        --out results/point/passages.json

Each ``NAME=ANALYSIS_DIR[:EVAL_DIR[@SEED]]``: ``ANALYSIS_DIR/analysis.json`` written by ``scripts/analyze.py
--routes <map>`` (its ``passages``: the critic's log-ratio contrast of every risky and safe gate crossing,
``momo_rl.passages``), and optionally an ``evaluate`` output whose ``plans.npz`` holds MoMo's route plans:
the share of their waypoints within ``--radius`` m of a risky (and of a safe) gate at each Δ, over every
seed in it, or over its seed ``SEED`` only (the index of ``--checkpoints`` there). The table is merged
into ``--out`` under ``<map>`` as ``{"command", "variants": {NAME: row}}`` and printed as markdown.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))

from momo_rl.cli_errors import run_cli  # noqa: E402
from momo_rl.config import flag_parser, list_flags, parse_command_line  # noqa: E402
from momo_rl.evaluation.routes import load_routes  # noqa: E402
from momo_rl.io import merge_json, read_json_to_merge  # noqa: E402
from momo_rl.passages import KINDS, waypoints_near_gates  # noqa: E402


@dataclass
class PassageTableConfig:
    map: str = ""
    variants: list[str] = field(default_factory=list)  # NAME=ANALYSIS_DIR[:EVAL_DIR[@SEED]]
    routes: str = ""  # route file of the gates (default: the map's own, configs/routes/<map>.yaml)
    method: str = "momo"  # whose route plans the evaluation's plans.npz holds
    radius: float = 0.5  # metres from a gate that count as "in the passage"
    out: str = "results/point/passages.json"

    def validate(self) -> None:
        if not (self.map and self.variants):
            raise ValueError("--map and --variants NAME=ANALYSIS_DIR[:EVAL_DIR[@SEED]] ... are required")
        if not self.radius > 0:
            raise ValueError(f"--radius must be > 0, got {self.radius}")
        for v in self.variants:
            if "=" not in v:
                raise ValueError(f"--variants takes NAME=ANALYSIS_DIR[:EVAL_DIR[@SEED]], got {v!r}")
            analysis, evaluation, _ = split_variant(v)
            if not (Path(analysis) / "analysis.json").is_file():
                raise ValueError(f"{analysis}/analysis.json does not exist (run scripts/analyze.py --routes)")
            if evaluation and not (Path(evaluation) / "plans.npz").is_file():
                raise ValueError(f"{evaluation}/plans.npz does not exist (run evaluate first)")


def split_variant(variant: str) -> tuple[str, str, int | None]:
    """NAME=ANALYSIS_DIR[:EVAL_DIR[@SEED]] -> (ANALYSIS_DIR, EVAL_DIR or "", SEED or None)."""
    analysis, _, evaluation = variant.split("=", 1)[1].partition(":")
    evaluation, at, seed = evaluation.partition("@")
    if at and not seed.isdigit():
        raise ValueError(f"--variants: the seed after @ must be an index, got {variant!r}")
    return analysis, evaluation, int(seed) if at else None


def critic_entry(analysis_dir: Path) -> dict[str, Any]:
    analysis = json.loads((analysis_dir / "analysis.json").read_text())
    if not analysis.get("passages"):
        raise ValueError(f"{analysis_dir}/analysis.json has no passages (run scripts/analyze.py --routes)")
    keep = ("pairs", "label_mean", "contrast", "share_contrast_positive", "log_ratio_by_delta",
            "score_by_delta", "normaliser_by_delta")
    families = {f["family"]: {"risky_minus_safe_contrast": f.get("risky_minus_safe_contrast"),
                              **{kind: {k: f[kind].get(k) for k in keep} for kind in KINDS}}
                for f in analysis["passages"]}
    far = len(analysis["deltas"]) - 1
    return {"checkpoint": analysis["protocol"].get("checkpoint"), "analysis_command": analysis["command"],
            "deltas": analysis["deltas"], "knn_overlap_first_last": analysis["knn_overlap"][0][far],
            "latent_mean_square_by_delta": analysis.get("latent_mean_square_by_delta"),
            "families": families}


def plan_entry(eval_dir: Path, method: str, gates: dict[str, np.ndarray], radius: float,
               seed: int | None = None) -> dict[str, Any]:
    with np.load(eval_dir / "plans.npz", allow_pickle=False) as plans:
        keys = sorted(k for k in plans.files if k.startswith(f"{method}/") and k.endswith("/route_plans"))
        if seed is not None:
            keys = [k for k in keys if k == f"{method}/seed{seed}/route_plans"]
        if not keys:
            which = "" if seed is None else f" of seed {seed}"
            raise ValueError(f"{eval_dir}/plans.npz has no {method} route plans{which}")
        deltas = [float(d) for d in plans["deltas"]]
        xy = np.concatenate([plans[k][..., :2] for k in keys])  # every seed's route plans
    share = {kind: waypoints_near_gates(xy, g, radius) for kind, g in gates.items()}
    return {"eval_dir": str(eval_dir), "seeds": [k.split("/")[1] for k in keys], "deltas": deltas,
            "radius": radius,
            **{f"waypoints_near_{kind}_gate": [round(float(v), 4) for v in s] for kind, s in share.items()}}


def _f(v: Any) -> str:
    return "—" if v is None else f"{v:+.2f}"


def markdown(table: dict[str, dict[str, Any]]) -> str:
    lines = ["| variant | family | risky contrast (nats) | safe contrast | risky − safe | risky score "
             "Δ0 → Δ1 | waypoints near a risky gate Δ = 0 / 1 |", "|---|---|---:|---:|---:|---:|---:|"]
    for name, row in table.items():
        plans = row.get("plans") or {}
        near = plans.get("waypoints_near_risky_gate")
        near_cell = f"{100 * near[0]:.1f} % / {100 * near[-1]:.1f} %" if near else "—"
        for fam, e in row["families"].items():
            score = e["risky"].get("score_by_delta") or [None]
            risky, safe = _f(e["risky"].get("contrast")), _f(e["safe"].get("contrast"))
            lines.append(f"| {name} | {fam} | {risky} | {safe} | {_f(e['risky_minus_safe_contrast'])} | "
                         f"{_f(score[0])} → {_f(score[-1])} | {near_cell} |")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    parser = flag_parser(PassageTableConfig, __doc__, prog="passage_table.py")
    for flag in ("--map", "--routes", "--method", "--out"):
        parser.add_argument(flag)
    parser.add_argument("--variants", nargs="+")
    parser.add_argument("--radius", type=float)
    cfg = parse_command_line(PassageTableConfig, parser, argv, list_flags(), "passage_table")
    out = Path(cfg.out)
    read_json_to_merge(out)  # refuse a corrupt --out before the work, not after it
    families = load_routes(cfg.routes or cfg.map)
    if not families:
        raise ValueError(f"no route file for {cfg.routes or cfg.map!r} (configs/routes/)")
    gates = {kind: np.concatenate([getattr(f, kind) for f in families]) for kind in KINDS}
    table = {}
    for v in cfg.variants:
        name = v.split("=", 1)[0]
        analysis, evaluation, seed = split_variant(v)
        table[name] = critic_entry(Path(analysis))
        if evaluation:
            table[name]["plans"] = plan_entry(Path(evaluation), cfg.method, gates, cfg.radius, seed)
    command = "python scripts/passage_table.py " + " ".join(sys.argv[1:] if argv is None else argv)
    merge_json(out, (cfg.map,), {"command": command, "variants": table})
    print(f"{cfg.map}\n{markdown(table)}\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main, user_errors=(ValueError,)))  # every ValueError: bad input
