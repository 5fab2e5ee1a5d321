"""Pair-sampler throughput: (anchor, discounted future) pairs per second of the fast path and of the TorchRL
buffer form, at one batch size.

    python benchmarks/bench_sampler.py [DATASET_DIR]      # a synthetic 3M-transition set without a dataset

``benchmarks/bench_data.py`` calls :func:`sampler_throughput` for its sampler row.
"""

from __future__ import annotations

import json
import sys
import time

import torch
from tensordict import TensorDict

from momo_rl.data.dataset import OfflineDataset, load_dataset
from momo_rl.data.sampler import PairSampler, make_pair_buffer, sample_pairs


def sampler_throughput(
    dataset: OfflineDataset | None = None,
    n_transitions: int = 3_000_000,
    mean_length: int = 200,
    batch_size: int = 256,
    duration_s: float = 2.0,
    device: str | torch.device = "cpu",
    seed: int = 0,
) -> dict[str, float]:
    """Pairs per second of the fast path and of the TorchRL buffer form, after a short warm-up.

    Without ``dataset`` it builds an in-memory one of ``n_transitions`` 4-D steps in trajectories of
    uniform random length in [mean_length / 2, 3 · mean_length / 2] (no disk, no simulator).
    """
    if dataset is None:
        g = torch.Generator().manual_seed(seed)
        n_traj = 2 * n_transitions // mean_length
        lengths = torch.randint(mean_length // 2, 3 * mean_length // 2 + 1, (n_traj,), generator=g)
        lengths = lengths[: int((torch.cumsum(lengths, 0) <= n_transitions).sum())]
        n = int(lengths.sum())
        td = TensorDict({"observation": torch.randn(n, 4, generator=g),
                         "delta": torch.rand(n, 1, generator=g)}, batch_size=[n])
        traj = TensorDict({"start": torch.cumsum(lengths, 0) - lengths, "length": lengths},
                          batch_size=[lengths.numel()])
        dataset = OfflineDataset(td=td, traj=traj, meta={}, scaler=None, content_hash="")  # type: ignore[arg-type]
    fast = PairSampler(dataset, batch_size, device=device, seed=seed)
    buffer = make_pair_buffer(dataset, batch_size, device=device, seed=seed)
    result = {"transitions": float(len(dataset)), "batch_size": float(batch_size)}
    forms = (("fast_pairs_per_s", fast.sample), ("buffer_pairs_per_s", lambda: sample_pairs(buffer)))
    for name, draw in forms:
        for _ in range(20):
            draw()
        n_batches, start = 0, time.perf_counter()
        while time.perf_counter() - start < duration_s:
            for _ in range(50):
                batch = draw()
            n_batches += 50
        if torch.device(device).type == "cuda":
            batch["anchor"].sum().item()  # wait for the queued kernels
        result[name] = n_batches * batch_size / (time.perf_counter() - start)
    return result


if __name__ == "__main__":
    source = load_dataset(sys.argv[1], verify=False) if len(sys.argv) > 1 else None
    print(json.dumps(sampler_throughput(source), indent=2))
