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

import heapq
import importlib.util
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from scipy.spatial import cKDTree
from torch import Tensor

from momo_rl.planning.cache import LRUCache
from momo_rl.preference import delta_key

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
        return delta_key(delta) in self._cache

    def get(self, delta: float | None) -> SupportIndex:
        """The search index over the support's embeddings under ``delta`` (None: Δ-independent)."""
        key = delta_key(delta)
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


# -- approximate decoding at scale: a grid of Δ values, candidates, exact ψ_Δ on the candidates only -------

Decode = Literal["exact", "indexed"]
DECODE_MODES = ("exact", "indexed")
GridBackend = Literal["auto", "kdtree", "torch", "faiss"]
GRID_BACKENDS = ("auto", "kdtree", "torch", "faiss")
# At this many support states and more, ``grid backend="auto"`` takes FAISS (when installed) for latents
# above KDTREE_MAX_DIM; at d_z ≤ 8 a KD-tree stays faster (1M states, d_z = 4, 12 points, k = 64, one
# core: 1.6 ms against 4.2 ms for an IVF index at nprobe 16 and 124 ms for a flat one).
FAISS_MIN_SUPPORT = 1_000_000


@dataclass(frozen=True)
class GridIndexConfig:
    """How ``decode="indexed"`` finds candidates (see :class:`DeltaGridIndex`).

    grid_size: the uniform grid of Δ in [0, 1] it starts from; max_grid_size: the most values after
    refinement (cells whose embeddings move more than ``refine_tolerance`` × the support's typical
    nearest-neighbour distance between their ends are halved, largest first); candidates: k per latent
    waypoint; sample_rows / align_rows: support rows that measure the cells / align a query's Δ to its grid
    value; backend: the search over one grid value's embeddings.
    """

    grid_size: int = 11
    max_grid_size: int = 21
    candidates: int = 32
    refine_tolerance: float = 1.0
    sample_rows: int = 2048
    align_rows: int = 128
    backend: GridBackend = "auto"
    cache_size: int = 16  # queried Δ whose alignment to their grid value is kept

    def __post_init__(self) -> None:
        for name in ("grid_size", "max_grid_size", "candidates", "sample_rows", "align_rows", "cache_size"):
            value = getattr(self, name)
            low = 2 if name == "grid_size" else 1
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise ValueError(f"index {name} must be an int >= {low}, got {value!r}")
        if self.max_grid_size < self.grid_size:
            raise ValueError(
                f"index max_grid_size ({self.max_grid_size}) must be >= grid_size ({self.grid_size})"
            )
        if not self.refine_tolerance > 0:
            raise ValueError(f"index refine_tolerance must be > 0, got {self.refine_tolerance!r}")
        if self.backend not in GRID_BACKENDS:
            raise ValueError(f"index backend must be one of {GRID_BACKENDS}, got {self.backend!r}")


class _GridPoint:
    """One grid value's support embeddings behind a top-k search (KD-tree, FAISS IVF or torch brute force)."""

    def __init__(self, embeddings: Tensor, backend: str, align_rows: Tensor) -> None:
        self.backend = backend
        self.device = embeddings.device
        self.align = embeddings[align_rows].double()  # ψ_g of the alignment rows
        self.memory_bytes = 0
        if backend == "kdtree":
            data = embeddings.detach().cpu().double().numpy()
            self.tree = cKDTree(data, balanced_tree=False)  # keeps its own float64 copy of the data
            self.memory_bytes = data.nbytes + self.tree.indices.nbytes
        elif backend == "faiss":
            self.faiss = _faiss_index(embeddings.detach().cpu().float().contiguous().numpy())
            self.memory_bytes = embeddings.shape[0] * (embeddings.shape[1] * 4 + 8)  # vectors and ids
        else:
            self.embeddings = embeddings.contiguous()
            self.sqnorm = self.embeddings.square().sum(-1)
            self.memory_bytes = self.embeddings.nbytes + self.sqnorm.nbytes

    def search(self, queries: Tensor, k: int) -> Tensor:
        """Indices [P, k] of the k support rows whose embedding here is nearest to each query [P, d]."""
        if self.backend == "kdtree":
            _, idx = self.tree.query(queries.detach().cpu().double().numpy(), k=k)
            return torch.as_tensor(np.asarray(idx, dtype=np.int64).reshape(-1, k), device=self.device)
        if self.backend == "faiss":
            _, idx = self.faiss.search(queries.detach().cpu().float().contiguous().numpy(), k)
            # fewer than k rows in the probed lists: -1 slots; repeat the nearest (a harmless duplicate)
            idx = np.where(idx < 0, idx[:, :1], idx)
            return torch.as_tensor(idx.astype(np.int64), device=self.device)
        idx, _ = nearest_neighbours(queries.to(self.embeddings.dtype), self.embeddings, k, self.sqnorm)
        return idx


def _faiss_index(data: np.ndarray) -> object:  # faiss.IndexIVFFlat (faiss is an optional extra)
    try:
        import faiss
    except ImportError as e:
        raise ImportError('decoding index backend "faiss" needs faiss-cpu: pip install -e ".[faiss]"') from e
    m, d = data.shape
    nlist = max(1, min(4096, int(math.sqrt(m))))
    index = faiss.IndexIVFFlat(faiss.IndexFlatL2(d), d, nlist)
    index.train(data[:: max(1, m // (64 * nlist))])  # ≥ 64 training points per list
    index.add(data)
    index.nprobe = min(nlist, 16)
    return index


class DeltaGridIndex:
    """Approximate nearest-neighbour decoding under ψ_Δ without embedding the whole support at each new Δ.

    The support is embedded once at a grid of Δ values and each grid value gets a top-k search index. A
    query at Δ takes the nearest grid value g, maps its latent waypoints into g's embedding space by an
    affine fit of ψ_g → ψ_Δ on ``align_rows`` support rows (ψ_Δ moves smoothly but not negligibly with Δ:
    a trained four-obstacle model moves 1.2 between Δ = 0.40 and 0.437 where its typical nearest-neighbour
    distance is 0.5), fetches the k nearest rows there, embeds only those under the exact ψ_Δ and picks
    the nearest among them exactly. Cost per cold query: ψ_Δ of align_rows + k·points rows, not M.

    The grid starts uniform (``grid_size``) and cells whose ends differ by more than ``refine_tolerance``
    × the support's median nearest-neighbour distance (after the same affine fit, median over
    ``sample_rows`` rows) are halved, largest first, up to ``max_grid_size`` values. The grid is chosen
    at the first query and each grid value's index is built when a query first needs it (or all by
    :meth:`build`); both are safe under concurrent queries.
    """

    def __init__(
        self,
        encoder_at: Callable[[float], Callable[[Tensor], Tensor]],
        support_obs: Tensor,
        config: GridIndexConfig | None = None,
    ) -> None:
        if support_obs.dim() != 2 or support_obs.shape[0] == 0:
            raise ValueError(
                f"support observations must have shape [M, obs_dim], M > 0; got {tuple(support_obs.shape)}"
            )
        self.config = config or GridIndexConfig()
        self.encoder_at = encoder_at
        self.support_obs = support_obs
        m = support_obs.shape[0]
        device = support_obs.device
        self.sample_rows = torch.linspace(0, m - 1, min(m, self.config.sample_rows), device=device).long()
        self.align_rows = torch.linspace(0, m - 1, min(m, self.config.align_rows), device=device).long()
        self._grid: list[float] | None = None
        self._lock = threading.Lock()
        self._points: LRUCache[float, _GridPoint] = LRUCache(self.config.max_grid_size)
        # per queried Δ: its grid value's index and the affine map (shift, inverse) into that value's space
        self._alignments: LRUCache[float, tuple[_GridPoint, Tensor, Tensor] | tuple[_GridPoint]] = LRUCache(
            self.config.cache_size
        )
        self.backend: str = self.config.backend
        self.nn_scale: float | None = None

    def __len__(self) -> int:
        return self.support_obs.shape[0]

    @property
    def grid(self) -> list[float]:
        """The grid of Δ values (chosen at the first call)."""
        if self._grid is None:
            with self._lock:
                if self._grid is None:
                    self._grid = self._choose_grid()
        return self._grid

    def build(self) -> DeltaGridIndex:
        """Embed the support and build the search index at every grid value now (else at first use)."""
        for g in self.grid:
            self._point(g)
        return self

    def memory_bytes(self) -> int:
        """Bytes held by the grid values' indices built so far."""
        return sum(p.memory_bytes for g in self.grid if (p := self._points.get(g)) is not None)

    def nearest_grid_value(self, delta: float) -> float:
        grid = self.grid
        return grid[int(np.argmin(np.abs(np.asarray(grid) - delta)))]

    def _point(self, g: float) -> _GridPoint:
        return self._points.get_or_make(g, lambda: self._make_point(g))

    def _make_point(self, g: float) -> _GridPoint:
        with torch.no_grad():
            emb = self.encoder_at(g)(self.support_obs)
        return _GridPoint(emb, self._resolve_backend(emb), self.align_rows)

    def _resolve_backend(self, emb: Tensor) -> str:
        if self.backend != "auto":
            return self.backend
        low_dim = emb.shape[1] <= KDTREE_MAX_DIM
        if emb.device.type == "cpu" and low_dim:
            return "kdtree"
        if emb.device.type == "cpu" and len(self) >= FAISS_MIN_SUPPORT and importlib.util.find_spec("faiss"):
            return "faiss"
        return "torch"

    def _choose_grid(self) -> list[float]:
        """The uniform grid, its cells halved (largest move first) while they move more than tolerated."""
        cfg = self.config
        self.nn_scale = self._nn_scale()
        sample = self.support_obs[self.sample_rows]

        def embed(g: float) -> Tensor:
            with torch.no_grad():
                return self.encoder_at(g)(sample).double()

        at = {g: embed(g) for g in (delta_key(v) for v in np.linspace(0.0, 1.0, cfg.grid_size))}
        limit = cfg.refine_tolerance * self.nn_scale
        heap: list[tuple[float, float, float]] = []

        def push(a: float, b: float) -> None:
            if b - a > 1e-4:  # no cell narrower than float32 keys can tell apart usefully
                heapq.heappush(heap, (-_affine_residual(at[a], at[b]), a, b))

        values = sorted(at)
        for a, b in zip(values[:-1], values[1:]):
            push(a, b)
        while heap and len(at) < cfg.max_grid_size and -heap[0][0] > limit:
            _, a, b = heapq.heappop(heap)
            mid = delta_key((a + b) / 2)
            at[mid] = embed(mid)
            push(a, mid)
            push(mid, b)
        return sorted(at)

    def _nn_scale(self) -> float:
        """Median distance from a sample row to its nearest other support row, under ψ at Δ = 0."""
        point = self._point(0.0)
        encode = self.encoder_at(0.0)
        with torch.no_grad():
            emb = encode(self.support_obs[self.sample_rows]).double()
            if len(self) < 2:
                return 1.0
            idx = point.search(emb.to(self.support_obs.dtype), 2)
            other = torch.where(idx[:, 0] == self.sample_rows, idx[:, 1], idx[:, 0])
            dist = (encode(self.support_obs[other]).double() - emb).norm(dim=1)
        scale = float(dist.median())
        return scale if math.isfinite(scale) and scale > 0 else 1e-6

    def query(
        self, latents: Tensor, delta: float, encoder: Callable[[Tensor], Tensor], k: int = 1
    ) -> tuple[Tensor, Tensor]:
        """Indices [..., k] and squared distances [..., k] of the k nearest candidates under ψ_Δ.

        ``encoder`` is ψ at ``delta`` (the planner's frozen encoder); distances are exact for the
        candidates, the candidates the nearest rows at the nearest grid value."""
        d = latents.shape[-1]
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= len(self):
            raise ValueError(f"k must be an int in [1, {len(self)}] (the support size), got {k!r}")
        flat = latents.reshape(-1, d)
        key = delta_key(delta)
        with torch.no_grad():
            point, *mapping = self._alignments.get_or_make(key, lambda: self._alignment(key, encoder))
            queries = flat if not mapping else ((flat.double() - mapping[0]) @ mapping[1]).to(flat.dtype)
            cand = point.search(queries, min(len(self), max(k, self.config.candidates)))
            rows, inverse = cand.unique(return_inverse=True)
            emb = encoder(self.support_obs[rows]).to(flat.dtype)
            d2 = (emb[inverse] - flat.unsqueeze(1)).square().sum(-1)
            dist, pos = d2.topk(k, dim=1, largest=False, sorted=True)
        shape = (*latents.shape[:-1], k)
        return cand.gather(1, pos).reshape(shape), dist.reshape(shape)


    def _alignment(
        self, key: float, encoder: Callable[[Tensor], Tensor]
    ) -> tuple[_GridPoint, Tensor, Tensor] | tuple[_GridPoint]:
        """The grid value nearest ``key`` and the map of ψ_key's space into its own (none if degenerate)."""
        point = self._point(self.nearest_grid_value(key))
        target = encoder(self.support_obs[self.align_rows]).double()
        mapping = _inverse_affine(point.align, target)
        return (point,) if mapping is None else (point, *mapping)


def _affine_fit(source: Tensor, target: Tensor) -> Tensor | None:
    """W [d+1, d] with target ≈ [source, 1] W (least squares), or None when the fit is degenerate."""
    x = torch.cat([source, source.new_ones(source.shape[0], 1)], 1)
    if x.shape[0] < x.shape[1]:
        return None
    try:
        w = torch.linalg.lstsq(x, target).solution
    except RuntimeError:
        return None
    return w if bool(torch.isfinite(w).all()) else None


def _affine_residual(source: Tensor, target: Tensor) -> float:
    """Median row distance between ``target`` and its best affine image of ``source``."""
    w = _affine_fit(source, target)
    fitted = source if w is None else torch.cat([source, source.new_ones(source.shape[0], 1)], 1) @ w
    return float((fitted - target).norm(dim=1).median())


def _inverse_affine(source: Tensor, target: Tensor) -> tuple[Tensor, Tensor] | None:
    """(shift, inverse) with z ↦ (z − shift) @ inverse taking ``target``'s space into ``source``'s, the
    inverse of the affine fit target ≈ source @ linear + shift; None when that fit is degenerate."""
    w = _affine_fit(source, target)
    if w is None:
        return None
    linear, shift = w[:-1], w[-1]
    if float(torch.linalg.cond(linear)) > 1e8:  # nearly singular: the fit says little, keep z as it is
        return None
    return shift, torch.linalg.inv(linear)
