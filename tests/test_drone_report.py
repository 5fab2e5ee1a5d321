"""The Drone's table row: scripts/reproduce.py (dry run, collect mode), the behaviour writer, 3-D figures;
the Point behaviour report's rebuild (scripts/behaviour_report.py --collect-only)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from momo_rl.evaluation.behaviour import CLOSED_LOOP_KEYS, behaviour_from_metrics, write_env_report
from momo_rl.runs import load_script

DELTAS = [0.0, 0.5, 1.0]
LAYERS = ("none", "geometry_detour")
BEHAVIOUR_KEYS = {"path_cvar_rho", "path_delta_c", "waypoint_rho", "leg_collision_frac", "route_change_frac",
                  "safe_route_frac", "seeds", "closed_loop"}


@pytest.fixture(scope="module")
def reproduce():
    return load_script("scripts/reproduce.py")


def _method(seeds: int, rho: float, new_style: bool = True) -> dict:
    """A method's metrics.json entry with the fields evaluate writes on a Drone dataset (no routes)."""
    curve = {"spearman_rho": rho, "delta_c": 2.0 * rho, "r_norm": 1.5}
    summary = {"delta_c": 3.0 * rho, "spearman_rho": rho, "r_norm": 1.2, "sse_ratio": 0.9,
               "leg_collision_frac": 0.02 if new_style else 0.4}
    if new_style:
        summary["plans_with_collision_frac"] = 0.4
    per_seed = [{"checkpoint": f"runs/drone/x-s{s}", "path_cvar_rho": rho, "path_delta_c": 0.2,
                 "spearman_rho": rho, "path": {"leg_collision_by_delta": {"0": 0.0, "0.5": 0.03, "1": 0.06}}}
                for s in range(seeds)]
    averaged = {"path_cvar": curve, "waypoint_cost": curve}
    return {"summary": summary, "seeds": per_seed, "seed_averaged": averaged}


def synthetic_metrics() -> dict:
    closed_row = {k: 0.5 for k in CLOSED_LOOP_KEYS} | {"success": 0.9}
    return {
        "protocol": {"queries": 8, "deltas": DELTAS, "delta_spec": "0,0.5,1", "dataset": "data/drone"},
        "methods": {"momo": _method(2, 0.9), "ivi_sa": _method(2, 0.6, new_style=False),
                    "ivi": _method(1, 0.0)},
        "closed_loop": {"methods": {name: {"geometric": {layer: dict(closed_row) for layer in LAYERS}}
                                    for name in ("momo", "ivi")},
                        "protocol": {"layers": list(LAYERS)}},
    }


def test_dry_run_prints_the_train_and_evaluate_commands(reproduce, tmp_path, capsys):
    done = tmp_path / "runs" / "drone" / "momo-s1"
    done.mkdir(parents=True)
    (done / "DONE").touch()
    argv = ["--env", "drone", "--dry-run", "--seeds", "0,1", "--methods", "momo,ivi_sa",
            "--data-dir", str(tmp_path / "data"), "--runs-dir", str(tmp_path / "runs"),
            "--results", str(tmp_path / "results")]
    assert reproduce.main(argv) == 0
    lines = capsys.readouterr().out.splitlines()
    generate = [x for x in lines if "datasets/generate.py" in x]
    assert len(generate) == 1 and "configs/datasets/drone.yaml" in generate[0]
    trained = [x for x in lines if x.startswith("[dry-run]") and "train_repr.py" in x]
    expected = {("momo", 0), ("ivi_sa", 0), ("ivi_sa", 1), ("ivi", 0), ("ivi", 1)}  # IvI: the SSE reference
    assert {(m, s) for m, s in expected if any(f"model.kind={m} seed={s} " in x for x in trained)} == expected
    assert len(trained) == len(expected)
    assert all("configs/repr/drone.yaml" in x for x in trained)
    assert any(x.startswith("[skip: DONE]") and "model.kind=momo seed=1" in x for x in lines)
    evaluate = [x for x in lines if "momo_rl.evaluation.cli" in x]
    assert len(evaluate) == 1
    e = evaluate[0]
    assert e.count("momo=") == 2 and e.count("ivi_sa=") == 2 and e.count("--ivi ") == 2
    assert "--closed-loop --layers none,geometry_detour" in e and "--queries 50" in e
    assert "--decode viterbi --knn 64 --viterbi-weight 0.1" in e  # the Drone's default decoding
    assert not (tmp_path / "data").exists() and not (tmp_path / "results").exists()  # ran nothing


def test_decoding_flags_reach_evaluate_and_eval_args_win(reproduce, tmp_path, capsys):
    base = ["--env", "drone", "--dry-run", "--methods", "momo", "--data-dir", str(tmp_path / "data"),
            "--runs-dir", str(tmp_path / "runs"), "--results", str(tmp_path / "results"), "--no-tracker"]
    assert reproduce.main([*base, "--decode", "exact", "--knn", "1"]) == 0
    e = next(x for x in capsys.readouterr().out.splitlines() if "momo_rl.evaluation.cli" in x)
    assert "--decode exact --knn 1" in e and "--viterbi-weight" not in e  # nearest neighbour
    assert reproduce.main([*base, "--eval-args", "--knn 8"]) == 0
    e = next(x for x in capsys.readouterr().out.splitlines() if "momo_rl.evaluation.cli" in x)
    assert e.index("--knn 64") < e.index("--knn 8")  # evaluate's argparse keeps the last one


def test_reproduce_refuses_bad_arguments(reproduce, tmp_path):
    with pytest.raises(SystemExit, match="--env"):
        reproduce.main(["--dry-run"])
    with pytest.raises(SystemExit):
        reproduce.main(["--env", "drone", "--methods", "momo,nope", "--dry-run"])
    with pytest.raises(SystemExit):
        reproduce.main(["--env", "drone", "--collect-only", str(tmp_path)])  # no metrics.json there


def test_behaviour_rows_have_point_schema_and_null_routes():
    table = behaviour_from_metrics(synthetic_metrics())
    assert set(table) == {"momo", "ivi_sa", "ivi"}
    for row in table.values():
        assert BEHAVIOUR_KEYS <= set(row)
        assert row["route_change_frac"] is None and row["safe_route_frac"] is None
        assert all(s["safe_route_frac"] is None for s in row["seeds"])
    assert table["momo"]["path_cvar_rho"] == 0.9 and len(table["momo"]["seeds"]) == 2
    assert set(table["momo"]["closed_loop"]["geometric"]) == set(LAYERS)
    assert set(table["momo"]["closed_loop"]["geometric"]["geometry_detour"]) == {*CLOSED_LOOP_KEYS,
                                                                                 "steps_change_frac"}
    assert table["ivi_sa"]["closed_loop"] == {}
    # an evaluation from before both collision shares were stored: legs from the per-Δ record
    assert table["ivi_sa"]["leg_collision_frac"] == pytest.approx(0.03)
    assert table["ivi_sa"]["plans_with_collision_frac"] == 0.4
    with pytest.raises(ValueError, match="methods"):
        behaviour_from_metrics({"protocol": {}})


def test_collect_only_writes_the_drone_reports(reproduce, tmp_path):
    eval_dir = tmp_path / "eval"
    eval_dir.mkdir()
    (eval_dir / "metrics.json").write_text(json.dumps(synthetic_metrics()))
    results = tmp_path / "results"
    argv = ["--env", "drone", "--collect-only", str(eval_dir), "--results", str(results), "--no-figures"]
    assert reproduce.main(argv) == 0
    summary = json.loads((results / "summary.json").read_text())
    assert set(summary) == {"drone"} and set(summary["drone"]) == {"momo", "ivi_sa", "ivi"}
    assert all(set(row) == {"delta_c", "spearman_rho", "r_norm", "sse_ratio"}
               for row in summary["drone"].values())
    behaviour = json.loads((results / "behaviour.json").read_text())
    assert set(behaviour) == {"drone"} and BEHAVIOUR_KEYS <= set(behaviour["drone"]["momo"])
    assert "0.87" in (results / "summary.md").read_text()  # the paper's Drone ρ of MoMo beside ours
    provenance = json.loads((results / "provenance.json").read_text())
    assert provenance["collected_from"] == str(eval_dir) and "--collect-only" in provenance["command"]
    assert (results / "eval" / "metrics.json").is_file() and (results / "behaviour.md").is_file()


def test_write_env_report_names_a_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="metrics.json"):
        write_env_report(tmp_path, "drone", tmp_path / "metrics.json", {})


def test_plot_plans_3d_writes_a_png(tmp_path):
    from momo_rl.evaluation.plots import plot_plans_3d

    rng = np.random.default_rng(0)
    q, k, n = 2, 3, 5
    starts, goals = rng.uniform(-2, 2, (q, 3)), rng.uniform(-2, 2, (q, 3))
    starts[:, 2] = goals[:, 2] = 1.0
    plans = rng.uniform(-2, 2, (q, k, n, 3))
    flown = [[rng.uniform(-2, 2, (20, 3)) for _ in range(k)] for _ in range(q)]
    path = plot_plans_3d(tmp_path / "p.png", starts, goals, plans, DELTAS, column=(0.5, 3.0), flown=flown)
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_drone_figures_from_plans_npz(tmp_path):
    """plans_3d.png and rollouts_3d.png from an evaluate-shaped plans.npz: one query, arcs round the column"""
    drone_figures = load_script("scripts/drone_figures.py")
    start, goal = np.zeros(18, np.float32), np.zeros(18, np.float32)
    start[:3], goal[:3] = (1.2, 0.0, 1.0), (0.0, 1.2, 1.0)
    angles = np.linspace(0.0, np.pi / 2, 6)[1:-1]
    plans = np.zeros((1, 3, len(angles), 18), np.float32)
    for k, radius in enumerate((1.0, 1.4, 1.8)):
        arc = [radius * np.cos(angles), radius * np.sin(angles), np.ones_like(angles)]
        plans[0, k, :, :3] = np.stack(arc, -1)
    np.savez(tmp_path / "plans.npz", deltas=np.array(DELTAS), query_start=start[None], query_goal=goal[None],
             query_delta=np.array([0.5], np.float32), **{"momo/seed0/plans": plans})
    out = tmp_path / "figures"
    assert drone_figures.main(["--eval", str(tmp_path), "--out", str(out), "--queries", "1"]) == 0
    for name in ("plans_3d.png", "rollouts_3d.png"):
        assert (out / name).stat().st_size > 10_000
    with pytest.raises(SystemExit, match="no 'ivi/seed0/plans'"):
        drone_figures.load_plans(tmp_path / "plans.npz", method="ivi")


def test_env_point_hands_over_to_reproduce_point(reproduce, tmp_path, capfd):
    argv = ["--env", "point", "--dry-run", "--maps", "contour", "--methods", "momo",
            "--data-dir", str(tmp_path / "data"), "--runs-dir", str(tmp_path / "runs")]
    assert reproduce.main(argv) == 0
    out = capfd.readouterr().out
    assert "reproduce_point.py --dry-run --maps contour" in out
    assert "configs/repr/contour.yaml model.kind=momo" in out and "model.kind=ivi " in out


def test_ablation_table_merges_variants_with_their_decoding(tmp_path, capsys):
    table = load_script("scripts/ablation_table.py")
    for name, decode in (("exact", "exact"), ("vit", "viterbi")):
        metrics = synthetic_metrics()
        metrics["protocol"] |= {"decode": decode, "knn": 16 if decode == "viterbi" else 1}
        metrics["closed_loop"]["methods"]["momo"]["geometric"][LAYERS[0]]["routes"] = {
            "safe_route_frac": {"0": 0.8, "1": 0.1}, "risky_route_frac": {"0": 0.1, "1": 0.9},
            "route_change_frac": 0.7}
        (tmp_path / name).mkdir()
        (tmp_path / name / "metrics.json").write_text(json.dumps(metrics))
    out = tmp_path / "ablations.json"
    out.write_text(json.dumps({"other": {"kept": True}}))
    argv = ["--name", "decoding", "--map", "drone", "--variants", f"exact={tmp_path / 'exact'}",
            f"vit={tmp_path / 'vit'}", "--out", str(out)]
    assert table.main(argv) == 0
    written = json.loads(out.read_text())
    assert written["other"] == {"kept": True} and "ablation_table.py --name decoding" in \
        written["decoding"]["drone"]["command"]
    rows = written["decoding"]["drone"]["variants"]
    assert (rows["vit"]["decode"], rows["vit"]["knn"], rows["exact"]["decode"]) == ("viterbi", 16, "exact")
    assert rows["exact"]["path_cvar_rho"] == 0.9 and rows["exact"]["seeds_path_cvar_rho"] == [0.9, 0.9]
    printed = capsys.readouterr().out
    assert "| vit | 0.90" in printed and "| risky route Δ = 0 / 1 |" in printed
    executed = rows["exact"]["closed_loop"]["geometric"][LAYERS[0]]
    assert executed["executed_risky_route_frac"] == {"0": 0.1, "1": 0.9}
    assert f"| exact | geometric / {LAYERS[0]} | 0.50 | 0.50 | 0.50 | 80 % / 90 % | 70 % | 0.50 |" in printed
    with pytest.raises(SystemExit):
        table.main(["--name", "d", "--map", "m", "--variants", f"x={tmp_path / 'missing'}",
                    "--out", str(out)])


def test_the_behaviour_report_passes_the_planner_options_on(tmp_path):
    report = load_script("scripts/behaviour_report.py")
    found = {"momo": [tmp_path / "momo-s0"]}
    plain = report.evaluate_argv("four_obstacles", found, tmp_path / "out", report.BehaviourConfig())
    assert "--planner" not in plain and "--graph-contrast" not in plain  # evaluate's own defaults
    cfg = report.parse_args(["--planner", "support_graph", "--graph-contrast", "0.9"])
    argv = report.evaluate_argv("four_obstacles", found, tmp_path / "out", cfg)
    assert argv[argv.index("--planner") + 1] == "support_graph"
    assert argv[argv.index("--graph-contrast") + 1] == "0.9"
    assert "--graph-excess-power" not in argv and "--graph-edge-cost" not in argv
    cfg = report.parse_args(["--graph-excess-power", "2", "--graph-edge-cost", "softmax"])
    argv = report.evaluate_argv("four_obstacles", found, tmp_path / "out", cfg)
    assert argv[argv.index("--graph-excess-power") + 1] == "2.0"
    assert argv[argv.index("--graph-edge-cost") + 1] == "softmax"


def test_a_rebuild_keeps_the_committed_rows_of_maps_it_did_not_evaluate(tmp_path, capsys):
    report = load_script("scripts/behaviour_report.py")
    runs, out = tmp_path / "runs", tmp_path / "results"
    (runs / "contour" / "behaviour_eval").mkdir(parents=True)
    metrics = synthetic_metrics()
    metrics["methods"]["momo"]["planner"] = "support_graph"
    (runs / "contour" / "behaviour_eval" / "metrics.json").write_text(json.dumps(metrics))
    out.mkdir()
    old_row = {"momo": behaviour_from_metrics(synthetic_metrics())["momo"] | {"path_cvar_rho": 0.5}}
    (out / "behaviour.json").write_text(json.dumps({"bypass": old_row, "contour": {"stale": {}}}))
    (out / "summary.json").write_text(json.dumps({"bypass": {"momo": {"delta_c": 1.0}}}))
    (out / "behaviour_provenance.json").write_text(json.dumps({"by_map": {"bypass": {"run": "old"}}}))
    argv = ["--collect-only", "--runs", str(runs), "--out", str(out)]
    assert report.main(argv) == 0
    table = json.loads((out / "behaviour.json").read_text())
    assert table["bypass"] == old_row  # no evaluation of it now: kept as committed
    assert set(table["contour"]) == {"momo", "ivi_sa", "ivi"}  # re-evaluated: rebuilt, the stale row gone
    assert table["contour"]["momo"]["planner"] == "support_graph"
    assert table["contour"]["ivi"]["planner"] is None  # an evaluation before the planner was recorded
    assert set(json.loads((out / "summary.json").read_text())) == {"bypass", "contour"}
    provenance = json.loads((out / "behaviour_provenance.json").read_text())
    assert provenance["kept_from_earlier_runs"] == ["bypass"]
    assert provenance["by_map"]["bypass"] == {"run": "old"}
    assert "kept the committed rows of bypass" in capsys.readouterr().out
    markdown = (out / "behaviour.md").read_text()
    assert "| contour | momo | support_graph | 0.90" in markdown and "| bypass | momo | — | 0.50" in markdown
    (out / "behaviour.json").write_text("{not json")  # a corrupt table is refused, and left as it is
    with pytest.raises(SystemExit, match="behaviour.json is not valid JSON"):
        report.main(argv)
    assert (out / "behaviour.json").read_text() == "{not json"
