"""The behaviour table: path risk, route choice and the closed loop with its controls, per env and method.

:func:`behaviour_from_metrics` reads one ``evaluate`` metrics.json (one env, several methods) into::

    {method: {"planner", "path_cvar_rho", "path_delta_c", "path_r_norm", "waypoint_rho", "waypoint_delta_c",
              "sse_ratio", "leg_collision_frac", "plans_with_collision_frac", "route_change_frac",
              "safe_route_frac": {"0": .., "1": ..}, "safe_route_frac_by_delta",
              "risky_route_frac": {"0": .., "1": ..}, "route_path_cvar_by_delta", "route_path_delta_c",
              "seeds": [..],
              "closed_loop": {tracker: {layer: {"spearman_delta_cvar", "min_success",
              "spearman_delta_steps", "control_fixed_plan_rho", "control_ivi_delta_c",
              "executed_*_route_frac", "route_spearman_delta_steps", ...}}}}}

(``path_cvar_rho`` / ``path_delta_c``: of the seed-averaged path-CVaR curve; ``seeds``: each seed's own;
``route_path_*``: the path CVaR of the route plans, where a route choice exists, averaged over seeds;
the route fields are null where the env has no route families, e.g. the Drone, or for evaluations made
before they were stored).
:func:`behaviour_markdown` renders ``{env: that}``; :func:`write_env_report` writes one env's
``summary.json`` / ``summary.md`` / ``provenance.json`` (the paper's table, :mod:`~momo_rl.evaluation.report`)
and ``behaviour.json`` / ``behaviour.md`` from one metrics.json.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from momo_rl.io import atomic_write_bytes, atomic_write_json

CLOSED_LOOP_KEYS = (
    "spearman_delta_cvar",
    "min_success",
    "spearman_delta_steps",
    "control_fixed_plan_rho",
    "control_ivi_delta_c",
)


def closed_loop_entry(closed: Mapping[str, Any] | None, method: str) -> dict[str, Any]:
    """``{tracker: {layer: {CLOSED_LOOP_KEYS...}}}`` of ``method`` from a metrics.json's ``closed_loop``."""
    per = ((closed or {}).get("methods") or {}).get(method) or {}
    out: dict[str, Any] = {}
    for tracker, per_layer in per.items():
        out[tracker] = {}
        for layer, row in per_layer.items():
            out[tracker][layer] = {k: row.get(k) for k in CLOSED_LOOP_KEYS}
            reached = (row.get("steps_to_goal_reached") or {}).get("by_delta")
            out[tracker][layer]["steps_change_frac"] = steps_change_frac(
                {d: v["mean"] for d, v in reached.items()} if reached else None)
            if row.get("routes"):
                routes = row["routes"]
                out[tracker][layer]["executed_safe_route_frac"] = routes["safe_route_frac"]
                if "risky_route_frac" in routes:  # evaluations before it was stored lack it
                    out[tracker][layer]["executed_risky_route_frac"] = routes["risky_route_frac"]
                    out[tracker][layer]["executed_route_change_frac"] = routes["route_change_frac"]
                out[tracker][layer].update(route_closed_loop_entry(routes.get("closed_loop")))
    return out


def route_closed_loop_entry(route_loop: Mapping[str, Any] | None) -> dict[str, Any]:
    """The route queries' steps trend and its fixed-plan control, as ``route_*`` keys of a closed-loop row
    (empty for evaluations made before the route rollouts' steps were stored)."""
    if not route_loop:
        return {}
    return {
        "route_steps_change_frac": steps_change_frac(route_loop["steps_by_delta"]),
        "route_spearman_delta_steps": route_loop["spearman_delta_steps"],
        "route_spearman_delta_cvar": route_loop["spearman_delta_cvar"],
        "route_min_success": route_loop["min_success"],
        "route_steps_by_delta": route_loop["steps_by_delta"],
        "route_control_fixed_plan_steps_rho": route_loop["control_fixed_plan_steps_rho"],
    }


def steps_change_frac(steps_by_delta: Mapping[str, float] | None) -> float | None:
    """Relative change of mean steps to goal from the lowest to the highest Δ ({Δ key: mean}).

    Spearman(Δ, steps) ranks the whole curve: it can reach −0.8 on a curve that moves by 2 % (a few
    queries) and stay near 0 on one that halves at high Δ after a mid-Δ bump; this says how much shorter
    the risky end's rollouts are, and is 0 for a plan that does not change."""
    if not steps_by_delta:
        return None
    steps = {float(d): v for d, v in steps_by_delta.items()}
    first, last = steps[min(steps)], steps[max(steps)]
    return (last - first) / first if first > 0 else None


def collision_fractions(m: Mapping[str, Any]) -> dict[str, Any]:
    """Share of plan legs through an obstacle (mean over plans, seeds) and share of plans with such a leg.

    Evaluations made before both were stored had only the second under "leg_collision_frac"; the first is
    then the mean of the per-Δ leg shares they stored."""
    summary = m["summary"]
    if "plans_with_collision_frac" in summary:
        return {
            "leg_collision_frac": summary.get("leg_collision_frac"),
            "plans_with_collision_frac": summary["plans_with_collision_frac"],
        }
    legs = [np.mean(list(s["path"]["leg_collision_by_delta"].values())) for s in m["seeds"]]
    return {
        "leg_collision_frac": float(np.mean(legs)),
        "plans_with_collision_frac": summary.get("leg_collision_frac"),
    }


def _seed_entry(s: Mapping[str, Any]) -> dict[str, Any]:
    return {
        "checkpoint": s.get("checkpoint"),
        "path_cvar_rho": s.get("path_cvar_rho"),
        "path_delta_c": s.get("path_delta_c"),
        "waypoint_rho": s.get("spearman_rho"),
        "route_change_frac": s.get("route_change_frac"),
        "safe_route_frac": _at_ends(s["routes"]["safe_route_frac"]) if s.get("routes") else None,
        "route_path_cvar_rho": (s.get("routes") or {}).get("path_cvar_rho"),
        "route_path_delta_c": (s.get("routes") or {}).get("path_delta_c"),
    }


def _route_share_by_delta(m: Mapping[str, Any], label: str) -> dict[str, float] | None:
    """A per-Δ quantity of the route queries (``safe_route_frac`` ..., or their mean ``path_cvar_by_delta``),
    averaged over the training seeds like route_change_frac; None where no seed has it."""
    shares = [s["routes"][label] for s in m["seeds"] if label in (s.get("routes") or {})]
    return {d: float(np.mean([r[d] for r in shares])) for d in shares[0]} if shares else None


def _at_ends(by_delta: dict[str, float] | None) -> dict[str, float] | None:
    return None if by_delta is None else {k: by_delta[k] for k in by_delta if k in ("0", "1")}


def method_entry(m: Mapping[str, Any], closed: Mapping[str, Any] | None, name: str) -> dict[str, Any]:
    """One method's row of behaviour.json from its metrics.json entry (``closed``: the file's closed loop)."""
    averaged = m["seed_averaged"]
    safe = _route_share_by_delta(m, "safe_route_frac")
    return {
        "planner": m.get("planner"),  # None: an evaluation made before it was stored
        "path_cvar_rho": averaged["path_cvar"]["spearman_rho"],
        "path_cvar_rho_ci": averaged["path_cvar"].get("spearman_rho_ci"),  # bootstrap over queries
        "path_cvar_rho_seed_mean": _mean([s.get("path_cvar_rho") for s in m["seeds"]]),
        "path_delta_c": averaged["path_cvar"]["delta_c"],
        "path_r_norm": averaged["path_cvar"]["r_norm"],
        "waypoint_rho": averaged["waypoint_cost"]["spearman_rho"],
        "waypoint_delta_c": averaged["waypoint_cost"]["delta_c"],
        "sse_ratio": m["summary"].get("sse_ratio"),
        **collision_fractions(m),
        "route_change_frac": m["summary"].get("route_change_frac"),
        "safe_route_frac": _at_ends(safe),
        "safe_route_frac_by_delta": safe,
        # the short risky passage's share at Δ = 0 / 1 (the route maps' bar asks for it at Δ = 1)
        "risky_route_frac": _at_ends(_route_share_by_delta(m, "risky_route_frac")),
        "route_path_cvar_by_delta": _route_share_by_delta(m, "path_cvar_by_delta"),
        "route_path_delta_c": _mean([(s.get("routes") or {}).get("path_delta_c") for s in m["seeds"]]),
        "seeds": [_seed_entry(s) for s in m["seeds"]],
        "closed_loop": closed_loop_entry(closed, name),
    }


def behaviour_from_metrics(metrics: Mapping[str, Any], source: str = "metrics.json") -> dict[str, Any]:
    """``{method: row}`` (see the module docstring) of every method of one evaluate metrics.json."""
    methods = metrics.get("methods") if isinstance(metrics, Mapping) else None
    if not isinstance(methods, Mapping) or not methods:
        raise ValueError(f"{source}: no 'methods' section (is it evaluate's metrics.json?)")
    closed = metrics.get("closed_loop")
    try:
        return {name: method_entry(m, closed, name) for name, m in methods.items()}
    except (KeyError, TypeError, IndexError) as e:
        raise ValueError(f"{source}: a method entry lacks {e} (is it evaluate's metrics.json?)") from None


def _mean(values: list[Any]) -> float | None:
    """Mean of the values that are numbers (a constant curve has no ρ), None when there are none."""
    numbers = [float(v) for v in values if isinstance(v, (int, float))]
    return float(np.mean(numbers)) if numbers else None


def _f(v: Any) -> str:
    return "—" if v is None else f"{v:.2f}"


def _pct(v: Any) -> str:
    return "—" if v is None else f"{100 * v:+.0f} %"


def _rho_cell(e: Mapping[str, Any]) -> str:
    """ρ of the seed-averaged curve [its CI over queries]; with several seeds, each seed's ρ and the mean."""
    ci = e.get("path_cvar_rho_ci")
    cell = _f(e["path_cvar_rho"]) + (f" [{_f(ci[0])}, {_f(ci[1])}]" if ci and None not in ci else "")
    if len(e["seeds"]) > 1:
        cell += " · seeds " + " / ".join(_f(s["path_cvar_rho"]) for s in e["seeds"])
        cell += f" (mean {_f(e.get('path_cvar_rho_seed_mean'))})"
    return cell


def behaviour_markdown(table: Mapping[str, Mapping[str, Any]]) -> str:
    """Two markdown tables of ``{env: {method: row}}``: open loop (path risk, routes), closed loop."""
    lines = [
        "| map | method | planner | path-CVaR ρ: seed-averaged [95 % CI over queries] · each seed (mean) | "
        "path ΔC | waypoint ρ | legs through obstacles | route change | "
        "safe route Δ=0 / Δ=1 | seeds |",
        "|---|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for map_name, methods in table.items():
        for name, e in methods.items():
            safe, planner = e["safe_route_frac"] or {}, e.get("planner") or "—"
            lines.append(
                f"| {map_name} | {name} | {planner} | {_rho_cell(e)} | {_f(e['path_delta_c'])} | "
                f"{_f(e['waypoint_rho'])} | {_f(e['leg_collision_frac'])} | {_f(e['route_change_frac'])} | "
                f"{_f(safe.get('0'))} / {_f(safe.get('1'))} | {len(e['seeds'])} |"
            )
    lines += [
        "",
        "| map | method | tracker | layer | Spearman(Δ, CVaR) | min success | "
        "Spearman(Δ, steps) (steps Δ = 0 → 1) | "
        "route queries: Spearman(Δ, steps) (steps Δ = 0 → 1) · fixed plan | fixed-plan ρ | IvI ΔC |",
        "|---|---|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for map_name, methods in table.items():
        for name, e in methods.items():
            for tracker, per_layer in (e.get("closed_loop") or {}).items():
                for layer, r in per_layer.items():
                    lines.append(
                        f"| {map_name} | {name} | {tracker} | {layer} | {_f(r['spearman_delta_cvar'])} | "
                        f"{_f(r['min_success'])} | {_f(r['spearman_delta_steps'])} "
                        f"({_pct(r.get('steps_change_frac'))}) | "
                        f"{_f(r.get('route_spearman_delta_steps'))} "
                        f"({_pct(r.get('route_steps_change_frac'))}) · "
                        f"{_f(r.get('route_control_fixed_plan_steps_rho'))} | "
                        f"{_f(r['control_fixed_plan_rho'])} | {_f(r['control_ivi_delta_c'])} |"
                    )
    return "\n".join(lines) + "\n"


def write_env_report(out_dir: str | Path, env: str, metrics_path: str | Path, provenance: Mapping[str, Any],
                     title: str | None = None) -> dict[str, Path]:
    """One env's reports from one evaluate metrics.json, under ``out_dir``: ``summary.json`` (exactly
    ``{env: {method: {delta_c, spearman_rho, r_norm, sse_ratio}}}``), ``summary.md`` (beside the paper's
    values), ``provenance.json``, ``behaviour.json`` (``{env: {method: row}}``) and ``behaviour.md``."""
    from momo_rl.evaluation.report import ENV_TITLES, summary_from_metrics, write_report

    out_dir, metrics_path = Path(out_dir), Path(metrics_path)
    if not metrics_path.is_file():
        raise FileNotFoundError(f"metrics file not found: {metrics_path}")
    metrics = json.loads(metrics_path.read_text())
    table = {env: behaviour_from_metrics(metrics, str(metrics_path))}
    summary = {env: summary_from_metrics(metrics, str(metrics_path))}
    heading = title or f"{ENV_TITLES.get(env, env)} reproduction: open-loop planning metrics"
    paths = write_report(out_dir, summary, provenance, merge=False, title=heading)
    paths["behaviour"] = atomic_write_json(out_dir / "behaviour.json", table)
    paths["behaviour_markdown"] = atomic_write_bytes(out_dir / "behaviour.md",
                                                     behaviour_markdown(table).encode())
    return paths
