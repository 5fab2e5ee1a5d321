"""Gauss-Markov solve, nearest-neighbour decoding and MoMoPlanner, checked against direct computations."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import Tensor, nn

from momo_rl.planning import (
    MoMoPlanner,
    SupportEmbeddings,
    SupportIndex,
    apply_operator,
    dense_precision,
    gauss_markov_covariance,
    gauss_markov_operator,
    gauss_markov_samples,
    gauss_markov_waypoints,
    information_vector,
    nearest_neighbours,
)

# --- small but real Representations (docs/DESIGN.md interface) ---------------------------------------


def _delta_column(delta: Tensor, batch: torch.Size) -> Tensor:
    """Δ given as [...], [..., 1] or 0-d (one Δ for all) → [..., 1]."""
    if delta.shape == (*batch, 1):
        return delta
    return delta.reshape(*delta.shape, 1).expand(*batch, 1)


class LinearMoMo(nn.Module):
    """ψ_Δ(s) = tanh(W0 s + Δ W1 s + Δ b), A_Δ = A0 + Δ U Vᵀ (non-symmetric): both depend on Δ."""

    kind = "momo"
    conditioned = True
    state_augmented = False
    plans_by = "gauss_markov"

    def __init__(self, obs_dim: int = 4, latent_dim: int = 4, seed: int = 0, norm_target: float = 10.0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.obs_dim, self.latent_dim, self.norm_target = obs_dim, latent_dim, norm_target
        self.W0 = nn.Parameter(torch.randn(latent_dim, obs_dim, generator=g))
        self.W1 = nn.Parameter(torch.randn(latent_dim, obs_dim, generator=g))
        self.b = nn.Parameter(torch.randn(latent_dim, generator=g))
        self.A0 = nn.Parameter(torch.eye(latent_dim) + 0.2 * torch.randn(latent_dim, latent_dim, generator=g))
        self.U = nn.Parameter(0.5 * torch.randn(latent_dim, 2, generator=g))
        self.V = nn.Parameter(0.5 * torch.randn(latent_dim, 2, generator=g))
        self.encode_calls = 0

    def encode(self, obs: Tensor, delta: Tensor | None) -> Tensor:
        self.encode_calls += 1
        dl = _delta_column(delta, obs.shape[:-1]).to(obs.dtype)
        return 3.0 * torch.tanh(obs @ self.W0.T + dl * (obs @ self.W1.T) + dl * self.b)

    def transition(self, delta: Tensor | None) -> Tensor:
        d = delta.reshape(*delta.shape[: delta.dim() - (delta.shape[-1:] == (1,))], 1, 1)
        return self.A0 + d * (self.U @ self.V.T)


class LinearIvI(nn.Module):
    """ψ(s) = W s, a fixed A; ignores Δ."""

    kind = "ivi"
    conditioned = False
    state_augmented = False
    plans_by = "gauss_markov"

    def __init__(self, obs_dim: int = 4, latent_dim: int = 4, seed: int = 1, norm_target: float = 10.0):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.obs_dim, self.latent_dim, self.norm_target = obs_dim, latent_dim, norm_target
        self.W = nn.Parameter(torch.randn(latent_dim, obs_dim, generator=g))
        self.A = nn.Parameter(torch.eye(latent_dim) + 0.1 * torch.randn(latent_dim, latent_dim, generator=g))

    def encode(self, obs: Tensor, delta: Tensor | None) -> Tensor:
        return obs @ self.W.T

    def transition(self, delta: Tensor | None) -> Tensor:
        return self.A


class LinearSA(nn.Module):
    """State augmentation: ψ([s; Δ]) = W [s; Δ]; plans by the solve (ivi_sa) or by interpolation (pca_sa)."""

    conditioned = True
    state_augmented = True

    def __init__(self, kind: str = "ivi_sa", obs_dim: int = 4, latent_dim: int = 4, seed: int = 2):
        super().__init__()
        g = torch.Generator().manual_seed(seed)
        self.kind = kind
        self.plans_by = "gauss_markov" if kind == "ivi_sa" else "interpolation"
        self.obs_dim, self.latent_dim, self.norm_target = obs_dim, latent_dim, 10.0
        self.W = nn.Parameter(torch.randn(latent_dim, obs_dim + 1, generator=g))
        self.W.data[:, -1] *= 8.0  # make Δ matter a lot in the embedding
        self.A = nn.Parameter(torch.eye(latent_dim) + 0.1 * torch.randn(latent_dim, latent_dim, generator=g))

    def encode(self, obs: Tensor, delta: Tensor | None) -> Tensor:
        dl = _delta_column(delta, obs.shape[:-1]).to(obs.dtype)
        return torch.cat([obs, dl], -1) @ self.W.T

    def transition(self, delta: Tensor | None) -> Tensor:
        return self.A


def make_support(m: int = 600, seed: int = 0) -> tuple[Tensor, Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = torch.cat([4 * torch.rand(m, 2, generator=g) - 2, 0.3 * torch.randn(m, 2, generator=g)], 1)
    delta = torch.rand(m // 20, generator=g).repeat_interleave(20)  # 20 steps per "trajectory"
    return obs, delta


def brute_decode(latent: Tensor, support_latent: Tensor, support_obs: Tensor) -> Tensor:
    return support_obs[torch.cdist(latent.double(), support_latent.double()).argmin(-1)]


# --- Gauss-Markov solve -------------------------------------------------------------------------------


def dense_mean(A: Tensor, z0: Tensor, zg: Tensor, n: int, c: float) -> Tensor:
    lam = dense_precision(A, n, c)
    eta = information_vector(A, z0, zg, n)
    eta = eta.reshape(*eta.shape[:-2], -1)
    lam = lam.expand(*eta.shape[:-1], *lam.shape[-2:])
    return torch.linalg.solve(lam, eta.unsqueeze(-1)).squeeze(-1).reshape(*eta.shape[:-1], n, -1)


@pytest.mark.parametrize("n", [1, 2, 7, 40])
def test_mean_matches_dense_solve_batched_nonsymmetric(n: int) -> None:
    g = torch.Generator().manual_seed(n)
    A = torch.randn(2, 3, 5, 5, generator=g, dtype=torch.float64)  # non-symmetric, one A per query
    assert not torch.allclose(A, A.mT)
    z0 = torch.randn(2, 3, 5, generator=g, dtype=torch.float64)
    zg = torch.randn(2, 3, 5, generator=g, dtype=torch.float64)
    mean = gauss_markov_waypoints(A, z0, zg, n, c=10.0)
    assert mean.shape == (2, 3, n, 5)
    torch.testing.assert_close(mean, dense_mean(A, z0, zg, n, 10.0), rtol=1e-9, atol=1e-9)


def test_precision_matches_the_paper_appendix_form() -> None:
    # diag (c/(c+1)) AᵀA + ((c+1)/c) I, sub −A, super −Aᵀ; η = [A z0, 0, ..., Aᵀ zg]
    A = torch.randn(3, 3, dtype=torch.float64)
    c = 4.0
    lam = dense_precision(A, 3, c)
    torch.testing.assert_close(lam[:3, :3], c / (c + 1) * A.T @ A + (c + 1) / c * torch.eye(3, dtype=A.dtype))
    torch.testing.assert_close(lam[3:6, :3], -A)
    torch.testing.assert_close(lam[:3, 3:6], -A.T)
    assert torch.all(lam[6:, :3] == 0)
    assert torch.all(torch.linalg.eigvalsh(lam) > 0)
    z0, zg = torch.randn(3, dtype=A.dtype), torch.randn(3, dtype=A.dtype)
    eta = information_vector(A, z0, zg, 3)
    torch.testing.assert_close(eta[0], A @ z0)
    torch.testing.assert_close(eta[2], A.T @ zg)
    assert torch.all(eta[1] == 0)


def test_mean_is_the_posterior_mode_of_the_latent_chain() -> None:
    # Independent of Λ's formula: maximise Σ_k log N(z_k; κ A z_{k-1}, κ I) over z_1..z_n numerically.
    torch.manual_seed(0)
    A = torch.randn(3, 3, dtype=torch.float64)
    z0, zg, n, c = torch.randn(3, dtype=A.dtype), torch.randn(3, dtype=A.dtype), 4, 2.0
    kappa = c / (c + 1)
    z = torch.zeros(n, 3, dtype=A.dtype, requires_grad=True)
    opt = torch.optim.LBFGS([z], max_iter=200, tolerance_grad=1e-12, tolerance_change=1e-14)

    def closure() -> Tensor:
        opt.zero_grad()
        chain = torch.cat([z0[None], z, zg[None]])
        loss = ((chain[1:] - kappa * chain[:-1] @ A.T) ** 2).sum() / (2 * kappa)
        loss.backward()
        return loss

    opt.step(closure)
    torch.testing.assert_close(gauss_markov_waypoints(A, z0, zg, n, c), z.detach(), rtol=1e-6, atol=1e-6)


def test_one_shared_transition_broadcasts_over_queries() -> None:
    A = torch.randn(4, 4, dtype=torch.float64)
    z0, zg = torch.randn(6, 4, dtype=torch.float64), torch.randn(6, 4, dtype=torch.float64)
    mean = gauss_markov_waypoints(A, z0, zg, 12, 10.0)
    per_query = torch.stack([gauss_markov_waypoints(A, z0[i], zg[i], 12, 10.0) for i in range(6)])
    torch.testing.assert_close(mean, per_query)
    torch.testing.assert_close(mean, dense_mean(A.expand(6, 4, 4), z0, zg, 12, 10.0))


@pytest.mark.parametrize("n", [1, 12])
def test_endpoint_operator_reproduces_the_mean(n: int) -> None:
    A = torch.randn(3, 4, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(4))
    z0, zg = torch.randn(8, 3, 4, dtype=A.dtype), torch.randn(8, 3, 4, dtype=A.dtype)
    P, Q = gauss_markov_operator(A, n, 10.0)
    assert P.shape == Q.shape == (3, n, 4, 4)
    torch.testing.assert_close(apply_operator(P, Q, z0, zg), gauss_markov_waypoints(A, z0, zg, n, 10.0))


@pytest.mark.parametrize("n", [1, 6])
def test_covariance_blocks_match_dense_inverse(n: int) -> None:
    A = torch.randn(2, 3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    blocks, cross = gauss_markov_covariance(A, n, 10.0, cross=True)
    inv = torch.linalg.inv(dense_precision(A, n, 10.0))
    assert blocks.shape == (2, n, 3, 3) and cross.shape == (2, n - 1, 3, 3)
    for k in range(n):
        torch.testing.assert_close(blocks[:, k], inv[:, 3 * k : 3 * k + 3, 3 * k : 3 * k + 3])
    for k in range(n - 1):
        torch.testing.assert_close(cross[:, k], inv[:, 3 * k + 3 : 3 * k + 6, 3 * k : 3 * k + 3])


def test_samples_have_the_posterior_mean_and_covariance() -> None:
    A = torch.randn(3, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(5))
    z0, zg, n = torch.ones(3, dtype=A.dtype), -torch.ones(3, dtype=A.dtype), 3
    g = torch.Generator().manual_seed(0)
    samples = gauss_markov_samples(A, z0, zg, n, 10.0, num_samples=20000, generator=g)
    assert samples.shape == (20000, n, 3)
    flat = samples.reshape(20000, -1)
    dense_cov = torch.linalg.inv(dense_precision(A, n, 10.0))
    torch.testing.assert_close(
        flat.mean(0), gauss_markov_waypoints(A, z0, zg, n, 10.0).reshape(-1), atol=0.05, rtol=0
    )
    torch.testing.assert_close(torch.cov(flat.T), dense_cov, atol=0.05 * dense_cov.abs().max().item(), rtol=0)


@pytest.mark.parametrize(
    "A, z0, zg, n, c, match",
    [
        (torch.randn(4, 3), torch.randn(3), torch.randn(3), 3, 10.0, "A must"),
        (torch.randn(4, 4), torch.randn(3), torch.randn(4), 3, 10.0, "z0 must"),
        (torch.randn(4, 4), torch.randn(4), torch.randn(2, 5), 3, 10.0, "zg must"),
        (torch.randn(2, 4, 4), torch.randn(3, 4), torch.randn(3, 4), 3, 10.0, "broadcast"),
        (torch.randn(4, 4), torch.randn(4), torch.randn(4), 0, 10.0, "positive int"),
        (torch.randn(4, 4), torch.randn(4), torch.randn(4), 3, -1.0, "norm target"),
        (torch.randn(4, 4), torch.randn(4), torch.randn(4), 3, float("nan"), "norm target"),
    ],
)
def test_bad_inputs_raise_clear_errors(A, z0, zg, n, c, match) -> None:
    with pytest.raises(ValueError, match=match):
        gauss_markov_waypoints(A, z0, zg, n, c)


# --- decoding ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("k", [1, 3])
def test_nearest_neighbours_match_brute_force_with_chunking(k: int) -> None:
    g = torch.Generator().manual_seed(k)
    support = torch.randn(500, 4, generator=g, dtype=torch.float64)
    queries = torch.randn(7, 5, 4, generator=g, dtype=torch.float64)
    idx, dist = nearest_neighbours(queries, support, k=k, chunk_elements=3 * 500)  # 3 rows per chunk
    full = torch.cdist(queries.reshape(-1, 4), support) ** 2
    ref_dist, ref_idx = full.topk(k, dim=1, largest=False)
    assert idx.shape == (7, 5, k)
    assert torch.equal(idx.reshape(-1, k), ref_idx)
    torch.testing.assert_close(dist.reshape(-1, k), ref_dist)
    with pytest.raises(ValueError, match="k must"):
        nearest_neighbours(queries, support, k=501)
    with pytest.raises(ValueError, match="queries must"):
        nearest_neighbours(torch.randn(3, 2), support)


@pytest.mark.parametrize("k", [1, 4])
def test_kdtree_and_torch_backends_agree_with_float64_brute_force(k: int) -> None:
    g = torch.Generator().manual_seed(10 + k)
    support = 3 * torch.randn(2000, 4, generator=g)
    latents = 3 * torch.randn(50, 12, 4, generator=g)
    ref_dist, ref_idx = (torch.cdist(latents.reshape(-1, 4).double(), support.double()) ** 2).topk(
        k, largest=False
    )
    for backend in ("torch", "kdtree"):
        index = SupportIndex(support, backend=backend)
        idx, dist = index.query(latents, k)
        assert idx.shape == (50, 12, k) and dist.shape == (50, 12, k)
        assert torch.equal(idx.reshape(-1, k), ref_idx), backend
        torch.testing.assert_close(dist.reshape(-1, k).double(), ref_dist, rtol=1e-4, atol=1e-4)
    auto = SupportIndex(support)  # CPU, d_z = 4: brute force for small queries, the tree for large ones
    assert auto.backend == "kdtree"
    assert torch.equal(auto.query(latents[:1], k)[0], ref_idx[:12].reshape(1, 12, k)) and auto._tree is None
    assert torch.equal(auto.query(latents[1:2], k)[0], ref_idx[12:24].reshape(1, 12, k))  # 2nd query: tree
    assert auto._tree is not None
    large = SupportIndex(support)  # a large first query (600 points) builds the tree at once
    assert torch.equal(large.query(latents, k)[0].reshape(-1, k), ref_idx) and large._tree is not None
    brute = SupportIndex(support, small_query_points=600)  # ... unless the threshold allows it
    assert torch.equal(brute.query(latents, k)[0].reshape(-1, k), ref_idx) and brute._tree is None
    assert SupportIndex(torch.randn(100, 12)).backend == "torch"
    with pytest.raises(ValueError, match="NaN or inf"):
        SupportIndex(torch.full((3, 4), float("nan")))
    one_inf = torch.zeros(3, 4)
    one_inf[1, 2] = float("-inf")
    with pytest.raises(ValueError, match="NaN or inf"):
        SupportIndex(one_inf)
    SupportIndex(torch.full((3, 4), 3e38))  # finite, however large: accepted
    SupportIndex(torch.full((50_000, 4), 60_000.0, dtype=torch.float16))  # its float16 sum would overflow
    with pytest.raises(ValueError, match="near float overflow"):  # float64 entries whose sum overflows
        SupportIndex(torch.full((3, 4), 1e308, dtype=torch.float64))
    with pytest.raises(ValueError, match="backend"):
        SupportIndex(support, backend="faiss")


def test_support_embeddings_are_cached_per_delta_with_lru_eviction() -> None:
    rep = LinearMoMo()
    obs, _ = make_support(200)
    cache = SupportEmbeddings(rep.encode, obs, cache_size=2, batch_size=64)
    index = cache.get(0.3)
    assert rep.encode_calls == 4  # 200 rows in chunks of 64
    torch.testing.assert_close(index.embeddings, rep.encode(obs, torch.full((200,), 0.3)).detach())
    torch.testing.assert_close(index.sqnorm, index.embeddings.square().sum(-1))
    calls = rep.encode_calls
    cache.get(torch.tensor(0.3).item())  # float32 0.3 and Python 0.3 share one entry
    assert rep.encode_calls == calls
    cache.get(0.5)
    cache.get(0.7)  # evicts 0.3
    assert not cache.cached(0.3) and cache.cached(0.5) and cache.cached(0.7)
    with pytest.raises(ValueError, match="in \\[0, 1\\]"):
        cache.get(float("nan"))


# --- MoMoPlanner -------------------------------------------------------------------------------------


def queries(q: int, seed: int = 7) -> tuple[Tensor, Tensor]:
    obs, _ = make_support(2 * q + 20, seed=seed)
    return obs[:q], obs[q : 2 * q]


def test_momo_plans_by_the_solve_under_the_queried_delta_and_decodes_under_it() -> None:
    rep = LinearMoMo()
    support_obs, support_delta = make_support()
    planner = MoMoPlanner(rep, support_obs, support_delta, n_waypoints=5)
    s0, sg = queries(6)
    pref = torch.tensor([0.0, 0.25, 0.25, 0.5, 1.0, 0.9])
    waypoints, latents = planner.plan(s0, sg, pref)
    assert waypoints.shape == (6, 5, 4) and latents.shape == (6, 5, 4)
    differs_from_own_delta = 0
    with torch.no_grad():
        for i in range(6):
            d = pref[i : i + 1]
            A = rep.transition(pref[i]).double()
            z0, zg = rep.encode(s0[i : i + 1], d)[0].double(), rep.encode(sg[i : i + 1], d)[0].double()
            z = gauss_markov_waypoints(A, z0, zg, 5, rep.norm_target)
            torch.testing.assert_close(latents[i].double(), z, rtol=1e-4, atol=1e-4)
            support_latent = rep.encode(support_obs, d.expand(len(support_obs)))
            assert torch.equal(waypoints[i], brute_decode(latents[i], support_latent, support_obs))
            own = brute_decode(latents[i], rep.encode(support_obs, support_delta), support_obs)
            differs_from_own_delta += int(not torch.equal(own, waypoints[i]))
    assert differs_from_own_delta > 0  # the check above can tell the two decodings apart
    assert all(planner.planner.is_cached(float(v)) for v in pref.unique())


def test_waypoint_count_can_be_overridden_per_call() -> None:
    rep = LinearMoMo()
    support_obs, support_delta = make_support()
    five = MoMoPlanner(rep, support_obs, support_delta, n_waypoints=5)
    two = MoMoPlanner(rep, support_obs, support_delta, n_waypoints=2)
    s0, sg = queries(4)
    pref = torch.tensor([0.0, 0.3, 0.3, 1.0])
    got, got_z = five.plan(s0, sg, pref, n_waypoints=2)
    want, want_z = two.plan(s0, sg, pref)
    assert got.shape == (4, 2, 4)
    assert torch.equal(got, want) and torch.equal(got_z, want_z)
    assert five.plan(s0, sg, pref)[0].shape == (4, 5, 4)  # the per-call n did not replace the cached one
    with pytest.raises(ValueError, match="n_waypoints"):
        five.plan(s0, sg, pref, n_waypoints=0)


def test_state_augmented_baselines_decode_among_states_with_their_own_delta() -> None:
    support_obs, support_delta = make_support()
    s0, sg = queries(4)
    pref = torch.tensor([0.1, 0.4, 0.4, 0.8])
    for kind in ("ivi_sa", "pca_sa"):
        rep = LinearSA(kind)
        planner = MoMoPlanner(rep, support_obs, support_delta, n_waypoints=6)
        waypoints, latents = planner.plan(s0, sg, pref)
        with torch.no_grad():
            own_latent = rep.encode(support_obs, support_delta)
            for i in range(4):
                z0, zg = (
                    rep.encode(s0[i : i + 1], pref[i : i + 1])[0],
                    rep.encode(sg[i : i + 1], pref[i : i + 1])[0],
                )
                if kind == "pca_sa":
                    frac = torch.arange(1, 7, dtype=z0.dtype)[:, None] / 7
                    expected = z0 + frac * (zg - z0)
                else:
                    expected = gauss_markov_waypoints(
                        rep.A.double(), z0.double(), zg.double(), 6, 10.0
                    ).float()
                torch.testing.assert_close(latents[i], expected, rtol=1e-4, atol=1e-4)
                assert torch.equal(waypoints[i], brute_decode(latents[i], own_latent, support_obs))
        assert planner.planner.is_cached(None)


def test_ivi_ignores_delta_and_knn_averages_neighbours() -> None:
    rep = LinearIvI()
    support_obs, support_delta = make_support()
    s0, sg = queries(3)
    planner = MoMoPlanner(rep, support_obs, support_delta, n_waypoints=4)
    w0, _ = planner.plan(s0, sg, 0.0)
    w1, _ = planner.plan(s0, sg, 1.0)
    assert torch.equal(w0, w1)
    knn = MoMoPlanner(rep, support_obs, support_delta, n_waypoints=4, knn=3)
    wk, zk = knn.plan(s0, sg, 0.5)
    with torch.no_grad():
        d2 = torch.cdist(zk.reshape(-1, 4), rep.encode(support_obs, None))
        expected = support_obs[d2.topk(3, largest=False).indices].mean(1).reshape(3, 4, 4)
    torch.testing.assert_close(wk, expected)


def test_tensordict_interface_batched_and_unbatched_and_composable() -> None:
    support_obs, support_delta = make_support()
    planner = MoMoPlanner(LinearMoMo(), support_obs, support_delta, n_waypoints=12)
    assert isinstance(planner, TensorDictModule)
    assert planner.in_keys == ["observation", "goal", "preference"]
    assert planner.out_keys == ["waypoints", "waypoints_latent"]
    s0, sg = queries(5)
    td = TensorDict({"observation": s0, "goal": sg, "preference": torch.full((5, 1), 0.4)}, batch_size=[5])
    out = planner(td)
    assert out["waypoints"].shape == (5, 12, 4) and out["waypoints_latent"].shape == (5, 12, 4)
    single = planner(TensorDict({"observation": s0[2], "goal": sg[2], "preference": torch.tensor([0.4])}, []))
    assert torch.equal(single["waypoints"], out["waypoints"][2])
    first = TensorDictModule(lambda w: w[..., 0, :2], in_keys=["waypoints"], out_keys=["first_target"])
    seq = TensorDictSequential(planner, first)
    assert torch.equal(seq(td.clone())["first_target"], out["waypoints"][:, 0, :2])


@pytest.mark.parametrize("bad", [float("nan"), 1.5, -0.1])
def test_bad_preference_raises(bad: float) -> None:
    support_obs, support_delta = make_support()
    planner = MoMoPlanner(LinearMoMo(), support_obs, support_delta)
    s0, sg = queries(2)
    with pytest.raises(ValueError, match="delta must lie in \\[0, 1\\]"):
        planner.plan(s0, sg, torch.tensor([0.2, bad]))


def test_bad_shapes_and_support_raise() -> None:
    support_obs, support_delta = make_support()
    rep = LinearMoMo()
    with pytest.raises(ValueError, match="support_obs"):
        MoMoPlanner(rep, support_obs[:, :3], support_delta)
    with pytest.raises(ValueError, match="support_delta"):
        MoMoPlanner(rep, support_obs, support_delta[:-1])
    with pytest.raises(ValueError, match="support delta"):
        MoMoPlanner(rep, support_obs, support_delta + 2)
    planner = MoMoPlanner(rep, support_obs, support_delta)
    s0, sg = queries(3)
    with pytest.raises(ValueError, match="observation and goal"):
        planner.plan(s0, sg[:, :2], 0.5)
    with pytest.raises(ValueError, match="preference must have shape"):
        planner.plan(s0, sg, torch.full((2,), 0.5))
    with pytest.raises(TypeError, match="Representation attributes"):
        MoMoPlanner(nn.Linear(4, 4), support_obs, support_delta)


def test_starts_and_goals_off_the_map_or_in_obstacles_are_rejected() -> None:
    from momo_rl.envs.maps import GridMap

    occupancy = np.ones((6, 6), dtype=bool)
    occupancy[1:5, 1:5] = False
    occupancy[2, 2] = True  # cell centre (-0.5, 0.5) with cell size 1
    grid = GridMap(name="box", occupancy=occupancy, cell_size=1.0, theta=0.5)
    support_obs, support_delta = make_support()
    planner = MoMoPlanner(LinearMoMo(), support_obs, support_delta, grid_map=grid)
    ok = torch.tensor([[1.5, -1.5, 0.0, 0.0]])
    planner.plan(ok, torch.tensor([[0.5, 0.5, 0.0, 0.0]]), 0.5)  # both free: no error
    with pytest.raises(ValueError, match="start 0 .* inside an obstacle"):
        planner.plan(torch.tensor([[-0.5, 0.5, 0.0, 0.0]]), ok, 0.5)
    with pytest.raises(ValueError, match="goal 0 .* off the map"):
        planner.plan(ok, torch.tensor([[9.0, 0.0, 0.0, 0.0]]), 0.5)


@pytest.mark.parametrize("kind", ["momo", "ivi", "ivi_sa", "pca_sa", "vip_sa"])
def test_planner_with_the_project_representations(kind: str) -> None:
    """The real models (momo_rl.models) through the planner equal a direct per-query computation."""
    from momo_rl.models.config import ModelConfig
    from momo_rl.models.representation import make_representation

    torch.manual_seed(0)
    rep = make_representation(ModelConfig(kind=kind, width=16, n_blocks=1, film_width=16, film_layers=1))
    support_obs, support_delta = make_support(400)
    if kind == "pca_sa":
        rep.fit(support_obs, support_delta)
    s0, sg = queries(3)
    pref = torch.tensor([0.0, 0.6, 1.0])
    waypoints, latents = MoMoPlanner(rep, support_obs, support_delta, n_waypoints=5).plan(s0, sg, pref)
    with torch.no_grad():
        for i in range(3):
            d = pref[i].expand(1) if rep.conditioned else None
            z0, zg = rep.encode(s0[i : i + 1], d)[0], rep.encode(sg[i : i + 1], d)[0]
            if rep.plans_by == "interpolation":
                z = z0 + torch.arange(1, 6)[:, None] / 6 * (zg - z0)
            else:
                A = rep.transition(pref[i].expand(1) if rep.conditioned else None).reshape(4, 4)
                z = gauss_markov_waypoints(A.double(), z0.double(), zg.double(), 5, rep.norm_target).float()
            torch.testing.assert_close(latents[i], z, rtol=1e-4, atol=1e-4)
            if kind == "momo":
                support_latent = rep.encode(support_obs, pref[i].expand(len(support_obs)))
            elif kind == "ivi":
                support_latent = rep.encode(support_obs, None)
            else:
                support_latent = rep.encode(support_obs, support_delta)
            assert torch.equal(waypoints[i], brute_decode(latents[i], support_latent, support_obs))


def test_momo_condition_networks_run_once_per_queried_delta() -> None:
    """The support and every query's endpoints at one Δ share one frozen ψ_Δ: the FiLM generator runs
    once per new Δ (not once for the support and again for the endpoints) and not at all when warm."""
    from momo_rl.models.config import ModelConfig
    from momo_rl.models.representation import make_representation

    torch.manual_seed(0)
    rep = make_representation(ModelConfig(kind="momo", width=16, n_blocks=1, film_width=16, film_layers=1))
    calls: list[int] = []
    rep.film.register_forward_hook(lambda *_: calls.append(1))
    support_obs, support_delta = make_support(300)
    planner = MoMoPlanner(rep, support_obs, support_delta, n_waypoints=4, cache_size=2)
    s0, sg = queries(2)
    planner.plan(s0, sg, 0.4)
    assert len(calls) == 1
    planner.plan(sg, s0, 0.4)
    assert len(calls) == 1  # warm: nothing recomputed
    planner.plan(s0, sg, torch.tensor([0.1, 0.4]))
    assert len(calls) == 2  # only the new Δ
    planner.plan(s0, sg, 0.7)  # evicts 0.1, the least recently used
    planner.plan(s0, sg, 0.4)
    assert len(calls) == 3 and len(planner.planner._encoders) == 2
    planner.plan(s0, sg, 0.1)
    assert len(calls) == 4
    # new weights: the cached Δ keep the old ones until clear_cache
    old_plan = planner.plan(s0, sg, 0.1)[1]
    with torch.no_grad():
        for p in rep.encoder.parameters():
            p.mul_(1.5)
    assert torch.equal(planner.plan(s0, sg, 0.1)[1], old_plan) and len(calls) == 4
    planner.planner.clear_cache()
    assert not planner.planner.is_cached(0.1)
    fresh_plan = planner.plan(s0, sg, 0.1)[1]
    assert len(calls) == 5 and not torch.allclose(fresh_plan, old_plan)


def test_lru_cache_keeps_the_most_recent_and_rejects_a_bad_size() -> None:
    from momo_rl.planning.cache import LRUCache

    cache: LRUCache[int, str] = LRUCache(2)
    made: list[int] = []

    def make(k: int) -> str:
        made.append(k)
        return str(k)

    assert [cache.get_or_make(k, lambda k=k: make(k)) for k in (1, 2, 1, 3)] == ["1", "2", "1", "3"]
    assert made == [1, 2, 3] and 1 in cache and 2 not in cache and len(cache) == 2  # 2 was least recent
    assert cache.get(2) is None and cache.get(3) == "3"
    cache.clear()
    assert len(cache) == 0
    for bad in (0, -1, 1.5, True):
        with pytest.raises(ValueError, match="cache_size must be an int >= 1"):
            LRUCache(bad)  # type: ignore[arg-type]


def test_one_planner_serves_many_threads_at_once() -> None:
    """Concurrent plans on one planner with a tiny cache: every Δ evicts another, from several threads
    switching as often as the interpreter allows. A bare OrderedDict raised KeyError here (one thread
    evicting the key another had just found); every plan must equal the same plan made alone."""
    import sys
    import threading

    torch.manual_seed(0)
    rep = LinearMoMo()
    support_obs, support_delta = make_support(200)
    planner = MoMoPlanner(rep, support_obs, support_delta, n_waypoints=3, cache_size=1)
    s0, sg = queries(2)
    deltas = [0.1, 0.3, 0.5, 0.7, 0.9]
    expected = {d: planner.plan(s0, sg, d)[0] for d in deltas}
    errors: list[BaseException] = []
    wrong: list[float] = []

    def work(seed: int) -> None:
        rng = np.random.default_rng(seed)
        try:
            for _ in range(150):
                d = deltas[int(rng.integers(len(deltas)))]
                if not torch.equal(planner.plan(s0, sg, d)[0], expected[d]):
                    wrong.append(d)
        except BaseException as e:  # noqa: BLE001 - any failure in a worker fails the test
            errors.append(e)

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        threads = [threading.Thread(target=work, args=(i,)) for i in range(6)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(interval)
    assert not errors, errors[:3]
    assert not wrong
    assert len(planner.planner._encoders) <= 1 and len(planner.planner._operators) <= 1
