"""Discounted-future pair sampler: offset law (chi-square), trajectory boundaries, k = 0 option, seeding."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
import torch
from scipy import stats
from tensordict import TensorDict

from momo_rl.data.dataset import load_dataset, write_dataset
from momo_rl.data.sampler import (
    DiscountedFutureSampler,
    PairSampler,
    VIPSampler,
    make_pair_buffer,
    sample_pairs,
    truncated_geometric_pmf,
)
from momo_rl.data.synthetic import random_walk_transitions

# Mixed lengths: single steps, shorter and longer than the horizon, so both caps of K matter.
LENGTHS = torch.tensor([1, 3, 7, 12, 25, 2, 40, 1, 9, 18])
STARTS = torch.cumsum(LENGTHS, 0) - LENGTHS
EPISODE = torch.repeat_interleave(torch.arange(LENGTHS.numel()), LENGTHS)
REMAINING = torch.repeat_interleave(STARTS + LENGTHS - 1, LENGTHS) - torch.arange(int(LENGTHS.sum()))


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    transitions, risk = random_walk_transitions(40, min_length=1, max_length=50, seed=11)
    return load_dataset(write_dataset(tmp_path_factory.mktemp("pairs") / "ds", transitions, risk))


def _conditional_chi_square(index: torch.Tensor, gamma: float, horizon: int, include_zero: bool):
    """Chi-square of the sampled offsets against P(k | anchor), pooling anchors with the same support."""
    k0 = 0 if include_zero else 1
    anchor, k = index[:, 0], index[:, 1] - index[:, 0]
    n_options = REMAINING[anchor].clamp_max(horizon - 1) - k0 + 1
    observed, expected = [], []
    for n in torch.unique(n_options).tolist():
        ks = k[n_options == n] - k0
        counts = torch.bincount(ks, minlength=n).double()
        assert counts.numel() == n, "an offset beyond the anchor's support"
        observed.append(counts)
        expected.append(counts.sum() * truncated_geometric_pmf(gamma, n))
    observed, expected = torch.cat(observed), torch.cat(expected)
    # Pool cells with tiny expectations (far tail) so the chi-square approximation holds.
    small = expected < 5
    observed = torch.cat([observed[~small], observed[small].sum(0, keepdim=True)])
    expected = torch.cat([expected[~small], expected[small].sum(0, keepdim=True)])
    if expected[-1] == 0:
        observed, expected = observed[:-1], expected[:-1]
    return stats.chisquare(observed.numpy(), expected.numpy(), ddof=0).pvalue


@pytest.mark.parametrize("gamma, horizon, include_zero", [(0.9, 10, True), (0.9, 10, False), (0.6, 200, True),
                                                           (1.0, 6, False)])
def test_offsets_follow_the_truncated_geometric(gamma, horizon, include_zero):
    sampler = DiscountedFutureSampler(STARTS, LENGTHS, gamma, horizon, include_zero)
    index = sampler.sample_index(200_000, torch.Generator().manual_seed(0))
    assert _conditional_chi_square(index, gamma, horizon, include_zero) > 1e-3
    # The test has power: the same draws are clearly not a γ = 0.8 (or, for γ = 1, a γ = 0.9) law.
    wrong = 0.8 if gamma != 0.8 and gamma < 1 else 0.9
    assert _conditional_chi_square(index, wrong, horizon, include_zero) < 1e-6


def test_marginal_offset_distribution_and_uniform_anchors():
    gamma, horizon = 0.9, 10
    sampler = DiscountedFutureSampler(STARTS, LENGTHS, gamma, horizon, include_zero=True)
    index = sampler.sample_index(300_000, torch.Generator().manual_seed(1))
    # Anchors uniform over all transitions.
    n = int(LENGTHS.sum())
    anchor_counts = torch.bincount(index[:, 0], minlength=n).double()
    assert stats.chisquare(anchor_counts.numpy()).pvalue > 1e-3
    # Marginal P(k) = mean over anchors of each anchor's truncated geometric.
    marginal = torch.zeros(horizon, dtype=torch.float64)
    for r in REMAINING.tolist():
        m = min(r, horizon - 1) + 1
        marginal[:m] += truncated_geometric_pmf(gamma, m) / n
    k_counts = torch.bincount(index[:, 1] - index[:, 0], minlength=horizon).double()
    assert stats.chisquare(k_counts.numpy(), (marginal * index.shape[0]).numpy()).pvalue > 1e-3


@pytest.mark.parametrize("include_zero", [True, False])
def test_pairs_never_cross_a_trajectory_boundary(include_zero):
    horizon = 15
    sampler = DiscountedFutureSampler(STARTS, LENGTHS, 0.95, horizon, include_zero)
    index = sampler.sample_index(100_000, torch.Generator().manual_seed(2))
    anchor, future = index[:, 0], index[:, 1]
    k = future - anchor
    assert (EPISODE[anchor] == EPISODE[future]).all()
    assert (k <= REMAINING[anchor]).all() and (k <= horizon - 1).all()
    if include_zero:
        assert (k >= 0).all() and (k == 0).any() and (k == horizon - 1).any()
    else:
        assert (k >= 1).all()
        assert (REMAINING[anchor] >= 1).all()  # last steps (and one-step trajectories) are never anchors
        assert sampler.num_anchors == int(LENGTHS.sum()) - LENGTHS.numel()


def test_seeded_and_buffer_matches_fast_path(dataset):
    a = make_pair_buffer(dataset, 64, seed=5)
    b = make_pair_buffer(dataset, 64, seed=5)
    fast = PairSampler(dataset, 64, seed=5)
    other = make_pair_buffer(dataset, 64, seed=6)
    for _ in range(3):
        pa, pb, pf, po = sample_pairs(a), sample_pairs(b), fast.sample(), sample_pairs(other)
        assert (pa == pb).all() and (pa == pf).all()
        assert not torch.equal(pa["offset"], po["offset"])


@pytest.mark.parametrize("include_zero", [True, False])
def test_sample_pairs_content(dataset, include_zero):
    buffer = make_pair_buffer(dataset, 512, gamma=0.8, max_horizon=30, include_zero=include_zero, seed=0)
    steps = buffer.sample()
    pairs = sample_pairs(buffer)
    assert steps.batch_size == (512, 2)
    assert pairs["anchor"].shape == (512, 4) and pairs["future"].shape == (512, 4)
    assert pairs["delta"].shape == (512, 1) and pairs["offset"].shape == (512,)
    obs, episode = dataset.td["observation"], dataset.td["episode"]
    # Recover each pair's anchor position from its observation (continuous states are unique).
    anchor_pos = (pairs["anchor"][:, None, :] == obs[None]).all(-1).float().argmax(1)
    assert torch.equal(obs[anchor_pos], pairs["anchor"])
    future_pos = anchor_pos + pairs["offset"]
    assert torch.equal(obs[future_pos], pairs["future"])
    assert (episode[anchor_pos] == episode[future_pos]).all()
    assert torch.equal(pairs["delta"][:, 0], dataset.traj["delta"][episode[anchor_pos]])
    assert (pairs["offset"] >= (0 if include_zero else 1)).all() and (pairs["offset"] <= 29).all()


def test_sampler_rejects_bad_arguments():
    with pytest.raises(ValueError, match="gamma"):
        DiscountedFutureSampler(STARTS, LENGTHS, gamma=0.0)
    with pytest.raises(ValueError, match="gamma"):
        DiscountedFutureSampler(STARTS, LENGTHS, gamma=1.5)
    with pytest.raises(ValueError, match="max_horizon"):
        DiscountedFutureSampler(STARTS, LENGTHS, max_horizon=1, include_zero=False)
    with pytest.raises(ValueError, match="overlap"):
        DiscountedFutureSampler(torch.tensor([0, 2]), torch.tensor([3, 3]))
    with pytest.raises(ValueError, match="positive"):
        DiscountedFutureSampler(torch.tensor([0, 2]), torch.tensor([2, 0]))
    with pytest.raises(ValueError, match="include_zero"):
        DiscountedFutureSampler(torch.tensor([0, 1]), torch.tensor([1, 1]), include_zero=False)


def test_buffer_refuses_a_storage_smaller_than_the_trajectories(dataset):
    buffer = make_pair_buffer(dataset, 8, seed=0)
    buffer.sampler.storage_size = len(dataset) + 1
    with pytest.raises(RuntimeError, match="storage holds"):
        buffer.sample()


def test_throughput_helper_runs():
    from momo_rl.runs import load_script

    sampler_throughput = load_script("benchmarks/bench_sampler.py").sampler_throughput
    result = sampler_throughput(n_transitions=20_000, mean_length=50, batch_size=256, duration_s=0.05)
    assert result["fast_pairs_per_s"] > 0 and result["buffer_pairs_per_s"] > 0


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_sampling_on_cuda(dataset):
    buffer = make_pair_buffer(dataset, 128, device="cuda", seed=3)
    pairs = sample_pairs(buffer)
    assert pairs.device.type == "cuda" and pairs["anchor"].device.type == "cuda"
    fast = PairSampler(dataset, 128, device="cuda", seed=3)
    assert (fast.sample() == pairs).all()


def _indexed_dataset(lengths: torch.Tensor) -> SimpleNamespace:
    """Observations that name their own row and trajectory, so a draw can be traced back in time."""
    n = int(lengths.sum())
    row = torch.arange(n, dtype=torch.float32)
    episode = torch.repeat_interleave(torch.arange(lengths.numel()), lengths).float()
    traj_delta = torch.linspace(0, 1, lengths.numel())
    td = TensorDict({"observation": torch.stack([row, episode], -1),
                     ("next", "observation"): torch.stack([row + 1, episode], -1),
                     "delta": traj_delta[episode.long()].unsqueeze(-1)}, batch_size=[n])
    starts = torch.cumsum(lengths, 0) - lengths
    traj = TensorDict({"start": starts, "length": lengths}, batch_size=[len(lengths)])
    return SimpleNamespace(td=td, traj=traj, traj_delta=traj_delta)


def test_vip_tuples_stay_in_one_trajectory_and_in_time_order():
    ds = _indexed_dataset(LENGTHS)
    batch = VIPSampler(ds, 4096, "cpu", seed=5).sample()
    first, obs, nxt, goal = (batch[k][:, 0] for k in ("first", "obs", "next_obs", "goal"))
    episode = batch["obs"][:, 1]
    for k in ("first", "next_obs", "goal"):
        assert torch.equal(batch[k][:, 1], episode), k  # one trajectory per tuple
    assert (first <= obs).all() and (obs < nxt).all() and (nxt <= goal).all()
    t, e = obs.long(), episode.long()
    assert (first >= STARTS[e]).all() and (goal <= (STARTS + LENGTHS)[e]).all()
    assert torch.equal(batch["delta"][:, 0], ds.traj_delta[e])
    # both ends of each range are reached: o_0 = the trajectory's first step, g = its final next observation
    assert (first == STARTS[e]).any() and (first == obs).any() and (goal == (STARTS + LENGTHS)[e]).any()
    assert (goal == nxt).any() and (t >= 0).all()
    again = VIPSampler(ds, 4096, "cpu", seed=5).sample()
    assert all(torch.equal(batch[k], again[k]) for k in batch)  # same seed, same draws (exact resume)
    other = VIPSampler(ds, 4096, "cpu", seed=6).sample()
    assert not torch.equal(batch["obs"], other["obs"])
