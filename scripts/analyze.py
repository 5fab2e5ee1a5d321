"""Deformation analysis of a trained representation on held-out states (``momo_rl.analysis``).

    python scripts/analyze.py --checkpoint checkpoints/point/four_obstacles/momo.pt \\
        --dataset data/four_obstacles --out results/point/four_obstacles

writes ``OUT/analysis.json`` (deltas, knn_overlap, distance_spearman, procrustes, film_norm_by_delta,
transition_fro_by_delta, latent_mean_square_by_delta, protocol, command) and ``OUT/analysis.png``.
``--routes MAP|FILE`` adds ``passages``: the critic's log-ratios of the route file's gate crossings at
each Δ (``momo_rl.passages``); with ``--route-margins`` also ``route_margins``: what each route of the
route queries costs the support-graph planner per Δ (``--graph-contrast C``, ``--graph-excess-power p``,
``--graph-edge-cost energy|softmax``). An existing analysis.json is
kept unless ``--overwrite``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

REPO_ROOT = Path(__file__).resolve().parent.parent

from momo_rl.analysis import AnalysisProtocol, analyze, plot_analysis  # noqa: E402
from momo_rl.checkpoint import CheckpointError, load_representation  # noqa: E402
from momo_rl.config import flag_parser, git_commit, parse_command_line  # noqa: E402
from momo_rl.data.dataset import load_dataset  # noqa: E402
from momo_rl.envs.maps import load_map  # noqa: E402
from momo_rl.evaluation.cli import parse_deltas  # noqa: E402
from momo_rl.evaluation.paths import map_geometry  # noqa: E402
from momo_rl.evaluation.routes import load_routes, sample_route_queries  # noqa: E402
from momo_rl.io import atomic_write_json  # noqa: E402
from momo_rl.passages import KINDS, PassageProtocol, passage_log_ratios, route_margins  # noqa: E402
from momo_rl.planning.support_graph import EDGE_COSTS, GraphConfig, GraphPlanner  # noqa: E402

SPLITS = ("held", "train")


@dataclass
class AnalyzeConfig:
    """The script's options (``--config FILE``, ``key=value`` or the flags, which win over both)."""

    checkpoint: str = ""  # required: representation checkpoint (file or run directory)
    dataset: str = ""  # required: dataset directory (its held-out split is analysed)
    out: str = ""  # required: output directory for analysis.json and analysis.png
    split: str = "held"  # held | train
    delta: str = "0..1"  # 0,0.5,1 | 0..1 | 0..1:21
    states: int = 2000  # size of the seeded state subset
    k: int = 10  # neighbours per state for the kNN overlap
    pairs: int = 200_000  # state pairs for the distance Spearman rho
    seed: int = 0
    # passage log-ratios (momo_rl.passages) of a route file's families: a map name or a YAML path; "" = off
    routes: str = ""
    passage_offset: int = 10  # steps either side of a gate crossing
    # also each route's least path energy under the support-graph planner (momo_rl.passages.route_margins)
    # on the route queries of --routes, the split as the support; at this GraphConfig.contrast
    route_margins: bool = False
    graph_contrast: float = 0.0
    graph_excess_power: float = 1.0  # GraphConfig.excess_power of that planner
    graph_edge_cost: str = "energy"  # GraphConfig.edge_cost of that planner
    threads: int = 1
    overwrite: bool = False

    def validate(self) -> None:
        missing = [f"--{name}" for name in ("checkpoint", "dataset", "out") if not getattr(self, name)]
        if missing:
            raise ValueError(f"the following arguments are required: {', '.join(missing)}")
        if self.split not in SPLITS:
            raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {self.split!r}")
        if self.route_margins and not self.routes:
            raise ValueError("--route-margins needs --routes MAP|FILE (the route queries it prices)")
        self.graph_config().validate()

    def graph_config(self) -> GraphConfig:
        return GraphConfig(contrast=self.graph_contrast, excess_power=self.graph_excess_power,
                           edge_cost=self.graph_edge_cost)


def build_parser() -> argparse.ArgumentParser:
    """The flags: a thin layer over :class:`AnalyzeConfig` (only the flags given are set)."""
    p = flag_parser(AnalyzeConfig, __doc__)
    p.add_argument("--checkpoint", help="required: representation checkpoint (file or run directory)")
    p.add_argument("--dataset", help="required: dataset directory (its held-out split is analysed)")
    p.add_argument("--out", help="required: output directory for analysis.json and analysis.png")
    p.add_argument("--split", choices=SPLITS, help="default held")
    p.add_argument("--delta", metavar="SPEC", help="0,0.5,1 | 0..1 | 0..1:21 (default 0..1)")
    p.add_argument("--states", type=int, help="size of the seeded state subset (default 2000)")
    p.add_argument("--k", type=int, help="neighbours per state for the kNN overlap (default 10)")
    p.add_argument("--pairs", type=int, help="state pairs for the distance Spearman ρ (default 200000)")
    p.add_argument("--seed", type=int, help="default 0")
    p.add_argument("--routes", metavar="MAP|FILE",
                   help="also the critic's log-ratios of this route file's gate crossings (default: off)")
    p.add_argument("--passage-offset", type=int, dest="passage_offset",
                   help="steps either side of a gate crossing (default 10)")
    p.add_argument("--route-margins", action="store_true", dest="route_margins",
                   help="also price each route of the --routes queries under the support-graph planner")
    p.add_argument("--graph-contrast", type=float, dest="graph_contrast",
                   help="GraphConfig.contrast of that planner (default 0)")
    p.add_argument("--graph-excess-power", type=float, dest="graph_excess_power",
                   help="GraphConfig.excess_power of that planner (default 1)")
    p.add_argument("--graph-edge-cost", choices=EDGE_COSTS, dest="graph_edge_cost",
                   help="GraphConfig.edge_cost of that planner (default energy)")
    p.add_argument("--threads", type=int, help="default 1")
    p.add_argument("--overwrite", action="store_true")
    return p


def parse_args(argv: Sequence[str] | None) -> AnalyzeConfig:
    """The command line (flags, ``--config FILE``, ``key=value``) as a validated :class:`AnalyzeConfig`; an
    unknown key or a bad value is a one-line ``UsageExit`` (status 2)."""
    return parse_command_line(AnalyzeConfig, build_parser(), argv, lambda given: dict(vars(given)), "analyze")


def _passages(cfg: AnalyzeConfig, representation: torch.nn.Module, data: Any, obs: torch.Tensor,
              deltas: list[float]) -> list[dict[str, Any]] | None:
    """The passage log-ratios of every family of ``cfg.routes`` (None when off)."""
    if not cfg.routes:
        return None
    families = load_routes(cfg.routes)
    if not families:
        raise ValueError(f"--routes {cfg.routes}: no route file of that name (configs/routes/)")
    protocol = PassageProtocol(offset=cfg.passage_offset, seed=cfg.seed)
    traj = data.traj
    return [passage_log_ratios(representation, obs, traj["start"].numpy(),
                               traj["length"].numpy(), traj["delta"].numpy(), family, deltas, protocol)
            for family in families]


def _route_margins(cfg: AnalyzeConfig, representation: torch.nn.Module, data: Any, obs: torch.Tensor,
                   deltas: list[float]) -> list[dict[str, Any]] | None:
    """Each route's least path energy per Δ under the support-graph planner (None when off)."""
    if not cfg.route_margins:
        return None
    map_name = data.meta.get("map")
    if not map_name:
        raise ValueError(f"--route-margins needs a Point map dataset; {cfg.dataset} records no map")
    queries = sample_route_queries(load_routes(cfg.routes), map_geometry(load_map(map_name)).clearance,
                                   seed=cfg.seed)
    planner = GraphPlanner(representation, obs, data.td["episode"].reshape(-1), config=cfg.graph_config())
    return [dict(entry, graph_contrast=cfg.graph_contrast, graph_excess_power=cfg.graph_excess_power,
                 graph_edge_cost=cfg.graph_edge_cost)
            for entry in route_margins(planner, queries, int(representation.obs_dim), deltas)]


def main(argv: list[str] | None = None) -> int:
    cfg = parse_args(argv)
    torch.set_num_threads(cfg.threads)
    out = Path(cfg.out)
    if (out / "analysis.json").exists() and not cfg.overwrite:
        print(f"error: {out / 'analysis.json'} exists (pass --overwrite to replace it)", file=sys.stderr)
        return 2
    try:
        protocol = AnalysisProtocol(n_states=cfg.states, k=cfg.k, n_pairs=cfg.pairs, seed=cfg.seed,
                                    deltas=tuple(parse_deltas(cfg.delta)))
        data = load_dataset(cfg.dataset, split=cfg.split)
        representation = load_representation(cfg.checkpoint, dataset=data)
        start = time.perf_counter()
        obs = data.td["observation"].float()  # one float copy of the split, for both analyses
        result = analyze(representation, obs, protocol)
        passages = _passages(cfg, representation, data, obs, list(protocol.deltas))
        margins = _route_margins(cfg, representation, data, obs, list(protocol.deltas))
    except (ValueError, OSError, CheckpointError) as e:  # bad arguments, data or checkpoint: one line
        print(f"error: {e}", file=sys.stderr)
        return 2
    result.protocol.update(checkpoint=cfg.checkpoint, dataset=cfg.dataset, split=cfg.split,
                           split_content_hash=data.content_hash, git_commit=git_commit(),
                           seconds=round(time.perf_counter() - start, 2))
    flags = argv if argv is not None else sys.argv[1:]
    command = " ".join(["python scripts/analyze.py", *flags])
    report = result.to_json(command)
    if passages is not None:
        report["passages"] = passages
    if margins is not None:
        report["route_margins"] = margins
    atomic_write_json(out / "analysis.json", report)
    plot_analysis(result, out / "analysis.png", title=f"{representation.kind}: {cfg.checkpoint}")
    far = len(result.deltas) - 1
    print(f"{representation.kind}: kNN overlap Δ0↔Δ{result.deltas[far]:g} {result.knn_overlap[0, far]:.3f}, "
          f"Spearman {result.distance_spearman[0, far]:.3f}, Procrustes {result.procrustes[0, far]:.3f}")
    for family in passages or []:
        for kind in KINDS:
            e = family[kind]
            contrast = f"contrast r(Δ1) − r(Δ0) {e['contrast']:+.2f} nats" if e["pairs"] else "no crossings"
            print(f"passages {family['family']}/{kind}: {e['pairs']} crossings, {contrast}")
        if "risky_minus_safe_contrast" in family:
            difference = family["risky_minus_safe_contrast"]
            print(f"passages {family['family']}: risky − safe contrast {difference:+.2f} nats")
    for family in margins or []:
        shares = zip(family["deltas"], family["safe_cheaper_share"])
        print(f"route margins {family['family']}: safe route the cheaper at Δ "
              + ", ".join(f"{d:g}: {share:.2f}" for d, share in shares))
    print(f"wrote {out / 'analysis.json'} and {out / 'analysis.png'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
