"""(anchor, discounted future, Δ) pairs for contrastive training, as a TorchRL sampler and a fast path.

Semantics (the same in both forms):

- anchors are uniform over the eligible transitions of the storage;
- the future of an anchor at step t of a trajectory of length L (transitions) is the ``observation`` at step
  t + k of the SAME trajectory, with offset k ∈ {k0, …, K}, K = min(L − 1 − t, max_horizon − 1) and
  P(k) ∝ γ^k (a truncated geometric, drawn exactly by inverse CDF in float64);
- k0 = 0 when ``include_zero`` (the IvI reference: ≈ 10 % of pairs are (s, s) at γ = 0.9), k0 = 1 otherwise
  (Contrastive RL / JaxGCRL); then a trajectory's last step has no future and is never an anchor.

Cap convention: L − 1 − t is the number of later *observations* in the anchor's trajectory (the issue's
H_i), so with the default max_horizon = 200 the offsets are the issue's {0, …, min(H_i, 199)}. The
trajectory's final ``("next", "observation")`` is never a future: it is not an ``observation`` of any step.
Default k0 = 0 (``include_zero=True``), following IvI, the method MoMo builds on.

``make_pair_buffer`` + ``sample_pairs`` is the composable TorchRL form (a ``TensorDictReplayBuffer`` over a
``TensorStorage`` of the dataset with an ``ImmutableDatasetWriter``); :class:`PairSampler` draws the very
same pairs (same seed → same batches) without the replay-buffer machinery, for the training loop.
"""

from __future__ import annotations

import math
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import TensorDictReplayBuffer, TensorStorage
from torchrl.data.replay_buffers.samplers import Sampler
from torchrl.data.replay_buffers.storages import Storage
from torchrl.data.replay_buffers.writers import ImmutableDatasetWriter

from momo_rl.data.dataset import OfflineDataset

__all__ = ["DiscountedFutureSampler", "PairSampler", "VIPSampler", "make_pair_buffer", "sample_pairs",
           "truncated_geometric_pmf"]


def truncated_geometric_pmf(gamma: float, n_options: int) -> Tensor:
    """P(j) ∝ γ^j for j ∈ {0, …, n_options − 1} (float64): the law of k − k0 for one anchor."""
    weights = torch.full((n_options,), float(gamma), dtype=torch.float64) ** torch.arange(n_options)
    return weights / weights.sum()


class DiscountedFutureSampler(Sampler):
    """TorchRL sampler returning an index [B, 2] of (anchor, future) storage positions (module docstring).

    Args:
        starts, lengths: [E] storage position of each trajectory's first step and its number of steps; the
            trajectories' steps are contiguous and may not overlap.
        gamma: discount of the offset distribution, in (0, 1].
        max_horizon: offsets are capped at max_horizon − 1.
        include_zero: allow k = 0 (the anchor itself as its future).
    """

    def __init__(
        self,
        starts: Tensor,
        lengths: Tensor,
        gamma: float = 0.9,
        max_horizon: int = 200,
        include_zero: bool = True,
        device: str | torch.device = "cpu",
    ) -> None:
        starts = torch.as_tensor(starts).to("cpu")
        lengths = torch.as_tensor(lengths).to("cpu")
        if starts.ndim != 1 or starts.shape != lengths.shape or starts.is_floating_point() \
                or lengths.is_floating_point():
            raise ValueError(f"starts and lengths must be 1-D integer tensors of one shape, got "
                             f"{list(starts.shape)} and {list(lengths.shape)}")
        if starts.numel() == 0:
            raise ValueError("no trajectories to sample from")
        starts, lengths = starts.long(), lengths.long()
        if (lengths <= 0).any() or (starts < 0).any():
            raise ValueError("trajectory lengths must be positive and starts non-negative")
        order = torch.argsort(starts)
        if (starts[order][1:] < (starts + lengths)[order][:-1]).any():
            raise ValueError("trajectories overlap: each needs its own contiguous steps")
        if not 0.0 < float(gamma) <= 1.0:
            raise ValueError(f"gamma must lie in (0, 1], got {gamma}")
        self.min_offset = 0 if include_zero else 1
        if int(max_horizon) < self.min_offset + 1:
            raise ValueError(f"max_horizon must be at least {self.min_offset + 1}, got {max_horizon}")
        self.gamma = float(gamma)
        self.max_horizon = int(max_horizon)
        self.include_zero = bool(include_zero)
        self.storage_size = int((starts + lengths).max())

        # Per transition: its storage position and how many later observations its trajectory has.
        first_row = torch.repeat_interleave(torch.cumsum(lengths, 0) - lengths, lengths)
        position = torch.repeat_interleave(starts, lengths) + torch.arange(first_row.numel()) - first_row
        remaining = torch.repeat_interleave(starts + lengths - 1, lengths) - position
        eligible = remaining >= self.min_offset
        if not eligible.any():
            raise ValueError("no transition has a future at offset >= 1 (every trajectory has one step); "
                             "use include_zero=True")
        self._anchor_cpu = position[eligible]
        # Number of admissible offsets per anchor: k ∈ {k0, …, K}.
        self._n_options_cpu = (remaining[eligible].clamp_max(self.max_horizon - 1) - self.min_offset + 1)
        self._tables: dict[torch.device, tuple[Tensor, Tensor]] = {}
        self._tables_on(torch.device(device))

    @property
    def num_anchors(self) -> int:
        return self._anchor_cpu.numel()

    def _tables_on(self, device: torch.device) -> tuple[Tensor, Tensor]:
        if device.type == "cuda" and device.index is None:
            device = torch.device("cuda", torch.cuda.current_device())
        if device not in self._tables:
            self._tables[device] = (self._anchor_cpu.to(device), self._n_options_cpu.to(device))
        return self._tables[device]

    def sample_index(
        self,
        batch_size: int,
        generator: torch.Generator | None = None,
        device: str | torch.device | None = None,
    ) -> Tensor:
        """Draw [B, 2] int64 (anchor, future) positions on ``device`` (default: the generator's, else CPU)."""
        if device is None:
            device = generator.device if generator is not None else torch.device("cpu")
        device = torch.device(device)
        anchors, n_options = self._tables_on(device)
        pick = torch.randint(anchors.numel(), (batch_size,), generator=generator, device=device)
        anchor, n = anchors[pick], n_options[pick]
        u = torch.rand(batch_size, generator=generator, device=device, dtype=torch.float64)
        if self.gamma == 1.0:
            j = torch.floor(u * n)
        else:
            # Inverse CDF of P(j) ∝ γ^j on {0..n−1}: F(j) = (1 − γ^{j+1}) / (1 − γ^n).
            log_gamma = math.log(self.gamma)
            j = torch.floor(torch.log1p(u * torch.expm1(n * log_gamma)) / log_gamma)
        k = torch.minimum(j.long(), n - 1) + self.min_offset  # the clamp only guards float rounding at u → 1
        return torch.stack([anchor, anchor + k], dim=-1)

    # ---- torchrl Sampler interface
    def sample(self, storage: Storage, batch_size: int) -> tuple[Tensor, dict]:
        if len(storage) < self.storage_size:
            raise RuntimeError(f"the storage holds {len(storage)} transitions but the trajectories given to "
                               f"DiscountedFutureSampler span {self.storage_size}")
        # Draw where the generator lives (a CUDA generator for a CUDA storage); the buffer moves the index.
        device = self._rng.device if self._rng is not None else getattr(storage, "device", "cpu")
        device = torch.device("cpu") if device in (None, "auto") else torch.device(device)
        return self.sample_index(batch_size, self._rng, device), {}

    def _empty(self) -> None:
        return

    def dumps(self, path) -> None:  # the sampler is rebuilt from the dataset; nothing to save
        return

    def loads(self, path) -> None:
        return

    def state_dict(self) -> dict[str, Any]:
        return {"gamma": self.gamma, "max_horizon": self.max_horizon, "include_zero": self.include_zero}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if state_dict and state_dict != self.state_dict():
            raise ValueError(f"sampler state {state_dict} does not match this sampler {self.state_dict()}")

    def __repr__(self) -> str:
        return (f"DiscountedFutureSampler(gamma={self.gamma}, max_horizon={self.max_horizon}, "
                f"include_zero={self.include_zero}, anchors={self.num_anchors})")


def _make_generator(device: torch.device, seed: int | None) -> torch.Generator:
    generator = torch.Generator(device=device)
    if seed is None:
        generator.seed()
    else:
        generator.manual_seed(int(seed))
    return generator


def _pair_table(dataset: OfflineDataset | TensorDictBase, keys: tuple[str, ...], device: torch.device):
    td = dataset.td if isinstance(dataset, OfflineDataset) else dataset
    missing = [k for k in keys if k not in td.keys()]
    if missing:
        raise ValueError(f"the dataset lacks the keys {missing} needed for pairs")
    # On its own device (a loaded CPU dataset: still the zero-copy maps) or copied to ``device``.
    return td.select(*keys).to(device)


def _trajectories(dataset: OfflineDataset) -> tuple[Tensor, Tensor]:
    if not isinstance(dataset, OfflineDataset):
        raise TypeError(f"expected an OfflineDataset (from load_dataset), got {type(dataset).__name__}")
    return dataset.traj["start"], dataset.traj["length"]


def make_pair_buffer(
    dataset: OfflineDataset,
    batch_size: int,
    gamma: float = 0.9,
    max_horizon: int = 200,
    include_zero: bool = True,
    device: str | torch.device = "cpu",
    seed: int | None = None,
    keys: tuple[str, ...] = ("observation", "delta"),
) -> TensorDictReplayBuffer:
    """A TorchRL replay buffer whose ``sample()`` is a [B, 2] TensorDict of (anchor, future) steps.

    The storage holds ``keys`` of ``dataset.td`` on ``device``; sampling runs there too (the buffer's
    generator is created on ``device`` and seeded with ``seed``). Use :func:`sample_pairs` to get the
    flat (anchor, future, delta, offset) batch.
    """
    device = torch.device(device)
    starts, lengths = _trajectories(dataset)
    sampler = DiscountedFutureSampler(starts, lengths, gamma, max_horizon, include_zero, device=device)
    return TensorDictReplayBuffer(
        storage=TensorStorage(_pair_table(dataset, keys, device), device=device),
        sampler=sampler,
        writer=ImmutableDatasetWriter(),
        batch_size=batch_size,
        generator=_make_generator(device, seed),
    )


def _pairs(steps: TensorDictBase, index: Tensor) -> TensorDict:
    """[B, 2] sampled steps (anchor, future) → the flat pair batch."""
    obs = steps["observation"]
    return TensorDict(
        {"anchor": obs[:, 0], "future": obs[:, 1], "delta": steps["delta"][:, 0],
         "offset": index[:, 1] - index[:, 0]},
        batch_size=[index.shape[0]], device=obs.device,
    )


def sample_pairs(buffer: TensorDictReplayBuffer, batch_size: int | None = None) -> TensorDict:
    """One batch from :func:`make_pair_buffer`: anchor [B, d], future [B, d], delta [B, 1] (the anchor
    trajectory's Δ), offset [B] (k, in steps)."""
    steps = buffer.sample(batch_size)
    return _pairs(steps, steps["index"])


class PairSampler:
    """The fast path: the same pairs as ``make_pair_buffer(...)`` + ``sample_pairs`` for the same arguments
    and seed, drawn with one gather per key and no replay-buffer bookkeeping."""

    def __init__(
        self,
        dataset: OfflineDataset,
        batch_size: int,
        gamma: float = 0.9,
        max_horizon: int = 200,
        include_zero: bool = True,
        device: str | torch.device = "cpu",
        seed: int | None = None,
    ) -> None:
        self.device = torch.device(device)
        starts, lengths = _trajectories(dataset)
        self.sampler = DiscountedFutureSampler(starts, lengths, gamma, max_horizon, include_zero, self.device)
        table = _pair_table(dataset, ("observation", "delta"), self.device)
        # Plain-tensor views of the memmaps (zero copy): indexing skips the subclass dispatch (~10 % faster).
        self.observation = table["observation"].as_subclass(Tensor)
        self.delta = table["delta"].as_subclass(Tensor)
        self.batch_size = int(batch_size)
        self.generator = _make_generator(self.device, seed)

    def sample(self, batch_size: int | None = None) -> TensorDict:
        batch = self.batch_size if batch_size is None else int(batch_size)
        index = self.sampler.sample_index(batch, self.generator, self.device)
        obs = self.observation[index.reshape(-1)].reshape(batch, 2, -1)
        return TensorDict(
            {"anchor": obs[:, 0], "future": obs[:, 1], "delta": self.delta[index[:, 0]],
             "offset": index[:, 1] - index[:, 0]},
            batch_size=[batch], device=self.device,
        )

    __call__ = sample


class VIPSampler:
    """VIP tuples (o_0, o, o', g) from one trajectory each (VIP-SA's training data).

    o is uniform over the dataset's steps t, o_0 the observation of a step uniform in the trajectory's
    0..t, o' the next observation of t and g the next observation of a step uniform in t..end, so that
    o_0 ≤ o < o' ≤ g in time within one trajectory. ``sample()`` gives a dict of plain tensors: first, obs,
    next_obs, goal ([B, obs_dim]) and delta ([B, 1], the trajectory's Δ). Same seed, same draws.
    """

    def __init__(self, dataset: OfflineDataset, batch_size: int, device: str | torch.device, seed: int):
        self.device, self.batch_size = torch.device(device), batch_size
        td = dataset.td
        self.obs = td["observation"].as_subclass(Tensor).to(self.device)
        self.next_obs = td["next", "observation"].as_subclass(Tensor).to(self.device)
        self.delta = td["delta"].as_subclass(Tensor).to(self.device)
        start, length = dataset.traj["start"].long(), dataset.traj["length"].long()
        self.first = torch.repeat_interleave(start, length).to(self.device)
        self.last = torch.repeat_interleave(start + length - 1, length).to(self.device)
        self.generator = torch.Generator(device=self.device).manual_seed(seed)

    def sample(self) -> dict[str, Tensor]:
        g, B = self.generator, self.batch_size
        t = torch.randint(self.obs.shape[0], (B,), generator=g, device=self.device)
        u = torch.rand(2, B, generator=g, device=self.device)
        first = self.first[t] + (u[0] * (t - self.first[t] + 1)).long().clamp_max(t - self.first[t])
        goal = t + (u[1] * (self.last[t] - t + 1)).long().clamp_max(self.last[t] - t)
        return {"first": self.obs[first], "obs": self.obs[t], "next_obs": self.next_obs[t],
                "goal": self.next_obs[goal], "delta": self.delta[t]}

    __call__ = sample
