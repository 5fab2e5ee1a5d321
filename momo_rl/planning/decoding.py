"""Decoding latent waypoints to observations: nearest neighbours among the held-out set's embeddings.

IvI and MoMo decode each latent waypoint to the held-out observation whose embedding ψ(s) is nearest in
squared Euclidean distance. For MoMo the support must be embedded under the *queried* Δ (ψ_Δ deforms
with Δ), so embeddings are computed on demand and cached per Δ value; the state-augmented baselines
embed each held-out state with its own trajectory's Δ ([s; Δ_own]), which is Δ-independent and computed once.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

# Elements of one [queries, support] distance block; 2**24 float32 = 64 MiB.
DEFAULT_CHUNK_ELEMENTS = 2**24


def nearest_neighbours(
    queries: Tensor,
    support: Tensor,
    k: int = 1,
    support_sqnorm: Tensor | None = None,
    chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
) -> tuple[Tensor, Tensor]:
    """Indices [..., k] and squared distances [..., k] of the k nearest ``support`` rows of each query.

    queries: [..., d]; support: [M, d]. Uses ‖q‖² − 2 q·s + ‖s‖² (one matmul per chunk) and processes the
    queries in chunks so that one distance block holds at most ``chunk_elements`` entries. Neighbours are
    sorted nearest first. ``support_sqnorm`` ([M], ‖s‖²) may be passed to skip recomputing it.
    """
    if support.dim() != 2 or support.shape[0] == 0:
        raise ValueError(f"support must have shape [M, d] with M > 0, got {tuple(support.shape)}")
    if queries.dim() < 1 or queries.shape[-1] != support.shape[1]:
        raise ValueError(
            f"queries must have shape [..., {support.shape[1]}] to match the support, "
            f"got {tuple(queries.shape)}"
        )
    m = support.shape[0]
    if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= m:
        raise ValueError(f"k must be an int in [1, {m}] (the support size), got {k!r}")
    if support_sqnorm is None:
        support_sqnorm = support.square().sum(-1)
    flat = queries.reshape(-1, support.shape[1]).to(support.dtype)
    rows_per_chunk = max(1, chunk_elements // m)
    indices, distances = [], []
    for q in flat.split(rows_per_chunk):
        # addmm fuses ‖s‖² − 2 q sᵀ in one pass; ‖q‖² does not change the ranking, added afterwards.
        d2 = torch.addmm(support_sqnorm.unsqueeze(0), q, support.T, alpha=-2.0)
        if k == 1:
            dist, idx = d2.min(dim=1, keepdim=True)
        else:
            dist, idx = d2.topk(k, dim=1, largest=False, sorted=True)
        indices.append(idx)
        distances.append((dist + q.square().sum(-1, keepdim=True)).clamp_min(0.0))
    shape = (*queries.shape[:-1], k)
    return torch.cat(indices).reshape(shape), torch.cat(distances).reshape(shape)


class SupportEmbeddings:
    """The held-out set's embeddings, computed on demand and cached per Δ (LRU, ``cache_size`` entries).

    ``get(Δ)`` embeds the support under the queried Δ: ``embed(support_obs, full(Δ) [M])`` (MoMo).
    ``get(None)`` is the Δ-independent embedding: ``embed(support_obs, support_delta)`` when the support's
    own Δ are given (state-augmented baselines: [s; Δ_own]), else ``embed(support_obs, None)`` (IvI).
    Embedding runs under ``torch.no_grad`` in ``batch_size`` chunks.
    """

    def __init__(
        self,
        embed: Callable[[Tensor, Tensor | None], Tensor],
        support_obs: Tensor,
        support_delta: Tensor | None = None,
        cache_size: int = 16,
        batch_size: int = 65536,
    ) -> None:
        if support_obs.dim() != 2 or support_obs.shape[0] == 0:
            raise ValueError(
                f"support observations must have shape [M, obs_dim], M > 0; got {tuple(support_obs.shape)}"
            )
        if support_delta is not None and support_delta.shape != support_obs.shape[:1]:
            raise ValueError(
                f"support_delta must have shape [{support_obs.shape[0]}], got {tuple(support_delta.shape)}"
            )
        if cache_size < 1:
            raise ValueError(f"cache_size must be >= 1, got {cache_size}")
        self.embed = embed
        self.support_obs = support_obs
        self.support_delta = support_delta
        self.cache_size = cache_size
        self.batch_size = batch_size
        self._cache: OrderedDict[float | None, tuple[Tensor, Tensor]] = OrderedDict()

    def __len__(self) -> int:
        return self.support_obs.shape[0]

    def clear(self) -> None:
        self._cache.clear()

    def cached(self, delta: float | None) -> bool:
        return _key(delta) in self._cache

    def get(self, delta: float | None) -> tuple[Tensor, Tensor]:
        """(embeddings [M, d_z], squared norms [M]) of the support under ``delta`` (None: Δ-independent)."""
        key = _key(delta)
        hit = self._cache.get(key)
        if hit is not None:
            self._cache.move_to_end(key)
            return hit
        with torch.no_grad():
            chunks = []
            for start in range(0, len(self), self.batch_size):
                obs = self.support_obs[start : start + self.batch_size]
                if key is not None:
                    delta = torch.full((obs.shape[0],), key, dtype=obs.dtype, device=obs.device)
                elif self.support_delta is not None:
                    delta = self.support_delta[start : start + self.batch_size]
                else:
                    delta = None
                chunks.append(self.embed(obs, delta))
            emb = torch.cat(chunks)
        entry = (emb, emb.square().sum(-1))
        self._cache[key] = entry
        if len(self._cache) > self.cache_size:
            self._cache.popitem(last=False)
        return entry


def _key(delta: float | None) -> float | None:
    if delta is None:
        return None
    value = float(delta)
    if math.isnan(value) or not 0.0 <= value <= 1.0:
        raise ValueError(f"preference delta must be in [0, 1], got {value}")
    # Round to float32 so that 0.3 given as a Python float and as a float32 tensor share one entry.
    return float(np.float32(value))
