"""What ``evaluate`` accepts: the typed :class:`EvaluateConfig` and the checks of its values.

The command's flags (``momo_rl.evaluation.cli``) are a thin layer over this dataclass; ``--config FILE``
and dotted ``key=value`` overrides set the same fields (``momo_rl.config``). A key is its flag's name with
``_`` for ``-`` (``--max-support 500`` is ``max_support=500``), except:

* ``--no-verify`` is ``verify=false``;
* the closed-loop flags live under ``closed_loop.``: ``--closed-loop`` is ``closed_loop.enabled=true``,
  ``--tracker`` ``closed_loop.tracker``, ``--layers`` ``closed_loop.layers``, ``--closed-loop-methods``
  ``closed_loop.methods`` (both lists: ``closed_loop.layers=[none]``), ``--max-steps``
  ``closed_loop.max_steps`` and so on for the rollout flags.

Nothing here imports torch: a bad value is answered before seconds of imports.
"""

from __future__ import annotations

import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from momo_rl.config import CONFIG_DIR, ConfigError
from momo_rl.preference import check_delta

# GraphConfig.edge_cost's choices (momo_rl.planning.support_graph.EDGE_COSTS, which imports torch; a test
# checks the two agree)
GRAPH_EDGE_COSTS = ("energy", "softmax")

DECODERS = ("exact", "viterbi")  # --decode: momo_rl.planning.planner.LatentPlanner's decode modes
# --planner: the latent chain's posterior mean, decoded (the paper), or the cheapest chain of support states
# under the model at Δ (momo_rl.planning.support_graph); the second applies to MoMo and IvI only
PLANNERS = ("gauss_markov", "support_graph")
# Without --planner: the support graph on Point maps, where it moves the route and the path risk with Δ
# (docs/experiments.md, "Planning over the support graph"); the latent chain on the other environments,
# where the graph is unmeasured, and wherever a decoding flag asks for the chain's own decoding.
POINT_DEFAULT_PLANNER = "support_graph"

DEFAULT_RANGE_POINTS = 11
# the RolloutConfig fields the closed-loop flags may set (momo_rl.evaluation.rollouts)
ROLLOUT_FIELDS = ("switch_radius", "waypoint_steps", "goal_radius", "max_steps", "lookahead")


class EvaluationError(ConfigError):
    """Bad input to ``evaluate``: printed as one clear line, exit status 2."""


def check_decoding(decode: str, knn: int, viterbi_weight: float, planner: str | None = "gauss_markov",
                   max_support: int | None = None) -> None:
    """evaluate's decoding flags (also checked by scripts that pass them on), each error naming its flag
    (``planner`` None: not given, see :func:`resolve_planner`)."""
    if planner is not None and planner not in PLANNERS:
        raise EvaluationError(f"--planner must be one of {', '.join(PLANNERS)}, got {planner!r}")
    if planner == "support_graph" and uses_chain_decoding(decode, knn, viterbi_weight, max_support):
        raise EvaluationError("--planner support_graph plans over whole held-out trajectories and decodes "
                              "nothing: drop --decode, --knn, --viterbi-weight and --max-support")
    if knn < 1:
        raise EvaluationError(f"--knn must be >= 1, got {knn}")
    if decode not in DECODERS:
        raise EvaluationError(f"--decode must be one of {', '.join(DECODERS)}, got {decode!r}")
    if not (math.isfinite(viterbi_weight) and viterbi_weight >= 0):
        raise EvaluationError(f"--viterbi-weight must be a finite number >= 0, got {viterbi_weight}")


def uses_chain_decoding(decode: str, knn: int, viterbi_weight: float, max_support: int | None) -> bool:
    """Whether a decoding flag departs from its default: those flags tune the latent chain's decoding."""
    return decode != "exact" or knn != 1 or viterbi_weight != 0.0 or max_support is not None


def map_evaluate_config(map_name: str) -> Path | None:
    """``configs/evaluate/<map>.yaml``, a map's evaluate settings (``--config`` it; its support-graph cost,
    say), or None when the map has none. The scripts that evaluate a map pass it; evaluate alone does not
    read it, so a command line shows every file its numbers depend on."""
    path = CONFIG_DIR / "evaluate" / f"{map_name}.yaml"
    return path if path.is_file() else None


def resolve_planner(cfg: EvaluateConfig, point_map: bool) -> str:
    """``--planner`` as given, else the default: the support graph on a Point map unless a decoding flag
    asks for the latent chain, the latent chain elsewhere."""
    planner = cfg.planner
    if planner is None:
        chain = uses_chain_decoding(cfg.decode, cfg.knn, cfg.viterbi_weight, cfg.max_support)
        planner = POINT_DEFAULT_PLANNER if point_map and not chain else "gauss_markov"
    flags = cfg.graph_flags()
    if flags and planner != "support_graph":
        raise EvaluationError(f"{', '.join(flags)} (a flag or a --config key) applies to the support graph, "
                              "and this run plans by the latent chain: add --planner support_graph")
    return planner


def parse_deltas(spec: str) -> list[float]:
    """``"0.3"`` → [0.3]; ``"0,0.5,1"`` → [0, 0.5, 1]; ``"0..1"`` → 11 values; ``"0..1:21"`` → 21 values.

    Values are sorted; every value must be a number in [0, 1], and a repeated value is an error.
    """
    spec = spec.strip()

    def number(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise EvaluationError(f"--delta {spec!r}: {text.strip()!r} is not a number") from None
        try:
            check_delta(v)
        except ValueError as e:
            raise EvaluationError(f"--delta {spec!r}: {e}") from None
        return v

    if ".." in spec:
        lo_text, rest = spec.split("..", 1)
        hi_text, _, count_text = rest.partition(":")
        lo, hi = number(lo_text), number(hi_text)
        count = DEFAULT_RANGE_POINTS
        if count_text:
            try:
                count = int(count_text)
            except ValueError:
                raise EvaluationError(
                    f"--delta {spec!r}: the number of points {count_text!r} is not an int"
                ) from None
        if count < 2:
            raise EvaluationError(f"--delta {spec!r}: a range needs at least 2 points, got {count}")
        if not lo < hi:
            raise EvaluationError(f"--delta {spec!r}: a range needs start < end, got {lo} .. {hi}")
        values = np.linspace(lo, hi, count).tolist()
    else:
        parts = [p for p in spec.split(",")]
        if not spec or any(not p.strip() for p in parts):
            raise EvaluationError(
                f"--delta {spec!r}: expected a value, a list like 0,0.5,1 or a range like 0..1"
            )
        values = [number(p) for p in parts]
        if len({round(v, 10) for v in values}) < len(values):  # ρ would be NaN on a merged grid
            raise EvaluationError(f"--delta {spec!r}: a Δ value is repeated (give each value once)")
    return sorted({round(v, 10) for v in values})


def parse_named(items: Sequence[str]) -> list[tuple[str, str]]:
    """``["momo=runs/a", "ivi=runs/b"]`` → [("momo", "runs/a"), ("ivi", "runs/b")]."""
    out = []
    for item in items:
        name, sep, path = item.partition("=")
        if not sep or not name.strip() or not path.strip():
            raise EvaluationError(f"--checkpoints expects name=PATH entries, got {item!r}")
        if not re.fullmatch(r"[A-Za-z0-9_.-]+", name.strip()):
            raise EvaluationError(f"--checkpoints: method name {name!r} may only use letters, digits, _ . -")
        out.append((name.strip(), path.strip()))
    return out


def split_list(text: str) -> list[str]:
    """``"none, grid_detour"`` → ["none", "grid_detour"] (a comma-separated flag value as a config list)."""
    return [x.strip() for x in text.split(",") if x.strip()]


@dataclass
class ClosedLoopOptions:
    """``--closed-loop`` and its flags; the rollout values left None keep ``RolloutConfig``'s defaults."""

    enabled: bool = False  # --closed-loop: also execute the plans in the simulator
    tracker: list[str] = field(default_factory=list)  # --tracker [NAME=]PATH, repeatable; pd always runs
    # --layers; each environment runs those its world supports (Point maps: none, grid_detour; a spec with a
    # detour, e.g. the Drone: none, geometry_detour) and records why it skipped the others
    layers: list[str] = field(default_factory=lambda: ["none", "grid_detour", "geometry_detour"])
    methods: list[str] = field(default_factory=lambda: ["momo", "ivi", "retrieval"])  # --closed-loop-methods
    switch_radius: float | None = None  # metres: next waypoint inside this distance
    waypoint_steps: int | None = None  # next waypoint after this many steps on one
    goal_radius: float | None = None  # metres: success inside this distance of the goal
    max_steps: int | None = None  # step budget per rollout
    lookahead: float | None = None  # metres: a carrot at most this far towards the waypoint

    def rollout_values(self) -> dict[str, float | int]:
        """The rollout fields given (``RolloutConfig`` keeps its defaults for the others)."""
        return {name: getattr(self, name) for name in ROLLOUT_FIELDS if getattr(self, name) is not None}


@dataclass
class EvaluateConfig:
    """Every option of ``evaluate``, with the flags' defaults (the paper's protocol)."""

    checkpoint: list[str] = field(default_factory=list)  # --checkpoint PATH: named by its kind
    checkpoints: list[str] = field(default_factory=list)  # --checkpoints NAME=PATH (a repeated name: seeds)
    ivi: list[str] = field(default_factory=list)  # --ivi PATH: reference of the waypoint-SSE ratio
    dataset: str = ""  # required: dataset directory (its held-out split: decoding support and queries)
    map: str | None = None  # map name or YAML path (default: the dataset's metadata)
    delta: str = "0..1"  # 0.3 | 0,0.5,1 | 0..1 | 0..1:21
    queries: int = 100
    seed: int = 0  # of the query set and the bootstrap
    waypoints: int = 12  # per plan, as the paper
    knn: int = 1  # decode each waypoint to the mean of its k nearest (viterbi: its k candidates)
    decode: str = "exact"  # exact: nearest neighbour(s); viterbi: the chain most likely under A_Δ
    planner: str | None = None  # gauss_markov | support_graph (None: resolve_planner, per environment)
    viterbi_weight: float = 0.0  # viterbi: pull of each choice towards its own latent waypoint
    graph_contrast: float = 0.0  # support_graph: weight off each edge's Δ-free energy (GraphConfig.contrast)
    graph_excess_power: float = 1.0  # support_graph: GraphConfig.excess_power
    graph_edge_cost: str = "energy"  # support_graph: GraphConfig.edge_cost (energy | softmax)
    bootstrap: int = 1000  # resamples for the CIs
    max_support: int | None = None  # decode among a seeded subset of N held-out states (None: all)
    plot_queries: int = 4
    routes: str | None = None  # route YAML (default: configs/routes/<map>.yaml when it exists; none: off)
    device: str = "cpu"
    threads: int | None = None  # torch CPU threads (None: torch's choice)
    verify: bool = True  # re-hash the dataset files (--no-verify: false)
    out: str = ""  # required: output directory (refused if it exists)
    overwrite: bool = False
    closed_loop: ClosedLoopOptions = field(default_factory=ClosedLoopOptions)

    def graph_flags(self) -> list[str]:
        """The support-graph flags given away from their defaults (they need that planner)."""
        given = {"--graph-contrast": self.graph_contrast != 0.0,
                 "--graph-excess-power": self.graph_excess_power != 1.0,
                 "--graph-edge-cost": self.graph_edge_cost != "energy"}
        return [flag for flag, on in given.items() if on]

    def graph_options(self) -> dict[str, float | str]:
        """The support graph's GraphConfig fields that these flags set (``GraphConfig(**options)``)."""
        return {"contrast": self.graph_contrast, "excess_power": self.graph_excess_power,
                "edge_cost": self.graph_edge_cost}

    def validate(self) -> None:
        """Every check that needs no heavy import nor the file system's output folder (``EvaluationError``,
        worded by the flag)."""
        missing = [f"--{name}" for name in ("dataset", "out") if not getattr(self, name)]
        if missing:
            raise EvaluationError(f"the following arguments are required: {', '.join(missing)}")
        if not (self.checkpoint or self.checkpoints or self.ivi):
            raise EvaluationError(
                "give at least one checkpoint: --checkpoint PATH, --checkpoints NAME=PATH or --ivi PATH"
            )
        if self.max_support is not None and self.max_support < 1:
            raise EvaluationError(f"--max-support must be >= 1, got {self.max_support}")
        for name in ("queries", "waypoints", "bootstrap"):
            if getattr(self, name) < 1:
                raise EvaluationError(f"--{name} must be >= 1, got {getattr(self, name)}")
        check_decoding(self.decode, self.knn, self.viterbi_weight, self.planner, self.max_support)
        if not (math.isfinite(self.graph_contrast) and 0 <= self.graph_contrast < 1):
            raise EvaluationError(f"--graph-contrast must be a number in [0, 1), got {self.graph_contrast}")
        if not (math.isfinite(self.graph_excess_power) and self.graph_excess_power >= 1):
            raise EvaluationError(f"--graph-excess-power must be a finite number >= 1, "
                                  f"got {self.graph_excess_power}")
        if self.graph_edge_cost not in GRAPH_EDGE_COSTS:
            raise EvaluationError(f"--graph-edge-cost must be one of {', '.join(GRAPH_EDGE_COSTS)}, "
                                  f"got {self.graph_edge_cost!r}")
        graph_flags = self.graph_flags()
        if graph_flags and self.planner == "gauss_markov":
            raise EvaluationError(f"{', '.join(graph_flags)} applies to --planner support_graph only "
                                  "(as a flag or a --config key, e.g. of configs/evaluate/<map>.yaml)")
        if self.plot_queries < 0:
            raise EvaluationError(f"--plot-queries must be >= 0, got {self.plot_queries}")
        if self.map is not None and not Path(self.map).suffix and Path(self.map).is_dir():
            raise EvaluationError(f"--map {self.map} is a directory; give a map name or a map YAML file")
        parse_deltas(self.delta)
        parse_named(self.checkpoints)
