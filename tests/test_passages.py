"""Passage log-ratios: crossings found where they are, the IvI control at exactly 0, a Δ-aware critic seen."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from momo_rl.evaluation.routes import RouteFamily
from momo_rl.models import ModelConfig, make_representation
from momo_rl.passages import PassageProtocol, crossing_steps, log_ratios, passage_log_ratios, passage_pairs

SMALL = dict(width=16, n_blocks=2, film_width=16, film_layers=2, lowrank_width=16)
# a vertical risky gate at x = 0 and a safe one at x = 2, both across y in [-1, 1]
FAMILY = RouteFamily("test", (0, 0, 1, 1), (0, 0, 1, 1), 1,
                     risky=np.array([[[0.0, -1.0], [0.0, 1.0]]]), safe=np.array([[[2.0, -1.0], [2.0, 1.0]]]))


def _walk(x0: float, n: int, dx: float = 0.25) -> np.ndarray:
    """A straight walk along y = 0 from x0 in steps of dx."""
    return np.stack([x0 + dx * np.arange(n), np.zeros(n)], 1)


def test_crossing_steps_are_the_legs_that_cut_a_gate():
    path = _walk(-1.1, 10)  # x = -1.1, -0.85, ..., crosses x = 0 between steps 4 (-0.1) and 5 (0.15)
    np.testing.assert_array_equal(crossing_steps(path, FAMILY.risky), [4])
    np.testing.assert_array_equal(crossing_steps(path[::-1].copy(), FAMILY.risky), [4])  # either direction
    assert crossing_steps(path, FAMILY.safe).size == 0  # never reaches x = 2
    assert crossing_steps(path[:1], FAMILY.risky).size == 0


def test_pairs_take_offset_steps_either_side_and_need_both_ends_inside():
    risky, safe, short = _walk(-1.1, 12), _walk(1.1, 12), _walk(-0.3, 4)  # short crosses at step 1
    positions = np.concatenate([risky, safe, short])
    starts, lengths = np.array([0, 12, 24]), np.array([12, 12, 4])
    pairs = passage_pairs(positions, starts, lengths, np.array([0.9, 0.2, 0.5]), FAMILY,
                          PassageProtocol(offset=3))
    np.testing.assert_array_equal(pairs["risky"].anchor, [1])  # crossing at 4: rows 4 - 3 and 4 + 3
    np.testing.assert_array_equal(pairs["risky"].future, [7])
    np.testing.assert_array_equal(pairs["risky"].label, [0.9])
    # safe walk from x = 1.1 crosses x = 2 between its steps 3 and 4: rows 12 + 0 and 12 + 6
    np.testing.assert_array_equal(pairs["safe"].anchor, [12])
    np.testing.assert_array_equal(pairs["safe"].future, [18])


def _crossing_data(n_traj: int = 40, length: int = 16
                   ) -> tuple[torch.Tensor, np.ndarray, np.ndarray, np.ndarray]:
    """Walks that cross the risky gate (odd trajectories, Δ 0.9) or the safe one (even, Δ 0.1)."""
    rng = np.random.default_rng(0)
    paths, labels = [], []
    for e in range(n_traj):
        x0 = (-2.0 if e % 2 else 0.1) + 0.1 * rng.random()
        paths.append(_walk(x0, length))
        labels.append(0.9 if e % 2 else 0.1)
    xy = np.concatenate(paths)
    obs = torch.zeros(len(xy), 4)
    obs[:, :2] = torch.as_tensor(xy, dtype=torch.float32)
    return obs, np.arange(n_traj) * length, np.full(n_traj, length), np.array(labels)


def test_ivi_is_the_control_its_contrast_is_exactly_zero():
    torch.manual_seed(0)
    ivi = make_representation(ModelConfig(kind="ivi", **SMALL)).eval()
    obs, starts, lengths, labels = _crossing_data()
    result = passage_log_ratios(ivi, obs, starts, lengths, labels, FAMILY, [0.0, 0.5, 1.0],
                                PassageProtocol(offset=3, negatives=64))
    for kind in ("risky", "safe"):
        entry = result[kind]
        assert entry["pairs"] == 20
        assert entry["contrast"] == 0.0 and entry["share_contrast_positive"] == 0.0
        assert len(set(entry["log_ratio_by_delta"])) == 1  # the same r at every Δ
    assert result["risky"]["label_mean"] == 0.9 and result["safe"]["label_mean"] == 0.1
    assert result["risky"]["label_share_by_bin"] == [0, 0, 0, 0, 1]
    assert result["safe"]["label_share_by_bin"][0] == 1
    assert result["risky_minus_safe_contrast"] == 0.0


def test_a_critic_that_reads_delta_shows_a_nonzero_contrast():
    torch.manual_seed(0)
    momo = make_representation(ModelConfig(kind="momo", **SMALL))
    torch.nn.init.normal_(momo.film.net[-1].weight, std=2.0)  # FiLM that moves with Δ
    torch.nn.init.normal_(momo.embedding.net[-1].weight, std=2.0)
    momo.eval()
    obs, starts, lengths, labels = _crossing_data()
    result = passage_log_ratios(momo, obs, starts, lengths, labels, FAMILY, [0.0, 1.0],
                                PassageProtocol(offset=3, negatives=64))
    assert abs(result["risky"]["contrast"]) > 1e-3
    f, c = log_ratios(momo, obs[:3], obs[3:6], obs[6:30], [0.0, 1.0])
    assert f.shape == c.shape == (2, 3) and np.isfinite(f - c).all() and (f <= 0).all()
    entry = result["risky"]
    np.testing.assert_allclose(entry["log_ratio_by_delta"],
                               np.subtract(entry["score_by_delta"], entry["normaliser_by_delta"]), atol=2e-4)


def test_bad_protocol_and_deltas_are_named():
    ivi = make_representation(ModelConfig(kind="ivi", **SMALL)).eval()
    obs, starts, lengths, labels = _crossing_data(4)
    with pytest.raises(ValueError, match="offset"):
        passage_log_ratios(ivi, obs, starts, lengths, labels, FAMILY, [0.0], PassageProtocol(offset=0))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        passage_log_ratios(ivi, obs, starts, lengths, labels, FAMILY, [0.0, 1.5])
    with pytest.raises(ValueError, match="obs must have shape"):
        passage_log_ratios(ivi, obs[:, :3], starts, lengths, labels, FAMILY, [0.0])


def test_script_adds_passages_for_a_route_file(tmp_path, capsys):
    from momo_rl.checkpoint import save_checkpoint
    from momo_rl.config import UsageExit, to_dict
    from momo_rl.data.dataset import load_dataset, write_dataset
    from momo_rl.data.synthetic import random_walk_transitions

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
    import analyze as script

    transitions, risk = random_walk_transitions(60, min_length=20, max_length=40, seed=3)
    data = write_dataset(tmp_path / "data", transitions, risk, held_fraction=0.3,
                         metadata={"map": "synthetic"})
    train = load_dataset(data, "train")
    rep = make_representation(ModelConfig(kind="ivi", **SMALL)).eval()
    ckpt = save_checkpoint(tmp_path / "ivi.pt", kind="representation", step=0,
                           config={"model": to_dict(rep.cfg)}, state={"model": rep},
                           dataset_hash=train.content_hash, scaler=train.scaler.state_dict())
    held = load_dataset(data, "held").td["observation"]
    x = float(held[:, 0].median())
    routes = tmp_path / "routes.yaml"
    routes.write_text(f"families:\n  - name: line\n    start: [0, 0, 1, 1]\n    goal: [0, 0, 1, 1]\n"
                      f"    risky: [[[{x}, -100], [{x}, 100]]]\n"
                      f"    safe: [[[{x + 50}, -100], [{x + 50}, 100]]]\n")
    base = ["--checkpoint", str(ckpt), "--dataset", str(data), "--states", "100", "--k", "5",
            "--pairs", "500", "--delta", "0,1"]
    assert script.main([*base, "--out", str(tmp_path / "out"), "--routes", str(routes), "--passage-offset",
                        "2"]) == 0
    written = json.loads((tmp_path / "out" / "analysis.json").read_text())
    (family,) = written["passages"]
    assert family["family"] == "line" and family["protocol"]["offset"] == 2
    assert family["risky"]["pairs"] > 0 and family["risky"]["contrast"] == 0.0  # IvI: the control
    assert family["safe"] == {"pairs": 0} and "risky_minus_safe_contrast" not in family
    assert "passages line/risky" in capsys.readouterr().out
    assert script.main([*base, "--out", str(tmp_path / "bad"), "--routes", "no_such_map"]) == 2
    assert "no route file" in capsys.readouterr().err
    assert not (tmp_path / "bad" / "analysis.json").exists()
    with pytest.raises(UsageExit, match="--route-margins needs --routes"):
        script.main([*base, "--out", str(tmp_path / "bad"), "--route-margins"])
    margins = [*base, "--out", str(tmp_path / "bad"), "--routes", str(routes), "--route-margins"]
    assert script.main(margins) == 2
    assert "synthetic" in capsys.readouterr().err  # no Point map of that name to draw route queries in
    assert not (tmp_path / "bad" / "analysis.json").exists()
    _check_passage_table(tmp_path, routes, x, capsys)


def _check_passage_table(tmp_path: Path, routes: Path, x: float, capsys) -> None:
    import passage_table

    evaluation = tmp_path / "eval"
    evaluation.mkdir()
    plans = np.zeros((3, 2, 4, 4))  # 3 route queries, Δ = 0 and 1, 4 waypoints
    plans[:, 0, :, 0] = x  # at Δ = 0 every waypoint sits on the risky gate, at Δ = 1 none (x + 10)
    plans[:, 1, :, 0] = x + 10
    seeds = {"momo/seed0/route_plans": plans, "momo/seed1/route_plans": plans[:, ::-1]}
    np.savez(evaluation / "plans.npz", deltas=np.array([0.0, 1.0]), **seeds)
    out = tmp_path / "passages.json"
    flags = ["--map", "synthetic", "--routes", str(routes), "--out", str(out), "--variants"]
    assert passage_table.main([*flags, f"ivi={tmp_path / 'out'}:{evaluation}@0",
                               f"both={tmp_path / 'out'}:{evaluation}"]) == 0
    table = json.loads(out.read_text())["synthetic"]
    assert table["command"].startswith("python scripts/passage_table.py --map synthetic")
    row = table["variants"]["ivi"]
    assert row["families"]["line"]["risky"]["contrast"] == 0.0 and row["knn_overlap_first_last"] == 1.0
    scale = row["latent_mean_square_by_delta"]
    assert len(scale) == 2 and scale[0] == scale[1] > 0  # IvI: one ψ at every Δ
    assert row["plans"]["waypoints_near_risky_gate"] == [1.0, 0.0] and row["plans"]["seeds"] == ["seed0"]
    assert table["variants"]["both"]["plans"]["waypoints_near_risky_gate"] == [0.5, 0.5]  # seeds pooled
    assert "| ivi | line |" in capsys.readouterr().out
    with pytest.raises(SystemExit):  # a missing analysis is a one-line usage error
        passage_table.main([*flags, f"x={tmp_path / 'nowhere'}"])
    assert "analysis.json does not exist" in capsys.readouterr().err
    with pytest.raises(ValueError, match="no momo route plans of seed 5"):
        passage_table.main([*flags, f"x={tmp_path / 'out'}:{evaluation}@5"])
    assert json.loads(out.read_text())["synthetic"]["variants"].keys() == {"ivi", "both"}  # kept as it was


def test_waypoints_near_gates_counts_by_preference():
    from momo_rl.passages import segment_distance, waypoints_near_gates

    np.testing.assert_allclose(segment_distance(np.array([[0.5, 0.0], [0.0, 3.0], [3.0, 0.0]]), FAMILY.risky),
                               [0.5, 2.0, 3.0])
    plans = np.zeros((2, 2, 4, 2))
    plans[:, 0, :, 0] = [-0.2, 0.3, 1.0, 1.5]  # first preference: two of four waypoints within 0.4 of x = 0
    plans[:, 1, :, 0] = [1.0, 1.2, 1.4, 1.6]  # second: none
    np.testing.assert_allclose(waypoints_near_gates(plans, FAMILY.risky, radius=0.4), [0.5, 0.0])
    with pytest.raises(ValueError, match="radius"):
        waypoints_near_gates(plans, FAMILY.risky, radius=0)
    with pytest.raises(ValueError, match="plans must have shape"):
        waypoints_near_gates(plans[0], FAMILY.risky)
