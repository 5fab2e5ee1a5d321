"""A fixed, seeded set of start–goal planning queries drawn from the held-out trajectories.

A query is a held-out trajectory τ: start τ[0], goal τ[−1] (the state after its last step), and its own Δ.
The same set serves the cost-vs-Δ curves (planned at every Δ of the grid) and IvI's waypoint-error
protocol (planned at τ's own Δ and compared with τ's states), so both metrics see the same pairs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor


@dataclass
class QuerySet:
    """Queries q = 0..Q−1: ``trajectory`` [Q] (row in the held-out ``traj`` table), ``start``/``goal``
    [Q, obs_dim], ``delta`` [Q] (the trajectory's own Δ), ``length`` [Q] (steps)."""

    trajectory: np.ndarray
    start: Tensor
    goal: Tensor
    delta: Tensor
    length: np.ndarray
    seed: int
    candidates: int

    def __len__(self) -> int:
        return int(self.trajectory.shape[0])

    def to(self, device: torch.device | str) -> QuerySet:
        return QuerySet(
            self.trajectory,
            self.start.to(device),
            self.goal.to(device),
            self.delta.to(device),
            self.length,
            self.seed,
            self.candidates,
        )


def trajectory_states(dataset: Any, index: int) -> Tensor:
    """τ as [length + 1, obs_dim]: every observation of held-out trajectory ``index`` and the final state."""
    start = int(dataset.traj["start"][index])
    length = int(dataset.traj["length"][index])
    obs = dataset.td["observation"][start : start + length]
    last = dataset.td["next", "observation"][start + length - 1]
    return torch.cat([obs, last[None]])


def sample_queries(
    dataset: Any,
    count: int,
    seed: int = 0,
    min_length: int = 1,
    grid_map: Any | None = None,
    device: torch.device | str = "cpu",
) -> QuerySet:
    """``count`` distinct held-out trajectories (seeded) with at least ``min_length`` steps whose start and
    goal lie in free cells of ``grid_map`` (when given); fewer when fewer qualify, none → ``ValueError``."""
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValueError(f"the number of queries must be a positive int, got {count!r}")
    starts = dataset.traj["start"].cpu().numpy().astype(np.int64)
    lengths = dataset.traj["length"].cpu().numpy().astype(np.int64)
    obs = dataset.td["observation"]
    next_obs = dataset.td["next", "observation"]
    ok = lengths >= min_length
    if grid_map is not None:
        first_xy = obs[torch.as_tensor(starts)][:, :2].cpu().numpy()
        last_xy = next_obs[torch.as_tensor(starts + lengths - 1)][:, :2].cpu().numpy()
        ok &= grid_map.is_free(first_xy) & grid_map.is_free(last_xy)
    candidates = np.flatnonzero(ok)
    if candidates.size == 0:
        raise ValueError(
            f"no held-out trajectory qualifies as a query (length >= {min_length} steps"
            + (", start and goal in free cells)" if grid_map is not None else ")")
        )
    rng = np.random.default_rng(seed)
    chosen = np.sort(rng.choice(candidates, size=min(count, candidates.size), replace=False))
    idx = torch.as_tensor(chosen)
    return QuerySet(
        trajectory=chosen,
        start=obs[torch.as_tensor(starts[chosen])].to(device, torch.float32),
        goal=next_obs[torch.as_tensor(starts[chosen] + lengths[chosen] - 1)].to(device, torch.float32),
        delta=dataset.traj["delta"][idx].reshape(-1).to(device, torch.float32),
        length=lengths[chosen],
        seed=seed,
        candidates=int(candidates.size),
    )
