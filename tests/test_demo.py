"""The main-job demo end to end with the tiny recipe: data → MoMo → SAC tracker → evaluate (closed loop)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from momo_rl.checkpoint import load_checkpoint, save_checkpoint
from momo_rl.config import git_commit, load_config
from momo_rl.data.dataset import write_dataset
from momo_rl.data.synthetic import random_walk_transitions
from momo_rl.demo import (
    MARKER,
    RECIPES,
    DemoConfig,
    main,
    parse_args,
    pretrained_representation,
    pretrained_tracker,
    run_demo,
)
from momo_rl.io import ExistsError


def strict_json(path: Path) -> dict:
    def no_nan(token: str) -> float:
        raise AssertionError(f"{path} is not strict JSON: {token}")

    return json.loads(path.read_text(), parse_constant=no_nan)


def test_demo_end_to_end(tmp_path, capsys) -> None:
    """One demo run (the expensive part) checked several ways; one test so xdist never runs it twice."""
    out = tmp_path / "demo"
    summary = run_demo(out, "tiny", pretrained=tmp_path / "no-checkpoints", progress=False, threads=1)
    demo = {"root": tmp_path, "out": out, "summary": summary}
    check_outputs(demo)
    check_idempotent_and_no_clobbering(demo, tmp_path, capsys)
    check_pretrained_checkpoints_only_on_their_own_map(demo, tmp_path / "shipped")


def check_outputs(demo: dict) -> None:
    out, summary = demo["out"], demo["summary"]
    metrics = strict_json(out / "eval" / "metrics.json")
    assert metrics["protocol"]["deltas"] == [0.0, 0.5, 1.0] and metrics["protocol"]["queries"] == 3
    assert "momo" in metrics["methods"]
    for png in ("plans_momo.png", "cost_vs_delta.png"):
        assert (out / "eval" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert strict_json(out / "summary.json") == json.loads(json.dumps(summary))
    assert (out / "data" / "meta.json").exists() and (out / "repr" / "momo" / "checkpoints").is_dir()
    ol = summary["open_loop"]
    assert set(ol["path_cvar_by_delta"]) == {"0", "0.5", "1"}
    assert ol["path_delta_c"] == pytest.approx(ol["path_cvar_by_delta"]["1"] - ol["path_cvar_by_delta"]["0"])
    assert set(ol["safe_route_by_delta"]) == {"0", "0.5", "1"}  # four obstacles has route queries
    assert (out / "tracker" / "tracker.pt").exists()
    assert set(summary["closed_loop"]) == {f"{t}/{layer}" for t in ("sac", "pd")
                                           for layer in ("none", "grid_detour")}
    for row in summary["closed_loop"].values():
        assert set(row["realized_cvar_by_delta"]) == {"0", "0.5", "1"}
        assert all(0.0 <= r <= 1.0 for r in row["success_by_delta"].values())
        assert row["control_fixed_plan_rho"] == 0.0  # Δ-agnostic layers: the fixed plan stays flat
        assert set(row["route_steps_by_delta"]) == set(row["route_safe_by_delta"]) == {"0", "0.5", "1"}
    assert summary["timings"]["total_s"] > 0


def check_idempotent_and_no_clobbering(demo: dict, tmp_path: Path, capsys) -> None:
    before = (demo["out"] / "summary.json").stat().st_mtime_ns
    assert main(["--recipe", "tiny", "--out", str(demo["out"]), "--no-progress"]) == 0  # already done
    assert "already holds a finished demo" in capsys.readouterr().out
    assert (demo["out"] / "summary.json").stat().st_mtime_ns == before
    assert main(["--recipe", "small", "--out", str(demo["out"]), "--no-progress"]) == 2  # another recipe
    assert "--overwrite" in capsys.readouterr().err
    assert (demo["out"] / "summary.json").stat().st_mtime_ns == before
    if git_commit() is not None:  # a finished demo of other code: kept, and said to be that code's
        older = tmp_path / "older-demo"
        shutil.copytree(demo["out"], older)
        summary = strict_json(older / "summary.json")
        assert summary["git_commit"] == git_commit()
        (older / "summary.json").write_text(json.dumps({**summary, "git_commit": "0" * 40}))
        kept = (older / "summary.json").read_bytes()
        assert main(["--recipe", "tiny", "--out", str(older), "--no-progress"]) == 0
        assert "made by commit 0000000000, not by this checkout" in capsys.readouterr().out
        assert (older / "summary.json").read_bytes() == kept
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(ExistsError, match="not made by the demo"):
        run_demo(foreign, "tiny", overwrite=True, progress=False)
    assert (foreign / "notes.txt").read_text() == "keep me"
    assert not (foreign / MARKER).exists()


def check_pretrained_checkpoints_only_on_their_own_map(demo: dict, tmp_path: Path) -> None:
    shipped = tmp_path / "checkpoints"
    shipped.mkdir(parents=True)
    latest = sorted((demo["out"] / "repr" / "momo" / "checkpoints").glob("step_*.pt"))[-1]
    shutil.copy(latest, shipped / "momo.pt")
    shutil.copy(demo["out"] / "tracker" / "tracker.pt", shipped / "tracker.pt")
    summary = run_demo(tmp_path / "again", "tiny", pretrained=shipped, progress=False, threads=1)
    assert summary["representation"] == str(shipped / "momo.pt")  # same map → usable
    assert not (tmp_path / "again" / "repr").exists() and not (tmp_path / "again" / "tracker").exists()
    assert summary["tracker"] == str(shipped / "tracker.pt")
    assert summary["open_loop"] == demo["summary"]["open_loop"]  # same checkpoint, data and queries
    # the shipped checkpoint's Δ scaler labelled the new dataset
    meta = json.loads((tmp_path / "again" / "data" / "meta.json").read_text())
    assert meta["generator"]["scaler_from"] == str(shipped / "momo.pt")
    assert meta["scaler"] == load_checkpoint(shipped / "momo.pt").scaler

    td, risk = random_walk_transitions(30, seed=1)
    other = write_dataset(tmp_path / "other", td, risk, held_fraction=0.2)
    path, why = pretrained_representation(other, shipped)  # data of no known map
    assert path is None and "cannot be used" in why

    elsewhere = tmp_path / "elsewhere"
    save_checkpoint(elsewhere / "tracker.pt", kind="tracker", step=1, config={"env": {"map": "contour"}},
                    state={})
    path, why = pretrained_tracker(elsewhere)
    assert path is None and "trained on map 'contour'" in why
    (elsewhere / "momo.pt").write_bytes(b"not a checkpoint")
    path, why = pretrained_representation(other, elsewhere)
    assert path is None and "cannot be used" in why


@pytest.mark.parametrize("name", sorted(RECIPES))
def test_every_recipe_fits_the_committed_configs(name) -> None:
    """A typo in a recipe's overrides would only surface minutes into a demo: check them all up front."""
    from momo_rl.demo import DATASET_CONFIG, REPR_CONFIG, TRACKER_CONFIG, _script

    recipe = RECIPES[name]
    data = load_config(_script("datasets/generate.py").GenerateConfig, [DATASET_CONFIG], recipe.dataset)
    data.validate()
    repr_cfg = load_config(_script("train_repr.py").Config, [REPR_CONFIG], ["model.kind=momo",
                                                                          *recipe.representation])
    assert repr_cfg.model.kind == "momo" and repr_cfg.steps >= 1
    from policies.sac import TrackerConfig

    tracker = load_config(TrackerConfig, [TRACKER_CONFIG], ["env.map=four_obstacles", *recipe.tracker])
    tracker.validate()
    assert recipe.queries >= 1


def test_demo_flags_config_file_and_keys_make_one_config(tmp_path, capsys) -> None:
    out = str(tmp_path / "demo")
    by_flags = parse_args(["--recipe", "tiny", "--out", out, "--no-progress", "--threads", "1", "--retrain",
                           "--overwrite", "--pretrained", "shipped"])
    config = tmp_path / "demo.yaml"
    config.write_text("recipe: tiny\nretrain: true\nprogress: false\npretrained: shipped\n")
    by_keys = parse_args(["--config", str(config), f"out={out}", "threads=1", "overwrite=true"])
    assert by_keys == by_flags == DemoConfig(out=out, recipe="tiny", retrain=True, overwrite=True,
                                             pretrained="shipped", threads=1, progress=False)
    assert parse_args(["--config", str(config), "--recipe", "small"]).recipe == "small"  # flags win
    assert parse_args([]) == DemoConfig()  # the flags' defaults: runs/demo, small, shipped checkpoints
    assert main(["recipe=huge"]) == 2 and "unknown recipe 'huge'" in capsys.readouterr().err
    assert main(["retrian=true"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("demo: error:") and "'retrian'" in err and len(err.strip().splitlines()) == 1
