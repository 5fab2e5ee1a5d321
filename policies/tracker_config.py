"""The tracker's configuration (task, SAC, training loop) as plain dataclasses, importable without torch.

``train_tracker.py`` parses and validates its command line against :class:`TrackerConfig` before it imports
torch, TorchRL or MuJoCo, so a mistyped key is answered at once. ``policies.goal_env`` and ``policies.sac``
re-export these classes.
"""

from __future__ import annotations

from dataclasses import dataclass, field

GOAL_ENV_KINDS = ("point", "drone")


@dataclass
class GoalEnvConfig:
    """The goal-reaching task a tracker is trained on (and must match at evaluation)."""

    kind: str = "point"  # which batch simulator: "point" (a Point map) or "drone" (the quadrotor)
    map: str = "four_obstacles"  # point: configs/maps/<map>.yaml (the drone has one world)
    goal_index: list[int] = field(default_factory=lambda: [0, 1])  # observation dims that form the goal
    min_cells: int = 1  # point: goal path distance from the start, in grid moves (8-connected BFS)
    max_cells: int = 5
    min_distance: float = 0.2  # drone: goal distance from the start (m), the leg clear of the column
    max_distance: float = 1.2
    success_radius: float = 0.15  # metres
    max_steps: int = 100  # episode length (truncation)
    chain_goals: bool = True  # on success draw the next goal from where the agent is (moving starts)
    # training only: this share of the sampled goals is drawn among those a wall hides from the start
    # cell's centre (the hard ones in a floor plan with doorways); 0 = uniform. Evaluation is uniform.
    hidden_goal_fraction: float = 0.0

    @property
    def name(self) -> str:
        """The env a tracker is trained for and may act in: ``point/<map>`` or ``drone``."""
        return f"point/{self.map}" if self.kind == "point" else self.kind

    def validate(self) -> None:
        if self.kind not in GOAL_ENV_KINDS:
            raise ValueError(f"env.kind must be one of {', '.join(GOAL_ENV_KINDS)}, got {self.kind!r}")
        if self.kind == "drone" and list(self.goal_index) != [0, 1, 2]:
            raise ValueError(f"drone goals are positions: env.goal_index must be [0, 1, 2], "
                             f"got {self.goal_index}")
        if not 0 < self.min_distance <= self.max_distance:
            raise ValueError(f"need 0 < min_distance <= max_distance, "
                             f"got {self.min_distance}..{self.max_distance}")
        if not 1 <= self.min_cells <= self.max_cells:
            raise ValueError(f"need 1 <= min_cells <= max_cells, got {self.min_cells}..{self.max_cells}")
        if not self.success_radius > 0:
            raise ValueError(f"env.success_radius must be > 0, got {self.success_radius}")
        if self.max_steps < 1:
            raise ValueError(f"env.max_steps must be >= 1, got {self.max_steps}")
        if not 0.0 <= self.hidden_goal_fraction <= 1.0:
            raise ValueError(f"env.hidden_goal_fraction must be in [0, 1], got {self.hidden_goal_fraction}")
        if not self.goal_index or len(set(self.goal_index)) != len(self.goal_index):
            raise ValueError(f"env.goal_index must be distinct observation dims, got {self.goal_index}")


@dataclass
class SACConfig:
    hidden: int = 128
    depth: int = 2
    gamma: float = 0.98
    tau: float = 0.005  # target network soft-update rate
    lr: float = 1e-3
    batch_size: int = 256
    alpha_init: float = 0.1
    buffer_size: int = 300_000
    her_ratio: float = 0.8  # fraction of sampled goals relabelled with a future achieved position

    def validate(self) -> None:
        for name in ("hidden", "batch_size", "buffer_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"sac.{name} must be >= 1, got {getattr(self, name)}")
        if self.depth < 0:
            raise ValueError(f"sac.depth must be >= 0, got {self.depth}")
        if not self.lr > 0:
            raise ValueError(f"sac.lr must be > 0, got {self.lr}")
        if not 0.0 < self.gamma < 1.0:
            raise ValueError(f"sac.gamma must lie in (0, 1), got {self.gamma}")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"sac.tau must lie in (0, 1], got {self.tau}")
        if not self.alpha_init > 0:
            raise ValueError(f"sac.alpha_init must be > 0, got {self.alpha_init}")
        if not 0.0 <= self.her_ratio <= 1.0:
            raise ValueError(f"sac.her_ratio must lie in [0, 1], got {self.her_ratio}")
        if self.batch_size > self.buffer_size:
            raise ValueError(f"sac.batch_size ({self.batch_size}) must be <= sac.buffer_size "
                             f"({self.buffer_size})")


@dataclass
class TrackerConfig:
    """Everything ``train_tracker.py`` needs; stored whole in every tracker checkpoint."""

    env: GoalEnvConfig = field(default_factory=GoalEnvConfig)
    sac: SACConfig = field(default_factory=SACConfig)
    steps: int = 50_000  # environment frames in total (all agents)
    num_envs: int = 16  # agents stepped together
    frames_per_batch: int = 400  # frames per collector batch (num_envs × rollout length)
    utd: float = 1.0  # gradient updates per collected frame
    init_random_frames: int = 4_000  # uniform random actions first
    eval_every: int = 10_000  # frames between evaluations on fixed goals
    eval_episodes: int = 256
    checkpoint_every: int = 10_000
    keep_checkpoints: int = 2
    log_every: int = 2_000
    device: str = "cpu"
    seed: int = 0
    threads: int = 1  # torch CPU threads (2-core machines: 1)
    out: str = "runs/tracker/point_four_obstacles"
    resume: bool = False  # continue from the latest checkpoint in ``out``
    overwrite: bool = False  # replace an existing ``out`` when not resuming
    wandb: bool = False  # also log to wandb, offline
    save_replay: bool = True  # dump the replay buffer beside the checkpoints (exact resume; ~1.3 kB/frame)
    target_success: float = 0.0  # stop early once an evaluation reaches this success rate (0: never)
    progress: bool = True  # a progress bar on stderr (progress=false for logs)

    def validate(self) -> None:
        self.env.validate()
        self.sac.validate()
        for name in ("steps", "num_envs", "frames_per_batch", "eval_episodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        for name in ("init_random_frames", "eval_every", "checkpoint_every", "log_every", "threads"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0.0 <= self.target_success <= 1.0:
            raise ValueError(f"target_success must lie in [0, 1], got {self.target_success}")
        if self.frames_per_batch % self.num_envs:
            raise ValueError(
                f"frames_per_batch ({self.frames_per_batch}) must be a multiple of num_envs ({self.num_envs})"
            )
        if self.steps < self.frames_per_batch:
            raise ValueError(f"steps ({self.steps}) must be >= frames_per_batch ({self.frames_per_batch})")
        if self.utd <= 0:
            raise ValueError(f"utd must be > 0, got {self.utd}")
