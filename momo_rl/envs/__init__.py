"""Maps, costs and the Point environment; importing this package registers the Gymnasium ids

``momo_rl/PointFourObstacles-v0``, ``momo_rl/PointContour-v0`` and ``momo_rl/PointApartment-v0``.
Without importing it first, ``gymnasium.make("momo_rl.envs:momo_rl/PointContour-v0")`` imports it.
"""

from __future__ import annotations

import gymnasium

from momo_rl.envs.costs import obstacle_distance, risk_cost
from momo_rl.envs.maps import GaussianField, GridMap, available_maps, load_map
from momo_rl.envs.point import PointEnv, make_point_env

ENV_IDS = {
    "momo_rl/PointFourObstacles-v0": "four_obstacles",
    "momo_rl/PointContour-v0": "contour",
    "momo_rl/PointApartment-v0": "apartment",
}

for _env_id, _map in ENV_IDS.items():
    if _env_id not in gymnasium.registry:
        gymnasium.register(id=_env_id, entry_point="momo_rl.envs.point:PointEnv", kwargs={"map_name": _map})

__all__ = [
    "ENV_IDS",
    "GaussianField",
    "GridMap",
    "PointEnv",
    "available_maps",
    "load_map",
    "make_point_env",
    "obstacle_distance",
    "risk_cost",
]
