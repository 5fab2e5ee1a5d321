"""Goal-conditioned SAC tracker in TorchRL: networks over (observation, goal), HER replay, updates, loading.

The actor and both critics see the observation and the goal relative to the achieved position,
``[observation, goal − observation[goal_index]]``, so a tracker is translation-aware but learns "go
there" once for the whole map. Training (``train_tracker.py``) uses :class:`SACAgent` (``SACLoss`` with
twin critics and a learned temperature, ``SoftUpdate`` target networks) on a
:class:`~torchrl.data.HERReplayBuffer` that relabels 80 % of sampled goals with a future achieved
position of the same episode. Dimensions come from the env (``obs_dim``, ``action_dim``,
``env.goal_index``) and every constructor takes a ``device``, so the same code trains an Ant on a GPU.

A finished tracker is a checkpoint of kind ``"sac_tracker"`` (``momo_rl/checkpoint.py``: atomic,
checksummed, the full :class:`TrackerConfig` inside); :func:`load_tracker` rebuilds the deterministic
policy from it alone and refuses a checkpoint trained on another env.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, HERReplayBuffer, LazyTensorStorage
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import SACLoss, SoftUpdate

from momo_rl.checkpoint import CheckpointError, load_checkpoint
from momo_rl.config import from_dict
from policies.goal_env import GoalEnvConfig
from policies.tracker_config import SACConfig, TrackerConfig

__all__ = [
    "TRACKER_KIND",
    "DeterministicPolicy",
    "GoalConditionedMLP",
    "SACAgent",
    "SACConfig",
    "TrackerConfig",
    "load_tracker",
    "make_actor",
    "make_her_buffer",
    "make_qvalue",
    "prepare_for_replay",
]

TRACKER_KIND = "sac_tracker"
SEGMENT_END = ("next", "segment_end")  # episode end, or the end of a collected batch row


class GoalConditionedMLP(nn.Module):
    """MLP over ``[observation, goal − observation[goal_index], *extra]`` (extra: e.g. the action)."""

    def __init__(self, obs_dim: int, goal_index: Sequence[int], out_dim: int, hidden: int, depth: int,
                 extra_dim: int = 0, device: str | torch.device = "cpu") -> None:
        super().__init__()
        self.register_buffer("goal_index", torch.as_tensor(list(goal_index), dtype=torch.long, device=device))
        in_dim = obs_dim + len(goal_index) + extra_dim
        self.mlp = MLP(in_features=in_dim, out_features=out_dim, num_cells=[hidden] * depth,
                       activation_class=nn.ReLU, device=device)

    def forward(self, observation: torch.Tensor, goal: torch.Tensor, *extra: torch.Tensor) -> torch.Tensor:
        relative = goal - observation[..., self.goal_index]
        return self.mlp(torch.cat([observation, relative, *extra], dim=-1))


def make_actor(obs_dim: int, action_dim: int, goal_index: Sequence[int], cfg: SACConfig,
               device: str | torch.device = "cpu") -> ProbabilisticActor:
    """Tanh-Gaussian policy (observation, goal) -> action in [−1, 1]^A, log-prob in ``action_log_prob``."""
    net = GoalConditionedMLP(obs_dim, goal_index, 2 * action_dim, cfg.hidden, cfg.depth, device=device)
    module = TensorDictSequential(
        TensorDictModule(net, in_keys=["observation", "goal"], out_keys=["params"]),
        TensorDictModule(NormalParamExtractor(), in_keys=["params"], out_keys=["loc", "scale"]),
    )
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        spec=Bounded(-1.0, 1.0, (action_dim,), device=device),
        distribution_class=TanhNormal,
        distribution_kwargs={"low": -1.0, "high": 1.0},
        return_log_prob=True,
    )


def make_qvalue(obs_dim: int, action_dim: int, goal_index: Sequence[int], cfg: SACConfig,
                device: str | torch.device = "cpu") -> ValueOperator:
    net = GoalConditionedMLP(obs_dim, goal_index, 1, cfg.hidden, cfg.depth, action_dim, device=device)
    return ValueOperator(net, in_keys=["observation", "goal", "action"])


class SACAgent(nn.Module):
    """Actor, twin critics, temperature, target networks and their optimisers; :meth:`update` is one step."""

    def __init__(self, obs_dim: int, action_dim: int, goal_index: Sequence[int], cfg: SACConfig,
                 device: str | torch.device = "cpu") -> None:
        super().__init__()
        self.actor = make_actor(obs_dim, action_dim, goal_index, cfg, device)
        qvalue = make_qvalue(obs_dim, action_dim, goal_index, cfg, device)
        # One forward pass initialises lazy shapes before SACLoss copies the critic into its twins.
        with torch.no_grad():
            from tensordict import TensorDict

            probe = TensorDict(
                {"observation": torch.zeros(1, obs_dim, device=device),
                 "goal": torch.zeros(1, len(goal_index), device=device)}, batch_size=[1], device=device)
            self.actor(probe)
            qvalue(probe)
        self.loss = SACLoss(self.actor, qvalue, num_qvalue_nets=2, loss_function="l2",
                            alpha_init=cfg.alpha_init, action_spec=self.actor.spec)
        self.loss.make_value_estimator(gamma=cfg.gamma)
        _ = self.loss.target_entropy  # registers the (lazily created) buffer, so state dicts always match
        self.target_updater = SoftUpdate(self.loss, tau=cfg.tau)
        self.optim_actor = torch.optim.Adam(self.loss.actor_network_params.values(True, True), lr=cfg.lr)
        self.optim_critic = torch.optim.Adam(self.loss.qvalue_network_params.values(True, True), lr=cfg.lr)
        self.optim_alpha = torch.optim.Adam([self.loss.log_alpha], lr=cfg.lr)

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One gradient step on critics, actor and temperature, then a soft target update."""
        out = self.loss(batch)
        total = out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]
        for opt in (self.optim_actor, self.optim_critic, self.optim_alpha):
            opt.zero_grad(set_to_none=True)
        total.backward()
        for opt in (self.optim_actor, self.optim_critic, self.optim_alpha):
            opt.step()
        self.target_updater.step()
        return {
            "loss_actor": out["loss_actor"].item(),
            "loss_qvalue": out["loss_qvalue"].item(),
            "alpha": out["alpha"].item(),
            "entropy": out["entropy"].item(),
        }

    def optimizer_state(self) -> dict[str, dict]:
        return {"actor": self.optim_actor.state_dict(), "critic": self.optim_critic.state_dict(),
                "alpha": self.optim_alpha.state_dict()}

    def load_optimizer_state(self, state: dict[str, dict]) -> None:
        self.optim_actor.load_state_dict(state["actor"])
        self.optim_critic.load_state_dict(state["critic"])
        self.optim_alpha.load_state_dict(state["alpha"])


def make_her_buffer(cfg: SACConfig, success_radius: float,
                    device: str | torch.device = "cpu") -> HERReplayBuffer:
    """Uniform replay with hindsight relabelling ("future" strategy) and the env's sparse reward.

    Stored transitions must carry ``("next", "segment_end")``: episode boundaries, and also the end of
    each collected batch row, so that relabelled goals never come from another agent's stream.
    """

    def reward(td: TensorDictBase) -> torch.Tensor:
        dist = (td.get(("next", "achieved_goal")) - td.get("goal")).norm(dim=-1, keepdim=True)
        return (dist <= success_radius).float() - 1.0

    return HERReplayBuffer(
        reward,
        her_ratio=cfg.her_ratio,
        strategy="future",
        goal_key="goal",
        achieved_goal_key=("next", "achieved_goal"),
        end_key=SEGMENT_END,
        storage=LazyTensorStorage(cfg.buffer_size, device=device),
        batch_size=cfg.batch_size,
    )


def prepare_for_replay(batch: TensorDictBase) -> TensorDictBase:
    """Collector batch [K, T] -> flat transitions [K·T] with consistent goals and segment ends.

    A transition's task is the goal it was acted on: ``("next", "goal")`` is reset to it (the env may have
    drawn the next goal on success), so the critic's bootstrap target uses the same goal as the reward.
    """
    batch = batch.exclude("collector", ("next", "collector"))
    batch.set(("next", "goal"), batch.get("goal"))
    end = batch.get(("next", "done")).clone()
    end[:, -1] = True
    batch.set(SEGMENT_END, end)
    return batch.reshape(-1)


class DeterministicPolicy(TensorDictModuleBase):
    """The actor's mean action (tanh of the Gaussian mode), no gradients: the tracker used at evaluation."""

    def __init__(self, actor: ProbabilisticActor) -> None:
        super().__init__()
        self.actor = actor
        self.in_keys = ["observation", "goal"]
        self.out_keys = ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            return self.actor(tensordict)


def load_tracker(path: str | Path, env: GoalEnvConfig | str | None = None,
                 device: str | torch.device = "cpu") -> DeterministicPolicy:
    """The deterministic SAC tracker of a checkpoint file or run directory.

    ``env`` (a map name or a :class:`GoalEnvConfig`) is the env it will act in: a checkpoint trained on
    another simulator or map raises :class:`CheckpointError` naming both.
    """
    ckpt = load_checkpoint(path, map_location=device)
    if ckpt.kind != TRACKER_KIND:
        raise CheckpointError(f"{ckpt.path} holds a {ckpt.kind!r} checkpoint, not a {TRACKER_KIND!r}")
    cfg = from_dict(TrackerConfig, ckpt.config)
    if env is not None:
        want = f"point/{env}" if isinstance(env, str) else env.name
        if cfg.env.name != want:
            raise CheckpointError(f"{ckpt.path} is a tracker for env {cfg.env.name}, "
                                  f"but it is asked to act in {want}")
    dims = ckpt.extra.get("dims")
    if dims is None or "actor" not in ckpt.state:
        raise CheckpointError(f"{ckpt.path} has no actor weights or env dimensions")
    actor = make_actor(dims["obs_dim"], dims["action_dim"], cfg.env.goal_index, cfg.sac, device)
    try:
        actor.load_state_dict(ckpt.state["actor"])
    except RuntimeError as e:
        raise CheckpointError(f"{ckpt.path}: actor weights do not fit the stored config: {e}") from e
    policy = DeterministicPolicy(actor.eval())
    policy.trained_frames = ckpt.step
    policy.env_config = cfg.env
    return policy
