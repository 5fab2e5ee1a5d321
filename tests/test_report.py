"""The reproduction report on metrics dicts built by evaluate's own metric functions (its real structure)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from momo_rl.evaluation.metrics import aggregate_seeds, summarize_costs, summarize_sse
from momo_rl.evaluation.report import (
    PAPER_POINT,
    ReportError,
    load_summary,
    markdown_report,
    summary_from_metrics,
    write_report,
)

DELTAS = np.linspace(0, 1, 5)


def method_entry(costs_by_seed: list[np.ndarray], sse: np.ndarray, reference: np.ndarray | None) -> dict:
    """What evaluate_open_loop puts under metrics["methods"][name]."""
    per_seed = []
    for costs in costs_by_seed:
        m = summarize_costs(costs, DELTAS, n_boot=50, seed=0)
        m.update(summarize_sse(sse, reference, n_boot=50, seed=0))
        per_seed.append(m)
    summary = aggregate_seeds(per_seed, n_boot=50)
    return {"kind": "x", "checkpoints": ["a"] * len(per_seed), "summary": summary, "seeds": per_seed}


@pytest.fixture
def metrics() -> dict:
    rng = np.random.default_rng(0)
    q = 8
    rising = np.linspace(1.0, 3.0, DELTAS.size)[None] + 0.01 * rng.standard_normal((q, DELTAS.size))
    flat = np.ones((q, DELTAS.size))
    ivi_sse = rng.uniform(1.0, 2.0, q)
    return {
        "protocol": {"deltas": DELTAS.tolist()},
        "methods": {
            "momo": method_entry([rising, rising + 0.5], 1.2 * ivi_sse, ivi_sse),
            "pca_sa": method_entry([flat], 3.0 * ivi_sse, ivi_sse),
            "ivi": method_entry([flat], ivi_sse, ivi_sse),
        },
        "closed_loop": None,
    }


def test_summary_reads_seed_means_and_keeps_undefined_as_none(metrics) -> None:
    summary = summary_from_metrics(metrics)
    assert set(summary) == {"momo", "pca_sa", "ivi"}
    momo = summary["momo"]
    assert set(momo) == {"delta_c", "spearman_rho", "r_norm", "sse_ratio"}
    assert momo["delta_c"] == pytest.approx(2.0, abs=0.05)
    assert momo["spearman_rho"] == pytest.approx(1.0)
    assert momo["sse_ratio"] == pytest.approx(1.2)
    assert summary["pca_sa"]["spearman_rho"] is None  # a flat curve has no ρ
    assert summary["pca_sa"]["delta_c"] == 0.0
    assert summary["ivi"]["sse_ratio"] == pytest.approx(1.0)


def test_bad_metrics_are_named(metrics, tmp_path) -> None:
    with pytest.raises(ReportError, match="no 'methods'"):
        summary_from_metrics({"table": {}})
    broken = {"methods": {"momo": {"seeds": []}}}
    with pytest.raises(ReportError, match="'momo' has no 'summary'"):
        summary_from_metrics(broken)
    metrics["methods"]["momo"]["summary"]["r_norm"] = "high"
    with pytest.raises(ReportError, match="momo.r_norm"):
        summary_from_metrics(metrics)
    with pytest.raises(ReportError, match="not found"):
        load_summary(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{")
    with pytest.raises(ReportError, match="not valid JSON"):
        load_summary(tmp_path / "bad.json")


def test_markdown_puts_paper_values_beside_measured(metrics) -> None:
    summary = {"four_obstacles": summary_from_metrics(metrics)}
    text = markdown_report(summary, provenance={"seeds": [0, 1], "delta_grid": "0..1 (5 values)"})
    rows = {line.split("|")[1].strip(): line for line in text.splitlines() if line.startswith("| ")}
    paper = PAPER_POINT["four_obstacles"]["momo"]
    assert rows["MoMo"].startswith("| MoMo | 2.0") and f"({paper['delta_c']:.2f})" in rows["MoMo"]
    assert f"({paper['spearman_rho']:.2f})" in rows["MoMo"]
    assert "n/a (-0.95)" in rows["PCA-SA"]  # our undefined ρ beside the paper's value
    assert "(—)" in rows["IvI"] and "(—)" in rows["MoMo"].split("|")[-2]  # no paper IvI row, no paper SSE
    assert list(rows)[:3] == ["method", "MoMo", "IvI"]  # the paper's method order
    assert "Point Four Obstacles" in text and "seeds: [0, 1]" in text


def test_write_report_keeps_the_summary_schema_exact(metrics, tmp_path) -> None:
    (tmp_path / "m.json").write_text(json.dumps(metrics))
    summary = {"apartment": load_summary(tmp_path / "m.json")}
    summary["apartment"]["momo"]["extra"] = 1.0  # only the four columns reach summary.json
    paths = write_report(tmp_path / "out", summary, {"seeds": [0], "commands": ["python x"]})
    written = json.loads(paths["summary"].read_text())
    assert list(written) == ["apartment"]
    columns = {"delta_c", "spearman_rho", "r_norm", "sse_ratio"}
    assert all(set(row) == columns for row in written["apartment"].values())
    assert json.loads(paths["provenance"].read_text())["by_env"]["apartment"]["commands"] == ["python x"]
    assert "Point Apartment (paper: Point Habitat)" in paths["markdown"].read_text()
    # a second call for another map adds to the report instead of replacing it
    other = {"contour": {"momo": dict(written["apartment"]["momo"])}}
    paths = write_report(tmp_path / "out", other, {"seeds": [1]})
    written = json.loads(paths["summary"].read_text())
    assert set(written) == {"apartment", "contour"}
    provenance = json.loads(paths["provenance"].read_text())["by_env"]
    assert provenance["apartment"]["seeds"] == [0] and provenance["contour"]["seeds"] == [1]
    assert "Point Contour" in paths["markdown"].read_text()
    with pytest.raises(ReportError, match="lacks"):
        write_report(tmp_path / "out2", {"contour": {"momo": {"delta_c": 1.0}}}, {})


def load_reproduce_script():
    import importlib.util
    import sys

    from momo_rl.config import REPO_ROOT

    path = REPO_ROOT / "scripts" / "reproduce_point.py"
    spec = importlib.util.spec_from_file_location("reproduce_point", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["reproduce_point"] = module  # dataclasses look their module up while the file executes
    spec.loader.exec_module(module)
    return module


def test_reproduce_dry_run_prints_commands_and_skips_finished_work(tmp_path, monkeypatch, capsys) -> None:
    script = load_reproduce_script()
    monkeypatch.chdir(tmp_path)
    common = ["--maps", "four_obstacles", "--methods", "momo,pca_sa", "--seeds", "0,1", "--set", "steps=30",
              "--dry-run"]
    assert script.main(common) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 1 + 3 * 2 + 1  # data, (momo, pca_sa, ivi added as the reference) × 2 seeds, evaluate
    assert all(line.startswith("[dry-run] ") for line in lines)
    assert "configs/datasets/four_obstacles.yaml out=data/four_obstacles" in lines[0]
    assert "model.kind=ivi seed=1" in "\n".join(lines) and "steps=30" in lines[1]
    evaluate = lines[-1]
    assert "--checkpoints momo=runs/point/four_obstacles/momo-s0" in evaluate
    assert "--ivi runs/point/four_obstacles/ivi-s0 --ivi runs/point/four_obstacles/ivi-s1" in evaluate
    assert not (tmp_path / "runs").exists() and not (tmp_path / "results").exists()  # nothing written

    # A dataset, a finished, a partial and a PCA run on disk: skipped, resumed, skipped.
    (tmp_path / "data" / "four_obstacles").mkdir(parents=True)
    (tmp_path / "data" / "four_obstacles" / "meta.json").write_text("{}")
    for run, step in (("momo-s0", 30), ("momo-s1", 10), ("pca_sa-s0", 0)):
        ckpt = tmp_path / "runs" / "point" / "four_obstacles" / run / "checkpoints"
        ckpt.mkdir(parents=True)
        (ckpt / f"step_{step:09d}.pt").write_bytes(b"")
    assert script.main(common) == 0
    out = capsys.readouterr().out
    assert "[skip: dataset exists]" in out and "[skip: trained (30 steps)]" in out
    assert "[skip: trained (0 steps)]" in out  # PCA-SA is fitted once, whatever steps says
    resumed = [line for line in out.splitlines() if "momo-s1" in line and "train_repr" in line]
    assert resumed[0].startswith("[dry-run]") and resumed[0].endswith("resume=true")


def test_reproduce_rejects_unknown_maps_and_methods() -> None:
    script = load_reproduce_script()
    with pytest.raises(SystemExit, match="unknown"):
        script.parse_args(["--maps", "moon"])
    with pytest.raises(SystemExit, match="unknown"):
        script.parse_args(["--methods", "momo,dqn"])


def test_reproduce_refuses_a_run_trained_with_another_recipe(tmp_path, monkeypatch) -> None:
    from momo_rl.config import CONFIG_DIR, load_config, to_dict

    script = load_reproduce_script()
    from momo_rl.runs import load_script

    train_repr = load_script("train_repr.py")

    monkeypatch.chdir(tmp_path)
    run = tmp_path / "runs" / "point" / "contour" / "momo-s0"
    overrides = ["model.kind=momo", "seed=0", "dataset=data/contour", f"out_dir={run.relative_to(tmp_path)}"]
    cfg = to_dict(load_config(train_repr.Config, [CONFIG_DIR / "repr" / "contour.yaml"], overrides))
    run.mkdir(parents=True)
    (run / "config.json").write_text(json.dumps({**cfg, "steps": 7, "device": "cuda"}))  # resumable keys
    args = ["--maps", "contour", "--methods", "momo", "--dry-run"]
    assert script.main(args) == 0
    (run / "config.json").write_text(json.dumps({**cfg, "batch_size": 3}))
    with pytest.raises(SystemExit, match=r"another config \(batch_size\)"):
        script.main(args)


def test_closed_loop_report_reads_the_table_and_merges_envs(tmp_path) -> None:
    from momo_rl.evaluation.report import load_closed_loop_table, write_closed_loop_report

    row = {"spearman_delta_cvar": 0.95, "min_success": 0.97, "spearman_delta_steps": -0.9,
           "spearman_delta_steps_censored": -0.7, "extra": 1}
    metrics = {"closed_loop": {"table": {"momo": {"sac": row, "pd": row}}}}
    (tmp_path / "m.json").write_text(json.dumps(metrics))
    table = load_closed_loop_table(tmp_path / "m.json")
    assert set(table) == {"sac", "pd"} and "extra" not in table["sac"]
    write_closed_loop_report(tmp_path / "out", {"four_obstacles": table}, {"seeds": [0]})
    paths = write_closed_loop_report(tmp_path / "out", {"contour": table}, {"seeds": [1]})
    written = json.loads(paths["closed_loop"].read_text())
    assert set(written) == {"four_obstacles", "contour"}
    assert written["contour"]["pd"]["min_success"] == 0.97
    assert "| Point Contour | sac | 0.95" in paths["closed_loop_markdown"].read_text()
    assert written["contour"]["sac"]["spearman_delta_steps_censored"] == -0.7
    (tmp_path / "open.json").write_text(json.dumps({"methods": {}}))
    with pytest.raises(ReportError, match="--closed-loop"):
        load_closed_loop_table(tmp_path / "open.json")


def test_parallel_reproduction_calls_keep_each_others_timings(tmp_path) -> None:
    import argparse
    import sys

    script = load_reproduce_script()
    args = argparse.Namespace(runs_dir=str(tmp_path / "runs"), dry_run=False)
    first, second = script.Pipeline(args), script.Pipeline(args)  # both read an empty file at start
    first.command([sys.executable, "-c", "pass"], key="four_obstacles/momo-s0")
    second.command([sys.executable, "-c", "pass"], key="contour/momo-s0")
    timings = json.loads((tmp_path / "runs" / "timings.json").read_text())
    assert set(timings) == {"four_obstacles/momo-s0", "contour/momo-s0"}


def test_reproduce_from_checkpoints_runs_only_the_closed_loop(tmp_path, monkeypatch, capsys) -> None:
    script = load_reproduce_script()
    monkeypatch.chdir(tmp_path)
    shipped = tmp_path / "shipped" / "contour"
    shipped.mkdir(parents=True)
    (shipped / "momo.pt").write_bytes(b"")
    args = ["--maps", "contour", "--from-checkpoints", "shipped", "--dry-run"]
    with pytest.raises(SystemExit):  # no tracker.pt: refused before anything runs
        script.parse_args(args)
    assert "shipped/contour/tracker.pt does not exist" in capsys.readouterr().err
    (shipped / "tracker.pt").write_bytes(b"")
    assert script.main(args) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 and "datasets/generate.py" in lines[0]  # data, then one closed-loop evaluation
    assert "--checkpoints momo=shipped/contour/momo.pt" in lines[1] and "--closed-loop" in lines[1]
    assert "--tracker shipped/contour/tracker.pt" in lines[1] and "train_repr" not in "\n".join(lines)


def test_reproduce_passes_the_maps_evaluate_config_and_spares_the_baselines_the_preference_term(
        tmp_path, monkeypatch, capsys) -> None:
    """The apartment's recipe trains MoMo with the preference term and evaluates with its graph cost: the
    dry run's commands say so, the baselines get ``loss.preference_weight=0`` in their own command line, and
    a map without settings (contour) gets no ``--config``."""
    script = load_reproduce_script()
    monkeypatch.chdir(tmp_path)
    assert script.main(["--maps", "apartment,contour", "--methods", "momo,ivi_sa", "--dry-run",
                        "--closed-loop"]) == 0
    lines = capsys.readouterr().out.splitlines()

    def key(line: str) -> str:  # method@recipe
        recipe = line.split("configs/repr/")[1].split()[0]
        return line.split("model.kind=")[1].split()[0] + "@" + recipe

    train = {key(line): line for line in lines if "train_repr.py" in line}
    assert "loss.preference_weight=0" not in train["momo@apartment.yaml"]
    assert train["ivi_sa@apartment.yaml"].endswith("loss.preference_weight=0")
    assert train["ivi@apartment.yaml"].endswith("loss.preference_weight=0")
    assert "preference_weight" not in train["ivi_sa@contour.yaml"]  # contour's recipe has no term
    evaluations = [line for line in lines if "momo_rl.evaluation.cli" in line]
    assert len(evaluations) == 4  # open and closed loop, two maps
    for line in evaluations:
        assert ("configs/evaluate/apartment.yaml" in line) == ("data/apartment" in line)
        assert line.split().count("--config") == ("data/apartment" in line)
