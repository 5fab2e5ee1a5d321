"""Deformation analysis of a conditioned representation: how ψ_Δ, its FiLM parameters and A_Δ move with Δ.

For a fixed subset of states embedded at every Δ of a grid (``embed_over_deltas``), three matrices over
pairs (Δ_i, Δ_j) tell how the latent geometry deforms:

* ``knn_overlap``: the mean fraction of each state's k nearest neighbours (within the subset, itself
  excluded) under ψ_Δi that are also among its k nearest under ψ_Δj (local topology; 1 = unchanged);
* ``distance_spearman``: Spearman's ρ between the latent distances of a fixed seeded set of state pairs
  under ψ_Δi and under ψ_Δj (global distance ranking; 1 = preserved);
* ``procrustes``: the RMS residual after the best orthogonal alignment (rotation or reflection) of the
  two embeddings, each first centred and scaled to unit RMS norm (so a change of overall scale or a
  translation costs nothing; 0 = a rigid motion, √2 = no better than unrelated point clouds).

The scale of ψ_Δ itself, ``latent_mean_square_by_delta`` (the subset's mean ψ² per latent dimension
at each Δ: the quantity of the norm constraint, here for every state under every Δ, not only under its
own trajectories' Δ), since the planner is blind to a change of scale and the critic is not.

And two paths over Δ of the conditioning itself: the FiLM generator's output (λ − 1, β over every site:
its L2 norm is how far the encoder's modulation departs from the identity; 0 for kinds without FiLM) and
A_Δ (Frobenius norm), each with its first two principal components across the grid.

An unconditioned representation (IvI) is the control: every overlap, ρ is 1 and every residual 0.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.stats import rankdata
from torch import Tensor, nn

from momo_rl.preference import check_delta

DEFAULT_DELTAS = tuple(round(0.1 * i, 1) for i in range(11))
PROCRUSTES_CONVENTION = ("each embedding centred and scaled to unit RMS norm, then the orthogonal map "
                         "(rotation or reflection) minimising the residual; RMS residual per state")


@dataclass(frozen=True)
class AnalysisProtocol:
    """How the analysis samples: ``n_states`` states (seeded), ``k`` neighbours, ``n_pairs`` state pairs."""

    n_states: int = 2000
    k: int = 10
    n_pairs: int = 200_000
    seed: int = 0
    deltas: tuple[float, ...] = DEFAULT_DELTAS

    def validate(self, available_states: int) -> None:
        if not 2 <= self.n_states <= available_states:
            raise ValueError(f"n_states must be in [2, {available_states}] (the states given), "
                             f"got {self.n_states}")
        if not 1 <= self.k < self.n_states:
            raise ValueError(f"k must be in [1, n_states - 1 = {self.n_states - 1}], got {self.k}")
        if self.n_pairs < 2:
            raise ValueError(f"n_pairs must be >= 2, got {self.n_pairs}")
        if not self.deltas:
            raise ValueError("deltas must be a non-empty list of values in [0, 1], got []")
        check_delta(list(self.deltas), "deltas")


@dataclass
class DeformationAnalysis:
    """Every result of :func:`analyze`; matrices are [D, D] over ``deltas``, paths [D] or [D, 2]."""

    deltas: list[float]
    knn_overlap: np.ndarray
    distance_spearman: np.ndarray
    procrustes: np.ndarray
    film_norm_by_delta: np.ndarray
    transition_fro_by_delta: np.ndarray
    latent_mean_square_by_delta: np.ndarray
    film_pca: np.ndarray
    transition_pca: np.ndarray
    protocol: dict[str, Any] = field(default_factory=dict)

    def to_json(self, command: str, digits: int = 5) -> dict[str, Any]:
        """The ``analysis.json`` schema: the seven results, ``protocol`` and ``command``."""

        def rounded(a: np.ndarray) -> Any:
            values = np.round(np.asarray(a, dtype=np.float64), digits).astype(object)
            values[~np.isfinite(np.asarray(a, dtype=np.float64))] = None  # an undefined ρ: null, not NaN
            return values.tolist()

        out = {name: rounded(getattr(self, name)) for name in
               ("knn_overlap", "distance_spearman", "procrustes", "film_norm_by_delta",
                "transition_fro_by_delta", "latent_mean_square_by_delta")}
        out["deltas"] = [float(d) for d in self.deltas]
        out["protocol"] = self.protocol
        out["command"] = command
        return out


def subset_indices(n_available: int, n_states: int, seed: int) -> Tensor:
    """``n_states`` distinct indices into ``n_available`` states, sorted, from a seeded permutation."""
    g = torch.Generator().manual_seed(seed)
    return torch.randperm(n_available, generator=g)[:n_states].sort().values


def embed_over_deltas(representation: nn.Module, obs: Tensor, deltas: list[float]) -> Tensor:
    """ψ_Δ(obs) for every Δ: [D, N, d_z] (float64). Unconditioned kinds ignore Δ."""
    with torch.no_grad():
        rows = [representation.encoder_at(float(d))(obs).double().contiguous() for d in deltas]
    return torch.stack(rows)


def nearest_neighbour_sets(z: Tensor, k: int) -> Tensor:
    """Indices [N, k] of each row's k nearest other rows of z [N, d] (squared Euclidean, itself excluded)."""
    d2 = torch.cdist(z, z).square()
    d2.fill_diagonal_(float("inf"))
    return d2.topk(k, dim=1, largest=False).indices


def knn_overlap_matrix(embeddings: Tensor, k: int) -> np.ndarray:
    """[D, D]: mean over states of |kNN_Δi ∩ kNN_Δj| / k for embeddings [D, N, d]."""
    n_deltas, n = embeddings.shape[:2]
    sets = [nearest_neighbour_sets(z, k) for z in embeddings]
    rows = torch.arange(n).unsqueeze(1)
    out = np.ones((n_deltas, n_deltas))
    for j in range(n_deltas):
        member = torch.zeros(n, n, dtype=torch.bool)
        member[rows, sets[j]] = True  # member[s, t]: t is among s's k nearest under Δ_j
        for i in range(j):
            out[i, j] = out[j, i] = member.gather(1, sets[i]).double().mean().item()
    return out


def sample_pairs(n_states: int, n_pairs: int, seed: int) -> Tensor:
    """[P, 2] seeded state pairs (a, b) with a ≠ b (P ≤ n_pairs: pairs drawn equal are dropped)."""
    g = torch.Generator().manual_seed(seed + 1)  # not the subset's stream
    pairs = torch.randint(n_states, (n_pairs, 2), generator=g)
    return pairs[pairs[:, 0] != pairs[:, 1]]


def distance_spearman_matrix(embeddings: Tensor, pairs: Tensor) -> np.ndarray:
    """[D, D]: Spearman's ρ of the pairs' latent distances under Δ_i and Δ_j (average ranks for ties)."""
    dist = (embeddings[:, pairs[:, 0]] - embeddings[:, pairs[:, 1]]).norm(dim=-1).numpy()  # [D, P]
    ranks = rankdata(dist, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        rho = np.corrcoef(ranks)  # a Δ whose distances are all equal has no ranking: NaN
    return np.atleast_2d(rho)


def _standardise(z: Tensor) -> Tensor:
    centred = z - z.mean(0)
    rms = centred.square().sum(-1).mean().sqrt()
    return centred / rms if rms > 0 else centred


def procrustes_residual(x: Tensor, y: Tensor) -> float:
    """RMS of x̂R − ŷ per state for the best orthogonal R, x̂, ŷ centred and at unit RMS norm."""
    xs, ys = _standardise(x), _standardise(y)
    u, _, vh = torch.linalg.svd(xs.T @ ys)
    residual = xs @ (u @ vh) - ys
    return residual.square().sum(-1).mean().sqrt().item()


def procrustes_matrix(embeddings: Tensor) -> np.ndarray:
    """[D, D] of :func:`procrustes_residual` (symmetric: both sides are standardised alike)."""
    n_deltas = embeddings.shape[0]
    out = np.zeros((n_deltas, n_deltas))
    for i in range(n_deltas):
        for j in range(i + 1, n_deltas):
            out[i, j] = out[j, i] = procrustes_residual(embeddings[i], embeddings[j])
    return out


def film_outputs(representation: nn.Module, deltas: list[float]) -> Tensor:
    """The FiLM generator's raw output (λ − 1 and β of every site) per Δ: [D, F]; [D, 0] without FiLM."""
    film, embedding = getattr(representation, "film", None), getattr(representation, "embedding", None)
    if film is None or embedding is None:
        return torch.zeros(len(deltas), 0, dtype=torch.float64)
    device = next(film.parameters()).device
    d = torch.tensor(deltas, dtype=torch.float32, device=device).unsqueeze(-1)
    with torch.no_grad():
        return film.net(embedding(d)).double().cpu()


def transitions(representation: nn.Module, deltas: list[float]) -> Tensor:
    """A_Δ per Δ: [D, d_z, d_z] (float64; the same A at every Δ for unconditioned kinds)."""
    d = torch.tensor(deltas, dtype=torch.float32)
    with torch.no_grad():
        A = representation.transition(d)
    return A.detach().expand(len(deltas), *A.shape[-2:]).double().cpu()


def pca_path(x: Tensor) -> np.ndarray:
    """[D, 2]: rows of x [D, F] projected on their first two principal components (zeros where none).

    Each component's sign is fixed so that its largest loading is positive (reproducible figures)."""
    out = np.zeros((x.shape[0], 2))
    if x.shape[0] < 2 or x.shape[1] == 0:
        return out
    centred = x - x.mean(0)
    _, s, vh = torch.linalg.svd(centred, full_matrices=False)
    for c in range(min(2, vh.shape[0])):
        if s[c] <= 1e-12 * max(float(s[0]), 1.0):
            break  # no variance left along this direction
        v = vh[c] * torch.sign(vh[c][vh[c].abs().argmax()])
        out[:, c] = (centred @ v).numpy()
    return out


def analyze(representation: nn.Module, obs: Tensor, protocol: AnalysisProtocol | None = None,
            ) -> DeformationAnalysis:
    """The deformation analysis of ``representation`` on a seeded subset of ``obs`` [M, obs_dim]."""
    protocol = protocol or AnalysisProtocol()
    if obs.dim() != 2 or obs.shape[1] != representation.obs_dim:
        raise ValueError(f"obs must have shape [M, {representation.obs_dim}], got {tuple(obs.shape)}")
    protocol.validate(obs.shape[0])
    deltas = [float(d) for d in protocol.deltas]
    subset = subset_indices(obs.shape[0], protocol.n_states, protocol.seed)
    embeddings = embed_over_deltas(representation, obs[subset], deltas)
    if not bool(torch.isfinite(embeddings).all()):
        raise ValueError("the representation gives NaN or inf embeddings on these states")
    pairs = sample_pairs(protocol.n_states, protocol.n_pairs, protocol.seed)
    film = film_outputs(representation, deltas)
    A = transitions(representation, deltas)
    return DeformationAnalysis(
        deltas=deltas,
        knn_overlap=knn_overlap_matrix(embeddings, protocol.k),
        distance_spearman=distance_spearman_matrix(embeddings, pairs),
        procrustes=procrustes_matrix(embeddings),
        film_norm_by_delta=film.norm(dim=-1).numpy(),
        transition_fro_by_delta=torch.linalg.matrix_norm(A).numpy(),
        latent_mean_square_by_delta=embeddings.square().mean((1, 2)).numpy(),
        film_pca=pca_path(film),
        transition_pca=pca_path(A.flatten(1)),
        protocol={**asdict(protocol), "deltas": deltas, "pairs_used": int(pairs.shape[0]),
                  "kind": str(getattr(representation, "kind", "")),
                  "procrustes": PROCRUSTES_CONVENTION,
                  "film_norm": "L2 norm of the FiLM generator's output (λ − 1, β at every site); 0: no FiLM",
                  "knn": "k nearest other states of the subset, squared Euclidean in ψ_Δ",
                  "spearman": "Spearman ρ of the Euclidean latent distances of the seeded state pairs"},
    )


def plot_analysis(result: DeformationAnalysis, path: str | Path, title: str = "") -> Path:
    """The three matrices as heat maps, the two norms over Δ and the two PCA paths, in one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    deltas = np.asarray(result.deltas)
    fig, axes = plt.subplots(2, 3, figsize=(15, 9.5))
    panels = ((result.knn_overlap, f"kNN overlap (k = {result.protocol.get('k')})", (0, 1)),
              (result.distance_spearman, "Spearman ρ of pairwise latent distances", (None, 1)),
              (result.procrustes, "Procrustes RMS residual (centred, unit RMS)", (0, None)))
    ticks = [f"{d:g}" for d in deltas]
    step = max(1, len(deltas) // 6)
    for ax, (matrix, name, (lo, hi)) in zip(axes[0], panels):
        image = ax.imshow(matrix, origin="lower", cmap="viridis", vmin=lo, vmax=hi)
        ax.set_xticks(range(0, len(deltas), step), ticks[::step])
        ax.set_yticks(range(0, len(deltas), step), ticks[::step])
        ax.set(xlabel="Δ_j", ylabel="Δ_i", title=name)
        fig.colorbar(image, ax=ax, fraction=0.046)
    ax = axes[1, 0]
    ax.plot(deltas, result.film_norm_by_delta, "o-", color="tab:blue", label="‖FiLM output‖₂")
    ax.set(xlabel="Δ", title="Conditioning norms over Δ")
    ax.set_ylabel("‖FiLM output‖₂ (λ − 1, β)", color="tab:blue")
    twin = ax.twinx()
    twin.plot(deltas, result.transition_fro_by_delta, "s--", color="tab:red", label="‖A_Δ‖_F")
    twin.set_ylabel("‖A_Δ‖_F", color="tab:red")
    for ax, path_2d, name in ((axes[1, 1], result.film_pca, "FiLM output path"),
                              (axes[1, 2], result.transition_pca, "A_Δ path (flattened)")):
        ax.plot(path_2d[:, 0], path_2d[:, 1], "-", color="0.6", zorder=1)
        points = ax.scatter(path_2d[:, 0], path_2d[:, 1], c=deltas, cmap="coolwarm", zorder=2)
        ax.set(xlabel="PC 1", ylabel="PC 2", title=f"{name}, first two principal components")
        fig.colorbar(points, ax=ax, fraction=0.046, label="Δ")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
