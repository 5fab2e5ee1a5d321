"""Planning over the support graph: the cheapest chain of held-out states under the model at Δ.

The Gauss-Markov posterior mean is a linear map of the two ends (:mod:`momo_rl.planning.gauss_markov`):
it cannot choose between two ways round an obstacle, it can only interpolate between ψ_Δ(start) and
ψ_Δ(goal). Measured on the Point maps, a representation whose critic does tell the risky passage from the
detour still gets plans through the passage, because the chain reads a passage that is improbable under Δ
as *far*, not as *avoided* (docs/experiments.md, "The critic at the passages").

Here the same model scores whole routes instead. The held-out states form a graph:

* **nodes**: every ``stride``-th state of each held-out trajectory (and its last state);
* **trajectory edges**: consecutive nodes of one trajectory, transitions the world really made;
* **stitch edges**: each node to its ``stitch_k`` nearest nodes within ``stitch_radius`` in position, so
  pieces of different trajectories join (a radius below the thinnest wall keeps stitches off walls).

Each directed edge s → s' costs the latent chain's energy at the queried Δ,

    e_Δ(s, s') = ‖ψ_Δ(s') − κ A_Δ ψ_Δ(s)‖² / (2κ),   κ = c / (c + 1),

the negative log of the chain's transition N(κ A_Δ z, κ I)
(:func:`~momo_rl.planning.viterbi.transition_energy`). The start and goal join the graph through their
``endpoint_k`` nearest nodes in position, and Dijkstra gives the chain of least energy. Its ``n``
waypoints are nodes at equal arclength along it. Only the model (ψ_Δ, A_Δ, c), the support's states and
their trajectory order enter, never the support's Δ labels; a Δ-free model (IvI) gets the same plan at
every Δ, which is the control.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import dijkstra
from scipy.spatial import cKDTree
from tensordict.nn import TensorDictModule
from torch import Tensor, nn

from momo_rl.planning.cache import LRUCache
from momo_rl.planning.gauss_markov import _kappa
from momo_rl.planning.planner import (
    _check_waypoints,
    check_query,
    check_representation_attributes,
    expand_preference,
)
from momo_rl.planning.viterbi import transition_energy
from momo_rl.preference import delta_key

__all__ = ["GraphConfig", "GraphPlanner", "SupportGraph", "SupportGraphPlanner"]

EMBED_CHUNK = 65536  # support rows per encoder call
EDGE_COSTS = ("energy", "softmax")
CONTRAST_DELTAS = tuple(float(d) for d in np.linspace(0.0, 1.0, 11))  # the grid of GraphConfig.contrast


@dataclass(frozen=True)
class GraphConfig:
    """How the support graph is built (module docstring); defaults chosen on the Point maps (0.5 m cells)."""

    stride: int = 5  # keep every stride-th state of a trajectory as a node
    stitch_k: int = 8  # stitch edges per node, to its nearest nodes in position ...
    stitch_radius: float = 0.25  # ... no farther than this (metres: below the thinnest wall)
    endpoint_k: int = 8  # nodes the start and the goal connect to
    queries_per_search: int = 8  # Dijkstra sources per call (bounds its [sources, nodes] arrays)
    # An edge costs E_Δ(e) − contrast · min over a Δ grid of E_Δ'(e): above 0, the part of each
    # transition's energy that no preference explains weighs less than the part Δ adds (0: the energy)
    contrast: float = 0.0
    # Above 1, an edge costs (1 − contrast) · floor + (E_Δ − floor) ** excess_power: the part Δ adds is
    # charged superlinearly, so one improbable passage outweighs a small rise spread over a long route
    # (route margins, docs/experiments.md); 1: the cost above. A Δ-free model's excess is 0 at every edge
    excess_power: float = 1.0
    # "energy": an edge costs its energy e_Δ. "softmax": it costs −log of its share of its source's out-edges
    # under exp(−e_Δ), the step of a random walk on the graph. The critic is learned up to a term in the
    # source (and Δ) alone, which "energy" sums once per node along a path, so a rise of that term at some Δ
    # taxes long routes; "softmax" cancels it. contrast and excess_power then act on these costs
    edge_cost: str = "energy"

    def validate(self) -> None:
        for name in ("stride", "stitch_k", "endpoint_k", "queries_per_search"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"GraphConfig.{name} must be a positive int, got {value!r}")
        if not (isinstance(self.stitch_radius, int | float) and math.isfinite(self.stitch_radius)
                and self.stitch_radius > 0):
            raise ValueError(f"GraphConfig.stitch_radius must be a finite number > 0, "
                             f"got {self.stitch_radius!r}")
        if not (isinstance(self.contrast, int | float) and 0 <= self.contrast < 1):
            raise ValueError(f"GraphConfig.contrast must be a number in [0, 1), got {self.contrast!r}")
        if not (isinstance(self.excess_power, int | float) and 1 <= self.excess_power < math.inf):
            raise ValueError(f"GraphConfig.excess_power must be a finite number >= 1, "
                             f"got {self.excess_power!r}")
        if self.edge_cost not in EDGE_COSTS:
            raise ValueError(f"GraphConfig.edge_cost must be one of {EDGE_COSTS}, got {self.edge_cost!r}")


def _node_rows(episode: np.ndarray, stride: int) -> np.ndarray:
    """Support rows kept as nodes: every stride-th row of each run of one episode, and the run's last."""
    new_run = np.r_[True, episode[1:] != episode[:-1]]
    run_start = np.maximum.accumulate(np.where(new_run, np.arange(len(episode)), 0))
    last = np.r_[episode[1:] != episode[:-1], True]
    return np.flatnonzero(((np.arange(len(episode)) - run_start) % stride == 0) | last)


class SupportGraph:
    """The graph's structure (nodes, positions, directed edges); its costs depend on Δ and are made per Δ.

    support_obs [M, obs_dim], support_episode [M]: the held-out states in trajectory order, whole
    trajectories only (each episode's rows contiguous and consecutive in time). ``position_dims``: the
    observation dims that are a position (stitching and waypoint spacing are in these).
    """

    def __init__(self, support_obs: Tensor, support_episode: Tensor | np.ndarray,
                 position_dims: Sequence[int] = (0, 1), config: GraphConfig | None = None) -> None:
        self.config = config or GraphConfig()
        self.config.validate()
        episode = np.asarray(torch.as_tensor(support_episode).reshape(-1).cpu())
        if support_obs.dim() != 2 or episode.shape[0] != support_obs.shape[0] or episode.shape[0] < 2:
            raise ValueError(f"support_episode must have shape [{support_obs.shape[0]}] (one per support "
                             f"row, M >= 2), got {tuple(episode.shape)}")
        dims = list(position_dims)
        if not dims or not all(0 <= d < support_obs.shape[1] for d in dims):
            raise ValueError(f"position_dims {dims} must index the observation's {support_obs.shape[1]} dims")
        if np.count_nonzero(np.r_[True, episode[1:] != episode[:-1]]) != np.unique(episode).size:
            raise ValueError("support rows of one episode must be contiguous (whole trajectories, in order)")
        self.position_dims = dims
        self.rows = torch.as_tensor(_node_rows(episode, self.config.stride))
        self.positions = support_obs[self.rows][:, dims].cpu().double().numpy()
        self.tree = cKDTree(self.positions)
        self.src, self.dst = self._edges(episode[self.rows.numpy()])

    def __len__(self) -> int:
        return int(self.rows.shape[0])

    def _edges(self, node_episode: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n, k = len(node_episode), min(self.config.stitch_k, len(node_episode) - 1)
        along = np.flatnonzero(node_episode[:-1] == node_episode[1:])
        dist, near = self.tree.query(self.positions, k=k + 1, distance_upper_bound=self.config.stitch_radius)
        ok = np.isfinite(dist[:, 1:]) & (near[:, 1:] != np.arange(n)[:, None])
        src = np.concatenate([along, np.repeat(np.arange(n), k)[ok.reshape(-1)]])
        dst = np.concatenate([along + 1, near[:, 1:][ok]])
        pairs = np.unique(src.astype(np.int64) * n + dst)  # a stitch may repeat a trajectory edge
        return pairs // n, pairs % n

    def nearest(self, positions: np.ndarray) -> np.ndarray:
        """Indices [Q, endpoint_k] of the nodes nearest to positions [Q, len(position_dims)]."""
        k = min(self.config.endpoint_k, len(self))
        _, idx = self.tree.query(positions, k=k)
        return np.asarray(idx).reshape(len(positions), k)


def source_logsumexp(values: Tensor, src: Tensor, n: int) -> Tensor:
    """log Σ exp(values) over the edges [E] of each of n sources: [n], −inf for a source without edges."""
    top = torch.full((n,), -math.inf, dtype=values.dtype, device=values.device)
    top = top.scatter_reduce(0, src, values, "amax")
    shift = torch.where(torch.isfinite(top), top, torch.zeros_like(top))  # stable, and no inf − inf
    total = torch.zeros_like(top).index_add_(0, src, (values - shift[src]).exp())
    return shift + total.log()


def _check_representation(representation: nn.Module) -> None:
    check_representation_attributes(representation)
    if representation.plans_by != "gauss_markov" or representation.state_augmented:
        raise ValueError(f"the support graph needs a representation with a latent chain and no Δ in its "
                         f"input (MoMo, IvI), got kind {representation.kind!r}")


class GraphPlanner(nn.Module):
    """The support-graph planner as a plain module: ``forward(observation, goal, preference) ->
    (waypoints, latents)``, the call of :class:`~momo_rl.planning.planner.LatentPlanner`.

    representation: MoMo or IvI; support_obs [M, obs_dim] and support_episode [M]: whole held-out
    trajectories in order (the queries' own excluded by the caller). Waypoints are support states;
    latents are their ψ_Δ. ``grid_map``: when given, starts and goals off the map or inside obstacles are
    rejected. Per Δ the support's embedding is cached (``cache_size`` values of Δ).
    """

    def __init__(self, representation: nn.Module, support_obs: Tensor, support_episode: Tensor | np.ndarray,
                 n_waypoints: int = 12, position_dims: Sequence[int] = (0, 1),
                 config: GraphConfig | None = None, grid_map: Any | None = None, cache_size: int = 16,
                 device: torch.device | str | None = None) -> None:
        super().__init__()
        _check_representation(representation)
        support_obs = torch.as_tensor(support_obs)
        if support_obs.dim() != 2 or support_obs.shape[1] != int(representation.obs_dim):
            raise ValueError(f"support_obs must have shape [M, {representation.obs_dim}] to match the "
                             f"representation, got {tuple(support_obs.shape)}")
        _check_waypoints(n_waypoints)
        if device is None:
            device = next(iter(representation.parameters()), support_obs).device
        self.representation = representation.to(device)
        self.graph = SupportGraph(support_obs, support_episode, position_dims, config)
        self.register_buffer("node_obs", support_obs[self.graph.rows].to(device, torch.float32))
        self.n_waypoints = n_waypoints
        self.grid_map = grid_map
        self.kappa = _kappa(float(representation.norm_target))
        self._latents: LRUCache[float | None, tuple[Tensor, Tensor, Any]] = LRUCache(cache_size)
        self._floor: Tensor | None = None

    def clear_cache(self) -> None:
        """Forget the per-Δ embeddings (after changing the representation's weights)."""
        self._latents.clear()
        self._floor = None

    def edge_floor(self) -> Tensor | None:
        """Each support edge's least energy over ``CONTRAST_DELTAS`` (made once; None: contrast 0 and
        excess_power 1, or a Δ-free model, whose energy is its own floor)."""
        cfg = self.graph.config
        if (cfg.contrast == 0 and cfg.excess_power == 1) or not self.representation.conditioned:
            return None
        if self._floor is None:
            floor = None
            for d in CONTRAST_DELTAS:
                z, A, _ = self.model_at(d)
                e = self._support_costs(z, A)[0]
                floor = e if floor is None else torch.minimum(floor, e)
            self._floor = floor
        return self._floor

    def _apply(self, fn: Any, recurse: bool = True) -> GraphPlanner:  # .to(device) invalidates the cache
        super()._apply(fn, recurse)
        if hasattr(self, "_latents"):
            self.clear_cache()
        return self

    def model_at(self, delta: float) -> tuple[Tensor, Tensor, Any]:
        """(ψ_Δ of the nodes [N, d] float64, A_Δ [d, d] float64, ψ_Δ as a function) at ``delta``."""
        rep = self.representation
        key = delta_key(delta) if rep.conditioned else None

        def make() -> tuple[Tensor, Tensor, Any]:
            d_t = None if key is None else torch.tensor(key, dtype=torch.float32, device=self.node_obs.device)
            encode = (lambda obs: rep.encode(obs, d_t)) if d_t is None or not hasattr(rep, "encoder_at") \
                else rep.encoder_at(d_t)
            with torch.no_grad():
                z = torch.cat([encode(chunk) for chunk in self.node_obs.split(EMBED_CHUNK)]).double()
                A = rep.transition(d_t).detach().double().reshape(z.shape[1], z.shape[1])
            return z, A, encode

        return self._latents.get_or_make(key, make)

    def _support_costs(self, z: Tensor, A: Tensor) -> tuple[Tensor, Tensor | None]:
        """Each support edge's cost [E] at one Δ by ``GraphConfig.edge_cost`` (before contrast and
        excess_power), and for "softmax" each node's log-normalizer [N] (−inf: a node without out-edges)."""
        src, dst = torch.as_tensor(self.graph.src), torch.as_tensor(self.graph.dst)
        energy = transition_energy(z[src], z[dst], A, self.kappa)
        if self.graph.config.edge_cost == "energy":
            return energy, None
        log_norm = source_logsumexp(-energy, src, len(self.graph))
        return (energy + log_norm[src]).clamp_min(0.0), log_norm

    def _costs(self, z: Tensor, A: Tensor, z0: Tensor, zg: Tensor, s_near: np.ndarray, g_near: np.ndarray
               ) -> csr_matrix:
        """The graph at one Δ with every query's start (node N + q) and goal (node N + Q + q) joined."""
        n, q = len(self.graph), z0.shape[0]
        src, dst = self.graph.src, self.graph.dst
        edges, log_norm = self._support_costs(z, A)
        floor, cfg = self.edge_floor(), self.graph.config
        if floor is not None and cfg.excess_power == 1:  # off the grid a Δ may dip below the floor: cost >= 0
            edges = (edges - cfg.contrast * floor).clamp_min(0.0)
        elif floor is not None:
            edges = (1 - cfg.contrast) * floor + (edges - floor).clamp_min(0.0) ** cfg.excess_power
        s_rows = np.repeat(np.arange(q), s_near.shape[1])
        g_rows = np.repeat(np.arange(q), g_near.shape[1])
        from_start = transition_energy(z0[torch.as_tensor(s_rows)], z[torch.as_tensor(s_near.reshape(-1))],
                                       A, self.kappa)
        to_goal = transition_energy(z[torch.as_tensor(g_near.reshape(-1))], zg[torch.as_tensor(g_rows)],
                                    A, self.kappa)
        if log_norm is not None:  # a start's steps share its endpoint edges; a goal joins its node's others
            from_start = from_start + torch.logsumexp(-from_start.reshape(q, -1), 1).repeat_interleave(
                s_near.shape[1])
            to_goal = to_goal + torch.logaddexp(log_norm[torch.as_tensor(g_near.reshape(-1))], -to_goal)
        rows = np.concatenate([src, n + s_rows, g_near.reshape(-1)])
        cols = np.concatenate([dst, s_near.reshape(-1), n + q + g_rows])
        # a zero-energy edge is still an edge: keep every weight above 0
        weights = torch.cat([edges, from_start, to_goal]).cpu().numpy() + 1e-12
        return csr_matrix((weights, (rows, cols)), shape=(n + 2 * q, n + 2 * q))

    def _paths(self, graph: csr_matrix, q: int) -> list[np.ndarray]:
        """Node sequences (start and goal left out) of the cheapest chains, one per query."""
        n, step = len(self.graph), self.graph.config.queries_per_search
        paths: list[np.ndarray] = []
        for first in range(0, q, step):
            sources = n + np.arange(first, min(first + step, q))
            dist, pred = dijkstra(graph, directed=True, indices=sources, return_predecessors=True)
            for row, source in enumerate(sources):
                goal = source + q
                if not np.isfinite(dist[row, goal]):
                    raise ValueError(f"query {source - n}: its goal is not reachable from its start in the "
                                     "support graph (raise GraphConfig.stitch_radius or stitch_k)")
                node, path = int(pred[row, goal]), []
                while node != source:
                    path.append(node)
                    node = int(pred[row, node])
                paths.append(np.asarray(path[::-1], dtype=np.int64))
        return paths

    def _waypoint_nodes(self, path: np.ndarray, start: np.ndarray, goal: np.ndarray, n: int) -> np.ndarray:
        """n nodes of a path at equal arclength fractions k/(n+1) of start → path → goal."""
        points = np.concatenate([start[None], self.graph.positions[path], goal[None]])
        arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))]
        at = arc[-1] * np.arange(1, n + 1) / (n + 1)
        return path[(np.searchsorted(arc[1:-1], at)).clip(0, len(path) - 1)]

    def query_graph(self, start: Tensor, goal: Tensor, delta: float) -> csr_matrix:
        """The weighted graph at one Δ with starts and goals [Q, obs_dim] joined: nodes 0..N-1 are the
        support's, N + q query q's start and N + Q + q its goal (what Dijkstra searches)."""
        z, A, encode = self.model_at(delta)
        with torch.no_grad():
            ends = encode(torch.cat([start, goal]).to(self.node_obs)).double()
        z0, zg = ends.split(start.shape[0])
        dims = self.graph.position_dims
        s_pos, g_pos = start[:, dims].cpu().double().numpy(), goal[:, dims].cpu().double().numpy()
        return self._costs(z, A, z0, zg, self.graph.nearest(s_pos), self.graph.nearest(g_pos))

    def plan_nodes(self, start: Tensor, goal: Tensor, delta: float, n: int) -> tuple[np.ndarray, Tensor]:
        """Waypoint nodes [Q, n] and their ψ_Δ [Q, n, d] for starts and goals [Q, obs_dim] at one Δ."""
        z = self.model_at(delta)[0]
        dims = self.graph.position_dims
        s_pos, g_pos = start[:, dims].cpu().double().numpy(), goal[:, dims].cpu().double().numpy()
        paths = self._paths(self.query_graph(start, goal, delta), start.shape[0])
        nodes = np.stack([self._waypoint_nodes(p, s, g, n) for p, s, g in zip(paths, s_pos, g_pos)])
        return nodes, z[torch.as_tensor(nodes)]

    def forward(self, observation: Tensor, goal: Tensor, preference: Tensor, n_waypoints: int | None = None
                ) -> tuple[Tensor, Tensor]:
        """observation, goal [..., obs_dim]; preference [...] or [..., 1] → waypoints [..., n, obs_dim],
        latents [..., n, d_z]."""
        obs_dim = self.node_obs.shape[1]
        pref = check_query(observation, goal, preference, obs_dim, self.grid_map).reshape(-1).cpu()
        n = self.n_waypoints if n_waypoints is None else _check_waypoints(n_waypoints)
        batch = observation.shape[:-1]
        s0, sg = observation.reshape(-1, obs_dim), goal.reshape(-1, obs_dim)
        d = int(self.representation.latent_dim)
        like = {"dtype": self.node_obs.dtype, "device": self.node_obs.device}
        waypoints = torch.empty((s0.shape[0], n, obs_dim), **like)
        latents = torch.empty((s0.shape[0], n, d), **like)
        conditioned = bool(self.representation.conditioned)
        for value in pref.unique().tolist() if conditioned else [float(pref[0])]:
            rows = (pref == value).nonzero().squeeze(1) if conditioned else torch.arange(len(pref))
            nodes, z = self.plan_nodes(s0[rows], sg[rows], value, n)
            waypoints[rows] = self.node_obs[torch.as_tensor(nodes)]
            latents[rows] = z.to(latents.dtype)
        return waypoints.reshape(*batch, n, obs_dim), latents.reshape(*batch, n, d)


class SupportGraphPlanner(TensorDictModule):
    """TensorDict form of :class:`GraphPlanner`: in_keys observation, goal, preference → out_keys waypoints,
    waypoints_latent (those of :class:`~momo_rl.planning.planner.MoMoPlanner`, so either plugs in)."""

    def __init__(self, representation: nn.Module, support_obs: Tensor, support_episode: Tensor | np.ndarray,
                 n_waypoints: int = 12, *, in_keys: Sequence[Any] = ("observation", "goal", "preference"),
                 out_keys: Sequence[Any] = ("waypoints", "waypoints_latent"), **kwargs: Any) -> None:
        core = GraphPlanner(representation, support_obs, support_episode, n_waypoints, **kwargs)
        super().__init__(core, in_keys=list(in_keys), out_keys=list(out_keys))

    @property
    def planner(self) -> GraphPlanner:
        return self.module  # type: ignore[return-value]

    def plan(self, observation: Tensor, goal: Tensor, preference: Tensor | float,
             n_waypoints: int | None = None) -> tuple[Tensor, Tensor]:
        """Tensor form, as :meth:`MoMoPlanner.plan <momo_rl.planning.planner.MoMoPlanner.plan>`."""
        return self.planner(observation, goal, expand_preference(preference, observation), n_waypoints)
