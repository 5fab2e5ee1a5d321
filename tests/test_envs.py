"""Maps, costs and the Point environment."""

from __future__ import annotations

import dataclasses

import gymnasium
import mujoco
import numpy as np
import pytest
import torch

from momo_rl.envs import ENV_IDS, available_maps, load_map, make_point_env, obstacle_distance, risk_cost
from momo_rl.envs.maps import GridMap
from momo_rl.envs.point import AGENT_RADIUS, point_model


def _brute_force_distance(xy: np.ndarray, m: GridMap) -> np.ndarray:
    """Distance to the nearest obstacle *cell* square, cell by cell (no rectangle merging)."""
    s = m.cell_size
    centers = m.cell_centers()[m.occupancy]  # [M, 2]
    lo, hi = centers - s / 2, centers + s / 2
    d = np.maximum(np.maximum(lo[None] - xy[:, None], xy[:, None] - hi[None]), 0.0)
    return np.sqrt((d**2).sum(-1)).min(1)


@pytest.mark.parametrize("name", ["four_obstacles", "contour", "apartment"])
def test_maps_load_and_rectangles_cover_exactly_the_obstacles(name: str) -> None:
    m = load_map(name)
    assert name in available_maps()
    rects = m.obstacle_rectangles()
    # Rasterise the rectangles back onto the grid: they must cover the obstacle cells and nothing else.
    covered = np.zeros(m.shape, dtype=int)
    centers = m.cell_centers()
    for x0, y0, x1, y1 in rects:
        cx, cy = centers[..., 0], centers[..., 1]
        covered += (cx > x0) & (cx < x1) & (cy > y0) & (cy < y1)
    assert np.array_equal(covered > 0, m.occupancy)
    assert covered.max() == 1, "merged rectangles overlap"
    assert len(rects) < m.occupancy.sum() / 4, "rectangles are not merged"


def test_cell_convention_and_is_free() -> None:
    m = load_map("four_obstacles")
    h, w = m.shape
    c = m.cell_centers()
    s = m.cell_size
    assert np.allclose(c[0, 0], [0.5 * s - w * s / 2, h * s / 2 - 0.5 * s])
    rc = np.stack(np.meshgrid(np.arange(h), np.arange(w), indexing="ij"), -1)
    assert np.array_equal(m.xy_to_cell(c), rc)
    assert np.array_equal(m.is_free(c), ~m.occupancy)
    assert not m.is_free(np.array([100.0, 0.0]))
    ct = torch.as_tensor(c, dtype=torch.float32)
    assert torch.equal(m.xy_to_cell(ct), torch.as_tensor(rc)) and m.xy_to_cell(ct).dtype == torch.int64
    assert torch.equal(m.is_free(ct), torch.as_tensor(~m.occupancy))


def test_obstacle_distance_matches_brute_force_numpy_and_torch() -> None:
    rng = np.random.default_rng(0)
    for name in ("four_obstacles", "apartment"):
        m = load_map(name)
        x0, x1, y0, y1 = m.extent
        xy = rng.uniform([x0, y0], [x1, y1], size=(3000, 2))
        ref = _brute_force_distance(xy, m)
        d_np = obstacle_distance(xy, m)
        d_t = obstacle_distance(torch.as_tensor(xy, dtype=torch.float32), m)
        assert isinstance(d_np, np.ndarray) and isinstance(d_t, torch.Tensor) and d_t.dtype == torch.float32
        np.testing.assert_allclose(d_np, ref, atol=1e-9)
        np.testing.assert_allclose(d_t.numpy(), ref, atol=1e-5)
        assert np.all(d_np[~m.is_free(xy)] == 0)


def test_obstacle_distance_batched_shapes_and_chunking(monkeypatch: pytest.MonkeyPatch) -> None:
    import momo_rl.envs.costs as costs

    m = load_map("four_obstacles")
    xy = np.random.default_rng(1).uniform(-6, 6, size=(7, 5, 2))
    full = obstacle_distance(xy, m)
    monkeypatch.setattr(costs, "CHUNK", 4)
    assert full.shape == (7, 5)
    np.testing.assert_allclose(obstacle_distance(xy, m), full)
    np.testing.assert_allclose(obstacle_distance(torch.as_tensor(xy), m).numpy(), full)
    with pytest.raises(ValueError, match=r"\[\.\.\., 2\]"):
        obstacle_distance(np.zeros((4, 3)), m)


def _box_map(theta: float = 1.5) -> GridMap:
    """8x8 cells of 1 m: walls at |x|, |y| >= 3 (inner surfaces), a 2x2 block on [-1, 1]^2."""
    occ = np.zeros((8, 8), bool)
    occ[0] = occ[-1] = occ[:, 0] = occ[:, -1] = True
    occ[3:5, 3:5] = True
    return GridMap("box", occ, cell_size=1.0, theta=theta)


def test_proximity_cost_values() -> None:
    m = _box_map(theta=1.5)
    xy = np.array([[-2.9, -2.0], [-2.5, -2.0], [-2.0, -2.0], [1.6, 1.8], [0.0, 1.2], [0.5, 0.5]])
    np.testing.assert_allclose(obstacle_distance(xy, m), [0.1, 0.5, 1.0, 1.0, 0.2, 0.0], atol=1e-12)
    expected = [1 - 0.1 / 1.5, 1 - 0.5 / 1.5, 1 - 1 / 1.5, 1 - 1 / 1.5, 1 - 0.2 / 1.5, 1.0]
    np.testing.assert_allclose(risk_cost(xy, m), expected, atol=1e-12)
    far = _box_map(theta=0.4)
    np.testing.assert_allclose(risk_cost(xy, far), [0.75, 0, 0, 0, 0.5, 1.0], atol=1e-12)


def test_field_cost_is_the_gaussian_mixture() -> None:
    m = load_map("contour")
    f = m.field
    assert f is not None and len(f.sigmas) >= 5 and len(set(f.sigmas.tolist())) > 1
    xy = np.random.default_rng(2).uniform(-6, 6, size=(100, 2))
    d2 = ((xy[:, None] - f.centers[None]) ** 2).sum(-1)
    ref = np.clip((f.heights * np.exp(-d2 / (2 * f.sigmas**2))).sum(-1), 0, 1)
    np.testing.assert_allclose(risk_cost(xy, m), ref)
    np.testing.assert_allclose(risk_cost(torch.as_tensor(xy), m).numpy(), ref)


def test_invalid_maps_raise(tmp_path) -> None:
    m = load_map("four_obstacles")
    with pytest.raises(ValueError, match="theta"):
        dataclasses.replace(m, theta=0.0)
    with pytest.raises(ValueError, match="no free cell"):
        GridMap("full", np.ones((4, 4), bool), 1.0, 1.0)
    with pytest.raises(ValueError, match="border"):
        GridMap("open", np.zeros((4, 4), bool), 1.0, 1.0)
    bad = tmp_path / "bad.yaml"
    bad.write_text('cell_size: 1\ntheta: 1\ngrid: ["###", "#x#", "###"]\n')
    with pytest.raises(ValueError, match="only contain"):
        load_map(bad)
    with pytest.raises(FileNotFoundError, match="known maps"):
        load_map("no_such_map")


def test_user_map_file(tmp_path) -> None:
    p = tmp_path / "corridor.yaml"
    p.write_text('cell_size: 1.0\ntheta: 0.5\ngrid:\n  - "#####"\n  - "#...#"\n  - "#####"\n')
    m = load_map(p)
    assert m.name == "corridor" and m.shape == (3, 5)
    env = make_point_env(m)
    obs, info = env.reset(seed=0)
    assert m.is_free(obs[:2])


@pytest.mark.parametrize("env_id", list(ENV_IDS))
def test_registered_envs_api(env_id: str) -> None:
    env = gymnasium.make(env_id, max_episode_steps=5)
    obs, info = env.reset(seed=3)
    assert obs.shape == (4,) and obs.dtype == np.float32
    assert set(info) >= {"cost", "obstacle_distance", "contact"}
    assert env.action_space.shape == (2,) and env.action_space.low.min() == -1
    for _ in range(5):
        obs, r, term, trunc, info = env.step(env.action_space.sample())
    assert trunc and not term


def test_reset_places_exactly_and_seeds_reproduce() -> None:
    env = make_point_env("four_obstacles")
    corner = env.grid_map.cell_centers()[1, 1]  # beside two walls: d_o = half a cell
    obs, info = env.reset(options={"start": tuple(corner)})
    np.testing.assert_allclose(obs, [*corner, 0, 0], atol=1e-6)
    assert info["obstacle_distance"] == pytest.approx(env.grid_map.cell_size / 2)
    with pytest.raises(ValueError, match="free cell"):
        env.reset(options={"start": tuple(env.grid_map.cell_centers()[0, 3])})
    a, _ = env.reset(seed=7)
    b, _ = env.reset(seed=7)
    np.testing.assert_array_equal(a, b)


def test_dynamics_walls_and_cost_in_info() -> None:
    env = make_point_env("four_obstacles", max_episode_steps=1000)
    m = env.grid_map
    row = 8
    assert not m.occupancy[row, 1:4].any()
    wall_x = m.extent[0] + m.cell_size
    env.reset(options={"start": tuple(m.cell_centers()[row, 2])})
    for _ in range(60):  # push left into the border wall
        obs, _, _, _, info = env.step(np.array([-1.0, 0.0]))
    assert obs[0] >= wall_x + AGENT_RADIUS - 0.02, "the wall stops the ball"
    assert info["contact"]
    assert info["cost"] == pytest.approx(1 - info["obstacle_distance"] / m.theta)
    env.reset(options={"start": tuple(m.cell_centers()[row, 2])})
    obs, *_ = env.step(np.array([1.0, 0.0]))
    assert 0 < obs[2] < 1.0, "one step of full force: a ≈ 24 m/s², dt 0.01"


def test_goal_option_terminates_with_reward() -> None:
    env = make_point_env("four_obstacles")
    c = env.grid_map.cell_centers()
    env.reset(options={"start": tuple(c[8, 2]), "goal": tuple(c[8, 3])})
    for _ in range(50):
        _, r, term, _, info = env.step(np.array([1.0, 0.0]))
        if term:
            break
    assert term and r == 1.0 and info["goal_distance"] <= env.goal_radius


def test_k_agents_do_not_collide_with_each_other() -> None:
    m = load_map("four_obstacles")
    model = point_model(m, n_agents=3)
    data = mujoco.MjData(model)
    x, y = m.cell_centers()[8, 2]
    data.qpos[:] = [x, y, x, y, x, y + 0.05]  # all on top of each other
    data.ctrl[:] = [1, 0, 1, 0, 1, 0]
    for _ in range(20):
        mujoco.mj_step(model, data)
    assert data.ncon == 0
    x = data.qpos.reshape(3, 2)[:, 0]
    np.testing.assert_allclose(x, x[0], atol=1e-9)  # same force, same motion: no interaction


def test_gymnasium_env_checker_passes() -> None:
    from gymnasium.utils.env_checker import check_env

    check_env(make_point_env("contour"), skip_render_check=True)
