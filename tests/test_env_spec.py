"""The environment interface: EnvSpec, the registry, the Point specs and what a dataset records."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import momo_rl.envs as envs
from momo_rl.config import REPO_ROOT, load_config
from momo_rl.envs.costs import obstacle_distance, risk_cost, segment_clearance
from momo_rl.envs.maps import load_map

POINT_MAPS = ("four_obstacles", "contour", "apartment")


def test_the_point_maps_are_registered_with_their_gym_ids() -> None:
    names = envs.registered()
    assert set(POINT_MAPS) <= set(names) and names == sorted(names)
    for gym_id, name in envs.ENV_IDS.items():
        spec = envs.get(name)
        assert (spec.name, spec.gym_id, spec.obs_dim, spec.action_dim) == (name, gym_id, 4, 2)
        assert spec.plan_index == (0, 1) and spec.repr_index == (0, 1, 2, 3) and spec.plot_index == (0, 1)


def test_unknown_name_is_an_error_that_lists_the_known_ones() -> None:
    with pytest.raises(KeyError, match="four_obstacles"):
        envs.get("no_such_env")


@pytest.mark.parametrize("name", POINT_MAPS)
def test_point_cost_and_geometry_are_the_maps_own(name: str) -> None:
    spec, grid_map = envs.get(name), load_map(name)
    rng = np.random.default_rng(0)
    x0, x1, y0, y1 = grid_map.extent
    xy = np.stack([rng.uniform(x0, x1, 500), rng.uniform(y0, y1, 500)], -1)
    obs = np.concatenate([xy, rng.normal(size=(500, 2))], -1)
    # to rounding: the field sum's SIMD order may differ between a slice and a fresh array
    np.testing.assert_allclose(spec.cost(obs), risk_cost(xy, grid_map), rtol=1e-12, atol=1e-15)
    np.testing.assert_array_equal(spec.cost(xy), risk_cost(xy, grid_map))
    torch.testing.assert_close(spec.cost(torch.from_numpy(obs)), risk_cost(torch.from_numpy(xy), grid_map))
    np.testing.assert_array_equal(spec.clearance(xy), obstacle_distance(xy, grid_map))
    np.testing.assert_array_equal(spec.is_valid(xy), grid_map.is_free(xy))
    inside = ~grid_map.is_free(xy)
    assert inside.any() and np.all(spec.clearance(xy[inside]) <= 0.0)
    a, b = torch.from_numpy(xy[:20]), torch.from_numpy(xy[20:40])
    torch.testing.assert_close(spec.segment_clearance(a, b), segment_clearance(a, b, grid_map))
    np.testing.assert_array_equal(spec.project(obs), xy)


def test_cost_rejects_an_input_of_the_wrong_width() -> None:
    with pytest.raises(ValueError, match=r"\[\.\.\., 4\] observations or \[\.\.\., 2\] points"):
        envs.get("four_obstacles").cost(np.zeros((3, 3)))


def test_factories_build_the_point_simulator_tracker_and_collector_config() -> None:
    spec = envs.get("four_obstacles")
    sim = spec.make_simulator(3)
    assert (sim.num_agents, sim.obs_dim, sim.action_dim) == (3, spec.obs_dim, spec.action_dim)
    sim.reset(np.arange(3), np.array([[-3.0, 3.5]] * 3))
    assert sim.observation().shape == (3, 4)
    tracker = spec.make_tracker(3)
    assert tracker.n_agents == 3 and tracker.config.noise == 0.0
    assert type(spec.make_collect_config()).__name__ == "CollectConfig"


def test_a_map_given_by_path_gets_a_spec(tmp_path: Path) -> None:
    text = (REPO_ROOT / "configs" / "maps" / "four_obstacles.yaml").read_text()
    path = tmp_path / "my_map.yaml"
    path.write_text(text.replace("name: four_obstacles", "name: my_map"))
    spec = envs.spec_for_map(str(path))
    assert spec.name == "my_map" and "my_map" not in envs.registered()
    xy = np.array([[0.1, 0.2], [-3.0, 3.5]])
    np.testing.assert_array_equal(spec.cost(xy), envs.get("four_obstacles").cost(xy))
    assert envs.spec_for_map("contour") is envs.get("contour")
    with pytest.raises(FileNotFoundError, match="unknown map"):
        envs.spec_for_map("no_such_map")


def test_a_spec_of_another_dimension_registers_and_validates() -> None:
    base = envs.get("four_obstacles")
    spec = dataclasses.replace(base, name="_test_3d", obs_dim=6, action_dim=3, plan_index=(0, 1, 2),
                               repr_index=(0, 1, 2, 3, 4, 5), point_cost=lambda p: (p**2).sum(-1))
    try:
        envs.register(spec)
        assert envs.get("_test_3d") is spec and "_test_3d" in envs.registered()
        assert spec.cost(np.ones((2, 6))).tolist() == [3.0, 3.0]  # positions are dims 0..2
        with pytest.raises(ValueError, match="already registered"):
            envs.register(dataclasses.replace(spec))
    finally:
        envs.base._REGISTRY.pop("_test_3d", None)
    with pytest.raises(ValueError, match="plan_index"):
        dataclasses.replace(base, plan_index=(0, 4))
    with pytest.raises(ValueError, match="plan_index"):
        dataclasses.replace(base, plan_index=(1, 1))


def test_importing_the_envs_does_not_import_policies() -> None:
    code = "import sys, momo_rl.envs as e; e.get('four_obstacles'); print('policies' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=REPO_ROOT)
    assert out.stdout.strip() == "False"


def test_a_generated_dataset_records_its_spec(tmp_path: Path) -> None:
    script = REPO_ROOT / "datasets" / "generate.py"
    module_spec = importlib.util.spec_from_file_location("_gen_env_spec", script)
    gen = importlib.util.module_from_spec(module_spec)
    sys.modules[module_spec.name] = gen  # dataclasses look their module up there
    module_spec.loader.exec_module(gen)
    cfg = load_config(gen.GenerateConfig, [REPO_ROOT / "configs" / "datasets" / "four_obstacles_tiny.yaml"],
                      [f"out={tmp_path / 'fo'}", "collect.n_trajectories=24", "collect.n_agents=24"])
    gen.generate(cfg, show_progress=False)
    meta = json.loads((tmp_path / "fo" / "meta.json").read_text())
    assert meta["env_spec"] == "four_obstacles" and meta["env"] == "momo_rl/PointFourObstacles-v0"
    assert meta["map"] == "four_obstacles" and meta["risk_weights"] == [0.0, 1.0, 4.0]
    assert envs.spec_for_map(meta["env_spec"]).obs_dim == meta["obs_dim"]
    tiny = str(REPO_ROOT / "configs" / "datasets" / "four_obstacles_tiny.yaml")
    assert gen.env_of_argv(["--config", tiny]) == "four_obstacles"
    assert gen.env_of_argv(["--config", tiny, "map=contour"]) == "contour"
