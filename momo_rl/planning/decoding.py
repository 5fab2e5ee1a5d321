"""Decoding latent waypoints to observations: nearest neighbours among the held-out set's embeddings.

IvI and MoMo decode each latent waypoint to the held-out observation whose embedding ψ(s) is nearest in
squared Euclidean distance. For MoMo the support must be embedded under the *queried* Δ (ψ_Δ deforms
with Δ), so embeddings are computed on demand and cached per Δ value; the state-augmented baselines
embed each held-out state with its own trajectory's Δ ([s; Δ_own]), which is Δ-independent and computed once.

Two exact search backends: a chunked brute force in torch (any device, any d_z), and a KD-tree
(scipy) for low-dimensional latents on the CPU, where brute force is memory-bound: 12,000 latent
waypoints against 50,000 held-out states is a 600M-entry distance matrix (≈ 2 s on 2 cores) against
≈ 40 ms for building and querying a tree. ``backend="auto"`` picks the tree on CPU for d_z ≤ 8, once
a query is large enough to pay for building it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from momo_rl.planning.cache import LRUCache

# Elements of one [queries, support] distance block; 2**24 float32 = 64 MiB.
DEFAULT_CHUNK_ELEMENTS = 2**24
KDTREE_MAX_DIM = 8
# A first query of at most this many points goes brute force: both its cost and a KD-tree's build grow
# with the support, so the crossover is a number of query points (≈ 150 on 2 cores at 50k and 450k
# states, d_z = 4: 12 points cost 0.6 / 4.1 ms brute force against a 13 / 114 ms build).
SMALL_QUERY_POINTS = 64
Backend = Literal["auto", "torch", "kdtree"]
BACKENDS = ("auto", "torch", "kdtree")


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


class SupportIndex:
    """Exact nearest-neighbour search over one set of support embeddings [M, d_z].

    ``backend="auto"`` on CPU with d_z ≤ 8 answers the first query by brute force when it is small (at
    most ``small_query_points`` latent points, e.g. one 12-waypoint plan) and builds the KD-tree at the
    next query or at a large one: a cold single query does not pay ≈ 13 ms (50k states) of tree building,
    repeated queries at the same Δ get the tree's ≈ 0.1 ms lookups.
    """

    def __init__(
        self,
        embeddings: Tensor,
        backend: Backend = "auto",
        chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
        small_query_points: int = SMALL_QUERY_POINTS,
    ) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"decoding backend must be one of {BACKENDS}, got {backend!r}")
        if embeddings.dim() != 2 or embeddings.shape[0] == 0:
            raise ValueError(
                f"support embeddings must have shape [M, d] with M > 0, got {tuple(embeddings.shape)}"
            )
        # A float64 sum is non-finite iff an entry is NaN or inf (float16/32 entries cannot overflow it):
        # ≈ 35 µs on 50k × 4 against ≈ 0.3 ms for an elementwise isfinite, which a cold query would pay.
        if not bool(torch.isfinite(embeddings.sum(dtype=torch.float64))):
            finite = bool(torch.isfinite(embeddings).all())
            what = "values near float overflow" if finite else "NaN or inf"
            raise ValueError(f"support embeddings contain {what}: the representation is broken at this Δ")
        self.small_query_points = small_query_points if backend == "auto" else 0
        if backend == "auto":
            low_dim = embeddings.shape[1] <= KDTREE_MAX_DIM
            backend = "kdtree" if embeddings.device.type == "cpu" and low_dim else "torch"
        self.embeddings = embeddings
        self.backend = backend
        self.chunk_elements = chunk_elements
        self.sqnorm = embeddings.square().sum(-1)
        self._tree: cKDTree | None = None
        self._queried = False

    def __len__(self) -> int:
        return self.embeddings.shape[0]

    def query(self, latents: Tensor, k: int = 1) -> tuple[Tensor, Tensor]:
        """Indices [..., k] and squared distances [..., k] of the k nearest support rows, nearest first."""
        # The first query at this Δ, if small, goes brute force; a second one means the Δ is in use
        # (or the query is large): then the tree pays for itself.
        points = latents.numel() // max(latents.shape[-1], 1)
        small = self._tree is None and not self._queried and points <= self.small_query_points
        self._queried = True
        if self.backend == "torch" or small:
            return nearest_neighbours(latents, self.embeddings, k, self.sqnorm, self.chunk_elements)
        d = self.embeddings.shape[1]
        if latents.dim() < 1 or latents.shape[-1] != d:
            raise ValueError(
                f"queries must have shape [..., {d}] to match the support, got {tuple(latents.shape)}"
            )
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= len(self):
            raise ValueError(f"k must be an int in [1, {len(self)}] (the support size), got {k!r}")
        tree = self._tree
        if tree is None:  # two threads may both build it: equal trees, the last one kept
            tree = self._tree = cKDTree(self.embeddings.detach().cpu().double().numpy(), balanced_tree=False)
        flat = latents.detach().reshape(-1, d).cpu().double().numpy()
        dist, idx = tree.query(flat, k=k)
        shape = (*latents.shape[:-1], k)
        idx_t = torch.as_tensor(np.asarray(idx, dtype=np.int64).reshape(shape), device=latents.device)
        dist_t = torch.as_tensor(np.square(dist).reshape(shape), dtype=latents.dtype, device=latents.device)
        return idx_t, dist_t


class SupportEmbeddings:
    """The held-out set's embeddings, computed on demand and cached per Δ (LRU, ``cache_size`` entries).

    ``get(Δ)`` embeds the support under the queried Δ: ``embed(support_obs, Δ as a 0-d tensor)`` (MoMo).
    ``get(None)`` is the Δ-independent embedding: ``embed(support_obs, support_delta)`` when the support's
    own Δ are given (state-augmented baselines: [s; Δ_own]), else ``embed(support_obs, None)`` (IvI).
    Embedding runs under ``torch.no_grad`` in ``batch_size`` chunks; each entry is a :class:`SupportIndex`.
    """

    def __init__(
        self,
        embed: Callable[[Tensor, Tensor | None], Tensor],
        support_obs: Tensor,
        support_delta: Tensor | None = None,
        cache_size: int = 16,
        batch_size: int = 65536,
        backend: Backend = "auto",
        chunk_elements: int = DEFAULT_CHUNK_ELEMENTS,
    ) -> None:
        if support_obs.dim() != 2 or support_obs.shape[0] == 0:
            raise ValueError(
                f"support observations must have shape [M, obs_dim], M > 0; got {tuple(support_obs.shape)}"
            )
        if support_delta is not None and support_delta.shape != support_obs.shape[:1]:
            raise ValueError(
                f"support_delta must have shape [{support_obs.shape[0]}], got {tuple(support_delta.shape)}"
            )
        if backend not in BACKENDS:
            raise ValueError(f"decoding backend must be one of {BACKENDS}, got {backend!r}")
        self.backend: Backend = backend
        self.chunk_elements = chunk_elements
        self.embed = embed
        self.support_obs = support_obs
        self.support_delta = support_delta
        self.cache_size = cache_size
        self.batch_size = batch_size
        self._cache: LRUCache[float | None, SupportIndex] = LRUCache(cache_size)

    def __len__(self) -> int:
        return self.support_obs.shape[0]

    def clear(self) -> None:
        self._cache.clear()

    def cached(self, delta: float | None) -> bool:
        return _key(delta) in self._cache

    def get(self, delta: float | None) -> SupportIndex:
        """The search index over the support's embeddings under ``delta`` (None: Δ-independent)."""
        key = _key(delta)
        return self._cache.get_or_make(key, lambda: self._index(key))

    def _index(self, key: float | None) -> SupportIndex:
        with torch.no_grad():
            chunks = []
            for start in range(0, len(self), self.batch_size):
                obs = self.support_obs[start : start + self.batch_size]
                if key is not None:
                    # One 0-d Δ for the whole chunk: lets a representation compute its Δ-conditioning once.
                    delta = torch.tensor(key, dtype=obs.dtype, device=obs.device)
                elif self.support_delta is not None:
                    delta = self.support_delta[start : start + self.batch_size]
                else:
                    delta = None
                chunks.append(self.embed(obs, delta))
            emb = chunks[0] if len(chunks) == 1 else torch.cat(chunks)  # one chunk: keep its layout
        return SupportIndex(emb, self.backend, self.chunk_elements)


def _key(delta: float | None) -> float | None:
    if delta is None:
        return None
    value = float(delta)
    if math.isnan(value) or not 0.0 <= value <= 1.0:
        raise ValueError(f"preference delta must be in [0, 1], got {value}")
    # Round to float32 so that 0.3 given as a Python float and as a float32 tensor share one entry.
    return float(np.float32(value))
