"""Learning curve of the behaviour metrics: evaluate every kept checkpoint of one training run.

    python train_repr.py --config configs/repr/four_obstacles.yaml seed=0 steps=75000 \
        checkpoint_every=7500 keep_checkpoints=0 out_dir=runs/ablations/four_obstacles/curve-s0
    python scripts/learning_curve.py --run runs/ablations/four_obstacles/curve-s0 --name momo_s0 \
        --dataset data/four_obstacles --out results/point/learning_curves.json -- --queries 100 --threads 1

Each checkpoint ``step_*.pt`` of ``--run`` gets one ``evaluate`` (open loop, the map's route queries, every
argument after ``--`` passed on) into ``<eval-root>/step_<N>``; a finished one (its ``metrics.json``) is
reused, so the script can be rerun while the training is still writing checkpoints. Each point is the
method's behaviour row (the ablation table's keys: path-CVaR ρ with its CI, route change, safe and risky
route shares at Δ = 0 / 1, legs through obstacles, waypoint ρ) plus the step and the training's elapsed
seconds at that step (its ``metrics.csv``). The curve is merged into ``--out`` under ``<map>/<name>`` as
``{"command", "run", "evaluate_args", "points": [...]}`` and drawn next to it as ``<stem>_<map>_<name>.png``.
"""

from __future__ import annotations

import csv
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO_ROOT))
sys.path.insert(0, str(REPO_ROOT / "scripts"))

from ablation_table import variant_row  # noqa: E402

from momo_rl.checkpoint import list_checkpoints  # noqa: E402
from momo_rl.cli_errors import run_cli  # noqa: E402
from momo_rl.config import flag_parser, list_flags, parse_command_line  # noqa: E402
from momo_rl.evaluation import cli as evaluate_cli  # noqa: E402
from momo_rl.io import merge_json, read_json_to_merge  # noqa: E402


@dataclass
class LearningCurveConfig:
    run: str = ""  # train_repr run directory (kept step_*.pt checkpoints)
    name: str = ""  # the curve's name, e.g. momo_s0 or pref_w1_s0
    dataset: str = ""
    method: str = "momo"
    eval_root: str = ""  # evaluate outputs (default: <run>/eval)
    out: str = "results/point/learning_curves.json"

    def validate(self) -> None:
        if not (self.run and self.name and self.dataset):
            raise ValueError("--run, --name and --dataset are required")
        if not Path(self.run).is_dir():
            raise ValueError(f"--run {self.run} is not a directory")
        if not (Path(self.dataset) / "meta.json").is_file():
            raise ValueError(f"--dataset {self.dataset} has no meta.json (not a generated dataset)")


def _f(v: float | None) -> str:
    return "—" if v is None else f"{v:.2f}"


def elapsed_by_step(run: Path) -> dict[int, float]:
    """Training seconds at each logged step (``metrics.csv``), summed over resumes (each restarts its clock
    at 0); empty when the run has no log."""
    log = run / "metrics.csv"
    if not log.is_file():
        return {}
    out, offset, last = {}, 0.0, 0.0
    with log.open() as f:
        for r in csv.DictReader(f):
            if not r.get("elapsed_s"):
                continue
            t = float(r["elapsed_s"])
            if t < last:  # a resumed segment
                offset += last
            out[int(r["step"])], last = offset + t, t
    return out


def evaluate_checkpoint(ckpt: Path, out: Path, method: str, dataset: str, extra: Sequence[str]) -> Path:
    """One ``evaluate`` of one checkpoint into ``out``, unless ``out/metrics.json`` already exists."""
    if not (out / "metrics.json").is_file():
        argv = ["--checkpoints", f"{method}={ckpt}", "--dataset", dataset, "--out", str(out), "--overwrite",
                *extra]
        if evaluate_cli.main(argv) != 0:
            raise RuntimeError(f"evaluate failed on {ckpt}")
    return out


def curve_points(run: Path, eval_root: Path, method: str, dataset: str, extra: Sequence[str]
                 ) -> list[dict[str, Any]]:
    checkpoints = list_checkpoints(run)
    if not checkpoints:
        raise ValueError(f"{run} holds no step_*.pt checkpoint (train with keep_checkpoints=0)")
    elapsed = elapsed_by_step(run)
    points = []
    for step, ckpt in checkpoints:
        if step == 0:
            continue
        done = evaluate_checkpoint(ckpt, eval_root / f"step_{step}", method, dataset, extra)
        row = variant_row(done, method)
        logged = [s for s in elapsed if s <= step]  # a stopped run's last checkpoint falls between log rows
        points.append({"step": step, "train_elapsed_s": elapsed[max(logged)] if logged else None, **row})
        print(f"step {step}: path-CVaR rho {_f(row['path_cvar_rho'])}, route change "
              f"{_f(row['route_change_frac'])}, safe at 0 {_f((row['safe_route_frac'] or {}).get('0'))}")
    return points


def plot(points: list[dict[str, Any]], title: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def value(v: float | None) -> float:  # an undefined ρ (a flat curve) is a gap in the line
        return float("nan") if v is None else v

    steps = [p["step"] for p in points]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.6))
    ci = [p["path_cvar_rho_ci"] or (None, None) for p in points]
    a.plot(steps, [value(p["path_cvar_rho"]) for p in points], "o-", label="path-CVaR ρ (CI over queries)")
    a.fill_between(steps, [value(c[0]) for c in ci], [value(c[1]) for c in ci], alpha=0.2)
    a.plot(steps, [value(p["waypoint_rho"]) for p in points], "s--", label="waypoint ρ")
    a.set(xlabel="training step", ylabel="Spearman(Δ, cost)", ylim=(-1, 1))
    a.legend()
    b.plot(steps, [value(p["route_change_frac"]) for p in points], "o-", label="route change Δ 0 ↔ 1")
    b.plot(steps, [value((p["safe_route_frac"] or {}).get("0")) for p in points], "s-",
           label="safe route at Δ = 0")
    b.plot(steps, [value((p["risky_route_frac"] or {}).get("1")) for p in points], "^-",
           label="risky route at Δ = 1")
    b.set(xlabel="training step", ylabel="share of route queries", ylim=(0, 1))
    b.legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    cut = argv.index("--") if "--" in argv else len(argv)
    own, extra = argv[:cut], argv[cut + 1:]  # after "--": evaluate's own arguments
    parser = flag_parser(LearningCurveConfig, __doc__, prog="learning_curve.py")
    for flag in ("--run", "--name", "--dataset", "--method", "--eval-root", "--out"):
        parser.add_argument(flag)
    cfg = parse_command_line(LearningCurveConfig, parser, own, list_flags(), "learning_curve")
    run, out = Path(cfg.run), Path(cfg.out)
    read_json_to_merge(out)  # refuse a corrupt --out before the evaluations, not after them
    map_name = json.loads((Path(cfg.dataset) / "meta.json").read_text())["map"]
    points = curve_points(run, Path(cfg.eval_root or run / "eval"), cfg.method, cfg.dataset, extra)
    merge_json(out, (map_name, cfg.name), {
        "command": "python scripts/learning_curve.py " + " ".join(argv), "run": str(run),
        "evaluate_args": extra, "points": points})
    figure = out.with_name(f"{out.stem}_{map_name}_{cfg.name}.png")
    plot(points, f"{map_name}: {cfg.name}", figure)
    print(f"wrote {out} and {figure}")
    return 0


if __name__ == "__main__":
    sys.exit(run_cli(main, user_errors=(ValueError,)))  # every ValueError: bad input
