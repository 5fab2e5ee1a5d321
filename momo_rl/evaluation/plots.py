"""PNG figures of the evaluation: plans on the map, cost and path risk vs Δ, waypoint error relative to IvI,
routes by Δ, executed rollouts and realised CVaR vs Δ; plans and flights in 3-D (``plot_plans_3d``)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import ListedColormap, Normalize  # noqa: E402

# Δ = 0 (risk-averse) dark blue → Δ = 1 (risk-tolerant) orange: plasma without its pale-yellow end,
# which vanishes on the light cost field.
DELTA_CMAP = ListedColormap(plt.get_cmap("plasma")(np.linspace(0.0, 0.82, 256)), name="plasma_dark")
METHOD_COLORS = {
    "momo": "#d62728",
    "ivi": "#7f7f7f",
    "ivi_sa": "#1f77b4",
    "pca_sa": "#2ca02c",
    "vip_sa": "#9467bd",
    "retrieval": "#8c564b",
}
START_COLOR = "#2ecc40"
GOAL_COLOR = "#17becf"
METHOD_LABELS = {"momo": "MoMo", "ivi": "IvI", "ivi_sa": "IvI-SA", "pca_sa": "PCA-SA", "vip_sa": "VIP-SA",
                 "retrieval": "retrieval"}


def method_label(name: str) -> str:
    return METHOD_LABELS.get(name, name)


def _color(name: str, i: int) -> str:
    return METHOD_COLORS.get(name, f"C{(i + 5) % 10}")


def draw_map(ax: Any, grid_map: Any, resolution: int = 240, cost: bool = True) -> None:
    """The cost field δ (white to grey) with the obstacles on top (black), in world coordinates."""
    from momo_rl.envs.costs import risk_cost

    h, w = grid_map.occupancy.shape
    s = grid_map.cell_size
    x0, x1, y0, y1 = -w * s / 2, w * s / 2, -h * s / 2, h * s / 2
    if cost:
        nx = resolution
        ny = max(2, int(round(resolution * h / w)))
        xs = np.linspace(x0, x1, nx)
        ys = np.linspace(y1, y0, ny)  # top row first, like the occupancy grid
        field = np.asarray(risk_cost(np.stack(np.meshgrid(xs, ys), axis=-1), grid_map), dtype=np.float64)
        ax.imshow(
            field,
            extent=(x0, x1, y0, y1),
            origin="upper",
            cmap="Greys",
            vmin=0.0,
            vmax=1.8,
            interpolation="bilinear",
            zorder=0,
        )
    walls = np.ma.masked_where(~grid_map.occupancy, np.ones_like(grid_map.occupancy, dtype=float))
    ax.imshow(
        walls,
        extent=(x0, x1, y0, y1),
        origin="upper",
        cmap=ListedColormap(["#1a1a1a"]),
        interpolation="nearest",
        zorder=1,
    )
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])


def plot_plans(
    path: str | Path,
    grid_map: Any,
    plans: np.ndarray,
    starts: np.ndarray,
    goals: np.ndarray,
    deltas: Sequence[float],
    title: str = "",
    max_deltas: int = 6,
    query_labels: Sequence[str] | None = None,
) -> Path:
    """Plans of a few queries on the map, one panel per query, one coloured line per Δ.

    plans: [Q, K, n, ≥2] decoded waypoints (xy first); starts, goals: [Q, ≥2]. At most ``max_deltas``
    evenly spaced Δ of the grid are drawn so the lines stay readable.
    """
    plans = np.asarray(plans)
    q = plans.shape[0]
    deltas = np.asarray(deltas, dtype=np.float64)
    pick = np.unique(np.round(np.linspace(0, len(deltas) - 1, min(max_deltas, len(deltas)))).astype(int))
    cmap = DELTA_CMAP
    norm = Normalize(0.0, 1.0)
    cols = min(q, 4)
    rows = int(np.ceil(q / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.6 * cols + 0.8, 3.6 * rows), squeeze=False)
    for i, ax in enumerate(axes.flat):
        if i >= q:
            ax.axis("off")
            continue
        draw_map(ax, grid_map)
        # Widths shrink with Δ so that plans which coincide show as nested stripes, not one line.
        widths = np.linspace(3.6, 1.2, len(pick))
        for j, lw in zip(pick, widths):
            xy = np.concatenate([starts[i, None, :2], plans[i, j, :, :2], goals[i, None, :2]])
            color = cmap(norm(deltas[j]))
            ax.plot(xy[:, 0], xy[:, 1], "-", color=color, lw=lw, alpha=0.95, zorder=3, solid_capstyle="round")
            ax.plot(
                plans[i, j, :, 0], plans[i, j, :, 1], "o", color=color, ms=3.2, mec="white", mew=0.4, zorder=4
            )
        ax.plot(*starts[i, :2], marker="o", color=START_COLOR, ms=9, mec="black", zorder=5, ls="none")
        ax.plot(*goals[i, :2], marker="*", color=GOAL_COLOR, ms=15, mec="black", zorder=5, ls="none")
        ax.set_title(f"query {i}" if query_labels is None else query_labels[i], fontsize=9)
    fig.suptitle(title, fontsize=11)
    sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
    cbar = fig.colorbar(sm, ax=axes.ravel().tolist(), shrink=0.85, pad=0.02)
    cbar.set_label("preference Δ (0 risk-averse → 1 risk-tolerant)")
    handles = [
        plt.Line2D([], [], marker="o", color=START_COLOR, mec="black", ms=8, ls="none", label="start"),
        plt.Line2D([], [], marker="*", color=GOAL_COLOR, mec="black", ms=13, ls="none", label="goal"),
        plt.Line2D([], [], marker="o", color="grey", ms=4, label="decoded waypoints"),
        plt.Rectangle((0, 0), 1, 1, color="#9a9a9a", label="cost δ (darker = higher)"),
        plt.Rectangle((0, 0), 1, 1, color="#1a1a1a", label="obstacle"),
    ]
    fig.legend(
        handles=handles, loc="lower center", ncol=5, fontsize=8, frameon=False, bbox_to_anchor=(0.45, -0.04)
    )
    return save_figure(fig, path)


def plot_cost_curves(
    path: str | Path,
    curves: Mapping[str, Mapping[str, Any]],
    title: str = "",
    band: str = "95 % CI of the mean",
    ylabel: str = "total waypoint cost Σ δ",
) -> Path:
    """Mean total plan cost vs Δ, one line per method, a band (``band`` says what), dashed linear trend.

    curves: {method: {"deltas": [K], "mean": [K], "lo": [K], "hi": [K]}}.
    """
    fig, ax = plt.subplots(figsize=(5.6, 4.0))
    for i, (name, c) in enumerate(curves.items()):
        d, m = np.asarray(c["deltas"]), np.asarray(c["mean"])
        color = _color(name, i)
        ax.plot(d, m, "-o", color=color, ms=3.5, lw=1.8, label=method_label(name))
        ax.fill_between(d, np.asarray(c["lo"]), np.asarray(c["hi"]), color=color, alpha=0.18, lw=0)
        if len(d) >= 2:
            slope, intercept = np.polyfit(d, m, 1)
            ax.plot(d, slope * d + intercept, "--", color=color, lw=1.0, alpha=0.8)
    ax.set_xlabel("preference Δ")
    ax.set_ylabel(ylabel)
    ax.set_xlim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best", framealpha=0.85)
    fig.text(0.01, -0.01, f"band: {band}; dashed: linear trend", fontsize=7, color="#444444", va="top")
    ax.set_title(title, fontsize=10)
    return save_figure(fig, path)


def plot_sse_ratio(
    path: str | Path,
    ratios: Mapping[str, tuple[float | None, Sequence[float] | None]],
    title: str = "",
    x_max: float | None = None,
) -> Path:
    """Waypoint SSE of each method relative to IvI's (reference line at 1.0), like the paper's figure.

    ratios: {method: (ratio, [lo, hi] or None)}. Bars beyond ``x_max`` are cut and labelled "28.8×"
    (default axis: 0–2, or 0–3 when some ratio exceeds 1.8).
    """
    names = [n for n, (r, _) in ratios.items() if r is not None]
    if x_max is None:  # room for ratios up to 2, cut anything beyond 3
        x_max = 2.0 if max((ratios[n][0] for n in names), default=0.0) < 1.8 else 3.0
    fig, ax = plt.subplots(figsize=(5.0, 0.55 * max(len(names), 1) + 1.2))
    for i, name in enumerate(names):
        r, ci = ratios[name]
        shown = min(r, x_max)
        ax.barh(i, shown, color=_color(name, i), alpha=0.85, height=0.6)
        right = shown
        if ci is not None:
            lo, hi = min(ci[0], x_max), min(ci[1], x_max)
            ax.errorbar(shown, i, xerr=[[shown - lo], [hi - shown]], color="black", capsize=3, lw=1)
            right = hi
        if r > x_max:  # cut bar: its value written inside, like the paper's "28.8×"
            ax.text(
                x_max * 0.97,
                i,
                f"{r:.1f}×",
                va="center",
                ha="right",
                fontsize=8,
                color="white",
                fontweight="bold",
            )
        else:
            ax.text(right + 0.02 * x_max, i, f"{r:.2f}", va="center", ha="left", fontsize=8)
    ax.axvline(1.0, color="black", ls="--", lw=1)
    ax.set_yticks(range(len(names)))
    ax.set_yticklabels([method_label(n) for n in names])
    ax.invert_yaxis()
    ax.set_xlim(0, x_max)
    ax.set_xlabel("waypoint SSE / IvI's")
    ax.set_title(title, fontsize=10)
    ax.grid(axis="x", alpha=0.3)
    return save_figure(fig, path)


def plot_routes(
    path: str | Path,
    grid_map: Any,
    routes: Any,
    plans_xy: np.ndarray,
    labels: np.ndarray,
    deltas: Sequence[float],
    title: str = "",
    shown: Sequence[float] = (0.0, 0.5, 1.0),
) -> Path:
    """Route queries' paths (start → waypoints → goal) at a few Δ, one panel each, gates drawn (risky red,
    safe green), each panel titled with its share of safe / risky routes. plans_xy [R, K, n, 2]."""
    d = np.asarray(deltas)
    cols = sorted({int(np.argmin(np.abs(d - v))) for v in shown})
    fig, axes = plt.subplots(1, len(cols), figsize=(3.8 * len(cols), 3.9), squeeze=False)
    colors = {"risky": "#d62728", "safe": "#2ca02c", "other": "#7f7f7f"}
    for ax, j in zip(axes.flat, cols):
        draw_map(ax, grid_map)
        for fam in routes.families:
            for gates, color in ((fam.risky, "#d62728"), (fam.safe, "#2ca02c")):
                for g in gates:
                    ax.plot(g[:, 0], g[:, 1], "-", color=color, lw=3.0, alpha=0.8, zorder=2)
        for r in range(plans_xy.shape[0]):
            line = np.concatenate([routes.start[r][None], plans_xy[r, j], routes.goal[r][None]])
            ax.plot(line[:, 0], line[:, 1], "-", color=colors[str(labels[r, j])], lw=0.9, alpha=0.7, zorder=3)
        ax.plot(routes.start[:, 0], routes.start[:, 1], "o", color=START_COLOR, ms=3, zorder=4)
        ax.plot(routes.goal[:, 0], routes.goal[:, 1], "*", color=GOAL_COLOR, ms=5, zorder=4)
        share = {k: float((labels[:, j] == k).mean()) for k in colors}
        ax.set_title(f"Δ = {d[j]:.2g}: safe {share['safe']:.0%}, risky {share['risky']:.0%}, "
                     f"other {share['other']:.0%}", fontsize=8)
    fig.suptitle(title or "route queries by Δ (green: safe route, red: short risky, grey: neither)",
                 fontsize=10)
    return save_figure(fig, path)


def plot_executed(path: Any, grid_map: Any, rollouts: Any, waypoints: Any, goals: Any,
                  n_queries: int, deltas: Sequence[float], queries: int = 4, max_deltas: int = 6,
                  title: str = "") -> Any:
    """Planned waypoints (dots) and executed trajectories (lines) of a few queries, coloured by Δ.

    Rollouts, ``waypoints`` [Q·K, n, ≥2] and ``goals`` [Q·K, ≥2] are query-major (see
    :func:`summarize_closed_loop`); a failed rollout ends in a cross.
    """
    k = len(deltas)
    shown = min(queries, n_queries)
    pick = np.unique(np.round(np.linspace(0, k - 1, min(max_deltas, k))).astype(int))
    norm = Normalize(0.0, 1.0)
    fig, axes = plt.subplots(1, shown, figsize=(3.6 * shown + 0.8, 3.8), squeeze=False)
    pos, steps, wps = rollouts.positions.cpu().numpy(), rollouts.steps.cpu().numpy(), waypoints.cpu().numpy()
    success, gxy = rollouts.success.cpu().numpy(), goals.cpu().numpy()
    for i, ax in enumerate(axes.flat):
        draw_map(ax, grid_map)
        for j in pick:
            b = i * k + j
            color = DELTA_CMAP(norm(deltas[j]))
            ax.plot(pos[b, : steps[b] + 1, 0], pos[b, : steps[b] + 1, 1], "-", color=color, lw=1.4, zorder=3)
            ax.plot(wps[b, :, 0], wps[b, :, 1], "o", color=color, ms=3.0, mec="white", mew=0.4, zorder=4)
            if not success[b]:
                ax.plot(*pos[b, steps[b], :2], marker="x", color=color, ms=7, mew=2, zorder=5, ls="none")
        b0 = i * k
        ax.plot(*pos[b0, 0], marker="o", color=START_COLOR, ms=9, mec="black", zorder=5, ls="none")
        ax.plot(*gxy[b0, :2], marker="*", color=GOAL_COLOR, ms=14, mec="black", zorder=5, ls="none")
        ax.set_title(f"query {i}", fontsize=9)
    sm = plt.cm.ScalarMappable(norm=norm, cmap=DELTA_CMAP)
    fig.colorbar(sm, ax=axes.ravel().tolist(), shrink=0.85, pad=0.02).set_label("preference Δ")
    fig.suptitle(title or "executed (lines) vs planned waypoints (dots)", fontsize=11)
    return save_figure(fig, path)


def plot_realized_curves(path: Any, summaries: dict[str, dict[str, Any]], title: str = "") -> Any:
    """Realised CVaR and steps to goal vs Δ, one line per (method, tracker), 95 % CI bands of the mean."""
    fig, axes = plt.subplots(1, 3, figsize=(14.0, 3.8), layout="constrained")
    lowest = 1.0
    for i, (name, s) in enumerate(summaries.items()):
        d = np.asarray(s["deltas"])
        for ax, metric in zip(axes[:2], ("realized_cvar", "steps_to_goal_reached")):
            if metric not in s:
                continue
            rows = list(s[metric]["by_delta"].values())
            mean = np.array([r["mean"] for r in rows])
            lo, hi = np.array([r["mean_ci"] for r in rows]).T
            ax.plot(d, mean, "-o", ms=3, color=f"C{i}", label=name)
            ax.fill_between(d, lo, hi, color=f"C{i}", alpha=0.18, lw=0)
        rate = np.array([v["rate"] for v in s["success_by_delta"].values()])
        axes[2].plot(d, rate, "-o", ms=3, color=f"C{i}", label=name)
        lowest = min(lowest, float(rate.min()))
    # a fixed top and a bottom at least 0.2 below it: a 1 % dip should look like one
    axes[2].set_ylim(min(0.8, lowest - 0.05), 1.01)
    for ax, label in zip(axes, ("realised CVaR_α", "steps to goal (queries reached at every Δ)",
                                "success rate")):
        ax.set_xlabel("preference Δ")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=11)
    return save_figure(fig, path)


def save_figure(fig: Any, path: str | Path) -> Path:
    """Write a figure as PNG (parents made) and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130, bbox_inches="tight")
    plt.close(fig)
    return path


def _draw_column_3d(ax: Any, radius: float, height: float) -> None:
    """A vertical cylinder of ``radius`` on the origin from the floor to ``height`` (the Drone's column)."""
    phi, z = np.meshgrid(np.linspace(0.0, 2 * np.pi, 48), np.array([0.0, height]))
    ax.plot_surface(radius * np.cos(phi), radius * np.sin(phi), z, color="0.45", alpha=0.35, linewidth=0,
                    shade=True, zorder=1)
    ring = np.linspace(0.0, 2 * np.pi, 96)
    for h in (0.0, height):
        ax.plot(radius * np.cos(ring), radius * np.sin(ring), np.full_like(ring, h), color="0.3", lw=0.8)


def _equal_box_3d(ax: Any, points: np.ndarray, column: tuple[float, float] | None
                  ) -> tuple[np.ndarray, np.ndarray]:
    """Limits (lo, hi) round ``points`` [N, 3] (and the column) with one scale on all three axes."""
    lo, hi = points.min(0), points.max(0)
    if column is not None:
        lo = np.minimum(lo, [-column[0], -column[0], 0.0])
        hi = np.maximum(hi, [column[0], column[0], 0.0])
    lo, hi = lo - 0.15, hi + 0.15
    lo[2] = max(lo[2], 0.0) if column is not None else lo[2]
    for set_lim, a, b in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), lo, hi):
        set_lim(a, b)
    ax.set_box_aspect(tuple(hi - lo))
    return lo, hi


def plot_plans_3d(
    path: str | Path,
    starts: np.ndarray,
    goals: np.ndarray,
    plans: Sequence[Sequence[np.ndarray]],
    deltas: Sequence[float],
    column: tuple[float, float] | None = None,
    flown: Sequence[Sequence[np.ndarray]] | None = None,
    title: str = "",
    query_labels: Sequence[str] | None = None,
) -> Path:
    """Plans in 3-D, one panel per query: start → waypoints → goal, one line per Δ coloured by Δ.

    starts, goals: [Q, 3]; ``plans[q][k]``: [n, 3] waypoints of query q at ``deltas[k]`` (n may differ,
    e.g. after an execution layer); ``column``: (radius, height) of a cylinder on the origin; ``flown``:
    ``flown[q][k]`` [T, 3] executed positions, drawn solid, the plans then thin and dashed.
    """
    starts, goals = np.asarray(starts, dtype=np.float64), np.asarray(goals, dtype=np.float64)
    q, norm = len(starts), Normalize(0.0, 1.0)
    cols = min(q, 2)
    rows = int(np.ceil(q / cols))
    fig = plt.figure(figsize=(5.6 * cols + 1.0, 4.8 * rows))
    axes = []
    for i in range(q):
        ax = fig.add_subplot(rows, cols, i + 1, projection="3d")
        axes.append(ax)
        drawn, shadows = [starts[i, None], goals[i, None]], []
        for k, delta in enumerate(deltas):
            color = DELTA_CMAP(norm(delta))
            line = np.concatenate([starts[i, None], np.asarray(plans[i][k])[:, :3], goals[i, None]])
            dashed = flown is not None
            ax.plot(*line.T, "--" if dashed else "-", color=color, lw=1.0 if dashed else 2.0, alpha=0.9)
            ax.plot(*line[1:-1].T, "o", color=color, ms=2.0 if dashed else 3.0, alpha=0.9)
            drawn.append(line)
            if flown is not None:
                path_k = np.asarray(flown[i][k])[:, :3]
                ax.plot(*path_k.T, "-", color=color, lw=2.0)
                drawn.append(path_k)
            shadows.append((drawn[-1], color))
        ax.scatter(*starts[i], color=START_COLOR, s=60, edgecolors="black", depthshade=False, zorder=5)
        ax.scatter(*goals[i], color=GOAL_COLOR, s=140, marker="*", edgecolors="black", depthshade=False,
                   zorder=5)
        lo, hi = _equal_box_3d(ax, np.concatenate(drawn), column)
        # Each line's shadow on the floor: where a path passes the column is hard to see in 3-D alone.
        for line, color in shadows:
            ax.plot(line[:, 0], line[:, 1], np.full(len(line), lo[2]), "-", color=color, lw=0.8, alpha=0.35)
        if column is not None:
            _draw_column_3d(ax, column[0], min(column[1], hi[2]))
        _style_3d(ax, f"query {i}" if query_labels is None else query_labels[i])
    sm = plt.cm.ScalarMappable(norm=norm, cmap=DELTA_CMAP)
    cbar = fig.colorbar(sm, ax=axes, shrink=0.6, pad=0.1)
    cbar.set_label("preference Δ (0 risk-averse → 1 risk-tolerant)")
    fig.legend(handles=_legend_3d(flown is not None, column is not None), loc="lower center", ncol=5,
               fontsize=9, frameon=False, bbox_to_anchor=(0.45, 0.04))
    fig.suptitle(title, fontsize=11)
    return save_figure(fig, path)


def _style_3d(ax: Any, title: str) -> None:
    ax.view_init(elev=32, azim=-60)
    for set_label, axis in ((ax.set_xlabel, "x"), (ax.set_ylabel, "y"), (ax.set_zlabel, "z")):
        set_label(f"{axis} (m)", fontsize=8)
    ax.tick_params(labelsize=7)
    ax.set_title(title, fontsize=9)


def _legend_3d(flown: bool, column: bool) -> list[Any]:
    handles = [
        plt.Line2D([], [], marker="o", color=START_COLOR, mec="black", ms=8, ls="none", label="start"),
        plt.Line2D([], [], marker="*", color=GOAL_COLOR, mec="black", ms=13, ls="none", label="goal"),
        plt.Line2D([], [], marker="o", color="grey", ms=3, ls="--" if flown else "-",
                   label="planned waypoints" if flown else "decoded plan"),
    ]
    if flown:
        handles.append(plt.Line2D([], [], color="grey", lw=2.0, label="flown"))
    if column:
        handles.append(plt.Rectangle((0, 0), 1, 1, color="0.6", label="column"))
    return handles
