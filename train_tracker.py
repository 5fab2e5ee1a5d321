"""Train a goal-conditioned SAC tracker on short-horizon goal reaching (closed-loop waypoint following).

    python train_tracker.py --config configs/tracker/point.yaml env.map=four_obstacles \
        steps=60000 device=cpu seed=0 out=runs/tracker/four_obstacles

K agents act in one batched env (``policies/goal_env.py``); a TorchRL ``Collector`` gathers
``frames_per_batch`` frames, they go into a HER replay buffer, and ``utd × frames`` SAC updates follow.
Every ``eval_every`` frames the deterministic policy is scored on a fixed set of random goals (success =
within ``env.success_radius`` within ``env.max_steps`` steps). The run directory gets ``metrics.csv``
(always), wandb offline logs (``wandb=true``), ``checkpoints/step_*.pt`` (full training state, atomic,
config inside), ``replay/step_*`` (the replay buffer at that checkpoint) and ``tracker.pt``, the final
deterministic policy that ``evaluate --closed-loop`` loads.

``resume=true`` continues from the latest checkpoint whose replay buffer was saved, and ends bitwise
where the uninterrupted run at the same seed ends: a checkpoint holds the networks, optimisers, every RNG
(python, numpy, torch, the env's goal sampler), the MuJoCo state, the env's goals and counters, the
collector's frame count and carried step, and the replay buffer. A second writer of the same ``out`` is
refused at once; ``overwrite=true`` replaces only a directory this script made.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
import sys
import time
from pathlib import Path
from typing import Any

from momo_rl import runs  # run directory, seeding, metrics log (shared with train_repr)
from momo_rl.cli_errors import UserError, run_cli
from momo_rl.config import check_memory, parse_config, to_dict
from momo_rl.io import atomic_directory, atomic_write_json, check_output_path, hold_lock, remove_temporaries
from policies.tracker_config import TrackerConfig

PROGRAM = "train_tracker"
# What train_tracker writes in its run directory (overwrite=true deletes only these)
RUN_FILES = ("metrics.csv", "checkpoints/*", "replay/*", "tracker.pt", "summary.json", "wandb/*")
# Keys a replay transition needs (the rest of the collector output is dropped to save memory).
REPLAY_KEYS = ["observation", "goal", "achieved_goal", "action",
               *[("next", k) for k in ("observation", "goal", "achieved_goal", "reward", "done", "terminated",
                                       "truncated", "segment_end")]]
# Settings that may change when a run is resumed: they do not change what is being learnt.
RESUMABLE = ["steps", "resume", "overwrite", "wandb", "device", "threads", "out", "eval_every",
             "eval_episodes", "checkpoint_every", "keep_checkpoints", "log_every", "target_success",
             "save_replay", "progress"]
CSV_FIELDS = ["frames", "updates", "wall_s", "loss_actor", "loss_qvalue", "alpha", "entropy", "train_success",
              "eval_success", "eval_steps", "eval_final_distance"]
REPLAY_BYTES_PER_FRAME = 1400  # measured ~1.3 kB per stored transition (Point, float32)


def open_log(out: Path, cfg: TrackerConfig, upto: int | None) -> runs.MetricsLog:
    """``metrics.csv``, appended across resumes (rows after ``upto`` frames, logged by a killed run after
    its last checkpoint, are dropped); an offline wandb mirror with ``wandb=true``."""
    wandb_run = None
    if cfg.wandb:
        wandb_run = runs.start_wandb(out, to_dict(cfg), project="momo-rl", mode="offline",
                                name=f"tracker-{cfg.env.map}-s{cfg.seed}")
    return runs.MetricsLog(out / "metrics.csv", CSV_FIELDS, "frames", upto, wandb_run=wandb_run,
                      extrasaction="ignore")


def replay_dir(out: Path, step: int) -> Path:
    return out / "replay" / f"step_{step:09d}"


def resume_point(out: Path, cfg: TrackerConfig) -> Path | None:
    """The checkpoint to resume from: the latest whose replay buffer is on disk (a kill between writing
    the buffer and the checkpoint leaves them out of step), else the latest; None: start fresh."""
    if not (cfg.resume and out.is_dir()):
        return None
    from momo_rl.checkpoint import list_checkpoints  # imports torch: only when there is something to resume

    found = list_checkpoints(out)
    for step, path in reversed(found):
        if not cfg.save_replay or replay_dir(out, step).is_dir():
            return path
    return found[-1][1] if found else None


def prepare_out(out: Path, cfg: TrackerConfig) -> Path | None:
    """Resume from, replace, or refuse the run directory (before any work); the checkpoint to resume."""
    check_output_path(out)
    resume_from = resume_point(out, cfg)
    if resume_from is None and runs.holds_run(out):
        runs.refuse_unless_overwrite(out, PROGRAM, cfg.overwrite, RUN_FILES,
                                     legacy=("checkpoints", "tracker.pt"))
    return resume_from


def check_resources(cfg: TrackerConfig) -> None:
    stored = min(cfg.sac.buffer_size, cfg.steps)
    check_memory(stored * REPLAY_BYTES_PER_FRAME, cfg.device, f"the replay buffer's {stored} frames",
                 "sac.buffer_size")


def main(argv: list[str] | None = None) -> dict[str, float]:
    """Train (or resume) a tracker as the command line says; returns the final summary."""
    cfg = parse_config(TrackerConfig, argv)
    check_resources(cfg)
    out = Path(cfg.out)
    check_output_path(out)
    with hold_lock(out):  # a second writer is refused here, at once
        resume_from = prepare_out(out, cfg)  # before the heavy imports: a refused run costs nothing
        return train(cfg, out, resume_from)


def train(cfg: TrackerConfig, out: Path, resume_from: Path | None) -> dict[str, float]:
    from momo_rl.checkpoint import check_compatible, load_checkpoint

    runs.configure_torch(cfg.threads, flush_denormal=True)
    ckpt = None
    if resume_from is not None:
        ckpt = load_checkpoint(resume_from, map_location=cfg.device)
        from policies.sac import TRACKER_KIND

        check_compatible(ckpt, kind=TRACKER_KIND, config=to_dict(cfg), may_differ=RESUMABLE)
        if ckpt.step >= cfg.steps:
            raise UserError(f"{resume_from} is already at {ckpt.step} >= steps={cfg.steps} frames",
                            f"raise steps above {ckpt.step} to train on")
    run = TrackerRun(cfg, out)  # builds the env first: a bad map fails before the directory exists
    if ckpt is None:
        runs.start_fresh(out, PROGRAM)  # prepare_out allowed replacing it: this program's own run
    else:
        remove_temporaries(out)  # a killed run's half-written checkpoint or replay buffer
        run.restore(ckpt, resume_from)
    return run.loop()


class TrackerRun:
    """The live training state (env, agent, replay, collector, counters) and its save / restore."""

    def __init__(self, cfg: TrackerConfig, out: Path) -> None:
        import numpy as np
        import torch
        from torchrl.collectors import Collector

        from policies.goal_env import make_goal_env
        from policies.sac import SACAgent, make_her_buffer

        self.cfg, self.out, self.device = cfg, out, torch.device(cfg.device)
        runs.seed_everything(cfg.seed)
        self.env = make_goal_env(cfg.env, cfg.num_envs, seed=cfg.seed, device=self.device)
        self.agent = SACAgent(self.env.obs_dim, self.env.action_dim, cfg.env.goal_index, cfg.sac,
                              device=self.device)
        self.buffer = make_her_buffer(cfg.sac, cfg.env.success_radius, device=self.device)
        self.dims = {"obs_dim": self.env.obs_dim, "action_dim": self.env.action_dim,
                     "goal_dim": self.env.goal_dim}
        # the same collector whether fresh or resumed: a resumed one gets its frame count back (restore)
        self.collector = Collector(
            self.env, self.agent.actor, frames_per_batch=cfg.frames_per_batch, total_frames=cfg.steps,
            init_random_frames=cfg.init_random_frames, device=self.device, storing_device=self.device,
            auto_register_policy_transforms=False,
        )
        self.frames, self.updates = 0, 0
        self.last_eval: dict[str, float] = {}
        self.successes: list[float] = []
        self.logged_upto: int | None = None
        self._np = np

    # -- checkpoints -------------------------------------------------------------------------------------

    def save(self) -> None:
        from momo_rl.checkpoint import capture_rng_state, checkpoint_path, list_checkpoints, prune_checkpoints
        from momo_rl.checkpoint import save_checkpoint as write
        from policies.sac import TRACKER_KIND

        cfg, out, step = self.cfg, self.out, self.frames
        if cfg.save_replay:  # first the buffer, then the checkpoint that names it (resume_point pairs them)
            with atomic_directory(replay_dir(out, step), overwrite=True) as tmp:
                self.buffer.dumps(tmp)
        collector = self.collector.state_dict()
        state = {"agent": self.agent, "actor": self.agent.actor, "optim": self.agent.optimizer_state(),
                 "env": self.env.snapshot(),
                 "collector": {"frames": collector["frames"], "iter": collector["iter"],
                               "traj_pool": collector.get("traj_pool", {}),
                               "carrier": self.collector._carrier.to_dict()}}
        extra = {"dims": self.dims, "updates": self.updates, "eval": self.last_eval,
                 "successes": list(self.successes)}
        write(checkpoint_path(out, step), kind=TRACKER_KIND, step=step, config=to_dict(cfg), state=state,
              rng=capture_rng_state(), extra=extra)
        prune_checkpoints(out, cfg.keep_checkpoints)
        # one buffer on disk, the latest checkpoint's (the previous one stays until this checkpoint exists)
        kept = {replay_dir(out, s) for s, _ in list_checkpoints(out)[-1:]}
        for old in (out / "replay").glob("step_*") if (out / "replay").is_dir() else ():
            if old not in kept:
                shutil.rmtree(old, ignore_errors=True)

    def restore(self, ckpt: Any, path: Path) -> None:
        """Put a checkpoint's training state back; the RNGs last (building the collector drew numbers)."""
        from tensordict import TensorDict

        from momo_rl.checkpoint import restore_rng_state

        self.agent.load_state_dict(ckpt.state["agent"])
        self.agent.load_optimizer_state(ckpt.state["optim"])
        self.frames, self.updates = ckpt.step, int(ckpt.extra["updates"])
        self.last_eval = dict(ckpt.extra.get("eval") or {})
        self.successes = list(ckpt.extra.get("successes") or [])
        self.logged_upto = ckpt.step
        replay = replay_dir(self.out, ckpt.step)
        legacy_replay = self.out / "replay"
        if replay.is_dir():
            self.buffer.loads(replay)
        elif self.cfg.save_replay and legacy_replay.is_dir() and not any(legacy_replay.glob("step_*")):
            self.buffer.loads(legacy_replay)  # the layout before replay/step_*: one buffer, maybe newer
        exact = replay.is_dir() and "env" in ckpt.state and "collector" in ckpt.state
        if "collector" in ckpt.state:
            saved = ckpt.state["collector"]
            self.collector.load_state_dict({"frames": saved["frames"], "iter": saved["iter"],
                                            "traj_pool": saved["traj_pool"] or None}, strict=False)
            pool = getattr(self.collector, "_traj_pool", None)
            if pool is not None and saved["traj_pool"]:  # load_state_dict drew fresh ids: undo that
                pool.load_state_dict(saved["traj_pool"])
            carrier = TensorDict(saved["carrier"], batch_size=self.env.batch_size, device=self.device)
            self.collector._carrier.update(carrier)
        else:
            self.collector.load_state_dict({"frames": ckpt.step, "iter": 0}, strict=False)
        if "env" in ckpt.state:
            self.env.restore(ckpt.state["env"])
        else:
            self.env.set_seed(self.cfg.seed + ckpt.step)
        restore_rng_state(ckpt.rng)
        note = "" if exact else " (inexact: this checkpoint lacks the env / collector / replay state)"
        print(f"resumed {path} at {self.frames} frames ({len(self.buffer)} in replay){note}", file=sys.stderr)

    # -- the loop ------------------------------------------------------------------------------------------

    def evaluate(self) -> dict[str, float]:
        from policies.goal_env import evaluate_goal_reaching
        from policies.sac import DeterministicPolicy

        eval_cfg = dataclasses.replace(self.cfg.env, chain_goals=False)
        return evaluate_goal_reaching(DeterministicPolicy(self.agent.actor), eval_cfg, self.cfg.eval_episodes,
                                      seed=self.cfg.seed + 1_000_003, device=self.device)

    def loop(self) -> dict[str, float]:
        from tqdm import tqdm

        cfg = self.cfg
        log = open_log(self.out, cfg, self.logged_upto)
        start, losses = time.perf_counter(), {}
        # a terminal gets a live bar; a log file a line every 30 s (progress=false: none)
        world = cfg.env.map if cfg.env.kind == "point" else cfg.env.kind
        bar = tqdm(total=cfg.steps, initial=self.frames, unit="frame", dynamic_ncols=True, file=sys.stderr,
                   disable=not cfg.progress, desc=f"tracker {world}",
                   mininterval=0.5 if sys.stderr.isatty() else 30.0)
        for batch in self.collector:
            losses = self.step(batch) or losses
            bar.update(batch.numel())
            prev = self.frames - batch.numel()

            def crossed(every: int, prev: int = prev, now: int = self.frames) -> bool:
                return every > 0 and now // every > prev // every

            row = None
            if crossed(cfg.eval_every) or self.frames >= cfg.steps:
                self.last_eval = self.evaluate()
                row = {f"eval_{k}": v for k, v in self.last_eval.items()}
                bar.set_postfix(success=f"{self.last_eval['success']:.3f}",
                                alpha=f"{losses.get('alpha', 0):.3f}")
            if row is not None or crossed(cfg.log_every):
                log({**(row or {}), **losses, "frames": self.frames, "updates": self.updates,
                     "wall_s": round(time.perf_counter() - start, 1),
                     "train_success": float(self._np.mean(self.successes))})
                self.successes.clear()
            good_enough = cfg.target_success > 0 and self.last_eval.get("success", 0.0) >= cfg.target_success
            done = self.frames >= cfg.steps or good_enough
            if crossed(cfg.checkpoint_every) or done:
                self.save()
            if done:
                break
        self.collector.shutdown()
        bar.close()
        log.close()
        return self.finish(round(time.perf_counter() - start, 1))

    def step(self, batch: Any) -> dict[str, float] | None:
        """One collected batch into the replay buffer, then its ``utd × frames`` SAC updates."""
        from policies.sac import prepare_for_replay

        self.buffer.extend(prepare_for_replay(batch).select(*REPLAY_KEYS))
        self.successes.append(batch.get(("next", "is_success")).float().mean().item())
        self.frames += batch.numel()
        losses = None
        if self.frames >= self.cfg.init_random_frames and len(self.buffer) >= self.cfg.sac.batch_size:
            for _ in range(round(self.cfg.utd * batch.numel())):
                losses = self.agent.update(self.buffer.sample())
                self.updates += 1
        return losses

    def finish(self, wall_s: float) -> dict[str, float]:
        """The deliverable: a small deterministic tracker checkpoint, and the run's summary."""
        from momo_rl.checkpoint import save_checkpoint
        from policies.sac import TRACKER_KIND

        final = {**self.last_eval, "frames": self.frames, "updates": self.updates, "wall_s": wall_s}
        save_checkpoint(self.out / "tracker.pt", kind=TRACKER_KIND, step=self.frames,
                        config=to_dict(self.cfg), state={"actor": self.agent.actor},
                        extra={"dims": self.dims, "updates": self.updates, "eval": self.last_eval})
        atomic_write_json(self.out / "summary.json", final)
        print(json.dumps(final))
        return final


if __name__ == "__main__":
    sys.exit(run_cli(main))
