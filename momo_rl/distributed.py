"""Multi-process training of one representation on a global batch split across ranks (torch.distributed).

``torchrun --nproc_per_node N train_repr.py ...`` runs N ranks (gloo on CPU, nccl on CUDA). Every rank
draws the same global batch of B pairs (same sampler, same seed: the sampler's state and a resume are
those of one process) and takes its own B/N rows. What makes the sum over ranks equal one process:

* the B × B InfoNCE needs every anchor against every future. Each rank computes its rows of the logit
  matrix, M[rows of its anchors, all B futures] (MoMo: the futures' observations are gathered, no
  gradient needed, and encoded under the rank's own anchors' Δ; IvI, IvI-SA: the futures' embeddings are
  gathered *with* their gradients), then :func:`all_gather_with_grad` assembles the whole M on every
  rank. Its backward sends each rank the sum of all ranks' gradients for its rows; a gather without that
  (:func:`all_gather_detached`) loses the other ranks' terms and gives wrong gradients;
* per rank, the loss is the whole-M InfoNCE divided by N (the sum over ranks is the single-process
  loss), and the norm statistic l2 is that rank's share of the global mean (the shares sum to l2);
* the dual term needs the global l2 itself: its detached value is all-reduced, each rank adds
  log λ · (c − l2) / N, so log λ's summed gradient is c − l2 as in one process;
* gradients are summed over ranks (:meth:`DistributedContext.all_reduce_gradients`, one flat
  all-reduce), so every rank takes the same clipped Adam step on the same parameters; rank 0 alone
  writes the run directory.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
import torch.distributed as dist
from torch import Tensor, nn

from momo_rl.models.losses import NormConstraint, info_nce, ivi_code_info_nce
from momo_rl.models.representation import REPRESENTATIONS, squared_distance_logits

# the representations trained by InfoNCE with the norm dual (not VIP-SA, not the fitted PCA-SA)
SUPPORTED_KINDS = tuple(k for k, c in REPRESENTATIONS.items() if c.trained_by == "contrastive")


class _AllGather(torch.autograd.Function):
    """all_gather whose backward returns, to each rank, the sum over ranks of the gradient of its slot."""

    @staticmethod
    def forward(ctx, tensor: Tensor, group: dist.ProcessGroup | None) -> tuple[Tensor, ...]:
        ctx.group = group
        tensor = tensor.contiguous()
        slots = [torch.empty_like(tensor) for _ in range(dist.get_world_size(group))]
        dist.all_gather(slots, tensor, group=group)
        return tuple(slots)

    @staticmethod
    def backward(ctx, *grads: Tensor) -> tuple[Tensor, None]:
        stacked = torch.stack([g if g is not None else torch.zeros_like(grads[0]) for g in grads])
        dist.all_reduce(stacked, op=dist.ReduceOp.SUM, group=ctx.group)
        return stacked[dist.get_rank(ctx.group)], None


def all_gather_with_grad(tensor: Tensor, group: dist.ProcessGroup | None = None) -> Tensor:
    """Every rank's ``tensor`` [n, ...] concatenated in rank order [N·n, ...], gradients flowing back to
    each rank's own slice. Every rank must pass the same shape. One process (or no process group): as is.

    One home for this: ``torch.distributed.nn.functional.all_gather`` is deprecated in torch 2.13."""
    if not dist.is_available() or not dist.is_initialized() or dist.get_world_size(group) == 1:
        return tensor
    return torch.cat(_AllGather.apply(tensor, group), dim=0)


def all_gather_detached(tensor: Tensor, group: dist.ProcessGroup | None = None) -> Tensor:
    """The common mistake, kept for the test that must catch it: other ranks' slices carry no gradient
    (only this rank's own slice does), so their terms of the loss are missing from the gradients."""
    if not dist.is_available() or not dist.is_initialized() or dist.get_world_size(group) == 1:
        return tensor
    slots = [torch.empty_like(tensor) for _ in range(dist.get_world_size(group))]
    dist.all_gather(slots, tensor.detach().contiguous(), group=group)
    slots[dist.get_rank(group)] = tensor
    return torch.cat(slots, dim=0)


@dataclass
class DistributedContext:
    """This process's place in the job: ``rank`` of ``world_size``, the device it trains on."""

    rank: int
    world_size: int
    device: torch.device
    gather: Callable[[Tensor], Tensor] = all_gather_with_grad

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def rows(self, batch_size: int) -> slice:
        """This rank's rows of a global batch of ``batch_size`` (B must be a multiple of the world size)."""
        if batch_size % self.world_size:
            raise ValueError(f"batch_size {batch_size} must be a multiple of the world size "
                             f"{self.world_size}")
        n = batch_size // self.world_size
        return slice(self.rank * n, (self.rank + 1) * n)

    def all_reduce_gradients(self, params: Sequence[nn.Parameter], stop: bool = False) -> bool:
        """Sum every parameter's gradient over ranks (one flat all-reduce); returns whether any rank asked
        to stop (a flag carried in the same message, so all ranks stop at the same step)."""
        grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
        flat = torch.cat([g.reshape(-1) for g in grads] + [grads[0].new_tensor([float(stop)])])
        dist.all_reduce(flat, op=dist.ReduceOp.SUM)
        offset = 0
        for p, g in zip(params, grads):
            n = g.numel()
            if p.grad is None:
                p.grad = g
            p.grad.copy_(flat[offset : offset + n].view_as(g))
            offset += n
        return bool(flat[-1] > 0)

    def broadcast_parameters(self, modules: Sequence[nn.Module]) -> None:
        """Rank 0's parameters and buffers on every rank (identical starting points)."""
        with torch.no_grad():
            for module in modules:
                for t in [*module.parameters(), *module.buffers()]:
                    dist.broadcast(t.data, src=0)

    def all_reduce_sum(self, value: Tensor) -> Tensor:
        """The sum over ranks of a detached ``value``."""
        out = value.detach().clone()
        dist.all_reduce(out, op=dist.ReduceOp.SUM)
        return out

    def broadcast_object(self, obj: object) -> object:
        box = [obj]
        dist.broadcast_object_list(box, src=0)
        return box[0]

    def barrier(self) -> None:
        dist.barrier()


def setup(device: str = "cpu") -> DistributedContext | None:
    """Join the job torchrun started (env ``WORLD_SIZE`` > 1): gloo on CPU, nccl on CUDA (one GPU per
    rank, ``LOCAL_RANK``). None when the process runs alone."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return None
    if not dist.is_available():
        raise RuntimeError("WORLD_SIZE > 1 but this torch build has no torch.distributed")
    dev = torch.device(device)
    if dev.type == "cuda":
        dev = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
    return DistributedContext(dist.get_rank(), dist.get_world_size(), dev)


def teardown(ctx: DistributedContext | None) -> None:
    """Leave the job :func:`setup` joined (nothing for a process that runs alone)."""
    if ctx is not None and dist.is_initialized():
        dist.destroy_process_group()


def local_logits(model: nn.Module, anchor: Tensor, future: Tensor, delta: Tensor, ctx: DistributedContext,
                 bf16: bool = False) -> tuple[Tensor, Tensor, Tensor]:
    """(this rank's rows of M [n, B] in global column order, ψ of its anchors [n, d], ψ of its positive
    futures [n, d]) for its n local pairs."""
    n = anchor.shape[0]
    if model.modulated:
        # futures are inputs: gathered without gradient, then encoded here under these anchors' Δ. Own
        # futures first, so the diagonal of the [n, B] block is each anchor's own positive.
        everyone = _gather_plain(future)
        others = torch.cat([everyone[: ctx.rank * n], everyone[(ctx.rank + 1) * n :]])
        logits, psi_a, psi_f = model.contrastive_logits(anchor, torch.cat([future, others]), delta, 0, bf16)
        logits = logits[0]
        order = torch.cat([logits[:, n : n + ctx.rank * n], logits[:, :n], logits[:, n + ctx.rank * n :]], 1)
        return order, psi_a, psi_f
    psi_a, psi_f = model.encode(anchor, delta), model.encode(future, delta)
    phi = psi_a @ model.A.t()
    return squared_distance_logits(phi, ctx.gather(psi_f)), psi_a, psi_f


def _gather_plain(tensor: Tensor) -> Tensor:
    slots = [torch.empty_like(tensor) for _ in range(dist.get_world_size())]
    dist.all_gather(slots, tensor.contiguous())
    return torch.cat(slots)


def distributed_objective(model: nn.Module, dual: NormConstraint, batch: dict[str, Tensor],
                          ctx: DistributedContext, convention: str = "softmax", negatives_group: int = 0,
                          bf16: bool = False) -> tuple[Tensor, Tensor]:
    """(this rank's objective, logged [loss, accuracy, l2] of the whole global batch).

    ``batch`` is the *global* batch (every rank draws the same); this rank uses its rows. The objectives'
    sum over ranks is the single-process ``loss + dual(l2)``, and so are their summed gradients."""
    if model.kind not in SUPPORTED_KINDS:
        raise ValueError(f"distributed training supports {SUPPORTED_KINDS}, not {model.kind!r}")
    rows = ctx.rows(batch["anchor"].shape[0])
    anchor, future, delta = batch["anchor"][rows], batch["future"][rows], batch["delta"][rows]
    total = batch["anchor"].shape[0]
    if negatives_group:  # groups inside a rank's rows need nothing from the other ranks but the sums
        n = anchor.shape[0]
        if n % negatives_group:
            raise ValueError(f"each rank's {n} rows must be a multiple of "
                             f"loss.negatives_group={negatives_group}")
        logits, psi_a, psi_f = model.contrastive_logits(anchor, future, delta, negatives_group, bf16)
        share = n / total
    else:
        rows_m, psi_a, psi_f = local_logits(model, anchor, future, delta, ctx, bf16)
        logits = ctx.gather(rows_m).unsqueeze(0)  # the whole [1, B, B], gradients to every rank's rows
        share = 1.0 / ctx.world_size  # every rank computes the same whole-batch loss: count it once
    if convention == "ivi_code":
        loss, acc = ivi_code_info_nce(logits, model.latent_dim)
    else:
        loss, acc = info_nce(logits, convention)
    # this rank's share of l2 = ½(mean ψ_a² + mean ψ_f²) over the global batch
    l2_share = 0.5 * (psi_a.pow(2).sum() + psi_f.pow(2).sum()) / (total * model.latent_dim)
    # one all-reduce for the three global statistics: loss, accuracy (shares) and l2 (detached)
    stats = ctx.all_reduce_sum(torch.stack([loss.detach() * share, acc.to(loss.dtype) * share,
                                            l2_share.detach()]))
    l2 = stats[2]
    dual_term = dual.log_multiplier * (dual.target - l2) / ctx.world_size
    objective = share * loss + dual.multiplier * l2_share + dual_term
    return objective, stats


def objective_fn(model: nn.Module, dual: NormConstraint, ctx: DistributedContext, loss_cfg: object
                 ) -> Callable[[dict[str, Tensor]], tuple[Tensor, Tensor]]:
    """train_repr's ``loss_fn`` for one rank: batch → (this rank's objective, logged global statistics)."""

    def loss_fn(batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        return distributed_objective(model, dual, batch, ctx, loss_cfg.convention, loss_cfg.negatives_group,
                                     loss_cfg.bf16)

    return loss_fn


def check_supported(kind: str, batch_size: int, world_size: int) -> None:
    """One-line errors, before any work, for a run the distributed path cannot do."""
    if kind not in SUPPORTED_KINDS:
        raise ValueError(f"distributed training (WORLD_SIZE={world_size}) supports model.kind in "
                         f"{SUPPORTED_KINDS}, not {kind!r}: run it as one process")
    if batch_size % world_size:
        raise ValueError(f"batch_size={batch_size} must be a multiple of WORLD_SIZE={world_size}")
