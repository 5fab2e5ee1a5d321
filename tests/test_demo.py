"""The main-job demo end to end with the tiny recipe: data → MoMo → SAC tracker → evaluate (closed loop)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from momo_rl.data.dataset import write_dataset
from momo_rl.data.synthetic import random_walk_transitions
from momo_rl.demo import MARKER, closed_loop_available, main, pretrained_representation, run_demo
from momo_rl.io import ExistsError


def strict_json(path: Path) -> dict:
    def no_nan(token: str) -> float:
        raise AssertionError(f"{path} is not strict JSON: {token}")

    return json.loads(path.read_text(), parse_constant=no_nan)


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> dict:
    root = tmp_path_factory.mktemp("demo")
    out = root / "demo"
    summary = run_demo(out, "tiny", pretrained=root / "no-checkpoints", progress=False, threads=1)
    return {"root": root, "out": out, "summary": summary}


def test_demo_leaves_metrics_plots_and_a_summary(demo) -> None:
    out, summary = demo["out"], demo["summary"]
    metrics = strict_json(out / "eval" / "metrics.json")
    assert metrics["protocol"]["deltas"] == [0.0, 0.5, 1.0] and metrics["protocol"]["queries"] == 3
    assert "momo" in metrics["methods"]
    for png in ("plans_momo.png", "cost_vs_delta.png"):
        assert (out / "eval" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert strict_json(out / "summary.json") == json.loads(json.dumps(summary))
    assert (out / "data" / "meta.json").exists() and (out / "repr" / "momo" / "checkpoints").is_dir()
    ol = summary["open_loop"]
    assert set(ol["plan_cost_by_delta"]) == {"0", "0.5", "1"}
    assert ol["delta_c"] == pytest.approx(ol["plan_cost_by_delta"]["1"] - ol["plan_cost_by_delta"]["0"])
    if closed_loop_available():
        assert (out / "tracker" / "tracker.pt").exists()
        assert set(summary["closed_loop"]) == {"sac", "pd"}
        for tracker in summary["closed_loop"].values():
            assert set(tracker["realized_cvar_by_delta"]) == {"0", "0.5", "1"}
            assert all(0.0 <= r <= 1.0 for r in tracker["success_by_delta"].values())
    else:
        assert summary["closed_loop"] is None
    assert summary["timings"]["total_s"] > 0


def test_demo_is_idempotent_and_refuses_to_clobber(demo, tmp_path, capsys) -> None:
    before = (demo["out"] / "summary.json").stat().st_mtime_ns
    assert main(["--recipe", "tiny", "--out", str(demo["out"]), "--no-progress"]) == 0  # already done
    assert "already holds a finished demo" in capsys.readouterr().out
    assert (demo["out"] / "summary.json").stat().st_mtime_ns == before
    assert main(["--recipe", "small", "--out", str(demo["out"]), "--no-progress"]) == 2  # another recipe
    assert "--overwrite" in capsys.readouterr().err
    assert (demo["out"] / "summary.json").stat().st_mtime_ns == before
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(ExistsError, match="not made by the demo"):
        run_demo(foreign, "tiny", overwrite=True, progress=False)
    assert (foreign / "notes.txt").read_text() == "keep me"
    assert not (foreign / MARKER).exists()


def test_pretrained_checkpoints_are_used_only_on_their_own_data(demo, tmp_path) -> None:
    shipped = tmp_path / "checkpoints"
    shipped.mkdir()
    latest = sorted((demo["out"] / "repr" / "momo" / "checkpoints").glob("step_*.pt"))[-1]
    shutil.copy(latest, shipped / "momo.pt")
    if closed_loop_available():
        shutil.copy(demo["out"] / "tracker" / "tracker.pt", shipped / "tracker.pt")
    summary = run_demo(tmp_path / "again", "tiny", pretrained=shipped, progress=False, threads=1)
    assert summary["representation"] == str(shipped / "momo.pt")  # same recipe → same data hash
    assert not (tmp_path / "again" / "repr").exists() and not (tmp_path / "again" / "tracker").exists()
    assert summary["open_loop"] == demo["summary"]["open_loop"]  # same checkpoint, data and queries

    td, risk = random_walk_transitions(30, seed=1)
    other = write_dataset(tmp_path / "other", td, risk, held_fraction=0.2)
    path, why = pretrained_representation(other, shipped)
    assert path is None and "not on the regenerated" in why
