"""scripts/*.py: the flags are a thin layer over a config dataclass, so the flags, ``key=value`` and a
``--config`` file give the same config, and an unknown key is a one-line error naming it."""

from __future__ import annotations

import pytest
from omegaconf import OmegaConf

from momo_rl.config import ConfigError
from momo_rl.runs import load_script

# script, its parse function, flags, the same options as key=value
CASES = [
    ("scripts/analyze.py", "parse_args",
     ["--checkpoint", "c.pt", "--dataset", "d", "--out", "o", "--split", "train", "--states", "150",
      "--delta", "0,1", "--overwrite"],
     ["checkpoint=c.pt", "dataset=d", "out=o", "split=train", "states=150", "delta='0,1'", "overwrite=true"]),
    ("scripts/evaluate_trackers.py", "parse_args",
     ["--maps", "contour,apartment", "--episodes", "16", "--seed", "3", "--out", "t.json"],
     ["maps=[contour,apartment]", "episodes=16", "seed=3", "out=t.json"]),
    ("scripts/ship_checkpoints.py", "parse_args",
     ["--maps", "contour", "--runs-dir", "r", "--trackers-dir", "t", "--overwrite"],
     ["maps=[contour]", "runs_dir=r", "trackers_dir=t", "overwrite=true"]),
    ("scripts/drone_figures.py", "parse_args",
     ["--eval", "e", "--method", "ivi", "--seed-index", "1", "--queries", "2", "--no-rollouts"],
     ["eval=e", "method=ivi", "seed_index=1", "queries=2", "rollouts=false"]),
    ("scripts/behaviour_report.py", "parse_args",
     ["--maps", "contour,bypass", "--queries", "10", "--bootstrap", "20", "--collect-only"],
     ["maps=[contour,bypass]", "queries=10", "bootstrap=20", "collect_only=true"]),
    ("scripts/reproduce_point.py", "parse_args",
     ["--maps", "contour", "--methods", "momo,ivi_sa", "--seeds", "1,0", "--set", "steps=30", "batch_size=8",
      "--repr-config", "configs/repr/gpu.yaml", "--tracker-set", "steps=10", "--closed-loop", "--no-progress",
      "--dataset-size", "tiny", "--dry-run"],
     ["maps=[contour]", "methods=[momo,ivi_sa]", "seeds=[0,1]", "set=[steps=30,batch_size=8]",
      "repr_config=[configs/repr/gpu.yaml]", "tracker_set=[steps=10]", "closed_loop=true", "progress=false",
      "dataset_size=tiny", "dry_run=true"]),
    ("scripts/reproduce.py", "parse_drone",
     ["--methods", "momo", "--seeds", "2", "--queries", "7", "--no-figures", "--figure-queries", "2",
      "--runs-dir", "r", "--eval-args", "--knn 2", "--decode", "exact", "--knn", "3"],
     ["methods=[momo]", "seeds=[2]", "queries=7", "figures=false", "figure_queries=2", "runs_dir=r",
      "eval_args='--knn 2'", "decode=exact", "knn=3"]),
]


def _parse(script: str, function: str):
    return getattr(load_script(script), function)


def _error(parse, argv: list[str]) -> str:
    """The message of the error ``parse`` answers ``argv`` with (a ConfigError or a SystemExit)."""
    with pytest.raises((ConfigError, SystemExit)) as info:
        parse(argv)
    return str(info.value)


@pytest.mark.parametrize(("script", "function", "flags", "keys"), CASES, ids=[c[0] for c in CASES])
def test_flags_keys_and_config_file_give_one_config(script, function, flags, keys, tmp_path):
    parse = _parse(script, function)
    from_flags = parse(flags)
    assert from_flags == parse(keys)
    config = tmp_path / "options.yaml"
    config.write_text(OmegaConf.to_yaml(OmegaConf.from_dotlist(keys)))
    assert from_flags == parse(["--config", str(config)])
    assert from_flags != type(from_flags)()  # the options changed something
    message = _error(parse, [*flags, "bogus_key=1"])
    assert "bogus_key" in message and "\n" not in message


def test_precedence_defaults_files_keys_flags(tmp_path):
    parse = _parse("scripts/reproduce_point.py", "parse_args")
    config = tmp_path / "a.yaml"
    config.write_text("queries: 3\neval_seed: 4\ndelta: '0,1'\n")
    cfg = parse(["--config", str(config), "queries=5", "eval_seed=6", "--queries", "7"])
    assert (cfg.queries, cfg.eval_seed, cfg.delta, cfg.data_dir) == (7, 6, "0,1", "data")


@pytest.mark.parametrize(("script", "function", "argv", "named"), [
    ("scripts/reproduce_point.py", "parse_args", ["data_workers=0"], "--data-workers"),
    ("scripts/reproduce_point.py", "parse_args", ["--seeds", "0,x"], "--seeds"),
    ("scripts/reproduce.py", "parse_drone", ["methods=[momo,dqn]"], "methods"),
    ("scripts/reproduce.py", "parse_drone", ["--decode", "nearest"], "--decode"),
    ("scripts/reproduce.py", "parse_drone", ["--viterbi-weight", "nan"], "--viterbi-weight"),
    ("scripts/drone_figures.py", "parse_args", ["--eval", "e", "queries=0"], "--queries"),
    ("scripts/evaluate_trackers.py", "parse_args", ["episodes=0"], "--episodes"),
    ("scripts/analyze.py", "parse_args", ["--checkpoint", "c"], "--dataset"),
])
def test_bad_values_are_one_line_errors_naming_the_option(script, function, argv, named):
    message = _error(_parse(script, function), argv)
    assert named in message and "\n" not in message


@pytest.mark.parametrize("script", sorted({case[0] for case in CASES}))
def test_a_bad_key_exits_with_status_2_and_one_line(script: str) -> None:
    import subprocess
    import sys

    from momo_rl.config import REPO_ROOT

    args = ["--env", "drone"] if script.endswith("/reproduce.py") else []
    done = subprocess.run([sys.executable, script, *args, "no_such_key=1"], cwd=REPO_ROOT,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "no_such_key" in lines[0] and "error" in lines[0]


def test_behaviour_report_evaluates_a_map_with_its_evaluate_config_and_lets_flags_win(tmp_path) -> None:
    """``configs/evaluate/<map>.yaml`` goes to evaluate as ``--config`` (apartment), none for a map without
    one, and a graph flag given to the script is passed after it, so it wins; one not given is not passed."""
    script = load_script("scripts/behaviour_report.py")
    found = {"momo": [tmp_path / "m.pt"]}
    apartment = script.evaluate_argv("apartment", found, tmp_path / "out", script.parse_args([]))
    assert apartment[apartment.index("--config") + 1].endswith("configs/evaluate/apartment.yaml")
    assert "--graph-contrast" not in apartment and "--graph-excess-power" not in apartment
    contour = script.evaluate_argv("contour", found, tmp_path / "out", script.parse_args([]))
    assert "--config" not in contour
    forced = script.evaluate_argv("apartment", found, tmp_path / "out",
                                  script.parse_args(["--graph-contrast", "0", "--graph-excess-power", "1"]))
    assert forced.index("--graph-contrast") > forced.index("--config")
    assert forced[forced.index("--graph-contrast") + 1] == "0.0"


def test_every_map_evaluate_config_is_a_valid_evaluate_config() -> None:
    """Each ``configs/evaluate/*.yaml`` loads into ``EvaluateConfig`` (no unknown key) and passes its
    checks."""
    from momo_rl.config import CONFIG_DIR, load_config
    from momo_rl.evaluation.config import EvaluateConfig, map_evaluate_config

    files = sorted((CONFIG_DIR / "evaluate").glob("*.yaml"))
    assert files and map_evaluate_config("apartment") in files and map_evaluate_config("moon") is None
    for path in files:
        cfg = load_config(EvaluateConfig, [path], ["dataset=d", "out=o", "checkpoint=[c]"])
        cfg.validate()
        assert cfg != EvaluateConfig(dataset="d", out="o", checkpoint=["c"])  # it sets something


def test_the_gpu_recipe_keeps_the_papers_loss_over_a_map_recipe_with_the_preference_term() -> None:
    from momo_rl.config import CONFIG_DIR, load_config

    config = load_script("train_repr.py").Config
    assert load_config(config, [CONFIG_DIR / "repr" / "apartment.yaml"], []).loss.preference_weight == 1.0
    recipes = [CONFIG_DIR / "repr" / "apartment.yaml", CONFIG_DIR / "repr" / "gpu.yaml"]
    stacked = load_config(config, recipes, [])
    assert stacked.loss.preference_weight == 0.0 and stacked.steps == 500_000
