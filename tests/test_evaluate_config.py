"""``evaluate``'s config convention: flags, ``--config FILE`` and ``key=value`` make one EvaluateConfig."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from momo_rl.config import REPO_ROOT, ConfigError, to_dict
from momo_rl.evaluation.cli import main, parse_args
from momo_rl.evaluation.config import EvaluateConfig, EvaluationError, resolve_planner

FLAGS = ("--checkpoints momo=runs/a momo=runs/b --checkpoint runs/c.pt --ivi runs/ivi --dataset data/x "
         "--map four_obstacles --delta 0,0.5,1 --queries 30 --seed 2 --waypoints 8 --knn 3 --bootstrap 50 "
         "--decode viterbi --viterbi-weight 0.5 --max-support 500 --plot-queries 0 --routes none "
         "--device cpu --threads 1 --no-verify --out o "
         "--overwrite --closed-loop --tracker sac=runs/t --layers none --closed-loop-methods momo,ivi "
         "--switch-radius 0.2 --waypoint-steps 40 --goal-radius 0.1 --max-steps 150 --lookahead 0.3")

YAML = """\
checkpoints: [momo=runs/a, momo=runs/b]
checkpoint: [runs/c.pt]
ivi: [runs/ivi]
dataset: data/x
map: four_obstacles
delta: 0,0.5,1
queries: 30
seed: 2
waypoints: 8
knn: 3
decode: viterbi
viterbi_weight: 0.5
bootstrap: 50
max_support: 500
routes: none
device: cpu
threads: 1
verify: false
overwrite: true
closed_loop:
  enabled: true
  tracker: [sac=runs/t]
  layers: [none]
  methods: [momo, ivi]
  switch_radius: 0.2
  waypoint_steps: 40
  goal_radius: 0.1
"""
OVERRIDES = ["plot_queries=0", "out=o", "closed_loop.max_steps=150", "closed_loop.lookahead=0.3"]


def write(path: Path, text: str) -> str:
    path.write_text(text)
    return str(path)


def test_config_file_and_overrides_make_the_flags_config(tmp_path) -> None:
    from_flags = parse_args(FLAGS.split())
    from_file = parse_args(["--config", write(tmp_path / "e.yaml", YAML), *OVERRIDES])
    assert from_file == from_flags
    assert from_flags.closed_loop.layers == ["none"] and from_flags.closed_loop.methods == ["momo", "ivi"]
    assert from_flags.verify is False and from_flags.closed_loop.rollout_values()["max_steps"] == 150
    # no flag, no key: the dataclass's defaults, which are the flags' documented ones
    defaults = parse_args(["--checkpoint", "a", "--dataset", "d", "--out", "o"])
    assert to_dict(defaults) == to_dict(EvaluateConfig(checkpoint=["a"], dataset="d", out="o"))
    paper = ("0..1", 100, 12, 1000)
    assert (defaults.delta, defaults.queries, defaults.waypoints, defaults.bootstrap) == paper
    assert defaults.closed_loop.layers == ["none", "grid_detour", "geometry_detour"]
    assert defaults.closed_loop.enabled is False


def test_precedence_defaults_files_overrides_flags(tmp_path) -> None:
    first = write(tmp_path / "a.yaml", "queries: 10\nseed: 1\nwaypoints: 5\nknn: 2\n")
    second = write(tmp_path / "b.yaml", "queries: 20\nseed: 2\nwaypoints: 6\n")
    cfg = parse_args(["--config", first, "--config", second, "seed=3", "waypoints=7", "--waypoints", "9",
                      "--checkpoint", "a", "--dataset", "d", "--out", "o"])
    assert (cfg.knn, cfg.queries, cfg.seed, cfg.waypoints) == (2, 20, 3, 9)
    # a flag replaces a list key, and a key=value after a single-value flag is still an override
    cfg = parse_args(["--config", write(tmp_path / "c.yaml", "checkpoint: [x, y]\n"), "--checkpoint", "z",
                      "--tracker", "sac=t.pt", "bootstrap=7", "--dataset", "d", "--out", "o"])
    assert cfg.checkpoint == ["z"] and cfg.closed_loop.tracker == ["sac=t.pt"] and cfg.bootstrap == 7


@pytest.mark.parametrize("argv, key", [
    (["querys=3"], "querys"),
    (["closed_loop.max_step=3"], "closed_loop.max_step"),
])
def test_an_unknown_key_is_a_one_line_error_naming_it(tmp_path, capsys, argv, key) -> None:
    base = ["--checkpoint", "a", "--dataset", "d", "--out", str(tmp_path / "o")]
    with pytest.raises(ConfigError, match=f"'{key}'"):
        parse_args([*base, *argv])
    assert main([*base, *argv]) == 2
    err = capsys.readouterr().err
    assert err.startswith("evaluate: error:") and len(err.strip().splitlines()) == 1 and key in err
    in_file = write(tmp_path / "bad.yaml", f"{key.split('.')[0]}: 3\n" if "." not in key
                    else "closed_loop:\n  max_step: 3\n")
    assert main([*base, "--config", in_file]) == 2
    assert key in capsys.readouterr().err


@pytest.mark.parametrize("flag, key", [
    (["--queries", "0"], "queries=0"),
    (["--delta", "1.5"], "delta=1.5"),
    (["--delta", "0..2"], "delta=0..2"),
    (["--max-support", "0"], "max_support=0"),
    (["--plot-queries", "-1"], "plot_queries=-1"),
    (["--checkpoints", "momo:x"], "checkpoints=[momo:x]"),
    (["--decode", "beam"], "decode=beam"),
    (["--viterbi-weight", "-1"], "viterbi_weight=-1"),
    (["--viterbi-weight", "nan"], "viterbi_weight=nan"),
])
def test_a_bad_value_is_the_flags_error(tmp_path, capsys, flag, key) -> None:
    base = ["--checkpoint", "a", "--dataset", "d", "--out", str(tmp_path / "o")]
    assert main([*base, *flag]) == 2
    by_flag = capsys.readouterr().err
    assert main([*base, key]) == 2
    assert capsys.readouterr().err == by_flag
    assert by_flag.startswith("evaluate: error: --") and len(by_flag.strip().splitlines()) == 1
    with pytest.raises(EvaluationError):  # the same exception type as a run() on a bad config
        parse_args([*base, key])
    assert not (tmp_path / "o").exists()


def test_missing_required_options_and_help(capsys) -> None:
    assert main(["--checkpoint", "a"]) == 2
    assert "required: --dataset, --out" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    shown = capsys.readouterr().out
    assert "--max-support" in shown and "closed_loop:" in shown and "--config FILE" in shown


def test_a_bad_key_is_answered_before_torch_is_imported(tmp_path) -> None:
    argv = ["--checkpoint", "a", "--dataset", "d", "--out", str(tmp_path / "o"), "querys=1"]
    code = (f"import sys; from momo_rl.evaluation.cli import main; rc = main({argv!r}); "
            "assert rc == 2 and 'torch' not in sys.modules, (rc, 'torch' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO_ROOT, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert "'querys'" in done.stderr


@pytest.mark.parametrize(
    ("options", "point_map", "planner"),
    [
        ({}, True, "support_graph"),  # Point maps: the graph, where it is measured to move the route
        ({}, False, "gauss_markov"),  # other environments: the latent chain
        ({"knn": 8}, True, "gauss_markov"),  # a decoding flag tunes the chain's decoding: the chain
        ({"decode": "viterbi"}, True, "gauss_markov"),
        ({"max_support": 100}, True, "gauss_markov"),
        ({"planner": "gauss_markov"}, True, "gauss_markov"),  # an explicit --planner wins
        ({"planner": "support_graph"}, False, "support_graph"),
    ],
)
def test_the_default_planner_follows_the_environment(options, point_map, planner) -> None:
    cfg = EvaluateConfig(dataset="d", out="o", checkpoint=["c"], **options)
    cfg.validate()
    assert resolve_planner(cfg, point_map) == planner


def test_graph_contrast_is_checked_and_belongs_to_the_support_graph() -> None:
    for bad in (1.0, -0.1, float("nan")):
        with pytest.raises(EvaluationError, match="--graph-contrast must be a number in"):
            EvaluateConfig(dataset="d", out="o", checkpoint=["c"], graph_contrast=bad).validate()
    with pytest.raises(EvaluationError, match="support_graph only"):
        EvaluateConfig(dataset="d", out="o", checkpoint=["c"], planner="gauss_markov",
                       graph_contrast=0.5).validate()
    cfg = EvaluateConfig(dataset="d", out="o", checkpoint=["c"], graph_contrast=0.5)
    assert resolve_planner(cfg, point_map=True) == "support_graph"
    with pytest.raises(EvaluationError, match="add --planner support_graph"):
        resolve_planner(cfg, point_map=False)  # the latent chain would ignore it: refused
    with pytest.raises(EvaluationError, match="add --planner support_graph"):
        resolve_planner(EvaluateConfig(dataset="d", out="o", checkpoint=["c"], graph_contrast=0.5, knn=4),
                        point_map=True)


def test_graph_excess_power_and_edge_cost_are_checked_and_belong_to_the_support_graph() -> None:
    from momo_rl.evaluation.config import GRAPH_EDGE_COSTS
    from momo_rl.planning.support_graph import EDGE_COSTS, GraphConfig

    assert GRAPH_EDGE_COSTS == EDGE_COSTS
    for bad in (0.5, float("inf"), float("nan")):
        with pytest.raises(EvaluationError, match="--graph-excess-power must be a finite number >= 1"):
            EvaluateConfig(dataset="d", out="o", checkpoint=["c"], graph_excess_power=bad).validate()
    with pytest.raises(EvaluationError, match="--graph-edge-cost must be one of energy, softmax"):
        EvaluateConfig(dataset="d", out="o", checkpoint=["c"], graph_edge_cost="sum").validate()
    with pytest.raises(EvaluationError, match="--graph-edge-cost applies to --planner support_graph only"):
        EvaluateConfig(dataset="d", out="o", checkpoint=["c"], planner="gauss_markov",
                       graph_edge_cost="softmax").validate()
    cfg = EvaluateConfig(dataset="d", out="o", checkpoint=["c"], graph_excess_power=2.0,
                         graph_edge_cost="softmax")
    cfg.validate()
    assert cfg.graph_flags() == ["--graph-excess-power", "--graph-edge-cost"]
    GraphConfig(**cfg.graph_options()).validate()  # every option is a GraphConfig field
    named = r"--graph-excess-power, --graph-edge-cost \(a flag or a --config key\) applies to the"
    with pytest.raises(EvaluationError, match=named):
        resolve_planner(cfg, point_map=False)
    assert EvaluateConfig(dataset="d", out="o", checkpoint=["c"]).graph_flags() == []


def test_a_map_config_with_graph_settings_is_refused_off_the_support_graph_naming_the_file_kind() -> None:
    """``configs/evaluate/apartment.yaml`` sets support-graph keys; with ``--planner gauss_markov`` the error
    says they may come from a ``--config`` file, since the user typed no graph flag."""
    from momo_rl.config import load_config
    from momo_rl.evaluation.config import map_evaluate_config

    path = map_evaluate_config("apartment")
    keys = ["dataset=d", "out=o", "checkpoint=[c]", "planner=gauss_markov"]
    with pytest.raises(EvaluationError, match=r"--graph-contrast.*--config key"):
        load_config(EvaluateConfig, [path], keys).validate()
