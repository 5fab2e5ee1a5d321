"""Train a representation (MoMo, IvI, IvI-SA, PCA-SA, VIP-SA) on a preference-labelled offline dataset.

    python train_repr.py --config configs/repr/four_obstacles.yaml model.kind=momo steps=20000 device=cuda
    python train_repr.py --config configs/repr/four_obstacles.yaml resume=true      # continue the latest

Reads top to bottom: config → data → model → loop (sample pairs, loss, norm dual, Adam) → checkpoints.
The run directory holds ``config.json`` (the resolved config), ``metrics.csv`` and ``checkpoints/``;
``momo_rl.load_representation(run_dir)`` gives the trained model back. A checkpoint records the training
data's content hash, Δ scaler and environment (env id, map, observation size: ``dataset_env``), so that
``evaluate`` accepts it on any dataset of that map.

Choices where the paper is silent (each one a config key): positive offsets include k = 0 (IvI reference,
``include_zero``); InfoNCE keeps the positive in the denominators (paper's implementation note,
``loss.convention``) and averages (row + column) / 2 over anchors (``loss.reduction=sum``: the paper's sum,
the log still shows the mean); the norm statistic l2 averages ψ² over
the anchors and the positive futures (for MoMo each under its own Δ); the dual log λ has its own Adam
parameter group (``loss.dual_lr``, default the model's lr) and is not part of the gradient clip
(``clip_dual``). VIP-SA draws (o_0, o, o', g) tuples from single trajectories (``VIPSampler``); PCA-SA is
fitted by one SVD and saved as a step-0 checkpoint.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from momo_rl.cli_errors import run_cli
from momo_rl.config import REPO_ROOT, ConfigError, check_memory, parse_config, to_dict
from momo_rl.io import atomic_write_json, check_output_path, hold_lock, remove_temporaries
from momo_rl.models.config import LossConfig, ModelConfig


@dataclass
class Config:
    dataset: str = "data/four_obstacles"  # a directory written by datasets/generate.py (write_dataset)
    out_dir: str = ""  # "" → runs/repr/<dataset name>-<model.kind>-s<seed>
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    steps: int = 500_000
    batch_size: int = 256
    lr: float = 3e-4
    grad_clip: float = 1.0  # global-norm clip of the model's gradients (0: off)
    # IvI's reference clips log λ together with the model; its gradient c − l2 (≈ 10 early on) would then
    # dominate the global norm and shrink every model update, so by default the dual is left out of the clip.
    clip_dual: bool = False
    gamma: float = 0.9  # discount of the positive-future offsets
    max_horizon: int = 200
    include_zero: bool = True  # offset k = 0 allowed (IvI reference)
    seed: int = 0
    device: str = "cpu"
    threads: int = 0  # torch.set_num_threads (0: torch's default)
    # Flush subnormal floats to zero on the CPU: after a few thousand steps MoMo's activations and Adam
    # moments hold subnormals that take the CPU's slow path (measured: 354-442 ms -> 80-141 ms per B = 128
    # step on this machine). No effect on CUDA kernels.
    flush_denormal: bool = True
    compile: bool = False  # torch.compile the loss (pays a one-off compile time)
    compile_mode: str = "default"  # torch.compile mode: default | reduce-overhead | max-autotune ...
    log_every: int = 100
    checkpoint_every: int = 5000
    keep_checkpoints: int = 2  # most recent checkpoints kept (0: all)
    resume: bool = False
    overwrite: bool = False
    progress: bool = True
    wandb: bool = False
    wandb_project: str = "momo-rl"
    wandb_mode: str = "offline"  # offline | online (online needs WANDB_API_KEY; never prompts)
    pca_samples: int = 200_000  # PCA-SA: training rows used by the SVD
    verify_dataset: bool = True

    def validate(self) -> None:
        self.model.validate()
        self.loss.validate()
        for name in ("steps", "batch_size", "log_every", "checkpoint_every", "max_horizon"):
            if getattr(self, name) < (0 if name == "steps" else 1):
                raise ValueError(f"{name} must be positive, got {getattr(self, name)}")
        if not 0 < self.gamma < 1:
            raise ValueError(f"gamma must be in (0, 1), got {self.gamma}")
        if not self.lr > 0:
            raise ValueError(f"lr must be > 0, got {self.lr}")
        if self.loss.negatives_group and self.batch_size % self.loss.negatives_group:
            raise ValueError(f"batch_size {self.batch_size} is not a multiple of loss.negatives_group")
        if self.loss.preference_weight and self.model.kind != "momo":
            raise ValueError(f"loss.preference_weight contrasts preferences of a Δ-conditioned encoder: momo "
                             f"only, not {self.model.kind}")
        if self.wandb_mode not in ("offline", "online"):
            raise ValueError(f"wandb_mode must be offline | online, got {self.wandb_mode!r}")


# The command line is parsed and checked here, before the heavy imports below (torch, the data and model
# modules: seconds), so a bad key or value is answered at once. Only the imports above may precede it.
if __name__ == "__main__":
    COMMAND_LINE: list[Config] = []
    _code = run_cli(lambda argv: COMMAND_LINE.append(parse_config(Config, argv)))
    if not COMMAND_LINE:
        sys.exit(_code)

import torch  # noqa: E402
from tqdm import tqdm  # noqa: E402

from momo_rl import distributed  # noqa: E402
from momo_rl.checkpoint import (  # noqa: E402
    DATASET_ENV,
    REPRESENTATION_KIND,
    CheckpointError,
    capture_rng_state,
    check_compatible,
    checkpoint_path,
    dataset_env,
    latest_checkpoint,
    load_checkpoint,
    prune_checkpoints,
    restore_rng_state,
    save_checkpoint,
)
from momo_rl.data.dataset import OfflineDataset, load_dataset  # noqa: E402
from momo_rl.data.sampler import PairSampler, VIPSampler  # noqa: E402
from momo_rl.envs.base import spec_of_dataset  # noqa: E402
from momo_rl.models import Representation, make_representation, representation_class  # noqa: E402
from momo_rl.models.losses import NormConstraint, contrastive_loss, vip_loss  # noqa: E402
from momo_rl.runs import (  # noqa: E402
    MetricsLog,
    configure_torch,
    holds_run,
    refuse_unless_overwrite,
    seed_everything,
    start_fresh,
    start_wandb,
)

# keys a run from before they existed lacks, with the value its training had: such a run still resumes
LEGACY_DEFAULTS = {("model", "repr_index"): [],  # the encoder saw every dim
                   ("loss", "reduction"): "mean",  # the mean over anchors
                   ("loss", "preference_weight"): 0.0,  # no preference-contrastive term
                   ("loss", "preference_candidates"): 16}


def with_legacy_defaults(config: dict) -> dict:
    """A stored run's ``config`` (changed in place, returned) with the :data:`LEGACY_DEFAULTS` it lacks."""
    for (section, key), value in LEGACY_DEFAULTS.items():
        config.get(section, {}).setdefault(key, copy.deepcopy(value))
    return config


# Keys a resumed run may change; anything else must match the checkpoint (model, loss, data, optimiser).
RESUMABLE_KEYS = ("steps", "resume", "overwrite", "device", "threads", "flush_denormal", "compile",
                  "compile_mode", "log_every", "checkpoint_every", "keep_checkpoints", "progress", "wandb",
                  "wandb_project", "wandb_mode",
                  "verify_dataset", "out_dir", "dataset")
METRICS = ("step", "loss", "accuracy", "l2", "multiplier", "steps_per_s", "elapsed_s")
PROGRAM = "train_repr"
# What train_repr writes in a run directory (overwrite=true deletes only these; see momo_rl.io)
RUN_FILES = ("config.json", "metrics.csv", "checkpoints/*", "wandb/*")


def resolve_run_dir(cfg: Config) -> Path:
    if cfg.out_dir:
        return Path(cfg.out_dir)
    return REPO_ROOT / "runs" / "repr" / f"{Path(cfg.dataset).name}-{cfg.model.kind}-s{cfg.seed}"


def prepare_run_dir(run_dir: Path, cfg: Config) -> Path | None:
    """Refuse to clobber a run; return the checkpoint to resume from (None: start fresh)."""
    check_output_path(run_dir)  # not a file, `.` or a parent of the working directory
    if holds_run(run_dir):
        if cfg.resume:
            remove_temporaries(run_dir)  # a killed run's half-written checkpoint (we hold the lock)
            return latest_checkpoint(run_dir)
        refuse_unless_overwrite(run_dir, PROGRAM, cfg.overwrite, RUN_FILES,
                                legacy=("config.json", "checkpoints"))
    start_fresh(run_dir, PROGRAM)
    return None


def check_batch_fits(cfg: Config, dataset: OfflineDataset) -> None:
    """Refuse, before any directory is made, a batch the data cannot fill or the memory cannot hold."""
    n, kind = len(dataset), cfg.model.kind
    rep = representation_class(kind)
    anchors = n if cfg.include_zero or rep.trained_by == "vip" else n - dataset.num_trajectories
    if cfg.batch_size > anchors:
        raise ConfigError(f"batch_size={cfg.batch_size} exceeds the {anchors} anchor transitions of "
                          f"{cfg.dataset} (set batch_size <= {anchors})")
    group = cfg.loss.negatives_group or cfg.batch_size
    if rep.trained_by != "contrastive":
        return
    if rep.modulated:  # every future is encoded under every anchor's Δ: B·K encoder passes kept for backward
        per_pair = 4 * (cfg.model.width * (2 * cfg.model.n_blocks + 2) + 4 * cfg.model.latent_dim)
        per_pair //= 2 if cfg.loss.bf16 else 1
    else:
        per_pair = 4 * 6  # the B×K logits, their softmaxes and gradients (row and column)
    check_memory(cfg.batch_size * group * per_pair, cfg.device,
                 f"the {cfg.batch_size}×{group} pairs of the {kind} loss", "batch_size")


def with_dataset_inputs(cfg: Config, dataset: OfflineDataset) -> Config:
    """``cfg`` with model.obs_dim set to the data's observation size and, unless the config names one,
    model.repr_index to the dims the dataset's environment spec lets the representation see (meta.json's
    ``env_spec``; e.g. the Drone's position and velocity). [] stands for every dim (Point)."""
    obs_dim = int(dataset.td["observation"].shape[-1])
    index = list(cfg.model.repr_index)
    if not index:
        try:
            spec = spec_of_dataset(dataset.meta)
        except ValueError:
            spec = None  # data of no known environment (hand-made): the encoder sees every dim
        if spec is not None and spec.obs_dim == obs_dim and spec.repr_index != tuple(range(obs_dim)):
            index = list(spec.repr_index)
    model = dataclasses.replace(cfg.model, obs_dim=obs_dim, repr_index=index)
    try:
        model.validate()
    except ValueError as e:
        raise ConfigError(f"{e} (the dataset's observations have {obs_dim} dims)") from None
    return dataclasses.replace(cfg, model=model)


def _one_writer(train):
    """Run ``train(cfg, ...)`` holding the run directory's lock: a second writer is refused at once."""

    def locked(cfg: Config, *args, **kwargs) -> Path:
        cfg.validate()
        if int(os.environ.get("RANK", "0")) != 0:  # distributed ranks other than 0 write no run directory
            return train(cfg, *args, **kwargs)
        with hold_lock(resolve_run_dir(cfg)):
            return train(cfg, *args, **kwargs)

    locked.__doc__, locked.__name__ = train.__doc__, train.__name__
    return locked


def fit_pca(model: Representation, dataset: OfflineDataset, n: int, seed: int) -> None:
    g = torch.Generator().manual_seed(seed)
    rows = torch.randperm(len(dataset), generator=g)[:n]
    obs = dataset.td["observation"].as_subclass(torch.Tensor)[rows]
    delta = dataset.td["delta"].as_subclass(torch.Tensor)[rows]
    model.fit(obs.to(model.mean.device), delta.to(model.mean.device))


def open_metrics(cfg: Config, run_dir: Path, resume_step: int, is_main: bool) -> MetricsLog:
    """metrics.csv (and wandb), kept across resumes; ranks other than 0 log into the void: rank 0 logs
    the global batch's statistics."""
    if not is_main:
        return MetricsLog(Path(os.devnull), METRICS, "step")
    wandb_run = None
    if cfg.wandb:
        wandb_run = start_wandb(run_dir, to_dict(cfg), project=cfg.wandb_project, mode=cfg.wandb_mode,
                                name=run_dir.name, resume="allow")
    return MetricsLog(run_dir / "metrics.csv", METRICS, "step", resume_step if resume_step > 0 else None,
                      wandb_run=wandb_run)


class StopRequest:
    """SIGINT / SIGTERM ask the loop to stop at the next step boundary, where it saves a checkpoint that
    resumes exactly; a second SIGINT interrupts at once."""

    def __init__(self) -> None:
        self.requested = False
        self._previous: dict[int, object] = {}

    def _handle(self, signum, frame) -> None:
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.requested = True

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


def start_process(cfg: Config) -> tuple[distributed.DistributedContext | None, torch.device]:
    """Torch settings, the distributed job when launched by torchrun (WORLD_SIZE > 1: this rank trains its
    share of each global batch, momo_rl.distributed) and the device; then the seeds."""
    configure_torch(cfg.threads, cfg.flush_denormal)
    device = torch.device(cfg.device)
    dist_ctx = distributed.setup(cfg.device)
    if dist_ctx is not None:
        distributed.check_supported(cfg.model.kind, cfg.batch_size, dist_ctx.world_size)
        device = dist_ctx.device
    seed_everything(cfg.seed)
    return dist_ctx, device


def open_run_dir(cfg: Config, run_dir: Path, dist_ctx: distributed.DistributedContext | None) -> Path | None:
    """Rank 0 prepares the run directory and writes config.json; every rank gets the checkpoint to resume
    from (None: start fresh), the other ranks once rank 0's directory is ready."""
    is_main = dist_ctx is None or dist_ctx.is_main
    resume_from = prepare_run_dir(run_dir, cfg) if is_main else None
    if is_main:
        atomic_write_json(run_dir / "config.json", to_dict(cfg))
    if dist_ctx is not None:
        resume_from = dist_ctx.broadcast_object(resume_from)
    return resume_from


class Training:
    """One run's live state (model, norm dual, optimiser, sampler) and how it saves, resumes and trains.

    What the loop does depends on the representation's ``trained_by``: InfoNCE with the norm constraint's
    dual on discounted-future pairs, VIP on (o_0, o, o', g) tuples, or a single fit (PCA-SA)."""

    def __init__(self, cfg: Config, dataset: OfflineDataset, run_dir: Path, device: torch.device,
                 dist_ctx: distributed.DistributedContext | None) -> None:
        self.cfg, self.dataset, self.run_dir, self.device = cfg, dataset, run_dir, device
        self.dist_ctx = dist_ctx
        self.is_main = dist_ctx is None or dist_ctx.is_main
        self.config_dict = to_dict(cfg)
        self.model = make_representation(cfg.model, device=device)
        self.dual = NormConstraint(cfg.model.norm_target, cfg.loss.dual_init, device=device)
        self.uses_dual = self.model.trained_by == "contrastive"  # InfoNCE with the norm constraint's dual
        self.vip = self.model.trained_by == "vip"
        self.groups = [{"params": list(self.model.parameters())}]
        if self.uses_dual:
            self.groups.append({"params": list(self.dual.parameters()), "lr": cfg.loss.dual_lr or cfg.lr})
        # fused Adam on CUDA: one kernel for the update instead of one per parameter group and op
        self.optimizer = (torch.optim.Adam(self.groups, lr=cfg.lr, fused=device.type == "cuda")
                          if self.model.trainable else None)
        dual_clipped = list(self.dual.parameters()) if cfg.clip_dual and self.uses_dual else []
        self.clipped = list(self.model.parameters()) + dual_clipped
        self.grad_params = [p for g in self.groups for p in g["params"]]
        if self.vip:
            self.sampler = VIPSampler(dataset, cfg.batch_size, device, cfg.seed)
        else:
            self.sampler = PairSampler(dataset, cfg.batch_size, cfg.gamma, cfg.max_horizon, cfg.include_zero,
                                       device, seed=cfg.seed)
        self.generators = {"sampler": self.sampler.generator}
        # the environment the data comes from: evaluate accepts this checkpoint on any dataset of it
        self.env_identity = dataset_env(dataset.meta, cfg.model.obs_dim)
        self.step = 0

    # -- checkpoints ------------------------------------------------------------------------------------

    def save(self, step: int) -> Path | None:
        if not self.is_main:  # one writer: every rank holds the same weights
            return None
        optimizer = {"optimizer": self.optimizer} if self.optimizer else {}
        path = save_checkpoint(
            checkpoint_path(self.run_dir, step), kind=REPRESENTATION_KIND, step=step, config=self.config_dict,
            state={"model": self.model, "dual": self.dual, **optimizer},
            rng=capture_rng_state(self.generators), dataset_hash=self.dataset.content_hash,
            scaler=self.dataset.scaler.state_dict(),
            extra={"obs_dim": self.cfg.model.obs_dim, DATASET_ENV: self.env_identity},
        )
        prune_checkpoints(self.run_dir, self.cfg.keep_checkpoints)
        return path

    def resume(self, path: Path) -> None:
        ckpt = load_checkpoint(path, map_location=self.device)
        if "exported_from" in ckpt.extra:
            raise CheckpointError(f"{path} is a weights-only export (no optimizer or RNG state): "
                                  "it loads for planning but cannot resume training")
        with_legacy_defaults(ckpt.config)
        check_compatible(ckpt, config=self.config_dict, dataset_hash=self.dataset.content_hash,
                         kind=REPRESENTATION_KIND, may_differ=RESUMABLE_KEYS)
        self.model.load_state_dict(ckpt.state["model"])
        self.dual.load_state_dict(ckpt.state["dual"])
        if self.optimizer is not None:
            self.optimizer.load_state_dict(ckpt.state["optimizer"])
        restore_rng_state(ckpt.rng, self.generators)
        self.step = ckpt.step
        print(f"resuming {self.run_dir} from step {self.step}")

    def fit(self, fresh: bool) -> Path:
        """PCA-SA has no training loop: one SVD, one checkpoint."""
        cfg = self.cfg
        if fresh:
            fit_pca(self.model, self.dataset, cfg.pca_samples, cfg.seed)
            self.save(0)
        print(f"fitted {cfg.model.kind} on {min(cfg.pca_samples, len(self.dataset))} rows → {self.run_dir}")
        return self.run_dir

    # -- training ---------------------------------------------------------------------------------------

    def loss_fn(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        """(objective to minimise, logged [loss, accuracy, l2]); the dual term stays out of the log."""
        model, loss_cfg = self.model, self.cfg.loss
        if self.vip:
            loss, _ = vip_loss(model, batch["first"], batch["obs"], batch["next_obs"], batch["goal"],
                               batch["delta"], loss_cfg.vip_gamma, loss_cfg.vip_eps)
            l2 = model.encode(batch["obs"], batch["delta"]).detach().pow(2).mean()
            return loss, torch.stack([loss.detach(), loss.new_zeros(()), l2])
        weight = loss_cfg.preference_weight
        loss, metrics, l2 = contrastive_loss(model, batch["anchor"], batch["future"], batch["delta"],
                                             loss_cfg.convention, loss_cfg.negatives_group, loss_cfg.bf16,
                                             loss_cfg.preference_candidates if weight else 0)
        objective = loss + weight * metrics["preference"] if weight else loss
        scale = batch["anchor"].shape[0] if loss_cfg.reduction == "sum" else 1  # the log keeps the mean
        logged = torch.stack([loss.detach(), metrics["accuracy"], l2.detach()])
        return scale * objective + self.dual(l2), logged

    def objective(self) -> Callable[[dict[str, torch.Tensor]], tuple[torch.Tensor, torch.Tensor]]:
        """The per-step loss function: this rank's share under torchrun, compiled with ``compile=true``."""
        loss_fn = self.loss_fn
        if self.dist_ctx is not None:
            if self.cfg.loss.preference_weight:
                raise ValueError("loss.preference_weight is single-process only (torchrun: set it to 0)")
            self.dist_ctx.broadcast_parameters([self.model, self.dual])  # identical starting points
            loss_fn = distributed.objective_fn(self.model, self.dual, self.dist_ctx, self.cfg.loss)
        return torch.compile(loss_fn, mode=self.cfg.compile_mode) if self.cfg.compile else loss_fn

    def update(self, step_loss: Callable, stop: StopRequest) -> torch.Tensor:
        """One optimiser step on a fresh batch; returns the logged [loss, accuracy, l2]."""
        objective, logged = step_loss(self.sampler.sample())
        self.optimizer.zero_grad(set_to_none=True)
        objective.backward()
        if self.dist_ctx is not None:  # summed over ranks: one process's gradient; any rank's stop stops all
            stop.requested = self.dist_ctx.all_reduce_gradients(self.grad_params, stop.requested)
        if self.cfg.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.clipped, self.cfg.grad_clip)
        self.optimizer.step()
        self.step += 1
        return logged

    def metrics_row(self, mean: list[float], window_steps: int, window_s: float, elapsed_s: float
                    ) -> dict[str, object]:
        return {"step": self.step, "loss": mean[0], "l2": mean[2],
                "accuracy": mean[1] if not self.vip else "",
                "multiplier": float(self.dual.multiplier) if self.uses_dual else "",
                "steps_per_s": window_steps / window_s, "elapsed_s": elapsed_s}

    def loop(self, step_loss: Callable, log: MetricsLog, stop_after: int | None) -> bool:
        """Train up to ``cfg.steps``; False when a stop request or ``stop_after`` ended it early."""
        cfg = self.cfg
        self.model.train()
        sums = torch.zeros(3, device=self.device)  # loss, accuracy, l2 summed over the logging window
        window_start, window_steps, t0 = time.perf_counter(), 0, time.perf_counter()
        bar = tqdm(total=cfg.steps, initial=self.step, disable=not (cfg.progress and self.is_main),
                   desc=f"{cfg.model.kind}", dynamic_ncols=True)
        steps_this_call = 0
        with StopRequest() as stop:
            while self.step < cfg.steps:
                sums += self.update(step_loss, stop)
                steps_this_call += 1
                window_steps += 1
                if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                    now = time.perf_counter()
                    mean = (sums / window_steps).tolist()
                    row = self.metrics_row(mean, window_steps, now - window_start, now - t0)
                    log(row)
                    bar.set_postfix(loss=f"{mean[0]:.3f}", acc=f"{mean[1]:.2f}", l2=f"{mean[2]:.2f}",
                                    sps=f"{row['steps_per_s']:.1f}")
                    sums.zero_()
                    window_start, window_steps = now, 0
                bar.update(1)
                if self.step % cfg.checkpoint_every == 0 and self.step < cfg.steps:
                    self.save(self.step)
                if stop.requested:
                    self.save(self.step)
                    print(f"\nstopped at step {self.step}; checkpoint saved, continue with resume=true")
                if stop.requested or (stop_after is not None and steps_this_call >= stop_after):
                    bar.close()
                    return False
        bar.close()
        return True

    def train(self, stop_after: int | None) -> Path:
        step_loss = self.objective()
        log = open_metrics(self.cfg, self.run_dir, self.step, self.is_main)
        finished = self.loop(step_loss, log, stop_after)
        log.close(finish_wandb=False)
        if not finished:
            distributed.teardown(self.dist_ctx)
            return self.run_dir
        if latest_checkpoint(self.run_dir) != checkpoint_path(self.run_dir, self.step):
            self.save(self.step)
        if log.wandb is not None:
            log.wandb.finish()
        distributed.teardown(self.dist_ctx)
        if self.is_main:
            print(f"trained {self.cfg.model.kind} for {self.step} steps → {self.run_dir}")
        return self.run_dir


@_one_writer
def main(cfg: Config, stop_after: int | None = None) -> Path:
    """Train and return the run directory. ``stop_after`` ends this call after that many steps without a
    final checkpoint, as if the process had been killed (used by the resume test)."""
    cfg.validate()
    dist_ctx, device = start_process(cfg)
    dataset = load_dataset(cfg.dataset, "train", verify=cfg.verify_dataset)
    check_batch_fits(cfg, dataset)
    cfg = with_dataset_inputs(cfg, dataset)
    run_dir = resolve_run_dir(cfg)
    resume_from = open_run_dir(cfg, run_dir, dist_ctx)
    training = Training(cfg, dataset, run_dir, device, dist_ctx)
    if resume_from is not None:
        training.resume(resume_from)
    if not training.model.trainable:
        return training.fit(fresh=resume_from is None)
    return training.train(stop_after)

if __name__ == "__main__":
    sys.exit(run_cli(lambda argv: main(COMMAND_LINE[0])))
