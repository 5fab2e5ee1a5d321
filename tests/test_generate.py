"""The generation and picture commands, and the evidence that the data span the preference axis."""

from __future__ import annotations

import importlib.util
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from momo_rl.config import REPO_ROOT, ConfigError, load_config
from momo_rl.data.dataset import load_dataset
from momo_rl.io import ExistsError


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"_datasets_{name}", REPO_ROOT / "datasets" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


generate_mod = _script("generate")
plot_mod = _script("plot")


def _tiny(map_name: str, out: Path, **overrides: object):
    extra = [f"{k}={v}" for k, v in overrides.items()]
    cfg = load_config(
        generate_mod.GenerateConfig,
        [REPO_ROOT / "configs" / "datasets" / f"{map_name}_tiny.yaml"],
        [f"out={out}", *extra],
    )
    return generate_mod.generate(cfg, show_progress=False)


@pytest.fixture(scope="module")
def datasets(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("data")
    return {name: _tiny(name, root / name) for name in ("four_obstacles", "contour", "apartment")}


@pytest.mark.parametrize("name", ["four_obstacles", "contour", "apartment"])
def test_risk_levels_are_ordered_in_delta_and_clearance(datasets, name: str) -> None:
    ds = load_dataset(datasets[name], split="train")
    grid_map = plot_mod.dataset_map(ds)
    rows = plot_mod.level_summary(ds, grid_map)
    weights = [r["risk_weight"] for r in rows]
    assert weights == sorted(weights) and len(rows) == (4 if name == "contour" else 3)
    medians = [r["delta_median"] for r in rows]
    assert all(a > b for a, b in zip(medians, medians[1:])), f"median Δ must fall as w grows: {medians}"
    assert medians[0] - medians[-1] > 0.3, f"levels barely separated: {medians}"
    if grid_map.cost == "proximity":
        clearance = [r["mean_clearance"] for r in rows]
        assert clearance[-1] > clearance[0], f"risk-averse data must keep more clearance: {clearance}"
    else:
        cost = [r["mean_cost"] for r in rows]
        assert cost[-1] < cost[0], f"risk-averse data must see less of the field: {cost}"


def test_generated_dataset_metadata(datasets) -> None:
    path = datasets["four_obstacles"]
    meta = json.loads((path / "meta.json").read_text())
    assert meta["env"] == "momo_rl/PointFourObstacles-v0" and meta["map"] == "four_obstacles"
    assert meta["risk_weights"] == [0.0, 1.0, 4.0] and meta["alpha"] == 0.9
    assert meta["theta"] == 0.75 and meta["seeds"]["collection"] == 0
    train, held = load_dataset(path, "train"), load_dataset(path, "held")
    assert train.num_trajectories + held.num_trajectories == 240
    delta = train.traj["delta"]
    assert delta.min() >= 0 and delta.max() <= 1


def test_generate_refuses_to_overwrite_and_bad_input_writes_nothing(tmp_path, datasets) -> None:
    existing = datasets["four_obstacles"]
    before = (existing / "meta.json").read_bytes()
    with pytest.raises(ExistsError):
        _tiny("four_obstacles", existing)
    assert (existing / "meta.json").read_bytes() == before
    for bad, error in (
        ({"alpha": 1.5}, ValueError),
        ({"map": "no_such_map"}, FileNotFoundError),
        ({"collect.risk_weights": "[0,-1]"}, ValueError),
        ({"collect.n_agnets": 3}, ConfigError),
        ({"zero_risk": "sometimes"}, ValueError),
    ):
        out = tmp_path / "bad"
        with pytest.raises(error):
            _tiny("four_obstacles", out, **bad)
        assert not out.exists() and not list(tmp_path.glob(".bad*")), f"{bad} left files behind"


def test_generate_cli_and_seed_reproducibility(tmp_path) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    args = [
        "--config",
        str(REPO_ROOT / "configs/datasets/four_obstacles_tiny.yaml"),
        "collect.n_trajectories=30",
    ]
    assert generate_mod.main([*args, f"out={a}", "seed=5"]) == 0
    assert generate_mod.main([*args, f"out={b}", "seed=5"]) == 0
    ha = json.loads((a / "meta.json").read_text())["content_hash"]
    hb = json.loads((b / "meta.json").read_text())["content_hash"]
    assert ha == hb
    assert generate_mod.main([*args, f"out={a}", "seed=6", "overwrite=true"]) == 0
    assert json.loads((a / "meta.json").read_text())["content_hash"] != ha
    assert generate_mod.main([*args, f"out={a}"]) == 2, "exists: refused with an error code"
    assert generate_mod.main([*args, f"out={tmp_path / 'c'}", "alpha=0"]) == 2
    assert not (tmp_path / "c").exists()


def test_plot_writes_a_png(datasets, tmp_path, capsys) -> None:
    out = tmp_path / "fig.png"
    assert plot_mod.main([str(datasets["contour"]), f"out={out}", "n_per_level=5"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    summary = json.loads(capsys.readouterr().out)
    assert len(summary["levels"]) == 4
    assert plot_mod.main([f"out={out}"]) == 2  # no dataset given
    with pytest.raises(ConfigError):
        plot_mod._main([str(datasets["contour"]), "n_per_levle=3"])
    assert np.isfinite([r["mean_cost"] for r in summary["levels"]]).all()
    assert plot_mod.main(["--help"]) == 0  # help, not "no dataset directory at --help"
    assert "usage: datasets/plot.py DATASET_DIR" in capsys.readouterr().out


def test_scaler_from_a_checkpoint_or_dataset_labels_on_its_scale(tmp_path, datasets) -> None:
    from momo_rl.checkpoint import save_checkpoint

    source = datasets["four_obstacles"]
    fitted = json.loads((source / "meta.json").read_text())["scaler"]
    ckpt = tmp_path / "momo.pt"
    save_checkpoint(ckpt, kind="representation", step=1, config={}, state={}, scaler=fitted)
    for origin in (ckpt, source):
        out = _tiny("four_obstacles", tmp_path / f"from_{origin.name}", seed=3, scaler_from=origin)
        meta = json.loads((out / "meta.json").read_text())
        assert meta["scaler"] == fitted and meta["generator"]["scaler_from"] == str(origin)
    own = _tiny("four_obstacles", tmp_path / "own", seed=3)  # same data, its own fit: other labels
    assert json.loads((own / "meta.json").read_text())["scaler"] != fitted
    save_checkpoint(tmp_path / "bare.pt", kind="tracker", step=1, config={}, state={})
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    for bad, message in ((tmp_path / "nothing.pt", "no such checkpoint"), (tmp_path / "bare.pt", "no fitted"),
                         (tmp_path / "junk.pt", "junk.pt")):
        with pytest.raises((ValueError, FileNotFoundError), match=message):
            _tiny("four_obstacles", tmp_path / "bad", scaler_from=bad)
        assert not (tmp_path / "bad").exists()
    with pytest.raises(ValueError, match="alpha"):
        _tiny("four_obstacles", tmp_path / "bad", scaler_from=source, alpha=0.8)
