"""One description of an environment, :class:`EnvSpec`, and a registry of them by name.

An ``EnvSpec`` says everything the pipeline needs to know about an environment without knowing which
one it is: observation and action sizes, the *planning coordinates* (``plan_index``: the observation
dims a waypoint or a goal lives in; ``repr_index``: the dims the representation sees), the per-step cost
δ, the world geometry (valid points, clearance to the nearest obstacle, segment clearance), a batched
simulator, the data-collection oracle, the reference tracker, and how to draw the world in a 2-D plot.

Factories that live in ``policies/`` (simulators, collectors, trackers) are imported only when called,
so importing the library never imports ``policies``.

    import momo_rl.envs as e
    e.registered()                       # ['apartment', 'contour', 'drone', 'four_obstacles']
    spec = e.get("four_obstacles")
    spec.cost(obs)                       # δ per observation [..., obs_dim] (or per position [..., P])
    e.spec_for_map("configs/maps/my_map.yaml")   # a Point spec for a map given by path
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

__all__ = ["EnvSpec", "MujocoState", "get", "lazy", "point_spec", "register", "registered", "spec_for_map",
           "spec_of_dataset"]


def lazy(target: str) -> Callable[..., Any]:
    """``"package.module:attr"`` -> a function that imports ``attr`` on first call and calls it."""
    module_name, _, attr = target.partition(":")
    if not module_name or not attr:
        raise ValueError(f"lazy target must look like 'package.module:attr', got {target!r}")

    def call(*args: Any, **kwargs: Any) -> Any:
        return getattr(importlib.import_module(module_name), attr)(*args, **kwargs)

    call.__name__ = attr
    call.__qualname__ = target
    return call


class MujocoState:
    """Save and restore a simulator's MuJoCo state (``self.model`` / ``self.data``) for exact resumes."""

    model: Any  # mujoco.MjModel
    data: Any  # mujoco.MjData

    def get_state(self) -> np.ndarray:
        """MuJoCo's full integration state (time, qpos, qvel, act, ctrl, solver warm start ...): restoring
        it with :meth:`set_state` makes the following steps bitwise those of the uninterrupted run."""
        import mujoco

        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(self.model, spec), dtype=np.float64)
        mujoco.mj_getState(self.model, self.data, state, spec)
        return state

    def set_state(self, state: np.ndarray) -> None:
        import mujoco

        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.ascontiguousarray(state, dtype=np.float64)
        if state.shape != (mujoco.mj_stateSize(self.model, spec),):
            raise ValueError(f"simulator state has {state.size} values, this model needs "
                             f"{mujoco.mj_stateSize(self.model, spec)} (another env or number of agents?)")
        mujoco.mj_setState(self.model, self.data, state, spec)


@dataclass(frozen=True)
class EnvSpec:
    """An environment as the pipeline sees it (see the module docstring).

    Geometry callables take *points* in planning coordinates ``[..., len(plan_index)]`` (numpy or torch,
    same type back); ``cost`` also takes full observations ``[..., obs_dim]``.
    """

    name: str
    obs_dim: int
    action_dim: int
    plan_index: tuple[int, ...]  # observation dims of a waypoint / goal (Point: x, y)
    repr_index: tuple[int, ...]  # observation dims the representation encodes
    point_cost: Callable[[Any], Any]  # δ of points [..., P] -> [...]
    is_valid: Callable[[Any], Any]  # points [..., P] -> [...] bool (inside the world, not in an obstacle)
    clearance: Callable[[Any], Any]  # points [..., P] -> [...] distance to the nearest obstacle (<= 0 inside)
    make_simulator: Callable[[int], Any]  # n -> a batch simulator of n agents (policies.goal_env protocol)
    collect: Callable[..., Any]  # (config, seed=, workers=, progress=) -> (transitions, risk_level, stats)
    make_collect_config: Callable[[], Any]  # -> the collector's default config dataclass
    make_tracker: Callable[[int], Any]  # n -> the reference waypoint tracker for n agents
    draw: Callable[[Any], None]  # ax -> draws the world (obstacles, cost) in plot_index coordinates
    dataset_metadata: Callable[[Any], dict[str, Any]]  # collect config -> facts for a dataset's meta.json
    plot_index: tuple[int, int] = (0, 1)  # observation dims of a 2-D plot (a top view for 3-D worlds)
    gym_id: str | None = None  # the Gymnasium id of the single-agent env, if registered
    world: Any = None  # the environment's own world object (a GridMap for Point)
    description: str = ""
    extras: dict[str, Any] = field(default_factory=dict)  # environment-specific constants
    # (a [P], b [P]) -> points [k, P] that take the leg a→b round the world's obstacles (k = 0: leg is
    # clear); used by the "geometry_detour" execution layer. None: the spec offers no such detour
    detour: Callable[[Any, Any], Any] | None = None

    def __post_init__(self) -> None:
        if not self.name or not isinstance(self.name, str):
            raise ValueError(f"an EnvSpec needs a non-empty name, got {self.name!r}")
        if self.obs_dim < 1 or self.action_dim < 1:
            raise ValueError(f"spec {self.name!r}: obs_dim and action_dim must be >= 1")
        for label, index in (("plan_index", self.plan_index), ("repr_index", self.repr_index),
                             ("plot_index", self.plot_index)):
            index = tuple(int(i) for i in index)
            object.__setattr__(self, label, index)
            if not index or len(set(index)) != len(index) or not all(0 <= i < self.obs_dim for i in index):
                raise ValueError(f"spec {self.name!r}: {label} {index} must be distinct dims in "
                                 f"[0, {self.obs_dim})")
        if len(self.plot_index) != 2:
            raise ValueError(f"spec {self.name!r}: plot_index must name 2 dims, got {self.plot_index}")

    @property
    def plan_dim(self) -> int:
        return len(self.plan_index)

    @property
    def repr_dim(self) -> int:
        return len(self.repr_index)

    def positions(self, x: Any) -> Any:
        """Observations ``[..., obs_dim]`` -> their planning coordinates ``[..., P]``; points pass through."""
        dim = x.shape[-1] if hasattr(x, "shape") and len(x.shape) else None
        if dim == self.obs_dim:
            return x[..., list(self.plan_index)]
        if dim == self.plan_dim:
            return x
        raise ValueError(f"spec {self.name!r}: expected [..., {self.obs_dim}] observations or "
                         f"[..., {self.plan_dim}] points, got shape {tuple(getattr(x, 'shape', ()))}")

    def cost(self, x: Any) -> Any:
        """δ per observation ``[..., obs_dim]`` or per point ``[..., P]`` -> ``[...]``."""
        if not isinstance(x, (np.ndarray, torch.Tensor)):
            x = np.asarray(x, dtype=np.float64)
        return self.point_cost(self.positions(x))

    def represented(self, x: Any) -> Any:
        """Observations ``[..., obs_dim]`` -> the dims the representation sees ``[..., repr_dim]``."""
        if x.shape[-1] != self.obs_dim:
            raise ValueError(f"spec {self.name!r}: expected [..., {self.obs_dim}] observations, "
                             f"got {tuple(x.shape)}")
        return x[..., list(self.repr_index)]

    def project(self, x: Any) -> Any:
        """Observations ``[..., obs_dim]`` -> their 2-D plot coordinates ``[..., 2]``."""
        if x.shape[-1] != self.obs_dim:
            raise ValueError(f"spec {self.name!r}: expected [..., {self.obs_dim}] observations, "
                             f"got {tuple(x.shape)}")
        return x[..., list(self.plot_index)]

    def segment_clearance(self, a: torch.Tensor, b: torch.Tensor, spacing: float = 0.05) -> torch.Tensor:
        """[S, P], [S, P] -> [S]: the smallest clearance at points at most ``spacing`` apart on a→b."""
        if a.shape != b.shape or a.dim() != 2 or a.shape[-1] != self.plan_dim:
            raise ValueError(f"segments need a, b of one shape [S, {self.plan_dim}], got "
                             f"{tuple(a.shape)}, {tuple(b.shape)}")
        from momo_rl.envs.costs import segment_points

        points = segment_points(a, b, spacing)
        if points.shape[0] == 0:
            return a.new_zeros(0)
        return self.clearance(points).amin(dim=1)


_REGISTRY: dict[str, EnvSpec] = {}


def register(spec: EnvSpec, overwrite: bool = False) -> EnvSpec:
    """Add ``spec`` to the registry under ``spec.name``; a second spec of that name needs ``overwrite``."""
    if not isinstance(spec, EnvSpec):
        raise TypeError(f"register takes an EnvSpec, got {type(spec).__name__}")
    if spec.name in _REGISTRY and not overwrite and _REGISTRY[spec.name] is not spec:
        raise ValueError(f"an environment named {spec.name!r} is already registered (pass overwrite=True)")
    _REGISTRY[spec.name] = spec
    return spec


def get(name: str) -> EnvSpec:
    """The registered spec called ``name``."""
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(f"unknown environment {name!r}; registered: {registered()}") from None


def registered() -> list[str]:
    return sorted(_REGISTRY)


def spec_of_dataset(meta: Any) -> EnvSpec:
    """The spec a dataset was collected in, from its meta.json: ``env_spec`` when registered, else the
    Point map it records (``map_file``, then ``map``; datasets written before ``env_spec`` existed)."""
    candidates = [meta.get(k) for k in ("env_spec", "map_file", "map")]
    names = [c for c in candidates if isinstance(c, str) and c]
    for name in names:
        if name in _REGISTRY:
            return _REGISTRY[name]
    errors = []
    for name in names:  # a Point map known by its YAML (by path or in configs/maps/)
        try:
            return spec_for_map(name)
        except (FileNotFoundError, ValueError, KeyError) as e:
            errors.append(f"{name!r}: {e}")
    raise ValueError(f"the dataset's environment is unknown (meta.json env_spec / map_file / map: "
                     f"{candidates}); {'; '.join(errors) or 'none recorded'}")


def spec_for_map(name_or_path: str | Path) -> EnvSpec:
    """A registered spec by name, else the Point spec of a map YAML (a name in configs/maps/ or a path)."""
    key = str(name_or_path)
    if key in _REGISTRY:
        return _REGISTRY[key]
    from momo_rl.envs.maps import load_map

    return point_spec(load_map(name_or_path), source=name_or_path)


# ----------------------------------------------------------------------------------------- Point


def point_metadata(grid_map: Any, source: str | Path | None, config: Any) -> dict[str, Any]:
    """What a Point dataset's meta.json records about its map and risk levels."""
    from momo_rl.envs.maps import map_path

    try:
        map_file: str | None = str(map_path(source if source is not None else grid_map.name))
    except FileNotFoundError:
        map_file = None
    return {
        "map": grid_map.name,
        "map_file": map_file,
        "map_spec": {"cell_size": grid_map.cell_size, "theta": grid_map.theta, "cost": grid_map.cost,
                     "shape": list(grid_map.shape)},
        "theta": grid_map.theta,
        "risk_weights": [float(w) for w in config.risk_weights],
        "risk_level_meaning": "index into risk_weights (w_Δ of the grid Q-iteration reward)",
    }


def point_spec(grid_map: Any, gym_id: str | None = None, source: str | Path | None = None) -> EnvSpec:
    """The 2-D Point agent in ``grid_map``: observation [x, y, vx, vy], action a force in [−1, 1]².

    ``source`` is the map's name or YAML path (recorded in datasets' meta.json as ``map_file``).
    """
    from momo_rl.envs.costs import obstacle_distance, risk_cost

    def make_simulator(n: int) -> Any:
        from policies.goal_env import PointSimulator

        return PointSimulator(grid_map, n)

    def collect(config: Any, seed: int = 0, workers: int = 1, progress: Any = None) -> Any:
        from policies.collect import collect as collect_point

        return collect_point(grid_map, config, seed=seed, workers=workers, progress=progress)

    def make_tracker(n: int) -> Any:  # the noise-free PD waypoint follower (D4RL's gains)
        from policies.pd import PDConfig, WaypointFollower

        return WaypointFollower(n, grid_map.cell_size, PDConfig(noise=0.0))

    def draw(ax: Any) -> None:
        from momo_rl.evaluation.plots import draw_map

        draw_map(ax, grid_map)

    return EnvSpec(
        name=grid_map.name,
        obs_dim=4,
        action_dim=2,
        plan_index=(0, 1),
        repr_index=(0, 1, 2, 3),
        point_cost=lambda xy: risk_cost(xy, grid_map),
        is_valid=grid_map.is_free,
        clearance=lambda xy: obstacle_distance(xy, grid_map),
        make_simulator=make_simulator,
        collect=collect,
        make_collect_config=lazy("policies.collect:CollectConfig"),
        make_tracker=make_tracker,
        draw=draw,
        dataset_metadata=lambda config: point_metadata(grid_map, source, config),
        plot_index=(0, 1),
        gym_id=gym_id,
        world=grid_map,
        description=f"2-D point mass in the {grid_map.name} map (MuJoCo)",
        extras={"theta": grid_map.theta, "cell_size": grid_map.cell_size},
    )
