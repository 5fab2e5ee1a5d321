"""`MoMoPlanner`: start, goal and preference Δ in a TensorDict → decoded waypoints (paper Algorithm 1).

For a query (s_0, s_g, Δ):

* ``plans_by == "gauss_markov"`` (MoMo, IvI, IvI-SA): z_0 = ψ_Δ(s_0), z_g = ψ_Δ(s_g), A_Δ, then the
  Gauss-Markov posterior mean of z_{1:n} (:func:`gauss_markov_waypoints`).
* ``plans_by == "interpolation"`` (PCA-SA, VIP-SA): z_k = z_0 + k/(n+1)·(z_g − z_0), as their references do.

Decoding is nearest neighbour among the held-out observations. Which embedding of the held-out set:

* MoMo (``conditioned`` and not state-augmented): ψ_Δ under the *queried* Δ, cached per Δ;
* SA baselines: each held-out state augmented with *its own* trajectory's Δ (the SA representation's
  ``encode`` builds [s; Δ] itself), Δ-independent;
* IvI (not conditioned): ψ(s), Δ-independent; the preference is validated and otherwise ignored.

Queries are batched; queries that share a Δ share one A_Δ factorisation and one support embedding.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from tensordict.nn import TensorDictModule
from torch import Tensor, nn

from momo_rl.planning.cache import LRUCache
from momo_rl.planning.decoding import (
    DECODE_MODES,
    DEFAULT_CHUNK_ELEMENTS,
    Backend,
    Decode,
    DeltaGridIndex,
    GridIndexConfig,
    SupportEmbeddings,
    SupportIndex,
)
from momo_rl.planning.gauss_markov import apply_operator, gauss_markov_operator
from momo_rl.planning.viterbi import planner_viterbi_rows
from momo_rl.preference import check_delta, delta_key

PLANS_BY = ("gauss_markov", "interpolation")
REPRESENTATION_ATTRIBUTES = ("kind", "obs_dim", "latent_dim", "norm_target", "conditioned", "state_augmented",
                             "plans_by")


def check_positions(xy: np.ndarray, grid_map: Any, what: str) -> None:
    """Raise ``ValueError`` when a position [..., 2] lies off ``grid_map`` or inside an obstacle cell."""
    h, w = grid_map.occupancy.shape
    half_w, half_h = w * grid_map.cell_size / 2, h * grid_map.cell_size / 2
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    off = ~np.isfinite(xy).all(-1) | (np.abs(xy[:, 0]) > half_w) | (np.abs(xy[:, 1]) > half_h)
    if off.any():
        i = int(np.argmax(off))
        raise ValueError(
            f"{what} {i} at (x, y) = {tuple(xy[i].round(3))} is off the map {grid_map.name!r} "
            f"(x in [{-half_w}, {half_w}], y in [{-half_h}, {half_h}])"
        )
    blocked = ~np.asarray(grid_map.is_free(xy), dtype=bool)
    if blocked.any():
        i = int(np.argmax(blocked))
        raise ValueError(
            f"{what} {i} at (x, y) = {tuple(xy[i].round(3))} is inside an obstacle of map {grid_map.name!r}"
        )


def _check_waypoints(n: Any) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"n_waypoints must be a positive int, got {n!r}")
    return n


def check_representation_attributes(representation: nn.Module) -> None:
    """Refuse an object that lacks the ``Representation`` attributes a planner reads (``TypeError``)."""
    missing = [a for a in REPRESENTATION_ATTRIBUTES if not hasattr(representation, a)]
    if missing:
        raise TypeError(f"representation lacks the Representation attributes {missing} (docs/DESIGN.md)")


def check_query(observation: Tensor, goal: Tensor, preference: Tensor, obs_dim: int, grid_map: Any | None
                ) -> Tensor:
    """A planner call's preference as [...] on the observations' device, once the shapes, Δ in [0, 1] and
    (with a ``grid_map``) the start and goal positions are checked; each error names what is wrong."""
    if observation.shape[-1:] != (obs_dim,) or goal.shape != observation.shape:
        raise ValueError(
            f"observation and goal must both have shape [..., {obs_dim}], got "
            f"{tuple(observation.shape)} and {tuple(goal.shape)}"
        )
    batch = observation.shape[:-1]
    preference = torch.as_tensor(preference, device=observation.device)
    if preference.shape == (*batch, 1):
        preference = preference.squeeze(-1)
    if preference.shape != batch:
        raise ValueError(
            f"preference must have shape {list(batch)} or {[*batch, 1]} to match the observations, "
            f"got {list(preference.shape)}"
        )
    check_delta(preference)
    if grid_map is not None:
        check_positions(observation[..., :2].detach().cpu().numpy(), grid_map, "start")
        check_positions(goal[..., :2].detach().cpu().numpy(), grid_map, "goal")
    return preference


def _check_options(representation: nn.Module, n_waypoints: int, decode: str, viterbi_weight: float,
                   index_config: Any) -> None:
    """Refuse a planner option or a representation the planner cannot use, naming it."""
    if decode not in (*DECODE_MODES, "viterbi"):
        raise ValueError(f"decode must be one of {(*DECODE_MODES, 'viterbi')}, got {decode!r}")
    weight_ok = isinstance(viterbi_weight, (int, float)) and math.isfinite(viterbi_weight)
    if not (weight_ok and viterbi_weight >= 0):
        raise ValueError(f"viterbi_weight must be a finite number >= 0, got {viterbi_weight!r}")
    if index_config is not None and not isinstance(index_config, GridIndexConfig):
        raise TypeError(f"index_config must be a GridIndexConfig, got {type(index_config).__name__}")
    check_representation_attributes(representation)
    if representation.plans_by not in PLANS_BY:
        raise ValueError(f"representation.plans_by must be one of {PLANS_BY}, got "
                         f"{representation.plans_by!r}")
    _check_waypoints(n_waypoints)


def _checked_support(support_obs: Tensor, support_delta: Tensor, obs_dim: int) -> tuple[Tensor, Tensor]:
    """The decoding support as tensors [M, obs_dim] and [M], once its shapes and Δ in [0, 1] are checked."""
    support_obs = torch.as_tensor(support_obs)
    if support_obs.dim() != 2 or support_obs.shape[1] != obs_dim or support_obs.shape[0] == 0:
        raise ValueError(
            f"support_obs must have shape [M, {obs_dim}] (M > 0) to match the representation, "
            f"got {tuple(support_obs.shape)}"
        )
    support_delta = torch.as_tensor(support_delta)
    if support_delta.dim() == 2 and support_delta.shape[1] == 1:
        support_delta = support_delta.squeeze(1)
    if support_delta.shape != support_obs.shape[:1]:
        raise ValueError(
            f"support_delta must have shape [{support_obs.shape[0]}] or [{support_obs.shape[0]}, 1], "
            f"got {tuple(support_delta.shape)}"
        )
    check_delta(support_delta, "support delta")
    return support_obs, support_delta


class LatentPlanner(nn.Module):
    """The planner as a plain module: ``forward(observation, goal, preference) -> (waypoints, latents)``.

    representation: a ``Representation`` (docs/DESIGN.md). support_obs [M, obs_dim] and support_delta [M]
    (or [M, 1]): the held-out observations and their trajectories' Δ. ``knn`` > 1 decodes each waypoint
    to the mean of its ``knn`` nearest held-out observations. ``grid_map``: when given, starts and goals
    off the map or inside obstacles are rejected. ``backend``: the exact nearest-neighbour search
    (:class:`~momo_rl.planning.decoding.SupportIndex`).

    ``decode``: ``"exact"`` (default) embeds the whole support under each new queried Δ and searches it
    exactly; ``"indexed"`` (MoMo) decodes through a :class:`~momo_rl.planning.decoding.DeltaGridIndex`:
    the support embedded once at a grid of Δ (``index_config``), candidates fetched at the nearest grid
    value, ψ_Δ at the exact Δ on the candidates only. A cold query then costs a few hundred rows of ψ_Δ,
    not M; ``build_index()`` builds the grid up front. Kinds whose support embedding does not depend on
    the queried Δ decode exactly either way (one embedding, computed once). ``"viterbi"``: of each
    waypoint's ``knn`` nearest held-out states (exact search), the sequence most likely under the
    Gauss-Markov chain of A_Δ with start and goal fixed (:mod:`momo_rl.planning.viterbi`); knn = 1 is
    nearest neighbour. ``viterbi_weight`` w > 0 pulls each choice towards its own latent waypoint
    (−(w/2)‖x_t − z_t‖²; w → ∞ is nearest neighbour again).

    One planner may be shared by several threads: its per-Δ caches (frozen encoders, support indices,
    plan operators) are :class:`~momo_rl.planning.cache.LRUCache` s, and frozen encoders keep their
    work buffers per thread.
    """

    def __init__(
        self,
        representation: nn.Module,
        support_obs: Tensor,
        support_delta: Tensor,
        n_waypoints: int = 12,
        knn: int = 1,
        grid_map: Any | None = None,
        cache_size: int = 16,
        chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
        backend: Backend = "auto",
        solve_dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
        decode: Decode = "exact",
        index_config: GridIndexConfig | None = None,
        viterbi_weight: float = 0.0,
    ) -> None:
        super().__init__()
        _check_options(representation, n_waypoints, decode, viterbi_weight, index_config)
        support_obs, support_delta = _checked_support(support_obs, support_delta, int(representation.obs_dim))
        if isinstance(knn, bool) or not isinstance(knn, int) or not 1 <= knn <= support_obs.shape[0]:
            raise ValueError(f"knn must be an int in [1, {support_obs.shape[0]}], got {knn!r}")
        if device is None:
            device = next(iter(representation.parameters()), support_obs).device
        self.representation = representation.to(device)
        dtype = torch.get_default_dtype() if not support_obs.is_floating_point() else support_obs.dtype
        self.register_buffer("support_obs", support_obs.to(device, dtype))
        self.register_buffer("support_delta", support_delta.to(device, dtype))
        self.n_waypoints = n_waypoints
        self.knn = knn
        self.grid_map = grid_map
        self.chunk_elements = chunk_elements
        self.backend: Backend = backend
        self.solve_dtype = solve_dtype
        self.cache_size = cache_size
        self.decode: Decode = decode
        self.viterbi_weight = float(viterbi_weight)
        self.index_config = index_config or GridIndexConfig()
        self._encoders: LRUCache[float, Callable[[Tensor], Tensor]] = LRUCache(cache_size)
        self._support = self._make_support()
        self.grid_index = self._make_grid_index()
        self._operators: LRUCache[tuple[float | None, int], tuple[Tensor, Tensor]] = LRUCache(cache_size)

    # -- which embedding each kind uses ------------------------------------------------------------
    @property
    def state_augmented(self) -> bool:
        """True for the -SA baselines: the held-out set is embedded with each state's own Δ."""
        return bool(self.representation.state_augmented)

    @property
    def decodes_under_query_delta(self) -> bool:
        """True for MoMo: the held-out set is embedded under the queried Δ."""
        return bool(self.representation.conditioned) and not self.state_augmented

    def _make_support(self) -> SupportEmbeddings:
        own_delta = self.support_delta if self.state_augmented else None
        return SupportEmbeddings(
            self._embed,
            self.support_obs,
            own_delta,
            cache_size=self.cache_size,
            backend=self.backend,
            chunk_elements=self.chunk_elements,
        )

    def _make_grid_index(self) -> DeltaGridIndex:
        # grid values' encoders are made, not cached: they would push queried Δ out of the LRU
        return DeltaGridIndex(lambda g: self._make_encoder(delta_key(g)), self.support_obs,
                              self.index_config)

    def build_index(self) -> DeltaGridIndex:
        """Choose the Δ grid of ``decode="indexed"`` and build every grid value's index now."""
        return self.grid_index.build()

    def clear_cache(self) -> None:
        """Forget everything computed per Δ (support embeddings, frozen encoders, plan operators).

        They are computed from the representation's weights when a Δ is first queried; after changing
        those weights (training on, ``load_state_dict``) call this, or plans mix old and new weights."""
        self._support = self._make_support()
        self.grid_index = self._make_grid_index()
        self._operators.clear()
        self._encoders.clear()

    def _apply(self, fn: Any, recurse: bool = True) -> LatentPlanner:  # .to(device) invalidates the cache
        super()._apply(fn, recurse)
        if hasattr(self, "_support"):
            self.clear_cache()
        return self

    def encoder_at(self, delta: float) -> Callable[[Tensor], Tensor]:
        """ψ_Δ at the queried Δ (``representation.encoder_at``, cached per Δ): it embeds the held-out set
        and every query's endpoints, so the condition networks run once per Δ, not once per call."""
        key = delta_key(delta)
        return self._encoders.get_or_make(key, lambda: self._make_encoder(key))

    def _make_encoder(self, key: float) -> Callable[[Tensor], Tensor]:
        rep = self.representation
        dtype, device = self.support_obs.dtype, self.support_obs.device
        at = getattr(rep, "encoder_at", None)
        delta_t = torch.tensor(key, dtype=dtype, device=device)
        return at(delta_t) if at is not None else (lambda obs: rep.encode(obs, delta_t))

    def _embed(self, obs: Tensor, delta: Tensor | None) -> Tensor:
        """The support's embedding: under the queried Δ (0-d) through :meth:`encoder_at`, else ``encode``."""
        if delta is not None and delta.dim() == 0 and self.decodes_under_query_delta:
            return self.encoder_at(float(delta))(obs)
        return self.representation.encode(obs, delta)

    def support_index(self, delta: float | None) -> SupportIndex:
        """The nearest-neighbour index over ψ(support) used to decode a query at ``delta`` (cached)."""
        return self._support.get(delta if self.decodes_under_query_delta else None)

    def nearest_support_rows(self, delta: float, latents: Tensor) -> Tensor:
        """Indices [..., knn] of the held-out rows that latents [..., d_z] at ``delta`` decode to."""
        if self.decode == "indexed" and self.decodes_under_query_delta:
            idx, _ = self.grid_index.query(latents, delta, self.encoder_at(delta), self.knn)
        else:
            idx, _ = self.support_index(delta).query(latents, self.knn)
        return idx

    def is_cached(self, delta: float | None) -> bool:
        return self._support.cached(delta if self.decodes_under_query_delta else None)

    # -- planning ---------------------------------------------------------------------------------
    def plan_operator(self, delta: float | None, n: int | None = None) -> tuple[Tensor, Tensor]:
        """(P, Q) [n, d_z, d_z] with latent waypoints z_k = P_k z_0 + Q_k z_g at this Δ (cached per Δ, n).

        ``n``: number of waypoints (``n_waypoints`` by default).

        Gauss-Markov: the posterior mean's linear map for A_Δ (one factorisation per Δ); interpolation:
        P_k = (1 − k/(n+1)) I, Q_k = k/(n+1) I.
        """
        rep = self.representation
        key = delta_key(delta) if rep.conditioned else None
        n = self.n_waypoints if n is None else _check_waypoints(n)
        return self._operators.get_or_make((key, n), lambda: self._make_operator(key, n))

    def _make_operator(self, key: float | None, n: int) -> tuple[Tensor, Tensor]:
        rep = self.representation
        d = int(rep.latent_dim)
        device, dtype = self.support_obs.device, self.support_obs.dtype
        if rep.plans_by == "interpolation":
            frac = torch.arange(1, n + 1, dtype=dtype, device=device).reshape(n, 1, 1) / (n + 1)
            eye = torch.eye(d, dtype=dtype, device=device)
            return (1 - frac) * eye, frac * eye
        with torch.no_grad():
            # A 0-d Δ: unambiguous under both the [...] and the [..., 1] conventions.
            A = rep.transition(None if key is None else torch.tensor(key, dtype=dtype, device=device))
        if A.dim() == 3 and A.shape[0] == 1:
            A = A[0]
        if A.shape != (d, d):
            raise ValueError(
                f"representation.transition returned shape {tuple(A.shape)}, expected [{d}, {d}] for one Δ"
            )
        P, Q = gauss_markov_operator(A.to(self.solve_dtype), n, float(rep.norm_target))
        return P.to(dtype), Q.to(dtype)

    def forward(
        self, observation: Tensor, goal: Tensor, preference: Tensor, n_waypoints: int | None = None
    ) -> tuple[Tensor, Tensor]:
        """observation, goal [..., obs_dim]; preference [...] or [..., 1] → waypoints [..., n, obs_dim],
        latents [..., n, d_z]; ``n_waypoints`` overrides n for this call."""
        obs_dim = self.support_obs.shape[1]
        preference = check_query(observation, goal, preference, obs_dim, self.grid_map)
        batch = observation.shape[:-1]

        device, dtype = self.support_obs.device, self.support_obs.dtype
        s0 = observation.reshape(-1, obs_dim).to(device, dtype)
        sg = goal.reshape(-1, obs_dim).to(device, dtype)
        pref = preference.reshape(-1).to(device, dtype)
        n = self.n_waypoints if n_waypoints is None else _check_waypoints(n_waypoints)
        d = int(self.representation.latent_dim)
        waypoints = torch.empty((s0.shape[0], n, obs_dim), dtype=dtype, device=device)
        latents = torch.empty((s0.shape[0], n, d), dtype=dtype, device=device)
        groups = [pref.unique()] if self.representation.conditioned else [pref[:1]]
        with torch.no_grad():
            for value in groups[0].tolist():
                rows = (pref == value).nonzero().squeeze(1) if self.representation.conditioned else None
                q0 = s0 if rows is None else s0[rows]
                qg = sg if rows is None else sg[rows]
                if self.decodes_under_query_delta:
                    ends = self.encoder_at(value)(torch.cat([q0, qg]))
                else:
                    # A 0-d Δ means "one Δ for every row": the condition networks run once, not per row.
                    shared = pref.new_tensor(value) if self.representation.conditioned else None
                    ends = self.representation.encode(torch.cat([q0, qg]), shared)
                z0, zg = ends.split(q0.shape[0])
                P, Q = self.plan_operator(value, n)
                z = apply_operator(P, Q, z0, zg)
                idx = self.nearest_support_rows(value, z)
                if self.decode == "viterbi":  # one of the knn nearest per waypoint: [..., n, 1]
                    idx = planner_viterbi_rows(self.representation, self.support_index(value), idx, z, z0, zg,
                                               value, self.viterbi_weight)
                decoded = self.support_obs[idx].mean(-2) if self.knn > 1 else self.support_obs[idx[..., 0]]
                if rows is None:
                    waypoints, latents = decoded, z
                else:
                    waypoints[rows] = decoded
                    latents[rows] = z
        return waypoints.reshape(*batch, n, obs_dim), latents.reshape(*batch, n, d)


class MoMoPlanner(TensorDictModule):
    """TensorDict planner: in_keys observation, goal, preference → out_keys waypoints, waypoints_latent.

    ``MoMoPlanner(representation, support_obs, support_delta, n_waypoints=12)`` plans for every
    representation kind (see the module docstring); keyword arguments are those of :class:`LatentPlanner`.
    It runs inside TorchRL pipelines like any ``TensorDictModule``, batched over the TensorDict's batch.
    """

    def __init__(
        self,
        representation: nn.Module,
        support_obs: Tensor,
        support_delta: Tensor,
        n_waypoints: int = 12,
        *,
        in_keys: Sequence[Any] = ("observation", "goal", "preference"),
        out_keys: Sequence[Any] = ("waypoints", "waypoints_latent"),
        **kwargs: Any,
    ) -> None:
        core = LatentPlanner(representation, support_obs, support_delta, n_waypoints, **kwargs)
        super().__init__(core, in_keys=list(in_keys), out_keys=list(out_keys))

    @property
    def planner(self) -> LatentPlanner:
        return self.module  # type: ignore[return-value]

    def plan(
        self,
        observation: Tensor,
        goal: Tensor,
        preference: Tensor | float,
        n_waypoints: int | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Tensor form: (waypoints [..., n, obs_dim], latents [..., n, d_z]); a float Δ applies to all;
        ``n_waypoints`` overrides the planner's n for this call."""
        return self.planner(observation, goal, expand_preference(preference, observation), n_waypoints)


def expand_preference(preference: Tensor | float, observation: Tensor) -> Tensor:
    """A planner's preference as a tensor on the observations' device: a float Δ applies to every query."""
    pref = torch.as_tensor(preference, dtype=observation.dtype, device=observation.device)
    if pref.dim() == 0:
        if math.isnan(float(pref)):
            check_delta(pref)
        pref = pref.expand(observation.shape[:-1])
    return pref
