"""Train a goal-conditioned SAC tracker on short-horizon goal reaching (closed-loop waypoint following).

    python train_tracker.py --config configs/tracker/point.yaml env.map=four_obstacles \
        steps=60000 device=cpu seed=0 out=runs/tracker/four_obstacles

K agents act in one batched env (``policies/goal_env.py``); a TorchRL ``Collector`` gathers
``frames_per_batch`` frames, they go into a HER replay buffer, and ``utd × frames`` SAC updates follow.
Every ``eval_every`` frames the deterministic policy is scored on a fixed set of random goals (success =
within ``env.success_radius`` within ``env.max_steps`` steps). The run directory gets ``metrics.csv``
(always), wandb offline logs (``wandb=true``), ``checkpoints/step_*.pt`` (full training state, atomic,
config inside; ``resume=true`` continues from the latest, replay buffer included), and ``tracker.pt``, the
final deterministic policy that ``evaluate --closed-loop`` loads.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import random
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torchrl.collectors import Collector
from tqdm import tqdm

from momo_rl.checkpoint import (
    capture_rng_state,
    check_compatible,
    checkpoint_path,
    latest_checkpoint,
    load_checkpoint,
    prune_checkpoints,
    restore_rng_state,
    save_checkpoint,
)
from momo_rl.config import parse_config, to_dict
from momo_rl.io import ExistsError, atomic_directory, atomic_write_json
from policies.goal_env import evaluate_goal_reaching, make_goal_env
from policies.sac import (
    TRACKER_KIND,
    DeterministicPolicy,
    SACAgent,
    TrackerConfig,
    make_her_buffer,
    prepare_for_replay,
)

# Keys a replay transition needs (the rest of the collector output is dropped to save memory).
REPLAY_KEYS = ["observation", "goal", "achieved_goal", "action",
               *[("next", k) for k in ("observation", "goal", "achieved_goal", "reward", "done", "terminated",
                                       "truncated", "segment_end")]]
# Settings that may change when a run is resumed: they do not change what is being learnt.
RESUMABLE = ["steps", "resume", "overwrite", "wandb", "device", "threads", "out", "eval_every",
             "eval_episodes", "checkpoint_every", "keep_checkpoints", "log_every", "target_success",
             "save_replay"]
CSV_FIELDS = ["frames", "updates", "wall_s", "loss_actor", "loss_qvalue", "alpha", "entropy", "train_success",
              "eval_success", "eval_steps", "eval_final_distance"]


class CsvLog:
    """One row per log event in ``metrics.csv``, appended across resumes; optional wandb mirror."""

    def __init__(self, path: Path, use_wandb: bool, cfg: TrackerConfig) -> None:
        new = not path.exists()
        self.file = path.open("a", newline="")
        self.writer = csv.DictWriter(self.file, fieldnames=CSV_FIELDS, extrasaction="ignore")
        if new:
            self.writer.writeheader()
        self.wandb = None
        if use_wandb:
            import wandb

            self.wandb = wandb.init(mode="offline", dir=str(path.parent), config=to_dict(cfg),
                                    project="momo-rl", name=f"tracker-{cfg.env.map}-s{cfg.seed}")

    def __call__(self, row: dict[str, float]) -> None:
        self.writer.writerow(row)
        self.file.flush()
        if self.wandb is not None:
            self.wandb.log(row, step=int(row["frames"]))

    def close(self) -> None:
        self.file.close()
        if self.wandb is not None:
            self.wandb.finish()


def main(argv: list[str] | None = None) -> dict[str, float]:
    cfg = parse_config(TrackerConfig, argv)
    torch.set_num_threads(cfg.threads)
    torch.set_flush_denormal(True)  # subnormals take the CPU's slow path (see train_repr.flush_denormal)
    device = torch.device(cfg.device)
    out = Path(cfg.out)

    # -- the run directory: resume from it, replace it, or refuse ------------------------------------
    resume_from = latest_checkpoint(out) if cfg.resume and out.exists() else None
    if resume_from is None and out.exists() and any(out.iterdir()):
        if not cfg.overwrite:
            raise ExistsError(f"{out} already exists: pass resume=true to continue it or overwrite=true")
        shutil.rmtree(out)
    out.mkdir(parents=True, exist_ok=True)

    random.seed(cfg.seed)
    np.random.seed(cfg.seed)  # noqa: NPY002 (seeds the legacy global state, which checkpoints capture)
    torch.manual_seed(cfg.seed)

    # -- env, agent, replay ---------------------------------------------------------------------------
    env = make_goal_env(cfg.env, cfg.num_envs, seed=cfg.seed, device=device)
    agent = SACAgent(env.obs_dim, env.action_dim, cfg.env.goal_index, cfg.sac, device=device)
    buffer = make_her_buffer(cfg.sac, cfg.env.success_radius, device=device)
    eval_cfg = dataclasses.replace(cfg.env, chain_goals=False)
    dims = {"obs_dim": env.obs_dim, "action_dim": env.action_dim, "goal_dim": env.goal_dim}

    frames, updates = 0, 0
    if resume_from is not None:
        ckpt = load_checkpoint(resume_from, map_location=device)
        check_compatible(ckpt, kind=TRACKER_KIND, config=to_dict(cfg), may_differ=RESUMABLE)
        agent.load_state_dict(ckpt.state["agent"])
        agent.load_optimizer_state(ckpt.state["optim"])
        frames, updates = ckpt.step, int(ckpt.extra["updates"])
        if (out / "replay").exists():
            buffer.loads(out / "replay")
        restore_rng_state(ckpt.rng)
        env.set_seed(cfg.seed + frames)
        print(f"resumed {resume_from} at {frames} frames ({len(buffer)} in replay)", file=sys.stderr)

    def save(step: int, last_eval: dict[str, float]) -> None:
        extra = {"dims": dims, "updates": updates, "eval": last_eval}
        if cfg.save_replay:
            with atomic_directory(out / "replay", overwrite=True) as tmp:
                buffer.dumps(tmp)
        save_checkpoint(checkpoint_path(out, step), kind=TRACKER_KIND, step=step, config=to_dict(cfg),
                        state={"agent": agent, "actor": agent.actor, "optim": agent.optimizer_state()},
                        rng=capture_rng_state(), extra=extra)
        prune_checkpoints(out, cfg.keep_checkpoints)

    def evaluate() -> dict[str, float]:
        return evaluate_goal_reaching(DeterministicPolicy(agent.actor), eval_cfg, cfg.eval_episodes,
                                      seed=cfg.seed + 1_000_003, device=device)

    if frames >= cfg.steps:
        raise ValueError(f"{resume_from} is already at {frames} >= steps={cfg.steps} frames: raise steps")

    # -- training loop ------------------------------------------------------------------------------
    collector = Collector(
        env, agent.actor, frames_per_batch=cfg.frames_per_batch, total_frames=cfg.steps - frames,
        init_random_frames=max(cfg.init_random_frames - frames, 0), device=device, storing_device=device,
        auto_register_policy_transforms=False,
    )
    log = CsvLog(out / "metrics.csv", cfg.wandb, cfg)
    start, last_eval, losses = time.perf_counter(), {}, {}

    def elapsed() -> float:
        return round(time.perf_counter() - start, 1)

    successes: list[float] = []
    bar = tqdm(total=cfg.steps, initial=frames, unit="frame", dynamic_ncols=True, disable=None)
    for batch in collector:
        buffer.extend(prepare_for_replay(batch).select(*REPLAY_KEYS))
        successes.append(batch.get(("next", "is_success")).float().mean().item())
        prev, frames = frames, frames + batch.numel()
        if frames >= cfg.init_random_frames and len(buffer) >= cfg.sac.batch_size:
            for _ in range(round(cfg.utd * batch.numel())):
                losses = agent.update(buffer.sample())
                updates += 1
        bar.update(batch.numel())

        def crossed(every: int, prev: int = prev, now: int = frames) -> bool:
            return every > 0 and now // every > prev // every

        row = None
        if crossed(cfg.eval_every) or frames >= cfg.steps:
            last_eval = evaluate()
            row = {f"eval_{k}": v for k, v in last_eval.items()}
            bar.set_postfix(success=f"{last_eval['success']:.3f}", alpha=f"{losses.get('alpha', 0):.3f}")
        if row is not None or crossed(cfg.log_every):
            row = {**(row or {}), **losses, "frames": frames, "updates": updates, "wall_s": elapsed(),
                   "train_success": float(np.mean(successes))}
            log(row)
            successes.clear()
        good_enough = cfg.target_success > 0 and last_eval.get("success", 0.0) >= cfg.target_success
        done = frames >= cfg.steps or good_enough
        if crossed(cfg.checkpoint_every) or done:
            save(frames, last_eval)
        if done:
            break
    collector.shutdown()
    bar.close()
    log.close()

    # -- the deliverable: a small deterministic tracker checkpoint ---------------------------------------
    final = {**last_eval, "frames": frames, "updates": updates, "wall_s": elapsed()}
    save_checkpoint(out / "tracker.pt", kind=TRACKER_KIND, step=frames, config=to_dict(cfg),
                    state={"actor": agent.actor}, extra={"dims": dims, "updates": updates, "eval": last_eval})
    atomic_write_json(out / "summary.json", final)
    print(json.dumps(final))
    return final


if __name__ == "__main__":
    main()
