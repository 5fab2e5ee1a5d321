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
    assert json.loads(paths["provenance"].read_text())["commands"] == ["python x"]
    assert "Point Apartment (paper: Point Habitat)" in paths["markdown"].read_text()
    with pytest.raises(ReportError, match="lacks"):
        write_report(tmp_path / "out2", {"contour": {"momo": {"delta_c": 1.0}}}, {})
