"""momo-rl: preference-modulated planning with conditioned contrastive representations (MoMo).

Public API (imported lazily so that ``import momo_rl`` stays cheap)::

    momo_rl.cvar(costs, alpha=0.9)                      # Rockafellar-Uryasev CVaR of per-step costs
    momo_rl.load_dataset(path, split="train")           # preference-labelled offline dataset
    momo_rl.load_representation(path)                   # trained IvI / MoMo / SA baseline
    momo_rl.gauss_markov_waypoints(A, z0, zg, n, c)     # latent waypoint posterior mean
    momo_rl.MoMoPlanner(...)                            # TensorDictModule -> waypoints
"""

from __future__ import annotations

import importlib
from typing import Any

__version__ = "0.1.0"

_LAZY = {
    "cvar": "momo_rl.data.cvar",
    "DeltaScaler": "momo_rl.data.scaler",
    "load_dataset": "momo_rl.data.dataset",
    "write_dataset": "momo_rl.data.dataset",
    "load_representation": "momo_rl.checkpoint",
    "gauss_markov_waypoints": "momo_rl.planning.gauss_markov",
    "MoMoPlanner": "momo_rl.planning.planner",
    "load_map": "momo_rl.envs.maps",
    "make_point_env": "momo_rl.envs.point",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'momo_rl' has no attribute {name!r}")


__all__ = list(_LAZY)
