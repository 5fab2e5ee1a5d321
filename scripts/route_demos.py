"""Does a dataset demonstrate its map's route queries? Counts by Δ label, and what the collector would do.

    python scripts/route_demos.py --dataset data/four_obstacles --out results/point/route_demos.json
    python scripts/route_demos.py --dataset data/four_obstacles \
        --routes configs/routes/four_obstacles_demonstrated.yaml

For each route family (``configs/routes/<map>.yaml`` or ``--routes``) two things are measured:

* ``by_delta``: the training trajectories that go from the family's start box to its goal box, per Δ bin,
  and which passage they take (``momo_rl.evaluation.routes.route_demonstrations``);
* ``collector``: the route the collection's own grid Q-iteration takes on the family's route queries at
  each of the dataset's risk weights (``policies.grid_planner``, the weights of its ``meta.json``, or
  ``--weights``).

A family whose safe route is never demonstrated asks the planner to stitch a detour that no trajectory
shows; the evaluation's route bars read differently there. The result is merged into ``--out`` under
``<map>/<routes>`` (other entries kept) and printed.
"""

from __future__ import annotations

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
from momo_rl.data.dataset import load_dataset  # noqa: E402
from momo_rl.envs.maps import load_map  # noqa: E402
from momo_rl.evaluation.paths import map_geometry, polylines  # noqa: E402
from momo_rl.evaluation.routes import (  # noqa: E402
    LABELS,
    RouteFamily,
    classify,
    load_routes,
    route_demonstrations,
    sample_route_queries,
)
from momo_rl.io import merge_json, read_json_to_merge  # noqa: E402
from policies.grid_planner import GridPlanner  # noqa: E402


@dataclass
class RouteDemosConfig:
    dataset: str = ""  # required: dataset directory (its train split is counted)
    routes: str = ""  # route YAML (default: the dataset's map's configs/routes/<map>.yaml)
    bins: int = 5  # equal Δ bins of [0, 1]
    seed: int = 0  # route queries' seed (the evaluation's default)
    weights: list[float] = field(default_factory=list)  # collector risk weights (default: the dataset's)
    out: str = ""  # JSON to merge the result into (default: print only)

    def validate(self) -> None:
        if not self.dataset:
            raise ValueError("--dataset is required")
        if self.bins < 1:
            raise ValueError(f"--bins must be >= 1, got {self.bins}")


def collector_routes(planner: GridPlanner, family: RouteFamily, seed: int) -> dict[str, dict[str, float]]:
    """Route shares of the collection's greedy Q-iteration paths on the family's queries, per risk weight."""
    grid_map = planner.grid_map
    queries = sample_route_queries([family], map_geometry(grid_map).clearance, seed=seed)
    centres = grid_map.cell_centers()
    start = np.asarray(grid_map.xy_to_cell(queries.start))
    goal = np.asarray(grid_map.xy_to_cell(queries.goal))
    rng = np.random.default_rng(seed)
    out = {}
    for level, weight in enumerate(planner.risk_weights):
        cells = planner.paths(start, goal, np.full(len(start), level), rng)
        lines = [polylines(queries.start[i], centres[c[:, 0], c[:, 1]], queries.goal[i])
                 for i, c in enumerate(cells)]
        # a cell centre on a gate line is not a proper crossing: nudge the polyline off it
        labels = np.array([classify(line[None] + 1e-6, family)[0] for line in lines])
        out[f"{weight:g}"] = {name: float((labels == name).mean()) for name in LABELS}
    return out


def family_report(ds: Any, planner: GridPlanner | None, family: RouteFamily, cfg: RouteDemosConfig
                  ) -> dict[str, Any]:
    rows = route_demonstrations(ds.td["observation"].numpy(), ds.traj["start"].numpy(),
                                ds.traj["length"].numpy(), ds.traj["delta"].numpy(), family, cfg.bins)
    collector = collector_routes(planner, family, cfg.seed) if planner is not None else {}
    return {"by_delta": rows, "collector": collector}


def print_report(name: str, report: dict[str, Any]) -> None:
    print(f"{name}: start box -> goal box trajectories by delta label (risky / safe / other)")
    for row in report["by_delta"]:
        lo, hi = row["delta"]
        print(f"  [{lo:.1f}, {hi:.1f}]  {row['demonstrations']:5d} of {row['trajectories']:6d}   "
              f"{row['risky']} / {row['safe']} / {row['other']}")
    for weight, shares in report["collector"].items():
        print(f"  collector at risk weight {weight}: risky {shares['risky']:.0%}, safe {shares['safe']:.0%}, "
              f"other {shares['other']:.0%}")


def main(argv: Sequence[str] | None = None) -> int:
    parser = flag_parser(RouteDemosConfig, __doc__, prog="route_demos.py")
    for flag in ("--dataset", "--routes", "--out"):
        parser.add_argument(flag)
    parser.add_argument("--bins", type=int)
    parser.add_argument("--seed", type=int)
    parser.add_argument("--weights", type=float, nargs="+", help="collector risk weights to try")
    cfg = parse_command_line(RouteDemosConfig, parser, argv, list_flags(), "route_demos")
    if cfg.out:
        read_json_to_merge(cfg.out)  # refuse a corrupt --out before the work, not after it
    ds = load_dataset(cfg.dataset, split="train", verify=False)
    grid_map = load_map(ds.meta["map"])
    routes = cfg.routes or grid_map.name
    families = load_routes(routes)
    if not families:
        raise SystemExit(f"route_demos: no route families for {routes!r} (configs/routes/)")
    weights = cfg.weights or ds.meta.get("risk_weights") or []
    planner = GridPlanner(grid_map, weights) if weights else None  # Q-iteration once, for every family
    result = {f.name: family_report(ds, planner, f, cfg) for f in families}
    for name, report in result.items():
        print_report(name, report)
    if cfg.out:
        out = Path(cfg.out)
        command = "python scripts/route_demos.py " + " ".join(sys.argv[1:] if argv is None else argv)
        merge_json(out, (grid_map.name, Path(routes).stem), {"command": command, "families": result})
        print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main))
