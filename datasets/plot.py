"""Draw a dataset: the map, its cost field and sampled trajectories coloured by Δ; Δ per risk level.

    python datasets/plot.py data/four_obstacles out=results/figures/four_obstacles_data.png
    python datasets/plot.py data/contour out=contour.png n_per_level=30 split=held

Left: the cost field δ(x, y) (grey obstacles on top), with ``n_per_level`` trajectories of every risk level
coloured by their Δ. Middle: the Δ distribution of each risk level (w_Δ). Right: each level's mean obstacle
clearance (proximity maps) or mean field cost (field maps), averaged per trajectory, with its spread.
A per-level summary (median Δ, median CVaR, mean clearance, mean cost) is printed as JSON.
"""

from __future__ import annotations

import io
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from momo_rl.cli_errors import run_cli  # noqa: E402
from momo_rl.config import ConfigError, config_help, load_config  # noqa: E402
from momo_rl.data.dataset import OfflineDataset, load_dataset  # noqa: E402
from momo_rl.envs.costs import obstacle_distance, risk_cost  # noqa: E402
from momo_rl.envs.maps import GridMap, load_map  # noqa: E402
from momo_rl.io import atomic_write_bytes  # noqa: E402


@dataclass
class PlotConfig:
    out: str = ""  # PNG path; default <dataset>/overview.png
    split: str = "train"
    n_per_level: int = 25  # trajectories drawn per risk level
    stats_per_level: int = 3000  # trajectories per level used for the clearance statistics (sampled)
    seed: int = 0
    dpi: int = 110

    def validate(self) -> None:
        if self.split not in ("train", "held"):
            raise ValueError(f"split must be train | held, got {self.split!r}")
        for name in ("n_per_level", "stats_per_level", "dpi"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")


def dataset_map(ds: OfflineDataset) -> GridMap:
    """The map a dataset was generated on (its recorded file, else its name)."""
    map_file = ds.meta.get("map_file")
    if map_file and Path(map_file).exists():
        return load_map(map_file)
    if "map" not in ds.meta:
        raise ValueError("dataset metadata names no map ('map' / 'map_file')")
    return load_map(ds.meta["map"])


def trajectory_slices(ds: OfflineDataset, ids: np.ndarray) -> list[slice]:
    starts = ds.traj["start"].numpy()
    lengths = ds.traj["length"].numpy()
    return [slice(int(starts[i]), int(starts[i] + lengths[i])) for i in ids]


def level_summary(ds: OfflineDataset, grid_map: GridMap, stats_per_level: int = 3000, seed: int = 0):
    """Per risk level: weight, count, Δ and CVaR quantiles, mean clearance and mean cost per trajectory."""
    rng = np.random.default_rng(seed)
    weights = ds.meta.get("risk_weights")
    level = ds.traj["risk_level"].numpy()
    delta = ds.traj["delta"].numpy()
    cvar = ds.traj["cvar"].numpy()
    obs = ds.td["observation"]
    rows: list[dict[str, Any]] = []
    for lv in np.unique(level):
        ids = np.flatnonzero(level == lv)
        sample = rng.choice(ids, size=min(stats_per_level, len(ids)), replace=False)
        clear, cost = [], []
        for sl in trajectory_slices(ds, sample):
            xy = obs[sl, :2].double().numpy()
            clear.append(float(obstacle_distance(xy, grid_map).mean()))
            cost.append(float(risk_cost(xy, grid_map).mean()))
        w = float(weights[int(lv)]) if weights is not None and float(lv).is_integer() else float(lv)
        rows.append(
            {
                "level": int(lv),
                "risk_weight": w,
                "trajectories": int(len(ids)),
                "delta_q25": float(np.quantile(delta[ids], 0.25)),
                "delta_median": float(np.median(delta[ids])),
                "delta_q75": float(np.quantile(delta[ids], 0.75)),
                "cvar_median": float(np.median(cvar[ids])),
                "mean_clearance": float(np.mean(clear)),
                "clearance_std": float(np.std(clear)),
                "mean_cost": float(np.mean(cost)),
                "cost_std": float(np.std(cost)),
                "mean_length": float(ds.traj["length"].numpy()[ids].mean()),
            }
        )
    return sorted(rows, key=lambda r: r["risk_weight"])


def cost_image(grid_map: GridMap, pixels_per_cell: int = 8) -> tuple[np.ndarray, list[float]]:
    x0, x1, y0, y1 = grid_map.extent
    h, w = grid_map.shape
    xs = np.linspace(x0, x1, w * pixels_per_cell)
    ys = np.linspace(y1, y0, h * pixels_per_cell)
    xy = np.stack(np.meshgrid(xs, ys), -1)
    return np.asarray(risk_cost(xy, grid_map)), [x0, x1, y0, y1]


def _draw_trajectories(fig: Any, ax: Any, ds: OfflineDataset, grid_map: GridMap, cfg: PlotConfig) -> None:
    """The map's cost field and walls with ``cfg.n_per_level`` trajectories per level, coloured by Δ."""
    rng = np.random.default_rng(cfg.seed)
    level = ds.traj["risk_level"].numpy()
    delta = ds.traj["delta"].numpy()
    obs = ds.td["observation"]
    img, extent = cost_image(grid_map)
    field = ax.imshow(img, extent=extent, origin="upper", cmap="YlOrBr", vmin=0, vmax=1.3)
    occ = np.ma.masked_where(~grid_map.occupancy, np.ones(grid_map.shape))
    walls = matplotlib.colors.ListedColormap(["#2b2b33"])
    ax.imshow(occ, extent=extent, origin="upper", cmap=walls, interpolation="nearest")
    cmap = plt.get_cmap("coolwarm")
    drawn = []
    for lv in np.unique(level):
        ids = np.flatnonzero(level == lv)
        drawn.extend(rng.choice(ids, min(cfg.n_per_level, len(ids)), replace=False).tolist())
    drawn = np.asarray(drawn)[np.argsort(delta[drawn])]  # risk-tolerant on top
    for i, sl in zip(drawn, trajectory_slices(ds, drawn)):
        xy = obs[sl, :2].numpy()
        ax.plot(xy[:, 0], xy[:, 1], color=cmap(float(delta[i])), lw=0.9, alpha=0.85)
        ax.plot(*xy[0], "o", ms=2.5, color=cmap(float(delta[i])))
        ax.plot(*xy[-1], "x", ms=3.5, color=cmap(float(delta[i])))
    sm = plt.cm.ScalarMappable(cmap=cmap, norm=plt.Normalize(0, 1))
    fig.colorbar(sm, ax=ax, fraction=0.046, pad=0.02, label="Δ (trajectory preference label)")
    bar = fig.colorbar(
        field, ax=ax, orientation="horizontal", fraction=0.04, pad=0.1, label="per-step cost δ"
    )
    bar.ax.set_xlim(0, 1)  # δ ≤ 1; the colour scale runs further so that δ = 1 stays distinct from the walls
    ax.set_aspect("equal")
    ax.set_xlim(extent[0], extent[1])
    ax.set_ylim(extent[2], extent[3])
    ax.set_title(f"{grid_map.name}: {len(drawn)} trajectories (o start, x goal), colour = Δ")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def _draw_delta_histograms(ax: Any, ds: OfflineDataset, summary: list[dict[str, Any]],
                           level_colors: np.ndarray) -> None:
    """Δ's distribution per risk level, with its median."""
    level = ds.traj["risk_level"].numpy()
    delta = ds.traj["delta"].numpy()
    bins = np.linspace(0, 1, 21)
    for row, c in zip(summary, level_colors):
        d = delta[level == row["level"]]
        ax.hist(d, bins=bins, density=True, histtype="stepfilled", alpha=0.3, color=c)
        ax.hist(
            d,
            bins=bins,
            density=True,
            histtype="step",
            lw=1.8,
            color=c,
            label=f"w = {row['risk_weight']:g}: median {row['delta_median']:.2f} (n={row['trajectories']})",
        )
        ax.axvline(row["delta_median"], color=c, ls="--", lw=1.2)
    ax.set_xlabel("Δ")
    ax.set_ylabel("density")
    ax.set_title("Δ per risk level (dashed: medians)")
    ax.set_ylim(0, ax.get_ylim()[1] * 1.3)  # room for the legend
    ax.legend(fontsize=8, loc="upper left", framealpha=0.9)


def _draw_level_bars(ax: Any, grid_map: GridMap, summary: list[dict[str, Any]], level_colors: np.ndarray
                     ) -> None:
    """Per risk level, the per-trajectory mean clearance (proximity cost) or field cost, ±1 sd."""
    proximity = grid_map.cost == "proximity"
    key, err, label = (
        ("mean_clearance", "clearance_std", "mean obstacle clearance d_o [m]")
        if proximity
        else ("mean_cost", "cost_std", "mean field cost δ")
    )
    xs = np.arange(len(summary))
    ax.bar(xs, [r[key] for r in summary], yerr=[r[err] for r in summary], color=level_colors, capsize=4)
    ax.set_xticks(xs, [f"w = {r['risk_weight']:g}" for r in summary])
    ax.set_ylabel(label)
    ax.set_title("per-trajectory mean, by risk level (±1 sd)")


def plot_dataset(
    ds: OfflineDataset, grid_map: GridMap, cfg: PlotConfig
) -> tuple[bytes, list[dict[str, Any]]]:
    summary = level_summary(ds, grid_map, cfg.stats_per_level, cfg.seed)
    fig, axes = plt.subplots(1, 3, figsize=(17, 5.6), gridspec_kw={"width_ratios": [1.25, 1, 0.8]})
    level_colors = plt.get_cmap("viridis")(np.linspace(0.1, 0.9, len(summary)))
    _draw_trajectories(fig, axes[0], ds, grid_map, cfg)
    _draw_delta_histograms(axes[1], ds, summary, level_colors)
    _draw_level_bars(axes[2], grid_map, summary, level_colors)
    fig.suptitle(
        f"dataset {ds.path.name if ds.path else ''} [{ds.split}]: {len(ds):,} transitions, "
        f"{ds.num_trajectories:,} trajectories, θ = {grid_map.theta:g} m, cost = {grid_map.cost}"
    )
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=cfg.dpi)
    plt.close(fig)
    return buf.getvalue(), summary


def main(argv: list[str] | None = None) -> int:
    """The command line; a user error is one line on stderr and exit code 2 (``--debug``: traceback)."""
    return run_cli(_main, argv, user_errors=(ValueError, FileNotFoundError))


def _main(argv: list[str]) -> int:
    if "-h" in argv or "--help" in argv:
        print(config_help(PlotConfig, __doc__).replace(
            "usage: --config FILE [--config FILE ...]", "usage: datasets/plot.py DATASET_DIR"))
        return 0
    paths = [a for a in argv if "=" not in a]
    if len(paths) != 1:
        raise ConfigError("usage: datasets/plot.py DATASET_DIR [out=FILE.png] [split=train] [n_per_level=25]")
    cfg = load_config(PlotConfig, overrides=[a for a in argv if "=" in a])
    out = Path(cfg.out) if cfg.out else Path(paths[0]) / "overview.png"
    if out.is_dir():
        raise ConfigError(f"out={out} is a directory (give a file name, e.g. out={out / 'overview.png'})")
    torch.set_num_threads(1)
    ds = load_dataset(paths[0], split=cfg.split)
    grid_map = dataset_map(ds)
    png, summary = plot_dataset(ds, grid_map, cfg)
    atomic_write_bytes(out, png)
    print(json.dumps({"figure": str(out), "levels": summary}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
