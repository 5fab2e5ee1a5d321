"""Deformation analysis: the IvI control, each metric on constructed cases, the script's JSON schema."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from momo_rl.analysis import (
    AnalysisProtocol,
    analyze,
    distance_spearman_matrix,
    knn_overlap_matrix,
    pca_path,
    procrustes_residual,
    sample_pairs,
)
from momo_rl.checkpoint import save_checkpoint
from momo_rl.config import to_dict
from momo_rl.data.dataset import load_dataset, write_dataset
from momo_rl.data.synthetic import random_walk_transitions
from momo_rl.models import ModelConfig, make_representation

SMALL = dict(width=16, n_blocks=2, film_width=16, film_layers=2, lowrank_width=16)
PROTOCOL = AnalysisProtocol(n_states=120, k=5, n_pairs=3000, deltas=(0.0, 0.25, 0.5, 0.75, 1.0))
SCHEMA = {"deltas", "knn_overlap", "distance_spearman", "procrustes", "film_norm_by_delta",
          "transition_fro_by_delta", "latent_mean_square_by_delta", "protocol", "command"}


def _momo_that_modulates(seed: int = 0):
    torch.manual_seed(seed)
    rep = make_representation(ModelConfig(kind="momo", **SMALL))
    torch.nn.init.normal_(rep.film.net[-1].weight, std=2.0)  # break the identity FiLM initialisation
    torch.nn.init.normal_(rep.embedding.net[-1].weight, std=2.0)  # and make e(Δ) vary with Δ
    torch.nn.init.normal_(rep.lowrank.U[-1].weight, std=0.5)
    return rep.eval()


def _random_rotation(d: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(d, d, generator=g, dtype=torch.float64))
    return q


def test_ivi_is_the_control_every_delta_the_same_geometry():
    torch.manual_seed(0)
    rep = make_representation(ModelConfig(kind="ivi", **SMALL)).eval()
    result = analyze(rep, torch.randn(400, 4), PROTOCOL)
    ones = np.ones((5, 5))
    np.testing.assert_array_equal(result.knn_overlap, ones)
    np.testing.assert_allclose(result.distance_spearman, ones, atol=1e-12)
    np.testing.assert_allclose(result.procrustes, 0.0, atol=1e-6)
    np.testing.assert_array_equal(result.film_norm_by_delta, np.zeros(5))  # IvI has no FiLM
    fro = result.transition_fro_by_delta
    np.testing.assert_allclose(fro, fro[0]) and np.testing.assert_allclose(fro[0], 2.0)  # A = I₄ at init
    np.testing.assert_array_equal(result.transition_pca, np.zeros((5, 2)))
    scale = result.latent_mean_square_by_delta
    assert scale.shape == (5,) and scale[0] > 0
    np.testing.assert_allclose(scale, scale[0])  # the same ψ at every Δ


def test_momo_with_modulating_film_deforms_its_latent_space():
    rep = _momo_that_modulates()
    result = analyze(rep, torch.randn(400, 4), PROTOCOL)
    for matrix in (result.knn_overlap, result.distance_spearman, result.procrustes):
        np.testing.assert_allclose(matrix, matrix.T)
    np.testing.assert_array_equal(np.diag(result.knn_overlap), np.ones(5))
    np.testing.assert_array_equal(np.diag(result.procrustes), np.zeros(5))
    assert result.knn_overlap.min() < 0.8 and result.procrustes.max() > 0.2
    assert result.distance_spearman.min() < 0.9
    assert (result.film_norm_by_delta > 0).all()
    assert np.ptp(result.transition_fro_by_delta) > 0 and np.abs(result.film_pca).max() > 0
    assert np.ptp(result.latent_mean_square_by_delta) > 0  # FiLM moves ψ's scale too


def test_fresh_momo_has_identity_film_so_no_deformation():
    torch.manual_seed(0)
    rep = make_representation(ModelConfig(kind="momo", **SMALL)).eval()  # FiLM output layer starts at zero
    result = analyze(rep, torch.randn(300, 4), PROTOCOL)
    np.testing.assert_array_equal(result.film_norm_by_delta, np.zeros(5))
    np.testing.assert_array_equal(result.knn_overlap, np.ones((5, 5)))


def test_procrustes_ignores_rigid_motion_and_scale_but_not_warping():
    x = torch.randn(500, 4, dtype=torch.float64)
    moved = 3.0 * x @ _random_rotation(4, 1) + torch.tensor([1.0, -2.0, 0.5, 4.0], dtype=torch.float64)
    assert procrustes_residual(x, moved) < 1e-10
    reflected = x * torch.tensor([-1.0, 1.0, 1.0, 1.0], dtype=torch.float64)
    assert procrustes_residual(x, reflected) < 1e-10  # orthogonal, reflections included
    warped = x + 0.5 * x.square()
    unrelated = torch.randn(500, 4, dtype=torch.float64)
    assert 0.1 < procrustes_residual(x, warped) < procrustes_residual(x, unrelated) <= math.sqrt(2) + 1e-9


def test_knn_overlap_sees_rotations_as_unchanged_and_shuffles_as_changed():
    x = torch.randn(300, 3, dtype=torch.float64)
    shuffled = x[torch.randperm(300, generator=torch.Generator().manual_seed(0))]
    overlap = knn_overlap_matrix(torch.stack([x, x @ _random_rotation(3, 2), shuffled]), k=8)
    assert overlap[0, 1] == pytest.approx(1.0)
    assert overlap[0, 2] < 0.15  # chance level is 8 / 299


def test_distance_spearman_is_rank_based():
    x = torch.randn(200, 3, dtype=torch.float64)
    pairs = sample_pairs(200, 5000, seed=0)
    assert (pairs[:, 0] != pairs[:, 1]).all() and len(pairs) > 4900
    unrelated = torch.randn(200, 3, dtype=torch.float64)
    rho = distance_spearman_matrix(torch.stack([x, 2.5 * x, unrelated]), pairs)
    assert rho[0, 1] == pytest.approx(1.0) and abs(rho[0, 2]) < 0.1


def test_pca_path_recovers_a_line_and_fixes_signs():
    t = torch.linspace(0, 1, 7, dtype=torch.float64)
    line = t.unsqueeze(1) * torch.tensor([[3.0, -4.0]], dtype=torch.float64)  # length 5 per unit t
    path = pca_path(line)
    np.testing.assert_allclose(np.abs(np.diff(path[:, 0])), 5.0 / 6, rtol=1e-9)
    np.testing.assert_allclose(path[:, 1], 0.0, atol=1e-12)
    np.testing.assert_allclose(path, pca_path(-line + 7.0)[::-1], atol=1e-12)  # sign and shift invariant


def test_protocol_rejects_bad_values_by_name():
    rep = make_representation(ModelConfig(kind="ivi", **SMALL))
    for bad, name in ((dict(n_states=10_000), "n_states"), (dict(k=120), "k must"),
                      (dict(deltas=(0.0, 1.5)), "deltas")):
        with pytest.raises(ValueError, match=name):
            analyze(rep, torch.randn(200, 4), AnalysisProtocol(**{**vars(PROTOCOL), **bad}))
    with pytest.raises(ValueError, match="obs must have shape"):
        analyze(rep, torch.randn(200, 3), PROTOCOL)


@pytest.fixture(scope="module")
def dataset_and_checkpoint(tmp_path_factory):
    root = tmp_path_factory.mktemp("analysis")
    transitions, risk = random_walk_transitions(60, min_length=20, max_length=40, seed=3)
    data = write_dataset(root / "data", transitions, risk, held_fraction=0.3, metadata={"map": "synthetic"})
    train = load_dataset(data, "train")
    rep = _momo_that_modulates()
    ckpt = save_checkpoint(root / "momo.pt", kind="representation", step=0,
                           config={"model": to_dict(rep.cfg)}, state={"model": rep},
                           dataset_hash=train.content_hash, scaler=train.scaler.state_dict())
    return data, ckpt, root


def test_script_writes_the_schema_and_the_figure(dataset_and_checkpoint, capsys):
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
    import analyze as script

    data, ckpt, root = dataset_and_checkpoint
    out = root / "out"
    flags = ["--checkpoint", str(ckpt), "--dataset", str(data), "--out", str(out), "--states", "150",
             "--k", "5", "--pairs", "2000", "--delta", "0,0.5,1"]
    assert script.main(flags) == 0
    written = json.loads((out / "analysis.json").read_text())
    assert set(written) == SCHEMA
    assert written["deltas"] == [0.0, 0.5, 1.0]
    assert np.asarray(written["knn_overlap"]).shape == (3, 3) and len(written["film_norm_by_delta"]) == 3
    assert written["protocol"]["n_states"] == 150 and written["protocol"]["kind"] == "momo"
    assert written["command"].startswith("python scripts/analyze.py --checkpoint")
    assert (out / "analysis.png").stat().st_size > 10_000
    assert script.main(flags) == 2  # kept without --overwrite
    assert "--overwrite" in capsys.readouterr().err
    assert script.main([*flags[:-2], "--delta", "0,2", "--overwrite"]) == 2
    assert "[0, 1]" in capsys.readouterr().err
