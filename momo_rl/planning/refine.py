"""Plan repair for execution: replace each leg that cuts through an obstacle by a demonstrated passage.

A decoded plan is a list of held-out states, and nearest-neighbour decoding does not know about walls: two
consecutive waypoints can sit on either side of an obstacle (plans were seen to jump ≈ 3 m across
a block). A tracker that steers straight at the next waypoint then presses against the wall until the
rollout's step budget runs out. :func:`refine_plans` checks every leg (start → w_1 → … → w_n → goal)
against the map, and replaces a leg a → b whose straight segment comes closer than ``clearance`` to an
obstacle by the shortest *demonstrated* passage: a stretch τ[i..j] of one held-out trajectory that starts
within ``radius`` of a and ends within ``radius`` of b, among the passages whose trajectory Δ is within
``delta_tolerance`` of the best match to the plan's Δ, kept every ``spacing`` metres. A leg with no such
passage is tried again with twice the radius, up to ``max_radius`` (on the four-obstacle map, legs
jumping a 2 m block often have demonstrations going round it only a little farther than 0.5 m from their
ends); the connecting legs this leaves are checked, and repaired, in the next round. (Matching Δ first
matters: on the four-obstacle map no passage within ±0.15 of Δ exists for about half the blocked legs of
plans at Δ ≤ 0.2; taking the shortest of all passages there executed cautious plans along risky ones.)
Held-out trajectories are collision-free, and the passage is chosen at the plan's preference, so the
repaired plan keeps both the route the plan chose and its risk attitude; the map only says *which* legs
need it. A leg with no passage is left as it is.

Why not ask the representation instead: the Gauss-Markov posterior between a leg's two ends decodes to
one of those ends (measured on the four-obstacle model: ψ_Δ puts states on both sides of a 2 m block
0.2–2.7 apart in latent space with no held-out state in between), so latent bisection cannot split them.

This is for execution only: the paper's open-loop metrics are computed on the unrefined plans.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import Tensor

from momo_rl.envs.costs import segment_clearance

__all__ = ["Demonstrations", "PlanRepair", "RefineConfig", "RefinedPlans", "refine_plans"]


@dataclass
class RefineConfig:
    # metres: a leg is feasible when its straight segment stays this far from every obstacle surface
    # (0.1 = the Point agent's radius: the ball passes without touching)
    clearance: float = 0.1
    radius: float = 0.5  # metres: a passage starts and ends this close to the leg's two ends
    # a leg with no passage that close is tried again at twice the radius, up to this (≤ radius: never); the
    # shorter connecting legs this leaves (a → τ[i], τ[j] → b) are checked in the next round
    max_radius: float = 1.0
    delta_tolerance: float = 0.15  # passages with |Δ_τ − Δ| at most this above the best-matching one
    spacing: float = 0.5  # metres of path between the passage states kept as waypoints
    rounds: int = 3  # legs still blocked after a round (e.g. a → τ[i]) are tried again, this many times
    goal_dims: tuple[int, int] = (0, 1)  # observation dims that are the map position

    def validate(self) -> None:
        if not self.clearance >= 0:
            raise ValueError(f"clearance must be >= 0 metres, got {self.clearance}")
        if not (self.radius > 0 and self.spacing > 0):
            raise ValueError(f"radius and spacing must be > 0 metres, got {self.radius}, {self.spacing}")
        if not self.max_radius >= 0:
            raise ValueError(f"max_radius must be >= 0 metres (<= radius: no wider retry), "
                             f"got {self.max_radius}")
        if not 0 <= self.delta_tolerance <= 1:
            raise ValueError(f"delta_tolerance must be in [0, 1], got {self.delta_tolerance}")
        if self.rounds < 0:
            raise ValueError(f"rounds must be >= 0, got {self.rounds}")


@dataclass
class Demonstrations:
    """Held-out trajectories, row-contiguous: ``observation`` [M, obs_dim], ``delta`` [M] (each row's
    trajectory Δ) and ``episode`` [M] (equal on a trajectory's consecutive rows)."""

    observation: Tensor
    delta: Tensor
    episode: Tensor

    def __post_init__(self) -> None:
        m = self.observation.shape[0]
        if self.observation.dim() != 2 or self.delta.shape != (m,) or self.episode.shape != (m,) or m == 0:
            raise ValueError(
                f"need observation [M, obs], delta [M], episode [M] with M > 0, got "
                f"{tuple(self.observation.shape)}, {tuple(self.delta.shape)}, {tuple(self.episode.shape)}"
            )
        starts = torch.ones(m, dtype=torch.bool, device=self.episode.device)
        starts[1:] = self.episode[1:] != self.episode[:-1]
        if int(starts.sum()) != int(self.episode.unique().numel()):
            raise ValueError("demonstrations must keep each trajectory's rows contiguous")

    @classmethod
    def from_dataset(cls, dataset: Any, device: torch.device | str = "cpu") -> Demonstrations:
        """The demonstrations of a loaded split (``momo_rl.data.dataset.load_dataset``)."""
        td = dataset.td
        return cls(
            observation=td["observation"].to(device, torch.float32),
            delta=td["delta"].reshape(-1).to(device, torch.float32),
            episode=td["episode"].reshape(-1).to(device),
        )


@dataclass
class RefinedPlans:
    """Repaired plans, padded: ``waypoints`` [B, N, obs_dim] (a short plan repeats its last waypoint),
    ``lengths`` [B] real waypoints, ``inserted`` [B] waypoints added, ``blocked_before``/``blocked_after``
    [B] legs closer than the clearance before and after."""

    waypoints: Tensor
    lengths: Tensor
    inserted: Tensor
    blocked_before: Tensor
    blocked_after: Tensor


def _blocked(plans: list[Tensor], grid_map: Any, cfg: RefineConfig) -> list[Tensor]:
    """Per plan (its states, start and goal included): [L - 1] bool, leg i → i+1 closer than clearance."""
    dims = list(cfg.goal_dims)
    a = torch.cat([p[:-1, dims] for p in plans])
    b = torch.cat([p[1:, dims] for p in plans])
    bad = segment_clearance(a, b, grid_map) < cfg.clearance
    return list(bad.split([len(p) - 1 for p in plans]))


def _passage(
    demos: Demonstrations, xy: Tensor, a: Tensor, b: Tensor, delta: float, cfg: RefineConfig, radius: float
) -> Tensor | None:
    """The kept states [k, obs_dim] of the shortest passage τ[i..j] from within ``radius`` of a to within
    ``radius`` of b, or None."""
    near_a = ((xy - a).norm(dim=-1) <= radius).nonzero().flatten()  # sorted rows
    near_b = ((xy - b).norm(dim=-1) <= radius).nonzero().flatten()
    if near_a.numel() == 0 or near_b.numel() == 0:
        return None
    # for each row j near b, the last row i < j near a; a passage when both lie on one trajectory
    pos = torch.searchsorted(near_a, near_b) - 1
    ok = pos >= 0
    i, j = near_a[pos.clamp_min(0)][ok], near_b[ok]
    same = demos.episode[i] == demos.episode[j]
    i, j = i[same], j[same]
    if i.numel() == 0:
        return None
    gap = (demos.delta[j] - delta).abs()
    close = gap <= gap.min() + cfg.delta_tolerance  # the passages that best match the plan's Δ
    i, j = i[close], j[close]
    best = int(torch.argmin(j - i))
    rows = torch.arange(int(i[best]), int(j[best]) + 1, device=xy.device)
    path = xy[rows]
    along = torch.cat([path.new_zeros(1), (path[1:] - path[:-1]).norm(dim=-1).cumsum(0)])
    marks = torch.searchsorted(along, torch.arange(0.0, float(along[-1]), cfg.spacing, device=xy.device))
    keep = torch.unique(torch.cat([marks, marks.new_tensor([len(rows) - 1])]))  # sorted, ends included
    return demos.observation[rows[keep]]


def _checked_preference(start: Tensor, waypoints: Tensor, goal: Tensor, preference: Tensor,
                        demonstrations: Demonstrations) -> Tensor:
    """``preference`` as [B], once the shapes of the plans, the preference and the demonstrations agree."""
    if (
        waypoints.dim() != 3
        or start.shape != goal.shape
        or start.shape != (waypoints.shape[0], waypoints.shape[2])
    ):
        raise ValueError(
            f"need start, goal [B, obs] and waypoints [B, n, obs]: {tuple(start.shape)}, "
            f"{tuple(goal.shape)}, {tuple(waypoints.shape)}"
        )
    if demonstrations.observation.shape[1] != start.shape[1]:
        raise ValueError(
            f"demonstrations have observations of size {demonstrations.observation.shape[1]}, plans "
            f"{start.shape[1]}"
        )
    preference = preference.reshape(-1)
    if preference.shape[0] != start.shape[0]:
        raise ValueError(f"preference must have {start.shape[0]} values, got {preference.shape[0]}")
    return preference


def _widening_passage(demonstrations: Demonstrations, xy: Tensor, a: Tensor, b: Tensor, preference: float,
                      cfg: RefineConfig) -> Tensor | None:
    """:func:`_passage` at radius, 2 × radius, ... up to ``max_radius``: the first that finds one."""
    radius = cfg.radius
    while True:
        extra = _passage(demonstrations, xy, a, b, preference, cfg, radius)
        if extra is not None or radius >= cfg.max_radius:
            return extra
        radius = min(2 * radius, cfg.max_radius)


def refine_plans(
    start: Tensor,
    waypoints: Tensor,
    goal: Tensor,
    preference: Tensor,
    demonstrations: Demonstrations,
    grid_map: Any,
    config: RefineConfig | None = None,
) -> RefinedPlans:
    """Repair B plans: start, goal [B, obs_dim], waypoints [B, n, obs_dim], preference [B] (each plan's Δ)."""
    cfg = config or RefineConfig()
    cfg.validate()
    preference = _checked_preference(start, waypoints, goal, preference, demonstrations)
    dims = list(cfg.goal_dims)
    device = demonstrations.observation.device
    xy = demonstrations.observation[:, dims]
    plans = [
        torch.cat([s[None], w, g[None]]).to(device, torch.float32) for s, w, g in zip(start, waypoints, goal)
    ]
    blocked = _blocked(plans, grid_map, cfg)
    before = torch.stack([b.sum() for b in blocked])
    tried: set[tuple[float, ...]] = set()  # legs (plan, then both ends) that have no passage
    for _ in range(cfg.rounds):
        changed = False
        for k, bad in enumerate(blocked):
            if not bad.any():
                continue
            pieces = [plans[k][:1]]
            for leg in range(len(plans[k]) - 1):
                a, b = plans[k][leg], plans[k][leg + 1]
                key = (k, *a[dims].tolist(), *b[dims].tolist())
                if bad[leg] and key not in tried:
                    extra = _widening_passage(demonstrations, xy, a[dims], b[dims], float(preference[k]), cfg)
                    if extra is None:
                        tried.add(key)
                    else:
                        pieces.append(extra)
                        changed = True
                pieces.append(plans[k][leg + 1 : leg + 2])
            plans[k] = torch.cat(pieces)
        if not changed:
            break
        blocked = _blocked(plans, grid_map, cfg)
    after = torch.stack([b.sum() for b in blocked])
    lengths = torch.tensor([len(p) - 2 for p in plans])
    n_max = int(lengths.max())
    out = torch.stack([torch.cat([p[1:-1], p[-2:-1].expand(n_max - len(p) + 2, -1)]) for p in plans])
    return RefinedPlans(
        waypoints=out.to(waypoints.device),
        lengths=lengths,
        inserted=lengths - waypoints.shape[1],
        blocked_before=before.cpu(),
        blocked_after=after.cpu(),
    )


class PlanRepair(TensorDictModuleBase):
    """:func:`refine_plans` as a TensorDict module, to chain after ``MoMoPlanner``:

    in_keys observation, goal [B, obs_dim], preference [B] or [B, 1], waypoints [B, n, obs_dim] →
    out_keys waypoints [B, N, obs_dim] (N ≥ n, padded with each plan's last waypoint) and
    waypoints_length [B] (the real waypoints of each plan).
    """

    def __init__(
        self, demonstrations: Demonstrations, grid_map: Any, config: RefineConfig | None = None
    ) -> None:
        super().__init__()
        self.demonstrations, self.grid_map = demonstrations, grid_map
        self.config = config or RefineConfig()
        self.config.validate()
        self.in_keys = ["observation", "goal", "preference", "waypoints"]
        self.out_keys = ["waypoints", "waypoints_length"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims != 1:
            raise ValueError(f"PlanRepair needs one batch dim [B], got batch size {tensordict.batch_size}")
        out = refine_plans(
            tensordict.get("observation"),
            tensordict.get("waypoints"),
            tensordict.get("goal"),
            tensordict.get("preference").reshape(-1),
            self.demonstrations,
            self.grid_map,
            self.config,
        )
        tensordict.set("waypoints", out.waypoints)  # replaces the [B, n] entry by the longer [B, N]
        tensordict.set("waypoints_length", out.lengths.to(out.waypoints.device))
        return tensordict
