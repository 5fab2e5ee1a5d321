"""Reproduction report: the paper's table columns from ``evaluate``'s metrics.json, beside the paper's values.

:func:`summary_from_metrics` reads one metrics.json (one map, several methods) into
``{method: {delta_c, spearman_rho, r_norm, sse_ratio}}``; :func:`markdown_report` renders a
``{env: {method: ...}}`` summary as a markdown table with the paper's number beside each measured one;
:func:`write_report` writes ``summary.json`` (exactly that schema, nothing else), ``provenance.json``
(seeds, commands, machine, steps, wall times) and ``summary.md``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from momo_rl.io import atomic_write_bytes, atomic_write_json

COLUMNS = ("delta_c", "spearman_rho", "r_norm", "sse_ratio")
COLUMN_TITLES = {"delta_c": "ΔC", "spearman_rho": "ρ", "r_norm": "R_norm", "sse_ratio": "SSE / IvI"}
METHOD_TITLES = {"momo": "MoMo", "ivi": "IvI", "ivi_sa": "IvI-SA", "pca_sa": "PCA-SA", "vip_sa": "VIP-SA"}
ENV_TITLES = {
    "four_obstacles": "Point Four Obstacles",
    "contour": "Point Contour",
    "apartment": "Point Apartment (paper: Point Habitat)",
    "drone": "Drone",
}

# Paper, Table "risk_profile_metrics". The paper's "Point Habitat" is our apartment map. It
# gives no IvI row (IvI is preference-agnostic, ΔC = 0) and no SSE ratios as numbers (only a figure).
PAPER_POINT: dict[str, dict[str, dict[str, float]]] = {
    "four_obstacles": {
        "momo": {"delta_c": 9.37, "spearman_rho": 0.99, "r_norm": 1.32},
        "ivi_sa": {"delta_c": 4.94, "spearman_rho": 0.77, "r_norm": 7.75},
        "pca_sa": {"delta_c": -0.01, "spearman_rho": -0.95, "r_norm": 2.70},
        "vip_sa": {"delta_c": -0.34, "spearman_rho": -0.32, "r_norm": 13.35},
    },
    "contour": {
        "momo": {"delta_c": 2.36, "spearman_rho": 0.99, "r_norm": 0.78},
        "ivi_sa": {"delta_c": 1.34, "spearman_rho": 0.85, "r_norm": 10.14},
        "pca_sa": {"delta_c": 0.00, "spearman_rho": -0.81, "r_norm": 2.78},
        "vip_sa": {"delta_c": -0.28, "spearman_rho": -0.57, "r_norm": 5.56},
    },
    "apartment": {
        "momo": {"delta_c": 7.29, "spearman_rho": 0.91, "r_norm": 1.42},
        "ivi_sa": {"delta_c": 15.71, "spearman_rho": 0.96, "r_norm": 2.23},
        "pca_sa": {"delta_c": 0.01, "spearman_rho": 0.67, "r_norm": 10.64},
        "vip_sa": {"delta_c": -3.00, "spearman_rho": -0.98, "r_norm": 0.88},
    },
}
# Same table, the Drone row (MoMo on the 6-D position + velocity subset of its 18-D state).
PAPER_DRONE: dict[str, dict[str, dict[str, float]]] = {
    "drone": {
        "momo": {"delta_c": 3.42, "spearman_rho": 0.87, "r_norm": 3.08},
        "ivi_sa": {"delta_c": 7.21, "spearman_rho": 0.60, "r_norm": 5.72},
        "pca_sa": {"delta_c": 0.03, "spearman_rho": 0.28, "r_norm": 15.04},
        "vip_sa": {"delta_c": 3.07, "spearman_rho": 0.80, "r_norm": 1.27},
    },
}
PAPER: dict[str, dict[str, dict[str, float]]] = {**PAPER_POINT, **PAPER_DRONE}


class ReportError(ValueError):
    """A metrics file that does not have the structure ``evaluate`` writes."""


def _number(value: Any, where: str) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ReportError(f"{where}: expected a number or null, got {value!r}")
    return float(value) if math.isfinite(value) else None


def summary_from_metrics(
    metrics: Mapping[str, Any], source: str = "metrics.json"
) -> dict[str, dict[str, Any]]:
    """``{method: {delta_c, spearman_rho, r_norm, sse_ratio}}`` (seed means) from one evaluate metrics.json.

    Reads ``metrics["methods"][name]["summary"]`` (the mean over training seeds); a metric evaluate could
    not define (flat curve, no IvI reference) stays ``None``. Missing structure raises ``ReportError``.
    """
    methods = metrics.get("methods") if isinstance(metrics, Mapping) else None
    if not isinstance(methods, Mapping) or not methods:
        raise ReportError(f"{source}: no 'methods' section (is it evaluate's metrics.json?)")
    out: dict[str, dict[str, Any]] = {}
    for name, entry in methods.items():
        summary = entry.get("summary") if isinstance(entry, Mapping) else None
        if not isinstance(summary, Mapping):
            raise ReportError(f"{source}: method {name!r} has no 'summary'")
        out[str(name)] = {c: _number(summary.get(c), f"{source}: {name}.{c}") for c in COLUMNS}
    return out


def load_summary(path: str | Path) -> dict[str, dict[str, Any]]:
    path = Path(path)
    if not path.exists():
        raise ReportError(f"metrics file not found: {path}")
    try:
        metrics = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ReportError(f"{path} is not valid JSON: {e}") from None
    return summary_from_metrics(metrics, str(path))


def _fmt(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.2f}"


def _ordered(names: Sequence[str]) -> list[str]:
    known = [m for m in METHOD_TITLES if m in names]
    return known + sorted(n for n in names if n not in METHOD_TITLES)


def markdown_report(
    summary: Mapping[str, Mapping[str, Mapping[str, Any]]],
    paper: Mapping[str, Mapping[str, Mapping[str, float]]] = PAPER,
    provenance: Mapping[str, Any] | None = None,
    title: str = "Point reproduction: open-loop planning metrics",
) -> str:
    """One table per env: a row per method, each column "ours (paper)"; "—" where the paper has no value."""
    lines = [f"# {title}", ""]
    lines += [
        "Each cell is *measured (paper)*. ΔC = mean plan cost at Δ=1 minus at Δ=0; ρ = Spearman(Δ, mean cost "
        "curve); R_norm = Σ|second differences| / |ΔC|; SSE / IvI = waypoint error relative to IvI (IvI "
        "protocol). n/a: undefined (flat curve, or no IvI reference); —: the paper gives no number.",
        "",
    ]
    by_env = (provenance or {}).get("by_env")
    if provenance and not isinstance(by_env, Mapping):
        lines += _facts(provenance)
    for env, methods in summary.items():
        lines += [f"## {ENV_TITLES.get(env, env)}", ""]
        if isinstance(by_env, Mapping) and isinstance(by_env.get(env), Mapping):
            lines += _facts(by_env[env])
        lines.append("| method | " + " | ".join(COLUMN_TITLES[c] for c in COLUMNS) + " |")
        lines.append("|---|" + "---:|" * len(COLUMNS))
        for method in _ordered(list(methods)):
            ref = paper.get(env, {}).get(method, {})
            cells = []
            for c in COLUMNS:
                ours = _fmt(methods[method].get(c))
                cells.append(f"{ours} ({_fmt(ref[c])})" if c in ref else f"{ours} (—)")
            lines.append(f"| {METHOD_TITLES.get(method, method)} | " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines)


def _facts(provenance: Mapping[str, Any]) -> list[str]:
    """One line of the facts a reader compares runs by (seeds, queries, machine, Δ grid)."""
    lines: list[str] = []
    if provenance:
        grid = provenance.get("delta_grid")
        facts = [f"{k}: {provenance[k]}" for k in ("seeds", "queries") if k in provenance]
        machine = provenance.get("machine")
        if isinstance(machine, Mapping):  # the fields a reader compares runs by
            shown = {k: machine.get(k) for k in ("host", "cpu_count", "torch", "cuda", "git_commit")}
            facts.append("machine: " + ", ".join(f"{k} {v}" for k, v in shown.items() if v is not None))
        elif machine:
            facts.append(f"machine: {machine}")
        if grid:
            facts.append(f"Δ grid: {grid}")
        if facts:
            lines += ["; ".join(facts), ""]
    return lines


def read_json(path: Path) -> dict[str, Any]:
    """A JSON object from ``path`` ({} when missing or not an object); ``ReportError`` when corrupt."""
    if not path.exists():
        return {}
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ReportError(f"{path} is not valid JSON ({e}); move it away to write a new report") from e
    return data if isinstance(data, dict) else {}


def write_report(
    out_dir: str | Path,
    summary: Mapping[str, Mapping[str, Mapping[str, Any]]],
    provenance: Mapping[str, Any],
    paper: Mapping[str, Mapping[str, Mapping[str, float]]] = PAPER,
    merge: bool = True,
    title: str = "Point reproduction: open-loop planning metrics",
) -> dict[str, Path]:
    """Write ``summary.json`` ({env: {method: {delta_c, spearman_rho, r_norm, sse_ratio}}}),
    ``provenance.json`` and ``summary.md`` under ``out_dir`` (each atomically).

    With ``merge`` (default) the envs of an earlier report in ``out_dir`` that this one does not cover are
    kept, so maps reproduced by separate calls add up; provenance is then kept per env (``by_env``).
    """
    out_dir = Path(out_dir)
    if merge:
        old_summary = read_json(out_dir / "summary.json")
        old_prov = read_json(out_dir / "provenance.json")
        by_env = dict(old_prov.get("by_env", {})) if isinstance(old_prov.get("by_env"), Mapping) else {}
        by_env.update({env: dict(provenance) for env in summary})
        summary = {**{e: m for e, m in old_summary.items() if e not in summary}, **summary}
        provenance = {"by_env": {e: by_env[e] for e in summary if e in by_env}}
    for env, methods in summary.items():
        for method, row in methods.items():
            missing = [c for c in COLUMNS if c not in row]
            if missing:
                raise ReportError(f"summary[{env!r}][{method!r}] lacks {missing}")
    clean = {
        env: {m: {c: row[c] for c in COLUMNS} for m, row in methods.items()}
        for env, methods in summary.items()
    }
    paths = {
        "summary": atomic_write_json(out_dir / "summary.json", clean),
        "provenance": atomic_write_json(out_dir / "provenance.json", dict(provenance)),
    }
    text = markdown_report(clean, paper, provenance, title=title)
    paths["markdown"] = atomic_write_bytes(out_dir / "summary.md", text.encode())
    return paths


CLOSED_LOOP_COLUMNS = ("spearman_delta_cvar", "min_success", "spearman_delta_steps",
                       "spearman_delta_steps_censored", "control_fixed_plan_rho")


def load_closed_loop_table(path: str | Path, method: str = "momo", layer: str = "none"
                           ) -> dict[str, dict[str, Any]]:
    """``{tracker: {spearman_delta_cvar, min_success, spearman_delta_steps, ..., control_fixed_plan_rho}}``
    of ``method``'s plans through execution ``layer`` ("none": as decoded), read from an
    ``evaluate --closed-loop`` metrics.json."""
    metrics = read_json(Path(path))
    table = ((metrics.get("closed_loop") or {}).get("table") or {}).get(method)
    if not isinstance(table, Mapping):
        raise ReportError(f"{path} has no closed-loop table for {method!r} "
                          "(was evaluate run with --closed-loop?)")
    rows = {tracker: per.get(layer, per) for tracker, per in table.items()}  # older tables had no layers
    return {tracker: {c: row.get(c) for c in CLOSED_LOOP_COLUMNS} for tracker, row in rows.items()}


def write_closed_loop_report(out_dir: str | Path, tables: Mapping[str, Mapping[str, Mapping[str, Any]]],
                             provenance: Mapping[str, Any]) -> dict[str, Path]:
    """``closed_loop.json`` ({env: {tracker: {...}}}, merged with an earlier one's other envs),
    ``closed_loop_provenance.json`` and ``closed_loop.md`` under ``out_dir``."""
    out_dir = Path(out_dir)
    merged = {**read_json(out_dir / "closed_loop.json"), **{e: dict(t) for e, t in tables.items()}}
    old = read_json(out_dir / "closed_loop_provenance.json").get("by_env", {})
    by_env = {**(old if isinstance(old, Mapping) else {}), **{e: dict(provenance) for e in tables}}
    lines = ["# Point closed loop: MoMo plans executed as decoded by a tracker", "",
             "Spearman(Δ, realized CVaR_0.9) should be positive (higher Δ, more risk), success high at "
             "every Δ, Spearman(Δ, steps to goal) negative (higher Δ, shorter routes). Steps are ranked on "
             "the queries that reached the goal at every Δ; 'censored' ranks the mean over all rollouts, a "
             "failure counted as the step budget. Fixed-plan ρ: each query's Δ = 0.5 plan executed at every "
             "Δ (must stay within ±0.3).", "",
             "| env | tracker | Spearman(Δ, CVaR) | min success | Spearman(Δ, steps) | "
             "Spearman(Δ, steps), censored | fixed-plan ρ |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for env, trackers in merged.items():
        for tracker, row in trackers.items():
            cells = " | ".join(_fmt(row.get(c)) for c in CLOSED_LOOP_COLUMNS)
            lines.append(f"| {ENV_TITLES.get(env, env)} | {tracker} | {cells} |")
    return {
        "closed_loop": atomic_write_json(out_dir / "closed_loop.json", merged),
        "closed_loop_provenance": atomic_write_json(out_dir / "closed_loop_provenance.json",
                                                    {"by_env": by_env}),
        "closed_loop_markdown": atomic_write_bytes(out_dir / "closed_loop.md",
                                                   ("\n".join(lines) + "\n").encode()),
    }
