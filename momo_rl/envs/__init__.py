"""Maps, costs and the environments; importing this package registers the Gymnasium ids

``momo_rl/PointFourObstacles-v0``, ``momo_rl/PointContour-v0``, ``momo_rl/PointApartment-v0`` and
``momo_rl/DroneCircle-v0`` (the quadrotor, ``momo_rl/envs/drone.py``).
Without importing it first, ``gymnasium.make("momo_rl.envs:momo_rl/PointContour-v0")`` imports it.
It also registers one :class:`~momo_rl.envs.base.EnvSpec` per environment (``registered()``, ``get(name)``,
``spec_for_map(name_or_path)``; docs/environments.md).
"""

from __future__ import annotations

import gymnasium

from momo_rl.envs.base import EnvSpec, get, point_spec, register, registered, spec_for_map
from momo_rl.envs.costs import obstacle_distance, risk_cost
from momo_rl.envs.drone import DroneCircleEnv, drone_spec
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
    register(point_spec(load_map(_map), gym_id=_env_id), overwrite=True)

DRONE_ENV_ID = "momo_rl/DroneCircle-v0"
if DRONE_ENV_ID not in gymnasium.registry:
    gymnasium.register(id=DRONE_ENV_ID, entry_point="momo_rl.envs.drone:DroneCircleEnv")
register(drone_spec(), overwrite=True)

__all__ = [
    "DRONE_ENV_ID",
    "DroneCircleEnv",
    "ENV_IDS",
    "EnvSpec",
    "GaussianField",
    "GridMap",
    "PointEnv",
    "available_maps",
    "get",
    "load_map",
    "make_point_env",
    "obstacle_distance",
    "point_spec",
    "register",
    "registered",
    "risk_cost",
    "spec_for_map",
]
