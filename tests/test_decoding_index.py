"""decode="indexed": candidates from a grid of Δ, exact ψ_Δ on them, checked against exact brute force."""

from __future__ import annotations

import importlib.util
import sys
import threading
from pathlib import Path

import numpy as np
import pytest
import torch

from momo_rl.planning import DeltaGridIndex, GridIndexConfig, MoMoPlanner

REPO = Path(__file__).resolve().parent.parent
CHECKPOINT = REPO / "checkpoints" / "point" / "four_obstacles" / "momo.pt"
sys.path.insert(0, str(REPO / "benchmarks"))
from bench_planning import support_states  # noqa: E402


@pytest.fixture(scope="module")
def trained() -> torch.nn.Module:
    """The shipped four-obstacle MoMo: unlike a random init, its ψ_Δ moves a lot with Δ (near Δ ≈ 0.36)."""
    if not CHECKPOINT.exists():
        pytest.skip(f"no shipped checkpoint at {CHECKPOINT}")
    from momo_rl import load_representation

    torch.set_num_threads(1)
    return load_representation(CHECKPOINT).eval()


def random_momo(device: str = "cpu") -> torch.nn.Module:
    from momo_rl.models.config import ModelConfig
    from momo_rl.models.representation import make_representation

    torch.manual_seed(0)
    return make_representation(ModelConfig(kind="momo", latent_dim=4), device=device).eval()


def recall(exact: MoMoPlanner, indexed: MoMoPlanner, obs: torch.Tensor, deltas: list[float]) -> float:
    """Fraction of waypoints the indexed planner decodes to the same held-out state as the exact one."""
    g = torch.Generator().manual_seed(1)
    pairs = torch.randint(0, obs.shape[0], (2, 40), generator=g)
    same = total = 0
    for d in deltas:
        w_exact, z_exact = exact.plan(obs[pairs[0]], obs[pairs[1]], d)
        w_index, z_index = indexed.plan(obs[pairs[0]], obs[pairs[1]], d)
        assert torch.equal(z_exact, z_index)  # the same latent plan; only its decoding differs
        same += int((w_exact == w_index).all(-1).sum())
        total += w_exact.shape[0] * w_exact.shape[1]
    return same / total


def test_indexed_decoding_matches_exact_on_a_trained_model(trained: torch.nn.Module) -> None:
    obs, delta = support_states(8000, 0, "cpu")
    exact = MoMoPlanner(trained, obs, delta, 12)
    indexed = MoMoPlanner(trained, obs, delta, 12, decode="indexed")
    deltas = np.random.default_rng(0).uniform(0, 1, 12).round(4).tolist()
    assert recall(exact, indexed, obs, deltas) >= 0.99
    # the grid was refined where ψ_Δ moves fast, not everywhere
    grid = np.asarray(indexed.planner.grid_index.grid)
    assert 11 < len(grid) <= 21 and grid[0] == 0.0 and grid[-1] == 1.0
    steps = np.diff(grid)
    assert steps[(grid[:-1] >= 0.25) & (grid[:-1] < 0.45)].max() < steps.max()


def test_without_alignment_or_refinement_recall_drops(trained: torch.nn.Module) -> None:
    """The two refinements matter on this model: a plain 5-value grid with few candidates misses."""
    obs, delta = support_states(8000, 0, "cpu")
    exact = MoMoPlanner(trained, obs, delta, 12)
    coarse = GridIndexConfig(grid_size=5, max_grid_size=5, candidates=4, align_rows=1)  # 1 row: no fit
    indexed = MoMoPlanner(trained, obs, delta, 12, decode="indexed", index_config=coarse)
    assert recall(exact, indexed, obs, [0.33, 0.37, 0.41]) < 0.9


@pytest.mark.parametrize("backend", ["kdtree", "torch", "faiss"])
def test_every_grid_backend_decodes_like_exact(backend: str) -> None:
    if backend == "faiss" and importlib.util.find_spec("faiss") is None:
        pytest.skip("faiss-cpu not installed (optional extra: pip install -e '.[faiss]')")
    rep = random_momo()
    obs, delta = support_states(6000, 1, "cpu")
    exact = MoMoPlanner(rep, obs, delta, 6, knn=3)
    config = GridIndexConfig(backend=backend)
    indexed = MoMoPlanner(rep, obs, delta, 6, knn=3, decode="indexed", index_config=config)
    assert recall(exact, indexed, obs, [0.05, 0.52, 0.97]) >= 0.99
    assert indexed.planner.grid_index._point(0.0).backend == backend


def test_index_is_built_once_and_cleared_with_the_cache() -> None:
    rep = random_momo()
    obs, delta = support_states(3000, 2, "cpu")
    planner = MoMoPlanner(rep, obs, delta, 4, decode="indexed")
    index = planner.planner.build_index()
    assert index.memory_bytes() > 0 and len(index._points) == len(index.grid)
    planner.plan(obs[:2], obs[-2:], 0.31)
    assert planner.planner.grid_index is index and not planner.planner.is_cached(0.31)  # no full embedding
    planner.planner.clear_cache()
    assert planner.planner.grid_index is not index and len(planner.planner.grid_index._points) == 0


def test_one_indexed_planner_serves_many_threads_at_once(trained: torch.nn.Module) -> None:
    """Threads that race to choose the grid and build its values get the plans of a planner used alone."""
    obs, delta = support_states(3000, 3, "cpu")
    alone = MoMoPlanner(trained, obs, delta, 5, decode="indexed")
    shared = MoMoPlanner(trained, obs, delta, 5, decode="indexed")
    deltas = [0.12, 0.34, 0.36, 0.58, 0.91]
    expected = {d: alone.plan(obs[:3], obs[-3:], d)[0] for d in deltas}
    errors: list[BaseException] = []
    wrong: list[float] = []

    def work(seed: int) -> None:
        rng = np.random.default_rng(seed)
        try:
            for _ in range(25):
                d = deltas[int(rng.integers(len(deltas)))]
                if not torch.equal(shared.plan(obs[:3], obs[-3:], d)[0], expected[d]):
                    wrong.append(d)
        except BaseException as e:  # noqa: BLE001 - any failure in a worker fails the test
            errors.append(e)

    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-5)
    try:
        threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
    finally:
        sys.setswitchinterval(interval)
    assert not errors, errors[:3]
    assert not wrong
    assert shared.planner.grid_index.grid == alone.planner.grid_index.grid


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"grid_size": 1}, "grid_size must be an int >= 2"),
        ({"max_grid_size": 5}, "max_grid_size .* must be >= grid_size"),
        ({"candidates": 0}, "candidates must be an int >= 1"),
        ({"refine_tolerance": 0.0}, "refine_tolerance must be > 0"),
        ({"backend": "annoy"}, "index backend must be one of"),
    ],
)
def test_bad_index_settings_raise(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        GridIndexConfig(**kwargs)


def test_bad_decode_mode_and_k_raise() -> None:
    rep = random_momo()
    obs, delta = support_states(500, 4, "cpu")
    with pytest.raises(ValueError, match="decode must be one of"):
        MoMoPlanner(rep, obs, delta, 4, decode="viterbi-ish")
    index = DeltaGridIndex(lambda g: rep.encoder_at(torch.tensor(g)), obs)
    with pytest.raises(ValueError, match="k must be an int in"):
        index.query(torch.zeros(3, 4), 0.5, rep.encoder_at(torch.tensor(0.5)), k=0)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_indexed_decoding_on_cuda_matches_exact() -> None:
    rep = random_momo("cuda")
    obs, delta = support_states(20000, 5, "cuda")
    exact = MoMoPlanner(rep, obs, delta, 8, device="cuda")
    indexed = MoMoPlanner(rep, obs, delta, 8, decode="indexed", device="cuda")
    assert recall(exact, indexed, obs, [0.1, 0.45, 0.8]) >= 0.99
    assert indexed.planner.grid_index._point(0.0).backend == "torch"
