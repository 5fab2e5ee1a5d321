"""Representations: the interface contract, Δ validation, and learning a Δ-dependent world."""

import dataclasses
import math
import threading

import pytest
import torch

from momo_rl.models import KINDS, ModelConfig, make_representation
from momo_rl.models.config import LossConfig
from momo_rl.models.losses import NormConstraint, contrastive_loss

SMALL = dict(width=16, n_blocks=2, film_width=16, film_layers=2, lowrank_width=16)


def _perturb_film(model, std=0.2):
    """Break the identity FiLM initialisation so Δ really modulates the encoder."""
    torch.nn.init.normal_(model.film.net[-1].weight, std=std)


@pytest.mark.parametrize("kind", KINDS)
def test_interface_shapes_and_attributes(kind):
    torch.manual_seed(0)
    m = make_representation(ModelConfig(kind=kind, obs_dim=3, latent_dim=5, rank=2, **SMALL))
    if kind == "pca_sa":
        m.fit(torch.randn(50, 3), torch.rand(50, 1))
    assert (m.kind, m.obs_dim, m.latent_dim, m.norm_target) == (kind, 3, 5, 10.0)
    assert m.conditioned == (kind != "ivi")
    assert m.plans_by == ("interpolation" if kind in ("pca_sa", "vip_sa") else "gauss_markov")
    obs = torch.randn(7, 2, 3)
    for delta in (0.3, torch.rand(7, 2), torch.rand(7, 2, 1)):
        assert m.encode(obs, delta).shape == (7, 2, 5)
    assert m.transition(torch.rand(6)).shape == (6, 5, 5)
    assert m.transition(torch.rand(6, 1)).shape == (6, 5, 5)
    assert m.transition(0.5).shape[-2:] == (5, 5)


@pytest.mark.parametrize("kind", KINDS)
def test_bad_delta_and_obs_are_named(kind):
    m = make_representation(ModelConfig(kind=kind, **SMALL))
    if kind == "pca_sa":
        m.fit(torch.randn(20, 4), torch.rand(20, 1))
    obs = torch.randn(4, 4)
    with pytest.raises(ValueError, match="observations"):
        m.encode(torch.randn(4, 3), 0.5)
    if m.conditioned:
        for bad in (float("nan"), 1.5, -0.1):
            with pytest.raises(ValueError, match=r"\[0, 1\]"):
                m.encode(obs, torch.full((4,), bad))
            with pytest.raises(ValueError, match=r"\[0, 1\]"):
                m.transition(torch.tensor([bad]))
        with pytest.raises(ValueError, match="need a Δ"):
            m.encode(obs, None)


def test_config_rejects_unknown_kind_and_bad_rank():
    with pytest.raises(ValueError, match="kind"):
        ModelConfig(kind="nope").validate()
    with pytest.raises(ValueError, match="rank"):
        ModelConfig(rank=5, latent_dim=4).validate()


def test_momo_film_starts_at_identity_and_then_modulates():
    torch.manual_seed(0)
    m = make_representation(ModelConfig(kind="momo", **SMALL))
    obs = torch.randn(10, 4)
    assert torch.allclose(m.encode(obs, 0.0), m.encode(obs, 1.0))  # zero-initialised FiLM output layer
    assert not torch.allclose(m.transition(0.0), m.transition(1.0))  # U, V are not zero-initialised
    _perturb_film(m)
    assert not torch.allclose(m.encode(obs, 0.0), m.encode(obs, 1.0), atol=1e-4)
    # A_Δ = A0 + U Vᵀ has rank-r perturbation
    pert = m.transition(0.3) - m.lowrank.A0
    assert torch.linalg.matrix_rank(pert.detach()) <= m.cfg.rank


def test_film_inner_has_more_sites():
    m = make_representation(ModelConfig(kind="momo", film_inner=True, **SMALL))
    assert m.encoder.num_sites == 1 + 2 * SMALL["n_blocks"]
    _perturb_film(m)
    logits, psi_a, psi_f = m.contrastive_logits(torch.randn(6, 4), torch.randn(6, 4), torch.rand(6, 1))
    assert logits.shape == (1, 6, 6)


@pytest.mark.parametrize("kind", ["momo", "ivi", "ivi_sa"])
def test_pairwise_logits_match_direct_encoding(kind):
    """M[i, j] = −½‖A_{Δi} ψ_{Δi}(s_i) − ψ_{Δi}(s⁺_j)‖² from plain encode/transition calls."""
    torch.manual_seed(1)
    m = make_representation(ModelConfig(kind=kind, **SMALL)).double()
    if kind == "momo":
        _perturb_film(m)
    B = 6
    a, f, d = torch.randn(B, 4).double(), torch.randn(B, 4).double(), torch.rand(B, 1).double()
    logits, psi_a, psi_f = m.contrastive_logits(a, f, d)
    for i in range(B):
        phi = m.transition(d[i]).reshape(4, 4) @ m.encode(a[i], d[i])
        # IvI-SA embeds each future with its own (= the anchor's trajectory's) Δ; MoMo and IvI with Δ_i
        dj = d if kind == "ivi_sa" else d[i].expand(B, 1)
        expect = -0.5 * ((phi - m.encode(f, dj)) ** 2).sum(-1)
        torch.testing.assert_close(logits[0, i], expect)
    torch.testing.assert_close(psi_f, m.encode(f, d))
    torch.testing.assert_close(psi_a, m.encode(a, d))


def test_negative_groups_are_diagonal_blocks_of_the_full_matrix():
    torch.manual_seed(2)
    m = make_representation(ModelConfig(kind="momo", **SMALL)).double()
    _perturb_film(m)
    a, f, d = torch.randn(8, 4).double(), torch.randn(8, 4).double(), torch.rand(8, 1).double()
    full, _, psi_full = m.contrastive_logits(a, f, d)
    grouped, _, psi_grouped = m.contrastive_logits(a, f, d, group=4)
    assert grouped.shape == (2, 4, 4)
    torch.testing.assert_close(grouped[0], full[0, :4, :4])
    torch.testing.assert_close(grouped[1], full[0, 4:, 4:])
    torch.testing.assert_close(psi_grouped, psi_full)
    with pytest.raises(ValueError, match="multiple"):
        m.contrastive_logits(a, f, d, group=3)


def test_pca_sa_fits_principal_directions():
    g = torch.Generator().manual_seed(0)
    # variance 9 along x, 1 along y, tiny elsewhere; Δ uniform (variance 1/12)
    obs = torch.randn(4000, 4, generator=g) * torch.tensor([3.0, 1.0, 0.01, 0.01])
    delta = torch.rand(4000, 1, generator=g)
    m = make_representation(ModelConfig(kind="pca_sa", latent_dim=2)).fit(obs, delta)
    comp = m.components.abs()
    assert comp[0, 0] > 0.99 and comp[1, 1] > 0.99
    z = m.encode(obs, delta)
    assert z.mean(0).abs().max() < 1e-4
    assert abs(z[:, 0].var().item() - 9.0) < 0.6
    with pytest.raises(RuntimeError, match="fit"):
        make_representation(ModelConfig(kind="pca_sa")).encode(obs, delta)


# ---- a Δ-dependent world: on a line, Δ = 0 drifts left and Δ = 1 drifts right

def _line_pairs(batch, g):
    x = torch.rand(batch, 1, generator=g) * 2 - 1
    delta = (torch.rand(batch, 1, generator=g) < 0.5).float()
    k = torch.floor(torch.log(torch.rand(batch, 1, generator=g)) / math.log(0.8))  # geometric offsets
    return x, x + (2 * delta - 1) * 0.05 * (k + 1), delta


def _train_line(kind, steps=250, batch=64):
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    m = make_representation(ModelConfig(kind=kind, obs_dim=1, width=32, n_blocks=2, film_width=32,
                                         film_layers=2, lowrank_width=16))
    dual = NormConstraint(10.0, LossConfig().dual_init)
    opt = torch.optim.Adam([*m.parameters(), *dual.parameters()], lr=3e-3)
    for _ in range(steps):
        a, f, d = _line_pairs(batch, g)
        loss, _, l2 = contrastive_loss(m, a, f, d)
        opt.zero_grad()
        (loss + dual(l2)).backward()
        opt.step()
    return m


def _score(m, anchor, future, delta):
    phi = (m.transition(delta) @ m.encode(anchor, delta).unsqueeze(-1)).squeeze(-1)
    return -0.5 * (phi - m.encode(future, delta)).pow(2).sum(-1)


@torch.no_grad()
def _ranks_true_future(m):
    x = torch.linspace(-0.7, 0.7, 29)[:, None]
    right, left, one, zero = x + 0.15, x - 0.15, torch.ones_like(x), torch.zeros_like(x)
    ok_right = _score(m, x, right, one) > _score(m, x, left, one)  # Δ = 1: the true future is to the right
    ok_left = _score(m, x, left, zero) > _score(m, x, right, zero)  # Δ = 0: ... and to the left
    return ok_right, ok_left


def test_momo_ranking_flips_with_delta_and_ivi_cannot():
    torch.set_num_threads(1)
    ok_right, ok_left = _ranks_true_future(_train_line("momo"))
    assert (ok_right & ok_left).float().mean() >= 0.9, (ok_right, ok_left)
    ok_right, ok_left = _ranks_true_future(_train_line("ivi", steps=100))
    # IvI's score ignores Δ, so for no anchor can it rank both futures correctly
    assert not (ok_right & ok_left).any()


@pytest.mark.parametrize("film_inner", [False, True])
def test_residual_mlp_equals_the_plain_two_layer_blocks(film_inner):
    """The fused block (W2 W1 product, residual in the addmm, bias in the FiLM shift) is the paper's block."""
    from torch.nn.functional import silu

    torch.manual_seed(0)
    enc = make_representation(ModelConfig(kind="momo", film_inner=film_inner, **SMALL)).double().encoder
    x = torch.randn(5, 4, dtype=torch.float64)
    n = enc.num_sites
    scales = [1 + 0.3 * torch.randn(5, 16, dtype=torch.float64) for _ in range(n)]
    shifts = [0.3 * torch.randn(5, 16, dtype=torch.float64) for _ in range(n)]
    h = silu(scales[0] * enc.input(x) + shifts[0])
    site = 1
    for inner, outer in zip(enc.inner, enc.outer):
        if film_inner:
            a = silu(scales[site] * h + shifts[site])
            site += 1
        else:
            a = silu(h)
        h = silu(scales[site] * (outer(inner(a)) + h) + shifts[site])
        site += 1
    torch.testing.assert_close(enc(x, scales, shifts), enc.output(h))
    plain = x.new_tensor(0.0)
    h = silu(enc.input(x))
    for inner, outer in zip(enc.inner, enc.outer):
        h = silu(outer(inner(silu(h))) + h)
    plain = enc.output(h)
    torch.testing.assert_close(enc(x), plain)


@pytest.mark.parametrize("film_inner", [False, True])
def test_momo_shared_delta_equals_the_expanded_per_row_path(film_inner):
    """One Δ for all rows (0-d, [1], [1, 1]) embeds Δ once and broadcasts λ, β: the same ψ as Δ per row."""
    torch.manual_seed(0)
    m = make_representation(ModelConfig(kind="momo", film_inner=film_inner, **SMALL))
    _perturb_film(m)
    obs = torch.randn(33, 4)
    calls = []
    m.embedding.register_forward_hook(lambda mod, args, out: calls.append(tuple(args[0].shape)))
    for delta in (torch.tensor(0.37), torch.tensor([0.37]), torch.tensor([[0.37]]), 0.37):
        calls.clear()
        shared = m.encode(obs, delta)
        assert calls and math.prod(calls[0][:-1]) == 1  # the embedding ran on one Δ, not on 33 copies
        expanded = m.encode(obs, torch.full((33, 1), 0.37))
        torch.testing.assert_close(shared, expanded, rtol=1e-5, atol=1e-6)
    per_row = torch.rand(33, 1)
    rows = torch.stack([m.encode(obs[i], per_row[i]) for i in range(33)])
    torch.testing.assert_close(m.encode(obs, per_row), rows, rtol=1e-5, atol=1e-6)
    # broadcasting keeps delta_column's rules: [B, 1, 1] Δ against [B, K, d] obs; a mismatch is named
    grid = torch.randn(5, 3, 4)
    d5 = torch.rand(5, 1, 1)
    torch.testing.assert_close(m.encode(grid, d5), m.encode(grid, d5.expand(5, 3, 1)), rtol=1e-5, atol=1e-6)
    assert m.encode(obs[0], torch.tensor(0.5)).shape == (m.latent_dim,)
    with pytest.raises(ValueError, match="does not broadcast"):
        m.encode(obs, torch.rand(7, 1))


@pytest.mark.parametrize("kind, film_inner",
                         [("momo", False), ("momo", True), ("ivi", False), ("vip_sa", False)])
def test_in_place_inference_trunk_is_bitwise_the_autograd_one(kind, film_inner):
    """Without autograd the trunk overwrites its own temporaries: same ψ and logits, inputs untouched."""
    torch.manual_seed(1)
    m = make_representation(ModelConfig(kind=kind, film_inner=film_inner, **SMALL))
    if kind == "momo":
        _perturb_film(m)
    obs, future, delta = torch.randn(24, 4), torch.randn(24, 4), torch.rand(24, 1)
    kept = obs.clone()
    for d in (delta, torch.tensor(0.3)):
        with_grad = m.encode(obs, d)
        assert with_grad.requires_grad
        with torch.no_grad():
            assert torch.equal(m.encode(obs, d), with_grad.detach())
        with torch.inference_mode():
            assert torch.equal(m.encode(obs.view(4, 6, 4), d if d.dim() == 0 else d.view(4, 6, 1)),
                               with_grad.detach().view(4, 6, -1))
    assert torch.equal(obs, kept)
    if kind != "vip_sa":
        logits = m.contrastive_logits(obs, future, delta, group=8)[0]
        with torch.no_grad():
            assert torch.equal(m.contrastive_logits(obs, future, delta, group=8)[0], logits.detach())


@pytest.mark.parametrize("kind, film_inner", [("momo", False), ("momo", True), ("ivi", False)])
def test_chunked_cpu_inference_is_the_one_piece_encode(kind, film_inner, monkeypatch):
    """Many rows without autograd go through a frozen encoder, chunk by chunk through reused buffers: the
    same ψ up to rounding (FiLM folded into the input layer, a matmul's blocking depends on its rows)."""
    torch.manual_seed(2)
    m = make_representation(ModelConfig(kind=kind, film_inner=film_inner, **SMALL))
    if kind == "momo":
        _perturb_film(m)
    enc = m.encoder
    obs = torch.randn(50, 4)
    delta = torch.tensor(0.42) if kind == "momo" else None
    with torch.no_grad():
        monkeypatch.setattr(type(enc), "cpu_inference_rows", 0)  # off: one piece
        whole = m.encode(obs, delta)
        monkeypatch.setattr(type(enc), "cpu_inference_rows", 7)  # 8 chunks, the last one short
        calls = []
        original = type(enc).freeze
        monkeypatch.setattr(type(enc), "freeze", lambda self, *a: calls.append(1) or original(self, *a))
        chunked = m.encode(obs, delta)
        assert calls == [1] and chunked.is_contiguous()  # row-major for callers, whatever the path
        torch.testing.assert_close(chunked, whole, rtol=1e-6, atol=1e-6)
        if kind == "momo":  # a Δ per row has per-row (λ, β): the one-piece path
            calls.clear()
            m.encode(obs, torch.rand(50, 1))
            assert calls == []
    assert m.encode(obs, delta).requires_grad and calls in ([], [1])  # with autograd: never frozen


def test_frozen_encoder_reuses_its_chunk_buffers_per_thread(monkeypatch):
    """The CPU chunks' work buffers outlive a call (a fresh pair per call cost ≈ 1 ms of a cold query):
    results never alias them, a 2-row call keeps them, inference mode does not lock them, and another
    thread gets its own pair."""
    from momo_rl.models import encoders

    torch.manual_seed(4)
    m = make_representation(ModelConfig(kind="momo", **SMALL))
    _perturb_film(m)
    monkeypatch.setattr(type(m.encoder), "cpu_inference_rows", 16)
    monkeypatch.setattr(encoders, "_CHUNK_SCRATCH", encoders._ChunkScratch())
    psi = m.encoder_at(torch.tensor(0.3))
    obs_a, obs_b = torch.randn(40, 4), torch.randn(40, 4)
    psi(obs_a[:3])
    assert encoders._CHUNK_SCRATCH.buffers[0].shape == (3, m.encoder.width)  # no more than a call needs
    with torch.inference_mode():  # buffers first made here still serve calls outside inference mode
        first = psi(obs_a)
    kept = first.clone()
    buffers = encoders._CHUNK_SCRATCH.buffers
    assert buffers is not None and buffers[0].shape == (16, m.encoder.width)
    second = psi(obs_b)
    psi(obs_b[:2])
    assert encoders._CHUNK_SCRATCH.buffers is buffers  # reused, also after a call smaller than a chunk
    assert torch.equal(first, kept)  # the first result is its own memory, not the buffers'
    with torch.no_grad():
        torch.testing.assert_close(second, m.encode(obs_b, torch.tensor(0.3)), rtol=1e-6, atol=1e-6)

    seen = {}

    def encode_in_thread() -> None:
        seen["out"] = psi(obs_a)
        seen["buffers"] = encoders._CHUNK_SCRATCH.buffers

    worker = threading.Thread(target=encode_in_thread)
    worker.start()
    worker.join()
    assert seen["buffers"] is not None and seen["buffers"][0] is not buffers[0]
    assert torch.equal(seen["out"], kept)


@pytest.mark.parametrize("film_inner", [False, True])
def test_encoder_at_one_delta_is_encode_at_that_delta(film_inner):
    """``encoder_at(Δ)`` is ψ_Δ with the Δ-only work done once: equal to ``encode`` up to rounding, for
    any number of rows (one piece or chunks), and unchanged if the parameters change afterwards."""
    torch.manual_seed(3)
    m = make_representation(ModelConfig(kind="momo", film_inner=film_inner, **SMALL))
    _perturb_film(m)
    obs = torch.randn(40, 4)
    psi = m.encoder_at(torch.tensor(0.7))
    for rows in (2, 40):
        with torch.no_grad():
            torch.testing.assert_close(psi(obs[:rows]), m.encode(obs[:rows], 0.7), rtol=1e-6, atol=1e-6)
    chunked = dataclasses.replace(psi, rows=6)
    torch.testing.assert_close(chunked(obs), psi(obs), rtol=1e-6, atol=1e-6)
    assert not psi(obs).requires_grad
    before = psi(obs)
    with torch.no_grad():
        for p in m.parameters():
            p.add_(1.0)
    assert torch.equal(psi(obs), before)
    with pytest.raises(ValueError, match="one Δ"):
        m.encoder_at(torch.tensor([0.1, 0.2]))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        m.encoder_at(1.5)
    with pytest.raises(ValueError, match=r"inputs \[N, 4\]"):
        psi(torch.randn(3, 5))
    ivi = make_representation(ModelConfig(kind="ivi", **SMALL))
    psi_ivi = ivi.encoder_at()  # the default: encode with that Δ, without autograd
    assert not psi_ivi(obs).requires_grad
    torch.testing.assert_close(psi_ivi(obs), ivi.encode(obs).detach())
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        make_representation(ModelConfig(kind="ivi_sa", **SMALL)).encoder_at(float("nan"))


def test_fourier_frequencies_below_one_separate_the_ends_of_the_preference_axis():
    from momo_rl.models.conditioning import FourierFeatures
    ends = torch.tensor([[0.0], [1.0]])
    paper = FourierFeatures((1, 2))(ends)  # period 1: Δ = 0 and 1 differ in the raw Δ only
    assert torch.allclose(paper[0, 1:], paper[1, 1:], atol=1e-6)
    half = FourierFeatures((0.5, 1))(torch.linspace(0, 1, 21).unsqueeze(1))
    assert (half[1:, 2] < half[:-1, 2]).all()  # cos πΔ: strictly decreasing, so no Δ shares features
    assert (half[0, 1:] - half[-1, 1:]).abs().max() > 1.9
    for bad in ([0.0], [-1.0], [float("nan")], [float("inf")]):
        with pytest.raises(ValueError, match="fourier_frequencies"):
            ModelConfig(fourier_frequencies=bad).validate()
    m = make_representation(ModelConfig(kind="momo", fourier_frequencies=[0.5, 1], **SMALL))
    assert m.encode(torch.randn(3, 4), 0.2).shape == (3, 4)
