"""The Drone: spec, cost, observation, the geometric controller, scripted orbits, the dataset, the Gym env."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
import sys
from pathlib import Path

import gymnasium
import mujoco
import numpy as np
import pytest
import torch

import momo_rl.envs as envs
from momo_rl.config import REPO_ROOT
from momo_rl.data.dataset import load_dataset
from momo_rl.envs.drone import DRONE, OBS_DIM, OBS_LAYOUT, drone_cost
from policies.drone_collect import (
    DroneCollectConfig,
    OrbitPlan,
    collect_drone,
    orbit_reference,
    scripted_actions,
)
from policies.drone_control import DroneStepper, DroneWaypointFollower, quat_to_matrix


def test_the_drone_spec_is_registered_with_its_planning_coordinates() -> None:
    spec = envs.get("drone")
    assert "drone" in envs.registered() and spec.gym_id == "momo_rl/DroneCircle-v0"
    assert (spec.obs_dim, spec.action_dim) == (18, 6)
    assert spec.plan_index == (0, 1, 2) and spec.repr_index == (0, 1, 2, 3, 4, 5)
    assert len(OBS_LAYOUT) == OBS_DIM and OBS_LAYOUT[:6] == ("x", "y", "z", "vx", "vy", "vz")
    assert type(spec.make_collect_config()) is DroneCollectConfig


def test_cost_is_linear_in_the_radial_distance_beyond_theta() -> None:
    spec, theta, span = envs.get("drone"), DRONE.theta, DRONE.cost_radius - DRONE.theta
    r = np.array([0.0, theta, theta + 0.25 * span, theta + 0.5 * span, DRONE.cost_radius, 3.4])
    phase = np.linspace(0, 5, len(r))
    points = np.stack([r * np.cos(phase), r * np.sin(phase), np.linspace(0.3, 2.5, len(r))], -1)
    np.testing.assert_allclose(spec.cost(points), [0.0, 0.0, 0.25, 0.5, 1.0, 1.0], atol=1e-12)
    obs = np.concatenate([points, np.random.default_rng(0).normal(size=(len(r), 15))], -1)
    np.testing.assert_allclose(spec.cost(obs), spec.cost(points))  # an observation is costed by its position
    torch.testing.assert_close(spec.cost(torch.from_numpy(points)), torch.from_numpy(drone_cost(points)))
    # clearance: to the column surface or the floor, negative inside the column
    np.testing.assert_allclose(spec.clearance(np.array([[2.0, 0, 2.0], [0.2, 0, 1.0], [2.0, 0, 0.3]])),
                               [1.5, -0.3, 0.3])
    valid = spec.is_valid(np.array([[2.0, 0, 1.0], [0.3, 0, 1.0], [2.0, 0, -0.1], [3.6, 0, 1.0]]))
    assert valid.tolist() == [True, False, False, False]


def test_observation_is_18_d_as_documented() -> None:
    env = gymnasium.make("momo_rl/DroneCircle-v0")
    obs, info = env.reset(seed=0, options={"start": (1.2, -0.5, 1.0)})
    assert obs.shape == (18,) and obs.dtype == np.float32 and env.observation_space.contains(obs)
    np.testing.assert_allclose(obs[:3], [1.2, -0.5, 1.0], atol=1e-6)
    np.testing.assert_allclose(obs[3:6], 0.0)
    np.testing.assert_allclose(obs[6:10], [1, 0, 0, 0])  # level, yaw 0
    np.testing.assert_allclose(obs[13:17], DRONE.mass * DRONE.gravity / 4 / DRONE.max_rotor_thrust, rtol=1e-6)
    np.testing.assert_allclose(obs[17], np.hypot(1.2, -0.5) - DRONE.theta, rtol=1e-6)
    assert info["cost"] == pytest.approx(float(drone_cost(obs[:3].astype(np.float64))))
    obs, _, _, _, info = env.step(np.array([0.5, 0, 0, 0.3, 0, 0]))
    assert obs[6] >= 0 and abs(np.linalg.norm(obs[6:10]) - 1) < 1e-5
    assert info["cost"] == pytest.approx(float(drone_cost(obs[:3].astype(np.float64))), abs=1e-6)


def test_the_controller_hovers() -> None:
    stepper = DroneStepper(3)
    starts = np.array([[1.0, 0.0, 1.0], [-2.0, 1.0, 0.5], [0.0, -2.5, 2.0]])
    stepper.reset(np.arange(3), starts)
    for _ in range(50):  # 5 s
        stepper.step(np.zeros((3, 6)))
    obs = stepper.observation()
    assert np.abs(obs[:, :3] - starts).max() < 1e-3 and np.abs(obs[:, 3:6]).max() < 1e-3
    hover = DRONE.mass * DRONE.gravity / 4 / DRONE.max_rotor_thrust
    np.testing.assert_allclose(obs[:, 13:17], hover, rtol=1e-3)


def test_the_controller_tracks_a_circle_at_100_hz_within_7_mm() -> None:
    """Lee controller with the circle's velocity and acceleration, 1.2 m/s on r = 0.9 and 2.4 m, after 3 s."""
    stepper = DroneStepper(2)
    radius, speed, height = np.array([0.9, 2.4]), 1.2, 1.0
    rate = speed / radius
    stepper.reset(np.arange(2), np.stack([radius, [0, 0], [height] * 2], 1))
    qpos, qvel = stepper.data.qpos.reshape(-1, 7), stepper.data.qvel.reshape(-1, 6)

    def circle(t: float, order: int) -> np.ndarray:
        c, s = np.cos(rate * t), np.sin(rate * t)
        k = radius * rate**order
        vectors = [(c, s), (-s, c), (-c, -s)]
        z = [height] * 2 if order == 0 else [0.0] * 2
        return np.stack([k * vectors[order][0], k * vectors[order][1], z], 1)

    errors = []
    for i in range(800):
        t = i * 0.01
        thrust = stepper.controller(qpos[:, :3], qvel[:, :3], qpos[:, 3:], qvel[:, 3:],
                                    circle(t, 0), circle(t, 1), circle(t, 2))
        stepper.data.ctrl[:] = thrust.reshape(-1)
        mujoco.mj_step(stepper.model, stepper.data)
        if t >= 3.0:
            errors.append(np.linalg.norm(qpos[:, :3] - circle(t + 0.01, 0), axis=1))
    assert np.max(errors) < 0.007, f"circle tracking error {np.max(errors):.4f} m"


def test_scripted_orbits_follow_their_reference_within_3_cm() -> None:
    """The 10 Hz scripted policy through the 6-D action (no reference noise), after 5 s."""
    cfg = DroneCollectConfig(reference_noise=0.0)
    levels = np.arange(8) % 4
    plan = OrbitPlan.draw(cfg, levels, np.random.default_rng(1))
    stepper = DroneStepper(len(levels))
    stepper.reset(np.arange(len(levels)), plan.start())
    phi, errors = plan.phase.copy(), []
    for i in range(150):
        t = i * 0.1
        p_ref, v_ref, a_ref, _ = orbit_reference(plan, t, phi)
        pos = stepper.observation()[:, :3].astype(np.float64)
        if t >= 5.0:
            errors.append(np.linalg.norm(pos - p_ref, axis=1))
        stepper.step(scripted_actions(p_ref, v_ref, a_ref, pos, DRONE, stepper.controller.gains))
        phi = phi + orbit_reference(plan, t + 0.05, phi)[3] * 0.1
    assert np.mean(errors) < 0.015 and np.max(errors) < 0.03, (np.mean(errors), np.max(errors))


def test_quaternion_matrix_matches_mujoco() -> None:
    q = np.random.default_rng(0).normal(size=(6, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    for qi, rot in zip(q, quat_to_matrix(q)):
        expected = np.zeros(9)
        mujoco.mju_quat2Mat(expected, qi)
        np.testing.assert_allclose(rot, expected.reshape(3, 3), atol=1e-12)


def test_collection_is_deterministic_and_independent_of_workers() -> None:
    cfg = DroneCollectConfig(n_trajectories=8, n_vehicles=4, steps=20, chunk_trajectories=4)
    a, levels_a, stats_a = collect_drone(cfg, seed=3)
    b, levels_b, _ = collect_drone(dataclasses.replace(cfg), seed=3, workers=2)
    assert torch.equal(a["observation"], b["observation"]) and torch.equal(levels_a, levels_b)
    assert levels_a.tolist() == [0, 1, 2, 3, 0, 1, 2, 3] and stats_a.transitions == 160
    assert not torch.equal(collect_drone(cfg, seed=4)[0]["observation"], a["observation"])
    with pytest.raises(ValueError, match="orbit radii"):
        collect_drone(DroneCollectConfig(orbit_radii=[0.6]))


def _generate(argv: list[str]) -> int:
    spec = importlib.util.spec_from_file_location("_gen_drone", REPO_ROOT / "datasets" / "generate.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module.main(argv)


def test_the_tiny_dataset_generates_and_loads(tmp_path: Path) -> None:
    out = tmp_path / "drone"
    config = str(REPO_ROOT / "configs" / "datasets" / "drone_tiny.yaml")
    assert _generate(["--config", config, f"out={out}", "collect.n_trajectories=32"]) == 0
    meta = json.loads((out / "meta.json").read_text())
    assert meta["env_spec"] == "drone" and meta["env"] == "momo_rl/DroneCircle-v0"
    assert (meta["obs_dim"], meta["action_dim"]) == (18, 6) and meta["observation_layout"] == list(OBS_LAYOUT)
    train = load_dataset(out, "train")
    assert train.td["observation"].shape[-1] == 18
    assert set(train.traj["length"].tolist()) == {300}
    cost = envs.get("drone").cost(train.td["next", "observation"].double())
    torch.testing.assert_close(train.td["next", "cost"].reshape(-1).double(), cost, atol=1e-6, rtol=0)
    medians = [train.traj["delta"][train.traj["risk_level"] == level].median().item() for level in range(4)]
    assert medians == sorted(medians) and medians[-1] - medians[0] > 0.5, medians  # farther orbits: higher Δ
    assert _generate(["--config", config, f"out={out}", "collect.no_such_key=1"]) == 2


def test_the_waypoint_follower_flies_a_plan_in_the_gym_env() -> None:
    env = gymnasium.make("momo_rl/DroneCircle-v0")
    obs, _ = env.reset(seed=0, options={"start": (1.5, 0, 1), "goal": (-1.5, 0.5, 1.5)})
    follower = envs.get("drone").make_tracker(1)
    assert isinstance(follower, DroneWaypointFollower)
    follower.assign([0], [np.array([[0.0, 1.5, 1.2], [-1.5, 0.5, 1.5]])])
    for _ in range(100):
        action = follower(obs[None, :3].astype(np.float64), obs[None, 3:6].astype(np.float64))[0]
        obs, reward, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    assert terminated and reward == 1.0 and not info["contact"] and info["goal_distance"] <= 0.15
    with pytest.raises(ValueError, match="start"):
        env.reset(options={"start": (0.1, 0.0, 1.0)})  # inside the column


def test_the_batch_simulator_reports_safety() -> None:
    sim = envs.get("drone").make_simulator(2)
    assert (sim.num_agents, sim.obs_dim, sim.action_dim) == (2, 18, 6)
    sim.reset(np.arange(2), np.array([[1.0, 0.0, 1.0], [0.0, 2.0, 1.5]]))
    sim.step(np.zeros((2, 6)))
    cost, clearance, contact = sim.safety()
    np.testing.assert_allclose(cost, [0.2, 0.6], atol=1e-3)
    np.testing.assert_allclose(clearance, [0.5, 1.5], atol=1e-3)
    assert not contact.any() and sim.observation().shape == (2, 18)
    with pytest.raises(ValueError, match="column"):
        sim.reset(np.arange(1), np.array([[0.2, 0.0, 1.0]]))


def test_the_world_draws_as_a_top_view() -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    try:
        envs.get("drone").draw(ax)
        assert len(ax.patches) == 3 and ax.get_xlim()[1] > DRONE.world_radius
    finally:
        plt.close(fig)


def _polyline_clearance(points: np.ndarray) -> float:
    spec = envs.get("drone")
    a, b = torch.as_tensor(points[:-1]), torch.as_tensor(points[1:])
    return float(spec.segment_clearance(a, b, spacing=0.01).min())


@pytest.mark.parametrize("a, b", [((2.0, 0.0, 1.0), (-2.0, 0.1, 1.5)), ((0.9, 0.9, 1.0), (-1.2, -0.3, 0.8)),
                                  ((0.7, 0.0, 1.0), (-0.1, 0.72, 1.0))])
def test_the_drone_detour_goes_round_the_column(a: tuple, b: tuple) -> None:
    from momo_rl.envs.drone import drone_detour

    a, b = np.array(a), np.array(b)
    assert _polyline_clearance(np.stack([a, b])) < 0.1  # through (or grazing) the column
    detour = drone_detour(a, b)
    assert len(detour) >= 1
    path = np.concatenate([a[None], detour, b[None]])
    assert _polyline_clearance(path) >= 0.15  # the vehicle's 0.06 m radius and a gap to spare
    assert detour[:, 2].min() >= min(a[2], b[2]) - 1e-9 and detour[:, 2].max() <= max(a[2], b[2]) + 1e-9
    # not a long way round: within 1.6× the straight distance
    assert np.linalg.norm(np.diff(path, axis=0), axis=1).sum() <= 1.6 * np.linalg.norm(b - a) + 0.5


def test_a_clear_leg_gets_no_detour() -> None:
    from momo_rl.envs.drone import drone_detour

    assert drone_detour(np.array([2.0, 0.0, 1.0]), np.array([2.0, 1.0, 1.2])).shape == (0, 3)


def test_the_geometry_detour_layer_clears_blocked_legs_and_ignores_the_preference() -> None:
    from momo_rl.planning.execution import GeometryDetour, check_preference_agnostic, make_layer

    spec = envs.get("drone")
    start = torch.tensor([[2.0, 0.0, 1.0], [2.0, 0.0, 1.0]], dtype=torch.float64)
    goal = torch.tensor([[-2.0, 0.0, 1.0], [2.0, 2.0, 1.0]], dtype=torch.float64)
    waypoints = torch.tensor([[[0.0, 1.5, 1.0], [0.0, -1.5, 1.0]],  # the middle leg crosses the column
                              [[2.2, 0.7, 1.0], [2.2, 1.4, 1.0]]], dtype=torch.float64)  # clear plan
    layer = make_layer("geometry_detour", None, spec=spec)
    assert isinstance(layer, GeometryDetour)
    out, lengths = layer(start, waypoints, goal, torch.tensor([0.0, 1.0]))
    assert check_preference_agnostic(layer, start, waypoints, goal)
    assert lengths[1] == 2 and torch.equal(out[1, :2], waypoints[1])  # a clear plan passes unchanged
    before = _polyline_clearance(torch.cat([start[:1], waypoints[0], goal[:1]]).numpy())
    after = _polyline_clearance(torch.cat([start[:1], out[0, : lengths[0]], goal[:1]]).numpy())
    assert before < 0.0 and after >= 0.1


def test_a_spec_without_a_detour_is_refused_by_the_layer() -> None:
    from momo_rl.planning.execution import GeometryDetour

    with pytest.raises(ValueError, match="offers no detour"):
        GeometryDetour(envs.get("four_obstacles"))
