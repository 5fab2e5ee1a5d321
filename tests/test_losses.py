"""Losses: the batched conditioned InfoNCE against a slow reference, IvI-code variant, norm dual, VIP."""

import math

import pytest
import torch

from momo_rl.models import ModelConfig, make_representation
from momo_rl.models.losses import (
    NormConstraint,
    conditioned_info_nce_reference,
    contrastive_loss,
    info_nce,
    preference_nce,
    vip_loss,
)

SMALL = dict(width=16, n_blocks=2, film_width=16, film_layers=2, lowrank_width=16)


def _momo(seed=0, **kw):
    torch.manual_seed(seed)
    m = make_representation(ModelConfig(kind="momo", **{**SMALL, **kw})).double()
    torch.nn.init.normal_(m.film.net[-1].weight, std=0.2)  # make Δ matter
    return m


def _batch(B, seed=0):
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(B, 4, generator=g, dtype=torch.float64)
    return a, a + 0.3 * torch.randn(B, 4, generator=g, dtype=torch.float64), torch.rand(B, 1, generator=g,
                                                                                        dtype=torch.float64)


@pytest.mark.parametrize("convention", ["softmax", "exclude_positive"])
@pytest.mark.parametrize("film_inner", [False, True])
def test_conditioned_loss_matches_slow_reference_value_and_gradient(convention, film_inner):
    m = _momo(film_inner=film_inner)
    a, f, d = _batch(12)
    fast, _, _ = contrastive_loss(m, a, f, d, convention)
    g_fast = torch.autograd.grad(fast, list(m.parameters()))
    slow = conditioned_info_nce_reference(m, a, f, d, convention)
    g_slow = torch.autograd.grad(slow, list(m.parameters()))
    torch.testing.assert_close(fast, slow, rtol=1e-10, atol=1e-10)
    for x, y in zip(g_fast, g_slow):
        torch.testing.assert_close(x, y, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("film_inner", [False, True])
def test_preference_logits_and_loss_match_plain_encode_calls(film_inner):
    m = _momo(film_inner=film_inner)
    a, f, d = _batch(10, seed=1)
    C = 4
    P = m.preference_logits(a, f, d, C)
    slow = torch.stack([-0.5 * ((m.encode(a, d[c].expand(10, 1)) @ m.transition(d[c]).reshape(4, 4).T
                                 - m.encode(f, d[c].expand(10, 1))) ** 2).sum(-1) for c in range(C)], 1)
    torch.testing.assert_close(P, slow, rtol=1e-10, atol=1e-10)
    _, metrics, _ = contrastive_loss(m, a, f, d, preference_candidates=C)
    phi = torch.stack([m.transition(d[i]).reshape(4, 4) @ m.encode(a[i], d[i]) for i in range(10)])
    own = -0.5 * ((phi - m.encode(f, d)) ** 2).sum(-1)  # log S^{Δi}_ii
    terms = [torch.logsumexp(torch.cat([own[i:i + 1], slow[i, [c for c in range(C) if c != i]]]), 0) - own[i]
             for i in range(10)]
    torch.testing.assert_close(metrics["preference"], torch.stack(terms).mean(), rtol=1e-10, atol=1e-10)
    grads = torch.autograd.grad(metrics["preference"], list(m.film.parameters()))
    assert any(g.abs().sum() > 0 for g in grads)  # it trains the conditioning


def test_preference_loss_is_chance_when_every_pair_has_one_preference():
    m = _momo()
    a, f, _ = _batch(10, seed=2)
    d = torch.full((10, 1), 0.4, dtype=torch.float64)
    positive = m.contrastive_logits(a, f, d)[0].diagonal(dim1=-2, dim2=-1).reshape(-1)
    # rows 0..3 have 3 alternatives besides themselves, rows 4..9 have 4, all scoring like the positive
    expected = (4 * math.log(4) + 6 * math.log(5)) / 10
    assert preference_nce(m, a, f, d, positive, 4).item() == pytest.approx(expected, rel=1e-12)


def test_conditioned_loss_matches_reference_in_float32():
    m = _momo().float()
    a, f, d = (x.float() for x in _batch(32, seed=3))
    fast, _, _ = contrastive_loss(m, a, f, d)
    torch.testing.assert_close(fast, conditioned_info_nce_reference(m, a, f, d), rtol=1e-5, atol=1e-5)


def test_info_nce_conventions_on_a_known_matrix():
    logits = torch.tensor([[0.0, -1.0, -2.0], [-3.0, 0.0, -1.0], [-1.0, -2.0, 0.0]])
    loss, acc = info_nce(logits, "softmax")
    row = [-(logits[i, i] - torch.logsumexp(logits[i], 0)) for i in range(3)]
    col = [-(logits[i, i] - torch.logsumexp(logits[:, i], 0)) for i in range(3)]
    torch.testing.assert_close(loss, 0.5 * (sum(row) + sum(col)) / 3)
    assert acc == 1.0
    ex, _ = info_nce(logits, "exclude_positive")
    expect = sum(-(logits[i, i] - torch.logsumexp(logits[i][torch.arange(3) != i], 0))
                 - (logits[i, i] - torch.logsumexp(logits[:, i][torch.arange(3) != i], 0)) for i in range(3))
    torch.testing.assert_close(ex, 0.5 * expect / 3)
    assert ex < loss  # removing the positive from the denominators can only lower the loss
    with pytest.raises(ValueError, match="convention"):
        info_nce(logits, "bogus")


def test_ivi_code_variant_matches_the_reference_formula():
    torch.manual_seed(0)
    m = make_representation(ModelConfig(kind="ivi", **SMALL)).double()
    a, f, d = _batch(10)
    loss, _, _ = contrastive_loss(m, a, f, d, "ivi_code")
    phi, psi = m.encode(a) @ m.A.t(), m.encode(f)
    align = ((phi - psi) ** 2).sum(-1)
    pdist = ((phi[:, None] - psi[None]) ** 2).mean(-1)
    off = 1 - torch.eye(10, dtype=torch.float64)
    unif = 0.5 * (torch.logsumexp(-(pdist * off), 1) + torch.logsumexp(-(pdist.t() * off), 1))
    torch.testing.assert_close(loss, (align + unif).mean())


def test_approximations_are_close_but_off_by_default():
    m = _momo().float()
    a, f, d = (x.float() for x in _batch(16, seed=1))
    exact, _, _ = contrastive_loss(m, a, f, d)
    bf16, _, _ = contrastive_loss(m, a, f, d, bf16=True)
    assert abs(bf16.item() - exact.item()) < 0.05 * abs(exact.item()) + 0.05
    grouped, _, _ = contrastive_loss(m, a, f, d, group=4)
    assert grouped < exact  # fewer negatives, easier task


def test_norm_dual_gradient_and_direction():
    dual = NormConstraint(target=10.0, init=1e-3)
    l2 = torch.tensor(4.0, requires_grad=True)
    dual(l2).backward()
    assert math.isclose(dual.log_multiplier.grad.item(), 10.0 - 4.0, rel_tol=1e-6)  # d/dlogλ = c − l2
    assert math.isclose(l2.grad.item(), 1e-3, rel_tol=1e-5)  # primal gradient λ, λ held fixed

    def run(l2_value):
        d = NormConstraint(10.0, 1e-3)
        opt = torch.optim.Adam(d.parameters(), lr=1e-2)
        for _ in range(50):
            opt.zero_grad()
            d(torch.tensor(l2_value)).backward()
            opt.step()
        return d.multiplier.item()

    assert run(20.0) > 1e-3 > run(5.0)  # too large a norm raises λ, a slack constraint lowers it


def test_norm_constraint_pulls_l2_to_target():
    """Latents free to grow (a plain parameter table) settle near (1/d_z)·E‖ψ‖² = c."""
    torch.manual_seed(0)
    psi = torch.nn.Parameter(torch.randn(32, 4) * 0.1)
    dual = NormConstraint(target=2.0, init=1e-3)
    opt = torch.optim.Adam([psi, *dual.parameters()], lr=5e-2)
    for _ in range(300):
        logits = -0.5 * (psi[:, None] - psi[None]).pow(2).sum(-1)
        loss, _ = info_nce(logits)  # spreading the points apart pushes l2 up without bound
        l2 = psi.pow(2).mean()
        opt.zero_grad()
        (loss + dual(l2)).backward()
        opt.step()
    assert abs(psi.pow(2).mean().item() - 2.0) < 0.5
    assert dual.multiplier.item() > 1e-3


def test_vip_loss_uses_the_l2_norm():
    m = make_representation(ModelConfig(kind="vip_sa", **SMALL)).double()
    g = torch.Generator().manual_seed(0)
    o0, o, o1, goal = (torch.randn(8, 4, generator=g, dtype=torch.float64) for _ in range(4))
    d = torch.rand(8, 1, generator=g, dtype=torch.float64)
    loss, parts = vip_loss(m, o0, o, o1, goal, d, gamma=0.98, eps=1e-6)
    z = {k: m.encode(x, d) for k, x in dict(o0=o0, o=o, o1=o1, g=goal).items()}

    def v(p, q):
        return -torch.linalg.vector_norm(p - q, dim=-1)

    expect = 0.02 * (-v(z["o0"], z["g"])).mean() + torch.log(
        1e-6 + torch.exp(-(-1 + 0.98 * v(z["o1"], z["g"]) - v(z["o"], z["g"]))).mean())
    torch.testing.assert_close(loss, expect)
