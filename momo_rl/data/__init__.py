"""Preference labels (CVaR → Δ), the offline dataset format, and the discounted-future pair sampler.

The sampler lives in ``momo_rl.data.sampler`` (it imports TorchRL, so it is not imported here).
"""

from momo_rl.data.cvar import cvar, segment_cvar
from momo_rl.data.dataset import DatasetError, OfflineDataset, load_dataset, write_dataset
from momo_rl.data.scaler import DeltaScaler

__all__ = ["cvar", "segment_cvar", "DeltaScaler", "DatasetError", "OfflineDataset", "load_dataset",
           "write_dataset"]
