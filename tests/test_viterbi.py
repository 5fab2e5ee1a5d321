"""Viterbi decoding: exact against brute force and the dense Gauss-Markov posterior, k = 1 and w → ∞ are
nearest neighbour, batching, and decoding through a support index."""

from __future__ import annotations

import itertools

import pytest
import torch

from momo_rl.planning.decoding import SupportIndex, nearest_neighbours
from momo_rl.planning.gauss_markov import dense_precision, gauss_markov_waypoints, information_vector
from momo_rl.planning.viterbi import sequence_log_likelihood, viterbi_decode, viterbi_path

C = 10.0


def _problem(seed: int, n: int = 4, k: int = 3, d: int = 3, batch: tuple[int, ...] = ()):
    g = torch.Generator().manual_seed(seed)
    A = torch.eye(d, dtype=torch.float64) + 0.3 * torch.randn(*batch, d, d, generator=g, dtype=torch.float64)
    z0 = 3 * torch.randn(*batch, d, generator=g, dtype=torch.float64)
    zg = 3 * torch.randn(*batch, d, generator=g, dtype=torch.float64)
    mean = gauss_markov_waypoints(A, z0, zg, n, C)
    candidates = mean.unsqueeze(-2) + 1.5 * torch.randn(*batch, n, k, d, generator=g, dtype=torch.float64)
    return A, z0, zg, mean, candidates


def _posterior_log_density(A, z0, zg, sequence):
    """−½ zᵀΛz + ηᵀz: the Gauss-Markov posterior's log density up to a constant (the dense reference)."""
    n, d = sequence.shape
    lam = dense_precision(A, n, C)
    eta = information_vector(A, z0, zg, n).reshape(n * d)
    z = sequence.reshape(n * d)
    return -0.5 * z @ lam @ z + eta @ z


def _brute_force(A, z0, zg, candidates, score):
    n, k, _ = candidates.shape
    best, best_value = None, -float("inf")
    for choice in itertools.product(range(k), repeat=n):
        value = float(score(A, z0, zg, candidates[torch.arange(n), torch.tensor(choice)]))
        if value > best_value:
            best, best_value = choice, value
    return list(best)


@pytest.mark.parametrize("seed", range(6))
def test_viterbi_equals_brute_force_enumeration(seed):
    A, z0, zg, _, candidates = _problem(seed, n=4, k=3)
    chosen = viterbi_path(z0, zg, candidates, A, C).tolist()
    assert chosen == _brute_force(A, z0, zg, candidates, _posterior_log_density)
    def chain(A, z0, zg, s):
        return sequence_log_likelihood(z0, zg, s, A, C)

    assert chosen == _brute_force(A, z0, zg, candidates, chain)


def test_chain_likelihood_is_the_posterior_density_up_to_a_constant():
    A, z0, zg, _, candidates = _problem(0, n=5, k=4)
    seqs = [candidates[torch.arange(5), torch.randint(4, (5,))] for _ in range(6)]
    chain = torch.stack([sequence_log_likelihood(z0, zg, s, A, C) for s in seqs])
    dense = torch.stack([_posterior_log_density(A, z0, zg, s) for s in seqs])
    torch.testing.assert_close(chain - chain[0], dense - dense[0])


def test_the_choice_is_not_always_the_nearest_candidate():
    """Where consecutive nearest candidates disagree with the dynamics, Viterbi picks others."""
    differs = 0
    for seed in range(10):
        A, z0, zg, mean, candidates = _problem(seed, n=6, k=5)
        nearest = (candidates - mean.unsqueeze(-2)).square().sum(-1).argmin(-1)
        differs += int((viterbi_path(z0, zg, candidates, A, C) != nearest).any())
    assert differs >= 5


def test_k1_and_a_large_waypoint_weight_are_nearest_neighbour():
    A, z0, zg, mean, candidates = _problem(1, n=5, k=4)
    assert viterbi_path(z0, zg, candidates[..., :1, :], A, C).tolist() == [0] * 5
    nearest = (candidates - mean.unsqueeze(-2)).square().sum(-1).argmin(-1)
    assert torch.equal(viterbi_path(z0, zg, candidates, A, C, mean, waypoint_weight=1e6), nearest)


def test_batched_queries_match_one_at_a_time_and_a_shared_A_broadcasts():
    A, z0, zg, _, candidates = _problem(2, n=3, k=4, batch=(5,))
    batched = viterbi_path(z0, zg, candidates, A, C)
    assert batched.shape == (5, 3)
    for b in range(5):
        assert torch.equal(batched[b], viterbi_path(z0[b], zg[b], candidates[b], A[b], C))
    shared = viterbi_path(z0, zg, candidates, A[0], C)
    assert torch.equal(shared[0], batched[0])


def test_decode_through_a_support_index_returns_support_rows():
    g = torch.Generator().manual_seed(3)
    support = torch.randn(400, 3, generator=g)
    A, z0, zg, mean, _ = _problem(3, n=6, d=3, batch=(2,))
    A, z0, zg, mean = A.float(), z0.float(), zg.float(), (mean / 3).float()
    index = SupportIndex(support, backend="torch")
    idx = viterbi_decode(index, mean, z0, zg, A, C, k=8)
    assert idx.shape == (2, 6) and idx.dtype == torch.int64
    knn, _ = nearest_neighbours(mean, support, 8)
    assert (knn == idx.unsqueeze(-1)).any(-1).all()  # every choice is one of its waypoint's 8 nearest
    nearest, _ = nearest_neighbours(mean, support, 1)
    assert torch.equal(viterbi_decode(index, mean, z0, zg, A, C, k=1), nearest[..., 0])
    assert viterbi_decode(index, mean, z0, zg, A, C, k=10_000).shape == (2, 6)  # k capped at the support


def test_bad_inputs_are_named():
    A, z0, zg, mean, candidates = _problem(4)
    with pytest.raises(ValueError, match="candidates must have shape"):
        viterbi_path(z0, zg, candidates[0], A, C)
    with pytest.raises(ValueError, match="A must have shape"):
        viterbi_path(z0, zg, candidates, A[:2, :2], C)
    with pytest.raises(ValueError, match="z0 must have shape"):
        viterbi_path(z0[:2], zg, candidates, A, C)
    with pytest.raises(ValueError, match="waypoint_weight"):
        viterbi_path(z0, zg, candidates, A, C, waypoint_weight=1.0)
    with pytest.raises(ValueError, match="norm target"):
        viterbi_path(z0, zg, candidates, A, -1.0)
    with pytest.raises(ValueError, match="positive int"):
        viterbi_decode(SupportIndex(torch.randn(10, 3)), mean, z0, zg, A, C, k=0)


def _planner_setup(kind: str):
    from momo_rl.models import ModelConfig, make_representation

    torch.manual_seed(0)
    rep = make_representation(ModelConfig(kind=kind, width=16, n_blocks=2, film_width=16, film_layers=2,
                                          lowrank_width=16)).eval()
    if kind == "momo":
        torch.nn.init.normal_(rep.film.net[-1].weight, std=0.5)
    g = torch.Generator().manual_seed(5)
    support = torch.randn(600, 4, generator=g)
    start, goal = torch.randn(7, 4, generator=g), torch.randn(7, 4, generator=g)
    pref = torch.rand(7, generator=g)
    return rep, support, torch.rand(600, generator=g), start, goal, pref


@pytest.mark.parametrize("kind", ["momo", "ivi", "ivi_sa"])
def test_planner_decode_viterbi_picks_likelier_chains_among_the_nearest(kind):
    from momo_rl.planning import MoMoPlanner

    rep, support, support_delta, start, goal, pref = _planner_setup(kind)
    exact = MoMoPlanner(rep, support, support_delta, n_waypoints=6)
    one = MoMoPlanner(rep, support, support_delta, n_waypoints=6, decode="viterbi")
    assert torch.equal(one.plan(start, goal, pref)[0], exact.plan(start, goal, pref)[0])  # knn = 1: NN
    viterbi = MoMoPlanner(rep, support, support_delta, n_waypoints=6, decode="viterbi", knn=8)
    waypoints, latents = viterbi.plan(start, goal, pref)
    torch.testing.assert_close(latents, exact.plan(start, goal, pref)[1])  # same latent plan
    assert waypoints.shape == (7, 6, 4)
    gained = 0.0
    with torch.no_grad():  # IvI's encode would otherwise track gradients
        for q in range(7):
            delta = float(pref[q]) if rep.conditioned else None
            index = exact.planner.support_index(delta)
            enc = exact.planner.encoder_at(float(pref[q])) if kind == "momo" else None
            z0, zg = (enc(torch.stack([start[q], goal[q]])) if enc is not None
                      else rep.encode(torch.stack([start[q], goal[q]]), pref[q] if rep.conditioned else None))
            knn, _ = index.query(latents[q], 8)
            rows = (support.unsqueeze(0) == waypoints[q].unsqueeze(1)).all(-1).float().argmax(-1)  # [n]
            assert (knn == rows.unsqueeze(-1)).any(-1).all()  # each decoded state is one of its 8 nearest
            A = rep.transition(torch.tensor(float(pref[q])) if rep.conditioned else None).reshape(4, 4)
            chain = sequence_log_likelihood(z0, zg, index.embeddings[rows], A, rep.norm_target)
            nearest = sequence_log_likelihood(z0, zg, index.embeddings[knn[:, 0]], A, rep.norm_target)
            assert chain >= nearest - 1e-4
            gained += float(chain - nearest)
    assert gained > 0


def test_planner_rejects_an_unknown_decode():
    from momo_rl.planning import MoMoPlanner

    rep, support, support_delta, *_ = _planner_setup("ivi")
    with pytest.raises(ValueError, match="viterbi"):
        MoMoPlanner(rep, support, support_delta, decode="beam")


def test_planner_viterbi_weight_moves_decoding_towards_nearest_neighbour():
    from momo_rl.planning import MoMoPlanner

    rep, support, support_delta, start, goal, pref = _planner_setup("momo")
    exact = MoMoPlanner(rep, support, support_delta, n_waypoints=6)
    free = MoMoPlanner(rep, support, support_delta, n_waypoints=6, decode="viterbi", knn=8)
    pulled = MoMoPlanner(rep, support, support_delta, n_waypoints=6, decode="viterbi", knn=8,
                         viterbi_weight=1e6)
    nearest = exact.plan(start, goal, pref)[0]
    assert not torch.equal(free.plan(start, goal, pref)[0], nearest)  # the chain term changes choices
    assert torch.equal(pulled.plan(start, goal, pref)[0], nearest)  # an overwhelming pull: nearest again
    for bad in (-1.0, float("nan"), "1"):
        with pytest.raises(ValueError, match="viterbi_weight"):
            MoMoPlanner(rep, support, support_delta, decode="viterbi", viterbi_weight=bad)
