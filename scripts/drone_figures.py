"""3-D figures of the Drone's plans: decoded plans by Δ, and the same plans flown round the column.

    python scripts/drone_figures.py --eval results/drone/momo-s0 --out results/drone/figures
    python scripts/drone_figures.py --eval runs/drone/eval --no-rollouts

Reads ``<eval>/plans.npz`` (written by ``evaluate`` on a Drone dataset) and writes under ``--out``:

- ``plans_3d.png``: the first ``--queries`` queries' decoded plans (start → waypoints → goal) of one method
  and training seed at six evenly spaced Δ of the grid, coloured by Δ, the column as a cylinder;
- ``rollouts_3d.png``: the same queries at Δ = 0, 0.5, 1, their plans through the ``geometry_detour``
  execution layer (legs through the column replaced by the tangent-and-arc path round it) and flown by
  the Drone's reference tracker (Lee SE(3) controller + waypoint follower, ``roll_out_drone``), the
  planned waypoints dashed, the flown paths solid.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from momo_rl.config import flag_parser, parse_command_line

ROLLOUT_DELTAS = (0.0, 0.5, 1.0)


def load_plans(npz: Path, method: str = "momo", seed: int = 0, queries: int = 4
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(deltas [K], starts [Q, 3], goals [Q, 3], plans [Q, K, n, 3]) of the first ``queries`` queries:
    the Drone's planning coordinates (positions) of ``method``'s ``seed``-th evaluated checkpoint."""
    from momo_rl.envs import get

    index = list(get("drone").plan_index)
    if not npz.is_file():
        raise SystemExit(f"drone_figures: {npz} not found (run evaluate on a Drone dataset first)")
    with np.load(npz) as z:
        key = f"{method}/seed{seed}/plans"
        if key not in z.files:
            known = sorted({k.rsplit("/", 1)[0] for k in z.files if k.endswith("/plans")})
            raise SystemExit(f"drone_figures: {npz} has no {key!r} (it has {', '.join(known)})")
        q = min(queries, len(z["query_start"]))
        return (z["deltas"].astype(np.float64), z["query_start"][:q][:, index].astype(np.float64),
                z["query_goal"][:q][:, index].astype(np.float64), z[key][:q][..., index].astype(np.float64))


def even_deltas(deltas: np.ndarray, count: int) -> np.ndarray:
    """Indices of ``count`` evenly spaced Δ of the grid (its ends included)."""
    return np.unique(np.round(np.linspace(0, len(deltas) - 1, min(count, len(deltas)))).astype(int))


def nearest_deltas(deltas: np.ndarray, wanted: Sequence[float]) -> np.ndarray:
    """Index of the grid's Δ nearest to each wanted value."""
    return np.array([int(np.argmin(np.abs(deltas - w))) for w in wanted])


def fly(starts: np.ndarray, goals: np.ndarray, plans: np.ndarray, deltas: np.ndarray
        ) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray]:
    """Each of the B plans [B, n, 3] through ``geometry_detour`` and flown from its start to its goal:
    (executed waypoints per plan, flown positions [T, 3] per plan, success [B])."""
    import torch

    from momo_rl.envs import get
    from momo_rl.evaluation.rollouts import RolloutConfig
    from momo_rl.evaluation.spec_rollouts import roll_out_drone
    from momo_rl.planning.execution import make_layer

    spec = get("drone")
    layer = make_layer("geometry_detour", None, spec=spec)
    waypoints, lengths = layer(torch.as_tensor(starts), torch.as_tensor(plans), torch.as_tensor(goals),
                               torch.as_tensor(deltas))
    r = roll_out_drone(spec, starts, waypoints.double().numpy(), goals, RolloutConfig())
    executed = [waypoints[b, : int(lengths[b])].double().numpy() for b in range(len(starts))]
    flown = [r.positions[b, : int(r.steps[b]) + 1].double().numpy() for b in range(len(starts))]
    return executed, flown, r.success.numpy()


def plans_figure(npz: Path, out: Path, method: str = "momo", seed: int = 0, queries: int = 4) -> Path:
    from momo_rl.envs import get
    from momo_rl.evaluation.plots import method_label, plot_plans_3d

    deltas, starts, goals, plans = load_plans(npz, method, seed, queries)
    pick = even_deltas(deltas, 6)
    world = get("drone").world
    return plot_plans_3d(out / "plans_3d.png", starts, goals, plans[:, pick], deltas[pick],
                         column=(world.theta, world.ceiling),
                         title=f"Drone: {method_label(method)} plans (seed {seed}) by preference Δ, decoded")


def rollouts_figure(npz: Path, out: Path, method: str = "momo", seed: int = 0, queries: int = 4
                    ) -> tuple[Path, dict[str, float]]:
    """rollouts_3d.png and the flights' facts (success rate, wall time)."""
    from momo_rl.envs import get
    from momo_rl.evaluation.plots import method_label, plot_plans_3d

    deltas, starts, goals, plans = load_plans(npz, method, seed, queries)
    pick = nearest_deltas(deltas, ROLLOUT_DELTAS)
    q, k = len(starts), len(pick)
    tic = time.perf_counter()
    executed, flown, success = fly(np.repeat(starts, k, 0), np.repeat(goals, k, 0),
                                   plans[:, pick].reshape(q * k, *plans.shape[2:]), np.tile(deltas[pick], q))
    wall_s = round(time.perf_counter() - tic, 1)
    facts = {"rollouts": q * k, "success": float(success.mean()), "wall_s": wall_s}
    world = get("drone").world
    labels = [f"query {i}: reached {int(success[i * k:(i + 1) * k].sum())}/{k}" for i in range(q)]
    path = plot_plans_3d(out / "rollouts_3d.png", starts, goals,
                         [executed[i * k:(i + 1) * k] for i in range(q)], deltas[pick],
                         column=(world.theta, world.ceiling),
                         flown=[flown[i * k:(i + 1) * k] for i in range(q)], query_labels=labels,
                         title=f"Drone: {method_label(method)} plans (seed {seed}) at Δ = 0, 0.5, 1 through "
                               "geometry_detour,"
                               " flown by the Lee SE(3) tracker")
    return path, facts


@dataclass
class FiguresConfig:
    """The script's options (``--config FILE``, ``key=value`` or the flags, which win over both)."""

    eval: str = ""  # required: an evaluate output folder holding plans.npz
    out: str = "results/drone/figures"
    method: str = "momo"
    seed_index: int = 0  # which evaluated checkpoint of the method
    queries: int = 4  # queries drawn (the first ones)
    rollouts: bool = True  # also rollouts_3d.png (--no-rollouts: false)

    def validate(self) -> None:
        if not self.eval:
            raise ValueError("the following arguments are required: --eval")
        if self.queries < 1:
            raise ValueError(f"--queries must be >= 1, got {self.queries}")


def build_parser() -> argparse.ArgumentParser:
    """The flags: a thin layer over :class:`FiguresConfig` (only the flags given are set)."""
    p = flag_parser(FiguresConfig, __doc__)
    p.add_argument("--eval", help="required: an evaluate output folder holding plans.npz")
    p.add_argument("--out", help="default results/drone/figures")
    p.add_argument("--method", help="default momo")
    p.add_argument("--seed-index", type=int, help="which evaluated checkpoint of the method (default 0)")
    p.add_argument("--queries", type=int, help="queries drawn (the first ones; default 4)")
    p.add_argument("--no-rollouts", action="store_true", help="only plans_3d.png (no flights)")
    return p


def flag_values(flags: argparse.Namespace) -> dict[str, Any]:
    """The :class:`FiguresConfig` keys the given flags set."""
    given = dict(vars(flags))
    if given.pop("no_rollouts", False):
        given["rollouts"] = False
    return given


def parse_args(argv: Sequence[str] | None = None) -> FiguresConfig:
    """The command line (flags, ``--config FILE``, ``key=value``) as a validated :class:`FiguresConfig`."""
    return parse_command_line(FiguresConfig, build_parser(), argv, flag_values, "drone_figures")


def main(argv: Sequence[str] | None = None) -> int:
    cfg = parse_args(argv)
    npz, out = Path(cfg.eval) / "plans.npz", Path(cfg.out)
    print(f"wrote {plans_figure(npz, out, cfg.method, cfg.seed_index, cfg.queries)}")
    if cfg.rollouts:
        path, facts = rollouts_figure(npz, out, cfg.method, cfg.seed_index, cfg.queries)
        print(f"wrote {path} ({facts['rollouts']} flights, success {facts['success']:.2f}, "
              f"{facts['wall_s']} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
