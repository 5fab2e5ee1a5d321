"""The five representations behind one interface (docs/DESIGN.md, "Representations").

``encode(obs, delta)`` gives ψ (ψ_Δ for conditioned kinds), ``transition(delta)`` gives A (A_Δ), and
``contrastive_logits`` gives the B×B matrix M[i, j] = −½‖φ(s_i) − ψ(s⁺_j)‖² that the InfoNCE losses of
``momo_rl.models.losses`` consume (for MoMo every future j is embedded under the anchor's Δ_i).

Every method takes full observations [..., obs_dim]; the representation itself keeps only the dims its
config names (``ModelConfig.repr_index``, the env spec's, e.g. the Drone's position and velocity, 6 of 18).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor, nn

from momo_rl.models.conditioning import ConditionEmbedding, FiLMGenerator, LowRankTransition
from momo_rl.models.config import ModelConfig
from momo_rl.models.encoders import FrozenEncoder, ResidualMLP
from momo_rl.preference import check_delta


def delta_column(delta: Tensor | float, batch_shape: torch.Size | tuple[int, ...] | None = None,
                 device: torch.device | str | None = None) -> Tensor:
    """Validate Δ ∈ [0, 1] and return it as [*batch_shape, 1] (a scalar or [...] or [..., 1] input)."""
    d = compact_delta(delta, batch_shape, device)
    return d if batch_shape is None else d.expand(*batch_shape, 1)


def compact_delta(delta: Tensor | float, batch_shape: torch.Size | tuple[int, ...] | None = None,
                  device: torch.device | str | None = None) -> Tensor:
    """:func:`delta_column` without the final expand: Δ as [..., 1] at its own shape, which broadcasts to
    [*batch_shape, 1] (checked). A 0-d Δ comes back as [1], so Δ-only work runs once, not once per row."""
    d = torch.as_tensor(delta, device=device)
    if not torch.is_floating_point(d):
        d = d.float()
    check_delta(d)
    if batch_shape is None:
        return d if (d.dim() and d.shape[-1] == 1) else d.unsqueeze(-1)
    batch_shape = tuple(batch_shape)
    if not (d.dim() == len(batch_shape) + 1 and d.shape[-1] == 1):
        d = d.unsqueeze(-1)
    target = (*batch_shape, 1)
    try:
        fits = tuple(torch.broadcast_shapes(d.shape, target)) == target
    except RuntimeError:
        fits = False
    if not fits:
        raise ValueError(f"Δ of shape {tuple(torch.as_tensor(delta).shape)} does not broadcast to the "
                         f"observations' batch shape {batch_shape}")
    return d


def observation_selection(repr_index: tuple[int, ...], obs_dim: int) -> slice | list[int] | None:
    """How to pick ``repr_index`` out of [..., obs_dim]: None (all dims in order: nothing to do), a slice
    (a contiguous run: a view, no copy) or a list of dims."""
    if not repr_index or repr_index == tuple(range(obs_dim)):
        return None
    lo = repr_index[0]
    if repr_index == tuple(range(lo, lo + len(repr_index))):
        return slice(lo, lo + len(repr_index))
    return list(repr_index)


def squared_distance_logits(phi: Tensor, psi: Tensor) -> Tensor:
    """M[..., i, j] = −½‖φ_i − ψ_j‖² for phi [..., B, d] and psi [..., B, d] (one big matmul)."""
    cross = phi @ psi.transpose(-1, -2)
    sq = (phi * phi).sum(-1, keepdim=True) + (psi * psi).sum(-1).unsqueeze(-2) - 2 * cross
    return -0.5 * sq


class Representation(nn.Module):
    """Common interface; subclasses set the class attributes below.

    The capabilities are what callers (training, distributed training, the planner) ask, never ``kind``,
    which only names the representation in configs and checkpoints."""

    kind: str = ""
    conditioned: bool = False  # encode / transition depend on Δ
    modulated: bool = False  # ψ_Δ, A_Δ are functions of Δ: futures embedded under each anchor's Δ (MoMo)
    state_augmented: bool = False  # Δ is one more input dim: held-out states carry their own trajectory's Δ
    plans_by: str = "gauss_markov"  # "gauss_markov" | "interpolation"
    trained_by: str = "contrastive"  # "contrastive" (InfoNCE + norm dual on pairs) | "vip" (tuples) | "fit"
    trainable: bool = True  # False: fitted in one step (no optimiser, no training loop)

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        cfg.validate()
        self.cfg = cfg
        self.obs_dim, self.latent_dim, self.norm_target = cfg.obs_dim, cfg.latent_dim, cfg.norm_target
        self.repr_index = tuple(int(i) for i in cfg.repr_index) or tuple(range(cfg.obs_dim))
        self._selection = observation_selection(self.repr_index, cfg.obs_dim)

    def _check_obs(self, obs: Tensor) -> Tensor:
        """Full observations [..., obs_dim] -> the dims the encoder sees [..., len(repr_index)]."""
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(f"{self.kind} expects observations [..., {self.obs_dim}], "
                             f"got {tuple(obs.shape)}")
        return obs if self._selection is None else obs[..., self._selection]

    def _delta_for(self, obs: Tensor, delta: Tensor | float | None) -> Tensor:
        if delta is None:
            raise ValueError(f"{self.kind} is preference-conditioned: encode/transition need a Δ")
        return delta_column(delta, obs.shape[:-1], obs.device).to(obs.dtype)

    def encode(self, obs: Tensor, delta: Tensor | float | None = None) -> Tensor:
        raise NotImplementedError

    def encoder_at(self, delta: Tensor | float | None = None) -> Callable[[Tensor], Tensor]:
        """ψ at one Δ as a function of the observations [N, obs_dim] alone, for inference (no autograd): a
        planner keeps one per queried Δ. Kinds whose Δ-only work is costly (MoMo) do it once, here."""
        if delta is not None:
            check_delta(delta)  # a bad Δ fails here, not at the first call

        def psi(obs: Tensor) -> Tensor:
            with torch.no_grad():
                return self.encode(obs, delta)

        return psi

    def transition(self, delta: Tensor | float | None = None) -> Tensor:
        raise NotImplementedError

    def contrastive_logits(self, anchor: Tensor, future: Tensor, delta: Tensor, group: int = 0,
                           bf16: bool = False) -> tuple[Tensor, Tensor, Tensor]:
        """(M [G, K, K], ψ of anchors [B, d], ψ of positive futures [B, d]); G·K = B (G = 1 by default).

        ``group`` contrasts each pair only with the K − 1 others of its group; ``bf16`` lowers the precision
        of the B² part (MoMo only; the other kinds have no B² encoder work)."""
        raise NotImplementedError(f"{self.kind} is not trained with a contrastive loss")


def _groups(x: Tensor, group: int) -> Tensor:
    """[B, ...] → [G, K, ...] with K = group (or B when group is 0)."""
    B = x.shape[0]
    K = group or B
    if B % K:
        raise ValueError(f"batch size {B} is not a multiple of loss.negatives_group={K}")
    return x.reshape(B // K, K, *x.shape[1:])


class IvIRepresentation(Representation):
    """IvI: ψ a residual MLP on s, φ(s) = A ψ(s) with A learned (identity init); Δ is ignored."""

    kind = "ivi"
    conditioned = False

    def __init__(self, cfg: ModelConfig, device: torch.device | str | None = None):
        super().__init__(cfg)
        self.encoder = ResidualMLP(self.input_dim, cfg.latent_dim, cfg.width, cfg.n_blocks, device=device)
        self.A = nn.Parameter(torch.eye(cfg.latent_dim, device=device))

    @property
    def input_dim(self) -> int:
        return self.cfg.input_dim

    def _inputs(self, obs: Tensor, delta: Tensor | float | None) -> Tensor:
        return self._check_obs(obs)

    def encode(self, obs: Tensor, delta: Tensor | float | None = None) -> Tensor:
        return self.encoder(self._inputs(obs, delta))

    def transition(self, delta: Tensor | float | None = None) -> Tensor:
        if delta is None:
            return self.A
        d = delta_column(delta, device=self.A.device)
        return self.A.expand(*d.shape[:-1], self.latent_dim, self.latent_dim)

    def contrastive_logits(self, anchor: Tensor, future: Tensor, delta: Tensor, group: int = 0,
                           bf16: bool = False) -> tuple[Tensor, Tensor, Tensor]:
        psi_a = self.encode(anchor, delta)
        psi_f = self.encode(future, delta)
        phi = psi_a @ self.A.t()
        return squared_distance_logits(_groups(phi, group), _groups(psi_f, group)), psi_a, psi_f


class IvISARepresentation(IvIRepresentation):
    """IvI-SA: IvI on the augmented state [s; Δ] (anchor and future both carry their trajectory's Δ)."""

    kind = "ivi_sa"
    conditioned = True
    state_augmented = True

    @property
    def input_dim(self) -> int:
        return self.cfg.input_dim + 1

    def _inputs(self, obs: Tensor, delta: Tensor | float | None) -> Tensor:
        return torch.cat([self._check_obs(obs), self._delta_for(obs, delta)], dim=-1)


class MoMoRepresentation(Representation):
    """MoMo: ψ_Δ = FiLM-modulated residual MLP, A_Δ = A0 + U(Δ)V(Δ)ᵀ, all fed by one embedding e(Δ)."""

    kind = "momo"
    conditioned = True
    modulated = True

    def __init__(self, cfg: ModelConfig, device: torch.device | str | None = None):
        super().__init__(cfg)
        self.encoder = ResidualMLP(cfg.input_dim, cfg.latent_dim, cfg.width, cfg.n_blocks, cfg.film_inner,
                                   device=device)
        self.embedding = ConditionEmbedding(cfg.fourier_frequencies, cfg.embed_width, cfg.embed_layers,
                                            cfg.embed_dim, device=device)
        self.film = FiLMGenerator(cfg.embed_dim, self.encoder.num_sites, cfg.width, cfg.film_width,
                                  cfg.film_layers, device=device)
        self.lowrank = LowRankTransition(cfg.embed_dim, cfg.latent_dim, cfg.rank, cfg.lowrank_width,
                                         cfg.lowrank_layers, device=device)

    def encode(self, obs: Tensor, delta: Tensor | float | None = None) -> Tensor:
        """ψ_Δ(obs). Δ is embedded at its own shape, not the observations': one shared Δ (0-d or [1], the
        planner's support embedding) runs the Fourier embedding and the FiLM generator once, and its
        (λ, β) broadcast over all N rows in the encoder; a per-row Δ [N, 1] is embedded row by row."""
        obs = self._check_obs(obs)
        if delta is None:
            raise ValueError(f"{self.kind} is preference-conditioned: encode/transition need a Δ")
        d = compact_delta(delta, obs.shape[:-1], obs.device).to(obs.dtype)
        scales, shifts = self.film(self.embedding(d))
        return self.encoder(obs, scales, shifts)

    def encoder_at(self, delta: Tensor | float | None = None) -> FrozenEncoder | Callable[[Tensor], Tensor]:
        """ψ_Δ at one Δ as a :class:`FrozenEncoder`: the Fourier embedding, the FiLM generator and the block
        products run once here, not once per :meth:`encode` call. With a ``repr_index`` that is not every
        dim, a function that selects those dims of its [N, obs_dim] input and calls the frozen encoder."""
        if delta is None:
            raise ValueError(f"{self.kind} is preference-conditioned: encoder_at needs a Δ")
        d = compact_delta(delta, device=self.lowrank.A0.device).to(self.lowrank.A0.dtype)
        if d.numel() != 1:
            raise ValueError(f"encoder_at takes one Δ, got shape {tuple(torch.as_tensor(delta).shape)}")
        with torch.no_grad():
            scales, shifts = self.film(self.embedding(d.reshape(1)))
        frozen = self.encoder.freeze(scales, shifts)
        if self._selection is None:
            return frozen

        def psi(obs: Tensor) -> Tensor:
            return frozen(self._check_obs(obs))

        return psi

    def transition(self, delta: Tensor | float | None = None) -> Tensor:
        if delta is None:
            raise ValueError("momo is preference-conditioned: transition needs a Δ")
        d = delta_column(delta, device=self.lowrank.A0.device).to(self.lowrank.A0.dtype)
        return self.lowrank(self.embedding(d))

    def contrastive_logits(self, anchor: Tensor, future: Tensor, delta: Tensor,
                           group: int = 0, bf16: bool = False) -> tuple[Tensor, Tensor, Tensor]:
        """M[i, j] = −½‖A_{Δi} ψ_{Δi}(s_i) − ψ_{Δi}(s⁺_j)‖², every future under every anchor's Δ.

        Δ enters only through e(Δ_i), so the embedding, the FiLM parameters and A_Δ are computed once per
        anchor and the future's input layer once per future; the K² encoder evaluations of each group
        then run as [K·K, width] matmuls with the FiLM parameters broadcast over the future axis.
        """
        anchor, future = self._check_obs(anchor), self._check_obs(future)
        d = self._delta_for(anchor, delta)
        e = self.embedding(d)
        scales, shifts = self.film(e)  # each [B, width]
        A = self.lowrank(e)  # [B, d, d]
        psi_a = self.encoder(anchor, scales, shifts)
        phi = (A @ psi_a.unsqueeze(-1)).squeeze(-1)  # [B, d]

        h = _groups(self.encoder.input(future), group)  # [G, K, w]: future j's input layer, Δ-free
        sc = [_groups(s, group).unsqueeze(2) for s in scales]  # [G, K_i, 1, w]
        sh = [_groups(s, group).unsqueeze(2) for s in shifts]
        # bf16, the approximation: the K² evaluations' weights, activations and matmuls in bfloat16
        psi_pair = self.encoder.trunk(h.unsqueeze(1), sc, sh, torch.bfloat16 if bf16 else None)
        psi_pair = psi_pair.to(phi.dtype)  # [G, K_i, K_j, d]
        diff = _groups(phi, group).unsqueeze(2) - psi_pair
        logits = -0.5 * (diff * diff).sum(-1)  # [G, K_i, K_j]
        psi_f = torch.diagonal(psi_pair, dim1=1, dim2=2).transpose(1, 2).reshape(-1, self.latent_dim)
        return logits, psi_a, psi_f

    def preference_logits(self, anchor: Tensor, future: Tensor, delta: Tensor, candidates: int) -> Tensor:
        """P[i, c] = −½‖A_{Δc} ψ_{Δc}(s_i) − ψ_{Δc}(s⁺_i)‖² [B, C]: pair i's logit under the preference of
        batch row c < C = min(candidates, B): the alternatives of ``losses.preference_nce``.
        One [2, C, B, width] trunk pass (anchors and futures under the C preferences)."""
        anchor, future = self._check_obs(anchor), self._check_obs(future)
        e = self.embedding(self._delta_for(anchor, delta)[:candidates])
        scales, shifts = self.film(e)  # each [C, width]
        A = self.lowrank(e)  # [C, d, d]
        h = torch.stack([self.encoder.input(anchor), self.encoder.input(future)]).unsqueeze(1)  # [2, 1, B, w]
        psi = self.encoder.trunk(h, [s.unsqueeze(1) for s in scales], [s.unsqueeze(1) for s in shifts])
        phi = psi[0] @ A.mT  # [C, B, d]: A_{Δc} ψ_{Δc}(s_i)
        return -0.5 * (phi - psi[1]).square().sum(-1).T


class VIPSARepresentation(Representation):
    """VIP-SA: a residual MLP on [s; Δ] trained with the VIP loss; plans by latent interpolation."""

    kind = "vip_sa"
    conditioned = True
    state_augmented = True
    plans_by = "interpolation"
    trained_by = "vip"

    def __init__(self, cfg: ModelConfig, device: torch.device | str | None = None):
        super().__init__(cfg)
        self.encoder = ResidualMLP(cfg.input_dim + 1, cfg.latent_dim, cfg.width, cfg.n_blocks, device=device)

    def encode(self, obs: Tensor, delta: Tensor | float | None = None) -> Tensor:
        return self.encoder(torch.cat([self._check_obs(obs), self._delta_for(obs, delta)], dim=-1))

    def transition(self, delta: Tensor | float | None = None) -> Tensor:
        """VIP learns no transition: the identity, so that interpolation is the only sensible planner."""
        eye = torch.eye(self.latent_dim, device=self.encoder.output.weight.device)
        if delta is None:
            return eye
        return eye.expand(*delta_column(delta).shape[:-1], self.latent_dim, self.latent_dim)


class PCASARepresentation(Representation):
    """PCA-SA: the top-d_z principal directions of [s; Δ], fitted by SVD on the training data."""

    kind = "pca_sa"
    conditioned = True
    state_augmented = True
    plans_by = "interpolation"
    trained_by = "fit"
    trainable = False

    def __init__(self, cfg: ModelConfig, device: torch.device | str | None = None):
        super().__init__(cfg)
        self.register_buffer("mean", torch.zeros(cfg.input_dim + 1, device=device))
        self.register_buffer("components", torch.zeros(cfg.latent_dim, cfg.input_dim + 1, device=device))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool, device=device))

    @torch.no_grad()
    def fit(self, obs: Tensor, delta: Tensor) -> PCASARepresentation:
        x = torch.cat([self._check_obs(obs), self._delta_for(obs, delta)], dim=-1).double()
        if x.shape[0] < 2:
            raise ValueError("PCA-SA needs at least two samples to fit")
        mean = x.mean(0)
        _, _, vh = torch.linalg.svd(x - mean, full_matrices=False)
        k = min(self.latent_dim, vh.shape[0])
        comp = torch.zeros_like(self.components, dtype=torch.float64)
        comp[:k] = vh[:k]  # d_z > d_in + 1 leaves the extra directions zero
        self.mean.copy_(mean)
        self.components.copy_(comp)
        self.fitted.fill_(True)
        return self

    def encode(self, obs: Tensor, delta: Tensor | float | None = None) -> Tensor:
        if not bool(self.fitted):
            raise RuntimeError("PCA-SA representation used before fit()")
        x = torch.cat([self._check_obs(obs), self._delta_for(obs, delta)], dim=-1)
        return (x - self.mean.to(x.dtype)) @ self.components.to(x.dtype).t()

    def transition(self, delta: Tensor | float | None = None) -> Tensor:
        eye = torch.eye(self.latent_dim, device=self.mean.device)
        if delta is None:
            return eye
        return eye.expand(*delta_column(delta).shape[:-1], self.latent_dim, self.latent_dim)


REPRESENTATIONS: dict[str, type[Representation]] = {
    cls.kind: cls for cls in (MoMoRepresentation, IvIRepresentation, IvISARepresentation,
                              PCASARepresentation, VIPSARepresentation)
}


def representation_class(kind: str) -> type[Representation]:
    """The class named ``kind``, to ask its capabilities (``conditioned``, ``trained_by`` ...) unbuilt."""
    if kind not in REPRESENTATIONS:
        raise ValueError(f"model.kind must be one of {tuple(REPRESENTATIONS)}, got {kind!r}")
    return REPRESENTATIONS[kind]


def make_representation(cfg: ModelConfig, device: torch.device | str | None = "cpu") -> Representation:
    """The representation named by ``cfg.kind``, with fresh parameters on ``device``."""
    cfg.validate()
    return REPRESENTATIONS[cfg.kind](cfg, device=device)


def count_parameters(model: nn.Module) -> int:
    return sum(math.prod(p.shape) for p in model.parameters())
