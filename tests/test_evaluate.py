"""The `evaluate` command end to end on a small collected Point dataset with saved checkpoints."""

from __future__ import annotations

import json
import math
import re
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from momo_rl.checkpoint import DATASET_ENV, CheckpointError, dataset_env, load_representation, save_checkpoint
from momo_rl.config import to_dict
from momo_rl.data.dataset import load_dataset, write_dataset
from momo_rl.evaluation.cli import EvaluationError, main, parse_deltas
from momo_rl.models.config import ModelConfig
from momo_rl.models.representation import make_representation

MAP = "four_obstacles"


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    from policies.collect import CollectConfig, collect

    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("evaluate")
    td, risk, _ = collect(MAP, CollectConfig(n_trajectories=80, n_agents=80), seed=0)
    data = write_dataset(
        root / "data",
        td,
        risk,
        held_fraction=0.25,
        seed=0,
        metadata={"map": MAP, "env": "momo_rl/PointFourObstacles-v0"},
    )
    train = load_dataset(data, "train")
    paths = {"data": data, "root": root}
    for kind in ("momo", "ivi", "ivi_sa", "pca_sa"):
        cfg = ModelConfig(kind=kind, width=32, n_blocks=2)
        rep = make_representation(cfg)
        if kind == "pca_sa":
            rep.fit(train.td["observation"], train.td["delta"])
        paths[kind] = save_checkpoint(
            root / f"{kind}.pt",
            kind="representation",
            step=0,
            config={"model": to_dict(cfg), "map": MAP},
            state={"model": rep},
            dataset_hash=train.content_hash,
            scaler=train.scaler.state_dict(),
        )
    other = make_representation(ModelConfig(kind="momo", width=32, n_blocks=2))
    paths["other_env"] = save_checkpoint(
        root / "other.pt",
        kind="representation",
        step=0,
        config={"model": to_dict(other.cfg), "data": {"map": "contour"}},
        state={"model": other},
        dataset_hash="another-dataset",
    )
    first = int((td["episode"] < 12).sum())  # the first 12 whole trajectories
    elsewhere = write_dataset(
        root / "contour_data", td[:first], risk[:12], held_fraction=0.5, metadata={"map": "contour"}
    )
    paths["trained_elsewhere"] = save_checkpoint(
        root / "elsewhere.pt",
        kind="representation",
        step=0,
        config={"model": to_dict(other.cfg), "dataset": str(elsewhere)},
        state={"model": other},
        dataset_hash="another-dataset",
    )
    # checkpoints as train_repr writes them: the training data's environment recorded
    env = dataset_env(train.meta, 4)
    paths["momo_env"] = save_checkpoint(
        root / "momo_env.pt", kind="representation", step=0, config={"model": to_dict(other.cfg)},
        state={"model": other}, dataset_hash=train.content_hash, scaler=train.scaler.state_dict(),
        extra={"obs_dim": 4, DATASET_ENV: env},
    )
    paths["contour_env"] = save_checkpoint(
        root / "contour_env.pt", kind="representation", step=0, config={"model": to_dict(other.cfg)},
        state={"model": other}, dataset_hash="a-contour-dataset",
        extra={DATASET_ENV: {"env": "momo_rl/PointContour-v0", "map": "contour", "obs_dim": 4}},
    )
    # a second dataset of the same map: another collection seed, another split seed
    td2, risk2, _ = collect(MAP, CollectConfig(n_trajectories=40, n_agents=40), seed=1)
    paths["same_map"] = write_dataset(
        root / "same_map", td2, risk2, held_fraction=0.25, seed=1,
        metadata={"map": MAP, "env": "momo_rl/PointFourObstacles-v0"},
    )
    paths["anonymous"] = save_checkpoint(
        root / "anon.pt",
        kind="representation",
        step=0,
        config={"model": to_dict(other.cfg)},
        state={"model": other},
        dataset_hash="another-dataset",
    )
    return paths


def cli(workspace: dict[str, Path], options: str, *extra: str) -> int:
    """Run ``evaluate`` with ``options`` ({name} fills in a workspace path) plus ``extra`` arguments."""
    paths = {k: str(v) for k, v in workspace.items()}
    return main([a.format(**paths) for a in options.split()] + list(extra))


def strict_json(path: Path) -> dict:
    def no_nan(token: str) -> float:
        raise AssertionError(f"metrics.json is not strict JSON: {token}")

    return json.loads(path.read_text(), parse_constant=no_nan)


def test_parse_deltas_forms_users_type() -> None:
    assert parse_deltas("0.3") == [0.3]
    assert parse_deltas("0,0.5,1") == [0.0, 0.5, 1.0]
    assert parse_deltas("1, 0.5,0") == [0.0, 0.5, 1.0]
    assert parse_deltas("0..1") == pytest.approx(np.linspace(0, 1, 11).tolist())
    assert len(parse_deltas("0..1:21")) == 21 and parse_deltas("0..1:21")[1] == pytest.approx(0.05)
    assert parse_deltas("0.2..0.8:4") == pytest.approx([0.2, 0.4, 0.6, 0.8])
    for bad, match in [
        ("1.5", "in \\[0, 1\\]"),
        ("nan", "in \\[0, 1\\]"),
        ("-0.1", "in \\[0, 1\\]"),
        ("0..2", "in \\[0, 1\\]"),
        ("a", "not a number"),
        ("0,,1", "expected"),
        ("", "expected"),
        ("1..0", "start < end"),
        ("0..1:1", "at least 2"),
        ("0..1:x", "not an int"),
    ]:
        with pytest.raises(EvaluationError, match=match):
            parse_deltas(bad)


def test_evaluate_writes_metrics_plans_and_plots(workspace, capsys) -> None:
    out = workspace["root"] / "eval"
    rc = cli(
        workspace,
        "--checkpoints momo={momo} ivi_sa={ivi_sa} --checkpoint {pca_sa} --ivi {ivi} --dataset {data} "
        "--delta 0..1:5 --queries 6 --seed 3 --waypoints 8 --bootstrap 50 --plot-queries 2 "
        "--planner gauss_markov",  # the paper's protocol: IvI's own plans are the SSE reference
        "--out",
        str(out),
    )
    assert rc == 0, capsys.readouterr().err
    metrics = strict_json(out / "metrics.json")
    # retrieval: IvI's plans with Δ-labelled passages, a baseline that needs no checkpoint of its own
    assert set(metrics["methods"]) == {"momo", "ivi_sa", "pca_sa", "ivi", "retrieval"}
    proto = metrics["protocol"]
    assert proto["deltas"] == pytest.approx([0, 0.25, 0.5, 0.75, 1]) and proto["n_waypoints"] == 8
    assert proto["queries"] == 6 and proto["map"] == MAP
    # the resolved EvaluateConfig, every option (defaults included)
    config = proto["config"]
    assert (config["queries"], config["seed"], config["delta"], config["knn"]) == (6, 3, "0..1:5", 1)
    assert config["ivi"] == [str(workspace["ivi"])] and config["closed_loop"]["enabled"] is False
    for name, m in metrics["methods"].items():
        seed0 = m["seeds"][0]
        assert len(seed0["cost_by_delta"]) == 5
        assert set(metrics["table"][name]) >= {"delta_c", "spearman_rho", "r_norm", "sse_ratio"}
        if name != "retrieval":
            assert m["loaded"][0]["dataset_hash_match"] is True
        assert m["summary"]["path_cvar_rho"] is None or -1 <= m["summary"]["path_cvar_rho"] <= 1
    # IvI is preference-agnostic: identical plans at every Δ, ΔC = 0, ρ undefined; its SSE ratio is 1.
    ivi = metrics["methods"]["ivi"]["seeds"][0]
    assert ivi["delta_c"] == 0.0 and ivi["spearman_rho"] is None and ivi["sse_ratio"] == pytest.approx(1.0)

    plans = np.load(out / "plans.npz")
    assert plans["momo/seed0/plans"].shape == (6, 5, 8, 4)
    from momo_rl.envs.costs import risk_cost
    from momo_rl.envs.maps import load_map

    recomputed = np.asarray(risk_cost(plans["momo/seed0/plans"][..., :2], load_map(MAP))).sum(-1)
    np.testing.assert_allclose(plans["momo/seed0/costs"], recomputed, rtol=1e-6)  # float32 recompute
    mean_at_0 = metrics["methods"]["momo"]["seeds"][0]["cost_by_delta"]["0"]["mean"]
    assert mean_at_0 == pytest.approx(recomputed[:, 0].mean())
    # path risk of the route plans, where a route choice exists; IvI's is flat (the control)
    route_cvar = plans["momo/seed0/route_path_cvar"]
    assert route_cvar.shape == (plans["momo/seed0/route_plans"].shape[0], 5)
    routes = metrics["methods"]["momo"]["seeds"][0]["routes"]
    assert routes["path_cvar_by_delta"]["0"] == pytest.approx(route_cvar[:, 0].mean())
    assert metrics["methods"]["ivi"]["seeds"][0]["routes"]["path_delta_c"] == 0.0
    assert "path_cvar_rho" in metrics["methods"]["retrieval"]["seeds"][0]["routes"]
    # Decoded waypoints are held-out states: every one of them is a row of the support.
    held = load_dataset(workspace["data"], "held").td["observation"].numpy()
    rows = {tuple(r) for r in held}
    for name in ("momo", "ivi_sa", "pca_sa", "ivi"):
        assert all(tuple(w) in rows for w in plans[f"{name}/seed0/plans"].reshape(-1, 4)), name
    for png in (
        "plans_momo.png",
        "plans_ivi_sa.png",
        "plans_pca_sa.png",
        "cost_vs_delta.png",
        "sse_ratio.png",
    ):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
    assert "momo:" in capsys.readouterr().out


def test_the_support_graph_planner_runs_beside_the_latent_baselines(workspace, capsys) -> None:
    """On a Point map the default planner is the support graph: MoMo and IvI are planned over it (IvI: the
    Δ-free control, flat at every Δ); the SA baselines, the SSE reference and retrieval keep the latent
    chain."""
    out = workspace["root"] / "graph"
    rc = cli(workspace, "--checkpoints momo={momo} ivi_sa={ivi_sa} --ivi {ivi} --dataset {data} "
             "--delta 0..1:3 --queries 4 --waypoints 6 --bootstrap 20 --plot-queries 0 --graph-contrast 0.5 "
             "--graph-excess-power 2 --graph-edge-cost softmax",
             "--out", str(out))
    assert rc == 0, capsys.readouterr().err
    metrics = strict_json(out / "metrics.json")
    assert metrics["protocol"]["planner"] == "support_graph" and metrics["protocol"]["graph_contrast"] == 0.5
    protocol = metrics["protocol"]
    assert protocol["graph_excess_power"] == 2.0 and protocol["graph_edge_cost"] == "softmax"
    assert metrics["methods"]["momo"]["planner"] == "support_graph"
    assert metrics["methods"]["ivi_sa"]["planner"] == "gauss_markov"
    assert set(metrics["methods"]) == {"momo", "ivi_sa", "ivi", "retrieval"}
    plans = np.load(out / "plans.npz")
    ivi = plans["ivi/seed0/plans"]
    assert ivi.shape == (4, 3, 6, 4) and (ivi == ivi[:, :1]).all()
    assert metrics["methods"]["ivi"]["seeds"][0]["delta_c"] == 0.0
    assert metrics["methods"]["ivi"]["seeds"][0]["routes"]["path_delta_c"] == 0.0
    held = load_dataset(workspace["data"], "held").td["observation"].numpy()
    rows = {tuple(r) for r in held}
    assert all(tuple(w) in rows for w in plans["momo/seed0/plans"].reshape(-1, 4))
    # the SSE reference is IvI's latent-chain plan, so IvI through the graph has a ratio of its own
    assert metrics["methods"]["ivi"]["seeds"][0]["sse_ratio"] > 0


def test_a_repeated_name_is_several_seeds(workspace) -> None:
    out = workspace["root"] / "seeds"
    rc = cli(
        workspace,
        "--checkpoints momo={momo} momo={momo} --dataset {data} --delta 0,0.5,1 --queries 4 --waypoints 6 "
        "--bootstrap 20 --plot-queries 0 --max-support 500",
        "--out",
        str(out),
    )
    assert rc == 0
    metrics = strict_json(out / "metrics.json")
    assert metrics["protocol"]["support"]["states"] == 500
    assert metrics["protocol"]["planner"] == "gauss_markov"  # a decoding flag asks for the latent chain
    momo = metrics["methods"]["momo"]
    assert momo["summary"]["seeds"] == 2 and len(momo["seeds"]) == 2
    assert momo["seeds"][0]["delta_c"] == momo["seeds"][1]["delta_c"]  # same weights, same queries
    assert "sse_ratio" not in momo["summary"]  # no --ivi given


def test_a_config_file_runs_as_the_flags_do(workspace, tmp_path) -> None:
    """``--config FILE`` + ``key=value`` drive the whole command as the equivalent flags do."""
    flags = "--checkpoint {momo} --dataset {data} --delta 0,1 --queries 3 --waypoints 4 --bootstrap 10"
    assert cli(workspace, f"{flags} --plot-queries 0", "--out", str(tmp_path / "flags")) == 0
    config = tmp_path / "eval.yaml"
    config.write_text(f"checkpoint: [{workspace['momo']}]\ndataset: {workspace['data']}\ndelta: 0,1\n"
                      "queries: 3\nwaypoints: 4\nplot_queries: 0\n")
    assert main(["--config", str(config), "bootstrap=10", f"out={tmp_path / 'keys'}"]) == 0
    by_flags, by_keys = (strict_json(tmp_path / name / "metrics.json") for name in ("flags", "keys"))
    assert by_keys["methods"] == by_flags["methods"]
    assert {**by_keys["protocol"]["config"], "out": None} == {**by_flags["protocol"]["config"], "out": None}


@pytest.mark.parametrize(
    "extra, message",
    [
        ("--checkpoint {other_env}", "does not match the dataset: data.map='contour'"),
        ("--checkpoint {anonymous}", "records no map/env name"),
        ("--checkpoint {trained_elsewhere}", "contour_data/meta.json:map='contour' but the dataset's map"),
        ("--checkpoint {root}/missing.pt", "checkpoint not found"),
        ("--checkpoint {root}/garbage.pt", "not a momo-rl checkpoint"),
        ("--checkpoint {momo} --delta 0..1.5", "must lie in \\[0, 1\\]"),
        ("--checkpoint {momo} --delta nan", "must lie in \\[0, 1\\]"),
        ("--ivi {momo}", "not 'ivi'"),
        ("--checkpoints momo:{momo}", "name=PATH"),
        ("--checkpoint {momo} --queries 0", "--queries must be >= 1"),
        ("--checkpoint {momo} --max-support 0", "--max-support must be >= 1"),
        ("--checkpoint {momo} --planner astar", "--planner must be one of gauss_markov, support_graph"),
        ("--checkpoint {momo} --planner support_graph --max-support 50", "drop --decode, --knn,"),
        ("--checkpoint {momo} --planner support_graph --viterbi-weight 0.5", "--viterbi-weight and"),
        ("", "at least one checkpoint"),
        ("--checkpoint {momo} --map contour", "not the dataset's map"),
        ("--checkpoint {momo} --device tpu9", "--device 'tpu9'"),
        ("--checkpoint {contour_env}", "trained on map 'contour' .*but the dataset is map 'four_obstacles'"),
    ],
)
def test_bad_input_is_a_clear_error(workspace, capsys, extra, message) -> None:
    (workspace["root"] / "garbage.pt").write_bytes(b"not a checkpoint")
    out = workspace["root"] / "bad"
    defaults = "" if "--queries" in extra else "--queries 3"
    rc = cli(workspace, f"{extra} --dataset {{data}} {defaults} --bootstrap 10", "--out", str(out))
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("evaluate: error:") and len(err.strip().splitlines()) == 1
    assert re.search(message, err), err
    assert not out.exists()  # nothing half-written


def test_existing_output_and_missing_dataset_are_refused(workspace, capsys) -> None:
    out = workspace["root"] / "exists"
    out.mkdir()
    (out / "notes.txt").write_text("mine")  # not evaluate's: never replaced, even with --overwrite
    base = "--checkpoint {momo} --queries 2 --bootstrap 10"
    assert cli(workspace, f"{base} --dataset {{data}}", "--out", str(out)) == 2
    assert "exists" in capsys.readouterr().err
    assert cli(workspace, f"{base} --dataset {{data}} --overwrite", "--out", str(out)) == 2
    assert (out / "notes.txt").read_text() == "mine"
    assert cli(workspace, f"{base} --dataset {{root}}/nope", "--out", str(out / "x")) == 2
    assert "--dataset" in capsys.readouterr().err
    (out / "notes.txt").unlink()
    rc = cli(
        workspace, f"{base} --dataset {{data}} --overwrite --delta 0.5 --plot-queries 1", "--out", str(out)
    )
    assert rc == 0
    m = strict_json(out / "metrics.json")["methods"]["momo"]["seeds"][0]
    assert m["spearman_rho"] is None and any("single" in n for n in m["notes"])
    assert not math.isnan(m["sse"])


def test_closed_loop_flag_hands_the_open_loop_plans_to_the_tracker_hook(workspace) -> None:
    out = workspace["root"] / "closed"
    options = "--checkpoint {momo} --dataset {data} --delta 0,1 --queries 2 --waypoints 4 --bootstrap 10"
    rc = cli(workspace, f"{options} --plot-queries 0 --closed-loop --max-steps 150", "--out", str(out))
    assert rc == 0
    closed = strict_json(out / "metrics.json")["closed_loop"]
    assert closed["protocol"]["queries"] == 2 and closed["protocol"]["deltas"] == [0.0, 1.0]
    assert set(closed["methods"]["momo"]["pd"]) == {"none", "grid_detour"}
    assert closed["methods"]["momo"]["pd"]["none"]["control_fixed_plan_rho"] == 0.0


def test_queries_never_sit_in_the_decoding_support(workspace) -> None:
    """Every row of a query trajectory is removed from D_held before decoding, so a plan cannot hand a
    query its own demonstrated path."""
    from momo_rl.envs.maps import load_map
    from momo_rl.evaluation.open_loop import OpenLoopSetup
    from momo_rl.evaluation.queries import sample_queries

    held = load_dataset(workspace["data"], "held")
    queries = sample_queries(held, 5, seed=0, min_length=5)
    setup = OpenLoopSetup(held, load_map(MAP), queries, [0.0, 1.0])
    support = set(setup.support.tolist())
    for t in queries.trajectory:
        start, length = int(held.traj["start"][t]), int(held.traj["length"][t])
        assert support.isdisjoint(range(start, start + length))
    assert len(support) == len(held) - int(queries.length.sum())


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the message on a machine without CUDA")
def test_cuda_device_without_cuda_is_a_clear_error(workspace, capsys) -> None:
    rc = cli(
        workspace, "--checkpoint {momo} --dataset {data} --device cuda", "--out", str(workspace["root"] / "c")
    )
    assert rc == 2 and "CUDA is not available" in capsys.readouterr().err


def test_a_checkpoint_works_on_another_dataset_of_its_map(workspace, capsys) -> None:
    """Recorded env/map: any dataset of that map is accepted (its held-out split is the support); other
    data than the training data is a warning, not an error."""
    out = workspace["root"] / "same_map_eval"
    options = "--checkpoints momo={momo_env} --dataset {same_map} --delta 0,1 --queries 3 --waypoints 4"
    rc = cli(workspace, f"{options} --bootstrap 10 --plot-queries 0", "--out", str(out))
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "warning" in err and "other data of map 'four_obstacles'" in err
    metrics = strict_json(out / "metrics.json")
    loaded = metrics["methods"]["momo"]["loaded"][0]
    assert loaded["dataset_hash_match"] is False and loaded["recorded_env"]["map"] == MAP
    held = load_dataset(workspace["same_map"], "held")
    assert metrics["protocol"]["support"]["held_out_states"] == len(held)
    assert metrics["protocol"]["dataset_hash"]["held"] == held.content_hash
    # on its own training data: no warning
    rc = cli(workspace, f"{options.replace('same_map', 'data')} --bootstrap 10 --plot-queries 0",
             "--out", str(workspace["root"] / "own_data_eval"))
    assert rc == 0 and "warning" not in capsys.readouterr().err


def test_load_representation_checks_the_dataset_environment(workspace) -> None:
    with pytest.warns(UserWarning, match="other data of map 'four_obstacles'"):
        rep = load_representation(workspace["momo_env"], dataset=workspace["same_map"])
    assert rep.dataset_env["map"] == MAP
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # its own training data: no warning
        load_representation(workspace["momo_env"], dataset=load_dataset(workspace["data"], "held"))
    with pytest.raises(CheckpointError, match="map 'contour'.*map 'four_obstacles'"):
        load_representation(workspace["contour_env"], dataset=workspace["same_map"])
    assert load_representation(workspace["momo"]).dataset_env is None  # older checkpoint: no record


def test_learning_curve_evaluates_each_kept_checkpoint_once(workspace, tmp_path, capsys) -> None:
    from momo_rl.checkpoint import checkpoint_path
    from momo_rl.runs import load_script

    curve = load_script("scripts/learning_curve.py")
    run = tmp_path / "run"
    steps = (100, 200)
    for step in steps:
        checkpoint_path(run, step).parent.mkdir(parents=True, exist_ok=True)
        checkpoint_path(run, step).write_bytes(Path(workspace["momo"]).read_bytes())
    # the second row was logged after a resume: its clock restarted
    (run / "metrics.csv").write_text("step,loss,elapsed_s\n100,1.0,5.0\n200,0.9,3.5\n")
    out = tmp_path / "curves.json"
    out.write_text(json.dumps({MAP: {"kept": {"points": []}}}))
    argv = ["--run", str(run), "--name", "tiny", "--dataset", str(workspace["data"]), "--out", str(out),
            "--", "--delta", "0,1", "--queries", "4", "--bootstrap", "20", "--threads", "1"]
    assert curve.main(argv) == 0, capsys.readouterr().err
    written = json.loads(out.read_text())[MAP]
    assert "kept" in written  # other curves of the map are kept
    points = written["tiny"]["points"]
    assert [p["step"] for p in points] == list(steps)
    assert [p["train_elapsed_s"] for p in points] == [5.0, 8.5]
    assert all(0 <= p["route_change_frac"] <= 1 and p["checkpoints"][0].endswith(f"step_{p['step']:09d}.pt")
               for p in points)
    assert written["tiny"]["evaluate_args"][:2] == ["--delta", "0,1"]
    assert (tmp_path / f"curves_{MAP}_tiny.png").read_bytes()[:4] == b"\x89PNG"
    # a rerun (e.g. while training adds checkpoints) reuses the finished evaluations
    first = (run / "eval" / "step_100" / "metrics.json").stat().st_mtime_ns
    assert curve.main(argv) == 0
    assert (run / "eval" / "step_100" / "metrics.json").stat().st_mtime_ns == first
    with pytest.raises(SystemExit):
        curve.main(["--run", str(tmp_path / "missing"), "--name", "x", "--dataset", str(workspace["data"])])


def test_route_demos_counts_every_training_trajectory_and_the_collectors_routes(workspace, tmp_path, capsys):
    from momo_rl.runs import load_script

    demos = load_script("scripts/route_demos.py")
    out = tmp_path / "route_demos.json"
    out.write_text(json.dumps({"contour": {"kept": True}}))
    argv = ["--dataset", str(workspace["data"]), "--weights", "0", "4", "--out", str(out)]
    assert demos.main(argv) == 0
    written = json.loads(out.read_text())
    assert written["contour"] == {"kept": True}
    report = written[MAP][MAP]["families"]["top_gap"]
    rows = report["by_delta"]
    assert sum(r["trajectories"] for r in rows) == load_dataset(workspace["data"], "train").num_trajectories
    assert all(r["demonstrations"] == r["risky"] + r["safe"] + r["other"] <= r["trajectories"] for r in rows)
    assert set(report["collector"]) == {"0", "4"}
    assert all(sum(shares.values()) == pytest.approx(1.0) for shares in report["collector"].values())
    assert "collector at risk weight 4" in capsys.readouterr().out
