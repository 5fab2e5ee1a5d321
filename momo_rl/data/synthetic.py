"""Small synthetic trajectories in the dataset layout, for tests and benchmarks that need no simulator."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor


def random_walk_transitions(
    n_traj: int,
    min_length: int = 5,
    max_length: int = 60,
    obs_dim: int = 4,
    action_dim: int = 2,
    n_levels: int = 3,
    seed: int = 0,
    device: str | torch.device = "cpu",
) -> tuple[TensorDict, Tensor]:
    """Random-walk trajectories with costs that grow with the risk level; returns (transitions [N], risk [E]).

    Trajectory e has a uniform random length in [min_length, max_length] and risk level ``e % n_levels``;
    its per-step cost is zero on most steps and ``Uniform(0, 1)·(level + 1) / n_levels`` on a random 20 %, so
    higher levels get higher CVaRs on average. The layout is exactly what ``write_dataset`` expects.
    """
    if n_traj < 1 or not 1 <= min_length <= max_length:
        raise ValueError(f"need n_traj >= 1 and 1 <= min_length <= max_length, got {n_traj}, {min_length}, "
                         f"{max_length}")
    g = torch.Generator().manual_seed(seed)
    lengths = torch.randint(min_length, max_length + 1, (n_traj,), generator=g)
    n = int(lengths.sum())
    episode = torch.repeat_interleave(torch.arange(n_traj), lengths)
    level = torch.arange(n_traj) % n_levels
    action = torch.rand(n, action_dim, generator=g) * 2 - 1
    # States: per trajectory a random start plus the running sum of its actions (padded to obs_dim).
    starts = torch.cumsum(lengths, 0) - lengths
    step = torch.zeros(n, obs_dim)
    step[:, : min(action_dim, obs_dim)] = 0.1 * action[:, : min(action_dim, obs_dim)]
    path = torch.cumsum(step, 0)
    path = path - torch.repeat_interleave(path[starts] - step[starts], lengths, dim=0)
    origin = torch.randn(n_traj, obs_dim, generator=g)
    states = torch.repeat_interleave(origin, lengths, dim=0) + path  # state after each step
    obs = torch.cat([origin[:1], states[:-1]])
    obs[starts] = origin
    risky = torch.rand(n, generator=g) < 0.2
    cost = torch.where(risky, torch.rand(n, generator=g) * (level[episode] + 1).float() / n_levels, 0.0)
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[starts + lengths - 1] = True
    td = TensorDict(
        {"observation": obs, "action": action, "episode": episode,
         "next": {"observation": states, "cost": cost[:, None], "done": done}},
        batch_size=[n],
    )
    return td.to(device), level.to(torch.float32).to(device)
