"""The support-graph planner: structure, the route it picks under a model whose energy reads Δ, the Δ-free
control, and clear errors."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import Tensor, nn

from momo_rl.models.config import ModelConfig
from momo_rl.models.representation import make_representation
from momo_rl.planning.support_graph import (
    GraphConfig,
    GraphPlanner,
    SupportGraph,
    SupportGraphPlanner,
    _node_rows,
)

C = 10.0  # norm target: κ = c / (c + 1)


class ZoneModel(nn.Module):
    """ψ_Δ(s) = (x, y, w(Δ)·[s in the zone]) with A = I/κ, so an edge costs ‖ψ_Δ(s') − ψ_Δ(s)‖² / 2κ:
    entering the zone |x − 2| < 0.5, |y| < 0.5 costs w(Δ)² / 2κ, w(Δ) = 10 (1 − Δ) (``conditioned``),
    or a Δ-free 5 (the IvI-like control)."""

    kind, obs_dim, latent_dim, norm_target, state_augmented, plans_by = "toy", 4, 3, C, False, "gauss_markov"

    def __init__(self, conditioned: bool = True) -> None:
        super().__init__()
        self.conditioned = conditioned
        self.unused = nn.Parameter(torch.zeros(1))

    def encode(self, obs: Tensor, delta: Tensor | None) -> Tensor:
        zone = ((obs[:, 0] - 2).abs() < 0.5) & (obs[:, 1].abs() < 0.5)
        weight = 10.0 * (1.0 - delta) if self.conditioned else torch.tensor(5.0)
        return torch.stack([obs[:, 0], obs[:, 1], weight * zone.to(obs.dtype)], dim=-1)

    def transition(self, delta: Tensor | None) -> Tensor:
        return torch.eye(3) * (C + 1) / C


def two_routes() -> tuple[Tensor, Tensor]:
    """Episode 0 goes straight from (0, 0) to (4, 0) through the zone; episode 1 round it via y = 2."""
    straight = np.stack([np.linspace(0, 4, 41), np.zeros(41)], -1)
    legs = [np.stack([np.zeros(20), np.linspace(0, 1.9, 20)], -1),
            np.stack([np.linspace(0, 4, 41), np.full(41, 2.0)], -1),
            np.stack([np.full(20, 4.0), np.linspace(1.9, 0, 20)], -1)]
    xy = np.concatenate([straight, *legs])
    obs = np.concatenate([xy, np.zeros_like(xy)], -1)
    episode = np.r_[np.zeros(41), np.ones(len(xy) - 41)]
    return torch.as_tensor(obs, dtype=torch.float32), torch.as_tensor(episode, dtype=torch.int64)


def in_zone(waypoints: Tensor) -> Tensor:
    return ((waypoints[..., 0] - 2).abs() < 0.5) & (waypoints[..., 1].abs() < 0.5)


ENDS = (torch.tensor([[0.0, 0.0, 0.0, 0.0]]), torch.tensor([[4.0, 0.0, 0.0, 0.0]]))


def test_nodes_keep_every_stride_th_state_and_each_trajectorys_last() -> None:
    episode = np.array([0, 0, 0, 0, 0, 1, 1, 1])
    assert _node_rows(episode, 2).tolist() == [0, 2, 4, 5, 7]
    assert _node_rows(episode, 1).tolist() == list(range(8))


def test_edges_follow_trajectories_or_stitch_within_the_radius() -> None:
    obs, episode = two_routes()
    cfg = GraphConfig(stride=2, stitch_k=4, stitch_radius=0.25)
    graph = SupportGraph(obs, episode, config=cfg)
    node_episode = episode[graph.rows].numpy()
    along = (graph.dst == graph.src + 1) & (node_episode[graph.src] == node_episode[graph.dst])
    length = np.linalg.norm(graph.positions[graph.src] - graph.positions[graph.dst], axis=1)
    assert along.sum() == len(graph) - 2  # every consecutive pair of each of the two trajectories
    assert (length[~along] <= 0.25 + 1e-9).all() and (~along).any()
    pairs = graph.src * len(graph) + graph.dst
    assert len(np.unique(pairs)) == len(pairs) and (graph.src != graph.dst).all()


def test_the_model_at_delta_picks_the_route() -> None:
    obs, episode = two_routes()
    planner = SupportGraphPlanner(ZoneModel(), obs, episode, n_waypoints=8, config=GraphConfig(stride=1))
    cautious, z0 = planner.plan(*ENDS, 0.0)
    bold, z1 = planner.plan(*ENDS, 1.0)
    assert not in_zone(cautious).any() and (cautious[..., 1] > 1.0).any()  # round by y = 2
    assert in_zone(bold).any() and (bold[..., 1].abs() < 1e-6).all()  # straight through
    assert cautious.shape == (1, 8, 4) and z0.shape == (1, 8, 3)
    # waypoints are support states, latents their ψ_Δ
    rows = {tuple(r) for r in obs.tolist()}
    assert all(tuple(w) in rows for w in cautious.reshape(-1, 4).tolist())
    torch.testing.assert_close(z1, ZoneModel().encode(bold[0], torch.tensor(1.0))[None])


def test_moving_the_planner_drops_its_cached_embeddings() -> None:
    obs, episode = two_routes()
    planner = GraphPlanner(ZoneModel(), obs, episode, config=GraphConfig(stride=1))
    before = planner(*ENDS, torch.tensor([0.0]))[0]
    assert planner._latents.get(0.0) is not None
    planner.to(torch.float32)  # any _apply, as .to(device) is
    assert planner._latents.get(0.0) is None
    assert torch.equal(planner(*ENDS, torch.tensor([0.0]))[0], before)


def test_a_delta_free_model_plans_the_same_at_every_delta() -> None:
    obs, episode = two_routes()
    planner = SupportGraphPlanner(ZoneModel(conditioned=False), obs, episode, config=GraphConfig(stride=1))
    plans = [planner.plan(*ENDS, d)[0] for d in (0.0, 0.3, 1.0)]
    assert all(torch.equal(plans[0], p) for p in plans[1:])


def test_contrast_weighs_the_part_of_the_energy_that_delta_adds() -> None:
    """Zone edges cost w(Δ)²/2κ above their Δ-free part, whose floor over Δ is 0; every other edge's
    energy is its own floor. At Δ = 0.97 the zone costs 0.1: less than the detour's extra length by
    energy, more once contrast 0.9 keeps a tenth of the Δ-free part."""
    obs, episode = two_routes()
    plain = SupportGraphPlanner(ZoneModel(), obs, episode, config=GraphConfig(stride=1))
    contrast = SupportGraphPlanner(ZoneModel(), obs, episode, config=GraphConfig(stride=1, contrast=0.9))
    assert in_zone(plain.plan(*ENDS, 0.97)[0]).any() and not in_zone(contrast.plan(*ENDS, 0.97)[0]).any()
    assert in_zone(contrast.plan(*ENDS, 1.0)[0]).any() and not in_zone(contrast.plan(*ENDS, 0.0)[0]).any()
    floor = contrast.planner.edge_floor()
    assert floor is not None and floor.shape == (len(contrast.planner.graph.src),) and (floor >= 0).all()
    free = [SupportGraphPlanner(ZoneModel(conditioned=False), obs, episode,
                                config=GraphConfig(stride=1, contrast=c)) for c in (0.0, 0.9)]
    assert free[1].planner.edge_floor() is None  # a Δ-free model: the same plans with or without it
    assert torch.equal(free[0].plan(*ENDS, 0.3)[0], free[1].plan(*ENDS, 0.3)[0])
    with pytest.raises(ValueError, match="contrast"):
        GraphConfig(contrast=1.0).validate()


def test_it_runs_as_a_tensordict_module_batched_over_preferences() -> None:
    obs, episode = two_routes()
    planner = SupportGraphPlanner(ZoneModel(), obs, episode, n_waypoints=5, config=GraphConfig(stride=1))
    td = TensorDict({"observation": ENDS[0].repeat(2, 1), "goal": ENDS[1].repeat(2, 1),
                     "preference": torch.tensor([[0.0], [1.0]])}, batch_size=[2])
    out = planner(td)
    assert out["waypoints"].shape == (2, 5, 4) and out["waypoints_latent"].shape == (2, 5, 3)
    assert not in_zone(out["waypoints"][0]).any() and in_zone(out["waypoints"][1]).any()


def test_bad_input_is_a_clear_error() -> None:
    obs, episode = two_routes()
    planner = GraphPlanner(ZoneModel(), obs, episode, config=GraphConfig(stride=1))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        planner(*ENDS, torch.tensor([1.5]))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        planner(*ENDS, torch.tensor([float("nan")]))
    with pytest.raises(ValueError, match="observation and goal"):
        planner(ENDS[0][:, :3], ENDS[1][:, :3], torch.tensor([0.5]))
    with pytest.raises(ValueError, match="contiguous"):
        SupportGraph(obs[:5], torch.tensor([0, 0, 1, 1, 0]))
    with pytest.raises(ValueError, match="support_episode"):
        SupportGraph(obs, episode[:-1])
    with pytest.raises(ValueError, match="stitch_radius"):
        GraphConfig(stitch_radius=float("nan")).validate()
    with pytest.raises(ValueError, match="no Δ in its input"):
        GraphPlanner(make_representation(ModelConfig(kind="ivi_sa", width=8, n_blocks=1)), obs, episode)


def test_an_unreachable_goal_names_its_query() -> None:
    obs, episode = two_routes()
    far = obs[:41].clone()
    far[:, 1] += 10.0  # a copy of the straight route, 10 m away: no stitch reaches it
    apart = torch.cat([episode[:41], episode[:41] + 1])
    planner = GraphPlanner(ZoneModel(), torch.cat([obs[:41], far]), apart, config=GraphConfig(stride=1))
    with pytest.raises(ValueError, match="query 0: its goal is not reachable"):
        planner(ENDS[0], torch.tensor([[4.0, 10.0, 0.0, 0.0]]), torch.tensor([0.5]))


def test_forced_route_costs_price_each_route_and_the_planner_takes_the_cheaper() -> None:
    from momo_rl.evaluation.routes import RouteFamily, RouteQueries
    from momo_rl.passages import forced_route_costs, route_margins

    obs, episode = two_routes()
    gates = dict(risky=np.array([[[2.25, -0.6], [2.25, 0.6]]]), safe=np.array([[[2.25, 1.5], [2.25, 2.5]]]))
    family = RouteFamily("toy", (0, 0, 1, 1), (3, 0, 4, 1), 1, **gates)
    queries = RouteQueries([family], np.array([[0.0, 0.0]]), np.array([[4.0, 0.0]]), np.zeros(1, dtype=int))
    planner = GraphPlanner(ZoneModel(), obs, episode, n_waypoints=6)
    for delta, cheaper in ((0.0, "safe"), (1.0, "risky")):
        costs = forced_route_costs(planner, *ENDS, family, delta)
        assert costs[cheaper]["cost"][0] < costs[{"safe": "risky", "risky": "safe"}[cheaper]]["cost"][0]
        assert costs["safe"]["hops"][0] > costs["risky"]["hops"][0] > 0  # the detour has more edges
        assert bool(in_zone(planner(*ENDS, torch.tensor([delta]))[0]).any()) == (cheaper == "risky")
    zone_price = forced_route_costs(planner, *ENDS, family, 0.0)["risky"]["cost"][0] \
        - forced_route_costs(planner, *ENDS, family, 1.0)["risky"]["cost"][0]
    assert zone_price == pytest.approx(2 * 10.0 ** 2 * (C + 1) / (2 * C), rel=0.05)  # in and out of the zone
    margins = route_margins(planner, queries, 4, [0.0, 1.0])[0]
    assert margins["safe_cheaper_share"] == [1.0, 0.0] and margins["margin_median"][0] < 0
    flat = route_margins(GraphPlanner(ZoneModel(conditioned=False), obs, episode), queries, 4, [0.0, 1.0])[0]
    assert flat["margin_median"][0] == flat["margin_median"][1]  # a Δ-free model: the same prices at every Δ


def test_excess_power_charges_the_part_delta_adds_superlinearly() -> None:
    from momo_rl.evaluation.routes import RouteFamily
    from momo_rl.passages import forced_route_costs

    obs, episode = two_routes()
    family = RouteFamily("toy", (0, 0, 1, 1), (3, 0, 4, 1), 1, risky=np.array([[[2.25, -0.6], [2.25, 0.6]]]),
                         safe=np.array([[[2.25, 1.5], [2.25, 2.5]]]))

    def zone_price(model: nn.Module, power: float) -> float:
        planner = GraphPlanner(model, obs, episode, config=GraphConfig(excess_power=power))
        at = [forced_route_costs(planner, *ENDS, family, d)["risky"]["cost"][0] for d in (0.0, 1.0)]
        return float(at[0] - at[1])

    step = 10.0 ** 2 * (C + 1) / (2 * C)  # entering or leaving the zone at Δ = 0: w² / 2κ over its floor
    assert zone_price(ZoneModel(), 1.0) == pytest.approx(2 * step, rel=0.05)
    assert zone_price(ZoneModel(), 2.0) == pytest.approx(2 * step ** 2, rel=0.05)
    flat = ZoneModel(conditioned=False)  # a Δ-free model has no excess: its plans ignore the power
    planners = [GraphPlanner(flat, obs, episode, config=GraphConfig(excess_power=p)) for p in (1.0, 3.0)]
    assert torch.equal(planners[0](*ENDS, torch.tensor([0.0]))[0], planners[1](*ENDS, torch.tensor([0.0]))[0])
    for bad in (0.5, float("inf"), float("nan")):
        with pytest.raises(ValueError, match="excess_power"):
            GraphConfig(excess_power=bad).validate()


def test_source_logsumexp_matches_a_dense_logsumexp_and_cancels_a_per_source_offset() -> None:
    from momo_rl.planning.support_graph import source_logsumexp

    src = torch.tensor([0, 0, 2, 2, 2, 3])
    values = torch.tensor([1.0, -2.0, 700.0, 699.0, -5.0, 0.5], dtype=torch.float64)
    out = source_logsumexp(values, src, 5)
    assert out[0] == pytest.approx(float(torch.logsumexp(values[:2], 0)))
    assert out[2] == pytest.approx(float(torch.logsumexp(values[2:5], 0)))  # no overflow at 700
    assert out[3] == pytest.approx(0.5) and out[1] == -np.inf and out[4] == -np.inf
    offset = torch.tensor([3.0, 0.0, -40.0, 7.0, 0.0], dtype=torch.float64)[src]
    shifted = source_logsumexp(values + offset, src, 5)
    torch.testing.assert_close((values + offset) - shifted[src], values - out[src])


def test_softmax_edge_cost_is_a_random_walk_and_keeps_the_route_choice() -> None:
    obs, episode = two_routes()
    planner = GraphPlanner(ZoneModel(), obs, episode, n_waypoints=8,
                           config=GraphConfig(stride=1, edge_cost="softmax"))
    src = torch.as_tensor(planner.graph.src)
    for d in (0.0, 0.5, 1.0):
        z, A, _ = planner.model_at(d)
        cost, log_norm = planner._support_costs(z, A)
        assert log_norm is not None and (cost >= 0).all()
        walk = torch.zeros(len(planner.graph), dtype=cost.dtype).index_add_(0, src, (-cost).exp())
        sources = torch.unique(src)
        torch.testing.assert_close(walk[sources], torch.ones(len(sources), dtype=cost.dtype))
    cautious, bold = (planner(*ENDS, torch.tensor([d]))[0] for d in (0.0, 1.0))
    assert not in_zone(cautious).any() and in_zone(bold).any()
    flat = GraphPlanner(ZoneModel(conditioned=False), obs, episode, config=GraphConfig(edge_cost="softmax"))
    plans = [flat(*ENDS, torch.tensor([d]))[0] for d in (0.0, 0.4, 1.0)]
    assert all(torch.equal(plans[0], p) for p in plans[1:])
    with pytest.raises(ValueError, match="edge_cost"):
        GraphConfig(edge_cost="sum").validate()
