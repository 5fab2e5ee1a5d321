"""Does the critic know which passage a preference takes? Log-ratios of passage crossings across Δ, and
where a planner's waypoints fall.

The deformation analysis (:mod:`momo_rl.analysis`) asks whether ψ_Δ's geometry moves with Δ as a whole.
A route choice hangs on a few transitions only: the ones through a map's passages. This asks the learned
critic about exactly those. Every dataset trajectory that crosses one of a route family's gates gives a
pair (s, s⁺) = (the state ``offset`` steps before the crossing, the state ``offset`` steps after), grouped
by the kind of gate ("risky" or "safe"). For each pair and each Δ of a grid the InfoNCE critic's estimate
of the density ratio is

    r_Δ(s, s⁺) = f_Δ(s, s⁺) − log mean_j exp f_Δ(s, m_j),   f_Δ(s, x) = −½‖A_Δ ψ_Δ(s) − ψ_Δ(x)‖²,

with m_j a seeded sample of the split's states (draws from the marginal over futures). It estimates
log p(s⁺ | s, Δ) / p(s⁺) up to the one-batch bias of InfoNCE. When the data take a passage only at high
Δ (the risky door of a route map), a critic that knows it gives the crossing a higher r at Δ = 1 than at
Δ = 0: its ``contrast`` r_1 − r_0 is positive, by as many nats as the data's odds. An unconditioned
representation (IvI) is the control: its contrast is exactly 0.

A route choice compares the passages at one Δ, so the family's headline is
``risky_minus_safe_contrast``: how much more the risky crossing gains from Δ = 0 to Δ = 1 than the safe
one (a preference-wide shift of every transition's score moves both alike and cancels here).

Only the critic and the states enter; the trajectories' Δ labels are reported beside the result
(``label_mean``, ``label_share_by_bin``), never used to compute it.

What the planner makes of it: :func:`waypoints_near_gates` is the share of plans' waypoints within a
radius of a gate, per Δ. A critic can say "rare under this Δ" only as a latent distance; a planner that
reads latent distance as time puts more waypoints into a passage that got longer, not fewer.
:func:`route_margins` prices both routes of every route query under the support-graph planner (each
route's least path energy, the other route's gates closed), so a route choice that goes the wrong way can
be traced to the passage's own edges or to the many more edges of the longer route.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from torch import Tensor, nn

from momo_rl.evaluation.open_loop import route_observations
from momo_rl.evaluation.routes import RouteFamily, RouteQueries, crosses
from momo_rl.planning.support_graph import GraphPlanner
from momo_rl.preference import check_delta

KINDS = ("risky", "safe")
LABEL_BINS = 5  # the crossings' Δ labels are reported as shares of 5 equal bins of [0, 1]


@dataclass(frozen=True)
class PassageProtocol:
    """``offset`` steps either side of a crossing; ``negatives`` marginal states for the normaliser; at most
    ``max_trajectories`` trajectories (a seeded subset) are searched for crossings."""

    offset: int = 10
    negatives: int = 2048
    max_trajectories: int = 8000
    seed: int = 0

    def validate(self) -> None:
        for name in ("offset", "negatives", "max_trajectories"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"passage {name} must be an int >= 1, got {value!r}")


@dataclass
class PassagePairs:
    """Rows [P] of the anchors and futures of one gate kind's crossings, and their trajectories' Δ [P]."""

    anchor: np.ndarray
    future: np.ndarray
    label: np.ndarray


def crossing_steps(positions: np.ndarray, gates: np.ndarray) -> np.ndarray:
    """Steps t [C] whose leg positions[t] → positions[t + 1] crosses one of ``gates`` [G, 2, 2]."""
    if len(positions) < 2 or len(gates) == 0:
        return np.zeros(0, dtype=np.int64)
    legs = np.stack([positions[:-1], positions[1:]], axis=1)  # [L - 1, 2, 2]: each leg a 2-vertex path
    return np.flatnonzero(crosses(legs, gates))


def passage_pairs(positions: np.ndarray, starts: np.ndarray, lengths: np.ndarray, labels: np.ndarray,
                  family: RouteFamily, protocol: PassageProtocol) -> dict[str, PassagePairs]:
    """The (anchor, future) rows of every crossing of the family's risky and safe gates.

    ``positions`` [N, 2] are the steps' planning positions, ``starts`` / ``lengths`` / ``labels`` [E] each
    trajectory's first row, length and Δ. A crossing counts when both ends lie inside its trajectory."""
    rng = np.random.default_rng(protocol.seed)
    order = rng.permutation(len(starts))[: protocol.max_trajectories]
    found: dict[str, list[tuple[int, int, float]]] = {kind: [] for kind in KINDS}
    k = protocol.offset
    for e in np.sort(order):
        s0, n = int(starts[e]), int(lengths[e])
        path = positions[s0 : s0 + n]
        for kind in KINDS:
            for t in crossing_steps(path, getattr(family, kind)):
                if t - k >= 0 and t + k < n:
                    found[kind].append((s0 + int(t) - k, s0 + int(t) + k, float(labels[e])))
    out = {}
    for kind, rows in found.items():
        table = np.asarray(rows, dtype=np.float64).reshape(-1, 3)
        out[kind] = PassagePairs(table[:, 0].astype(np.int64), table[:, 1].astype(np.int64), table[:, 2])
    return out


def log_ratios(representation: nn.Module, anchor: Tensor, future: Tensor, negatives: Tensor,
               deltas: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """r_Δ = f_Δ − log-normaliser of each pair (module docstring) at each Δ, as (f [D, P], normaliser [D, P])
    (float64): whether Δ moves the pair's own score (the latent geometry between s and s⁺) or the anchor's
    normaliser (how close ψ_Δ(s) lies to the states at large)."""
    energy, normaliser = np.zeros((2, len(deltas), anchor.shape[0]))
    d = int(representation.latent_dim)
    with torch.no_grad():
        for i, delta in enumerate(deltas):
            psi = representation.encoder_at(float(delta))
            A = representation.transition(torch.tensor(float(delta))).reshape(d, d)
            phi = psi(anchor).double() @ A.double().T
            energy[i] = (-0.5 * (phi - psi(future).double()).square().sum(-1)).cpu().numpy()
            negative = -0.5 * torch.cdist(phi, psi(negatives).double()).square()
            normaliser[i] = (torch.logsumexp(negative, dim=1) - math.log(negatives.shape[0])).cpu().numpy()
    return energy, normaliser


def passage_log_ratios(representation: nn.Module, obs: Tensor, starts: Any, lengths: Any, labels: Any,
                       family: RouteFamily, deltas: list[float], protocol: PassageProtocol | None = None,
                       plan_index: tuple[int, int] = (0, 1)) -> dict[str, Any]:
    """The passage analysis of one route family on a dataset split (its ``obs`` [N, obs_dim] and per
    trajectory ``starts``, ``lengths``, Δ ``labels``) as a JSON-ready dict, one entry per gate kind."""
    protocol = protocol or PassageProtocol()
    protocol.validate()
    check_delta(list(deltas), "deltas")
    if obs.dim() != 2 or obs.shape[1] != representation.obs_dim:
        raise ValueError(f"obs must have shape [N, {representation.obs_dim}], got {tuple(obs.shape)}")
    positions = obs[:, list(plan_index)].cpu().numpy()
    pairs = passage_pairs(positions, np.asarray(starts), np.asarray(lengths), np.asarray(labels), family,
                          protocol)
    g = torch.Generator().manual_seed(protocol.seed)
    negatives = obs[torch.randint(0, obs.shape[0], (protocol.negatives,), generator=g)].float()
    result: dict[str, Any] = {"family": family.name, "deltas": [float(d) for d in deltas],
                              "protocol": asdict(protocol)}
    for kind, p in pairs.items():
        entry: dict[str, Any] = {"pairs": int(len(p.anchor))}
        if len(p.anchor):
            score, normaliser = log_ratios(representation, obs[p.anchor].float(), obs[p.future].float(),
                                           negatives, deltas)
            r = score - normaliser
            contrast = r[-1] - r[0]
            counts = np.histogram(p.label, bins=LABEL_BINS, range=(0.0, 1.0))[0]
            entry.update(label_mean=round(float(p.label.mean()), 4),
                         label_share_by_bin=[round(float(n) / len(p.label), 4) for n in counts],
                         log_ratio_by_delta=[round(float(v), 4) for v in r.mean(1)],
                         score_by_delta=[round(float(v), 4) for v in score.mean(1)],
                         normaliser_by_delta=[round(float(v), 4) for v in normaliser.mean(1)],
                         contrast=round(float(contrast.mean()), 4),
                         share_contrast_positive=round(float((contrast > 0).mean()), 4))
        result[kind] = entry
    if all("contrast" in result[kind] for kind in KINDS):
        difference = result["risky"]["contrast"] - result["safe"]["contrast"]
        result["risky_minus_safe_contrast"] = round(difference, 4)
    return result


def segment_distance(points: np.ndarray, gates: np.ndarray) -> np.ndarray:
    """Euclidean distance [...] from points [..., 2] to the nearest of ``gates`` [G, 2, 2] (segments)."""
    points = np.asarray(points, dtype=np.float64)[..., None, :]  # [..., 1, 2]
    a, b = gates[:, 0], gates[:, 1]  # [G, 2]
    ab = b - a
    t = np.clip(((points - a) * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0.0, 1.0)
    nearest = a + t[..., None] * ab
    return np.linalg.norm(points - nearest, axis=-1).min(-1)


def waypoints_near_gates(plans: np.ndarray, gates: np.ndarray, radius: float = 0.5) -> np.ndarray:
    """Share [K] of the waypoints of plans [Q, K, n, 2] (K preferences) within ``radius`` of a gate."""
    if not radius > 0:
        raise ValueError(f"radius must be > 0, got {radius!r}")
    plans = np.asarray(plans, dtype=np.float64)
    if plans.ndim != 4 or plans.shape[-1] != 2:
        raise ValueError(f"plans must have shape [Q, K, n, 2], got {plans.shape}")
    if len(gates) == 0:
        return np.zeros(plans.shape[1])
    return (segment_distance(plans, np.asarray(gates, dtype=np.float64)) <= radius).mean(axis=(0, 2))


def forced_route_costs(planner: GraphPlanner, start: Tensor, goal: Tensor, family: RouteFamily,
                       delta: float) -> dict[str, dict[str, np.ndarray]]:
    """What each route of a family costs the support-graph planner at one Δ: per kind ("risky", "safe"), the
    least path energy [Q] from the starts to the goals [Q, obs_dim] with every support edge that crosses the
    *other* kind's gates removed, and its number of edges [Q] (inf and -1 where no such path exists).

    The planner takes the cheaper of the two, so their difference says whether a route choice is lost in
    the passages (one route's few improbable transitions) or in the rest of the path (how many edges the
    longer route adds, each at that Δ's price). Only support edges are removed: those joining a start or a
    goal to its nearest nodes are kept as they are."""
    graph = planner.query_graph(start, goal, delta).tocoo()
    g, q = planner.graph, start.shape[0]
    n = len(g)
    support_edge = np.flatnonzero((graph.row < n) & (graph.col < n))
    legs = np.stack([g.positions[graph.row[support_edge]], g.positions[graph.col[support_edge]]], 1)
    out: dict[str, dict[str, np.ndarray]] = {}
    for kind, other in (("risky", family.safe), ("safe", family.risky)):
        keep = np.ones(graph.nnz, dtype=bool)
        keep[support_edge[crosses(legs, other)]] = False
        forced = csr_matrix((graph.data[keep], (graph.row[keep], graph.col[keep])), shape=graph.shape)
        dist, pred = dijkstra(forced, directed=True, indices=n + np.arange(q), return_predecessors=True)
        cost = dist[np.arange(q), n + q + np.arange(q)]
        hops = np.full(q, -1)
        for i in np.flatnonzero(np.isfinite(cost)):
            node, hops[i] = n + q + i, 0
            while node != n + i:
                node, hops[i] = int(pred[i, node]), hops[i] + 1
        out[kind] = {"cost": cost, "hops": hops}
    return out


def route_margins(planner: GraphPlanner, queries: RouteQueries, obs_dim: int, deltas: list[float],
                  plan_index: tuple[int, int] = (0, 1)) -> list[dict[str, Any]]:
    """Per family and Δ: the median safe − risky path energy of its route queries, the share whose safe route
    is the cheaper (the share a support-graph plan sends the safe way, up to ties and 'other' routes), and
    each route's median energy and edge count. JSON-ready."""
    check_delta(list(deltas), "deltas")
    start, goal = route_observations(queries, obs_dim, plan_index)
    result = []
    for index, family in enumerate(queries.families):
        rows = torch.as_tensor(np.flatnonzero(queries.family == index))
        entry: dict[str, Any] = {"family": family.name, "deltas": [float(d) for d in deltas]}
        for key in ("margin_median", "safe_cheaper_share", "risky_cost_median", "safe_cost_median",
                    "risky_hops_median", "safe_hops_median"):
            entry[key] = []
        for d in deltas:
            c = forced_route_costs(planner, start[rows], goal[rows], family, float(d))
            margin = c["safe"]["cost"] - c["risky"]["cost"]
            entry["margin_median"].append(round(float(np.median(margin)), 4))
            entry["safe_cheaper_share"].append(round(float(np.mean(margin < 0)), 4))
            for kind in KINDS:
                entry[f"{kind}_cost_median"].append(round(float(np.median(c[kind]["cost"])), 4))
                entry[f"{kind}_hops_median"].append(float(np.median(c[kind]["hops"])))
        result.append(entry)
    return result
