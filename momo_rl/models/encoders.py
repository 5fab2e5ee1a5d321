"""The residual MLP encoder ψ of IvI, with optional FiLM modulation of its pre-activations (MoMo)."""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn


class ResidualMLP(nn.Module):
    """ψ: Linear(d_in→w)+swish, ``n_blocks`` × [x = swish(W2 W1 swish(x) + x)], Linear(w→d_out).

    FiLM (paper eq. film-layer) replaces ``swish(h)`` by ``swish(λ⊙h + β)`` at each modulation site:
    the input layer and every block output, plus the activation inside each block when ``film_inner``.
    ``scales``/``shifts`` are sequences of ``num_sites`` tensors broadcastable against the hidden
    activations, so one call can evaluate B futures under B anchors' preferences ([B, 1, w] against
    [1, B, w]) without copying the input layer.
    """

    # Inference on more rows than this on CPU (no autograd, one Δ) goes through :meth:`freeze`, in chunks
    # of this many rows through two reused [rows, width] buffers (see :class:`FrozenEncoder`); 0 turns it off.
    cpu_inference_rows: int = 8192

    def __init__(self, in_dim: int, out_dim: int, width: int = 64, n_blocks: int = 5,
                 film_inner: bool = False, device: torch.device | str | None = None):
        super().__init__()
        self.in_dim, self.out_dim, self.width, self.n_blocks = in_dim, out_dim, width, n_blocks
        self.film_inner = film_inner
        self.input = nn.Linear(in_dim, width, device=device)
        self.inner = nn.ModuleList(nn.Linear(width, width, device=device) for _ in range(n_blocks))
        self.outer = nn.ModuleList(nn.Linear(width, width, device=device) for _ in range(n_blocks))
        self.output = nn.Linear(width, out_dim, device=device)

    @property
    def num_sites(self) -> int:
        return 1 + self.n_blocks * (2 if self.film_inner else 1)

    def forward(self, x: Tensor, scales: Sequence[Tensor] | None = None,
                shifts: Sequence[Tensor] | None = None) -> Tensor:
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"encoder expects inputs [..., {self.in_dim}], got {tuple(x.shape)}")
        rows = self.cpu_inference_rows
        if (rows and x.device.type == "cpu" and x.dim() == 2 and x.shape[0] > rows
                and not torch.is_grad_enabled() and self._shared(scales, shifts)):
            return self.freeze(scales, shifts)(x).contiguous()  # row-major, as for any other input
        # the input layer's output is this call's own temporary: without autograd the trunk may overwrite it
        return self.trunk(self.input(x), scales, shifts, reuse_input=True)

    def _shared(self, scales: Sequence[Tensor] | None, shifts: Sequence[Tensor] | None) -> bool:
        """No FiLM, or one (λ, β) per site shared by every row (a single Δ)."""
        if scales is None:
            return shifts is None
        return (shifts is not None and len(scales) == len(shifts) == self.num_sites
                and all(t.numel() == self.width for t in (*scales, *shifts)))

    def freeze(self, scales: Sequence[Tensor] | None = None,
               shifts: Sequence[Tensor] | None = None) -> FrozenEncoder:
        """This encoder at one (λ, β) per site (one Δ; none without FiLM) as inference-only weights."""
        if not self._shared(scales, shifts):
            raise ValueError(f"freeze needs no FiLM or one (λ, β) of {self.width} values for each of the "
                             f"{self.num_sites} sites")
        with torch.no_grad():
            w = self.width
            sc = [t.reshape(w) for t in scales] if scales is not None else None
            sh = [t.reshape(w) for t in shifts] if shifts is not None else None
            w_in, b_in = self.input.weight, self.input.bias
            if sc is not None:
                w_in, b_in = sc[0].unsqueeze(1) * w_in, torch.addcmul(sh[0], sc[0], b_in)
            blocks = []
            site = 1
            for inner, outer in zip(self.inner, self.outer):
                weight, bias = _block_product(inner, outer)
                weight_t = weight.t()
                inner_film = None
                if sc is not None and self.film_inner:
                    inner_film, site = (sc[site], sh[site]), site + 1
                scale = None if sc is None else sc[site]
                shift = bias if sc is None else torch.addcmul(sh[site], sc[site], bias)
                blocks.append(FrozenBlock(weight_t, inner_film, scale, shift))
                site += 1
            # copies, not views of the parameters: a frozen encoder stays what it was if training goes on
            return FrozenEncoder(w_in.t().clone(), b_in.clone(), tuple(blocks), self.output.weight.clone(),
                                 self.output.bias.unsqueeze(1).clone(), self.cpu_inference_rows)

    def trunk(self, h: Tensor, scales: Sequence[Tensor] | None = None,
              shifts: Sequence[Tensor] | None = None, dtype: torch.dtype | None = None,
              reuse_input: bool = False) -> Tensor:
        """Everything after the (Δ-independent) input layer; ``h`` is the input layer's pre-activation.

        A block has no nonlinearity between W1 and W2, so it applies their product W = W2 W1 (bias
        c = W2 b1 + b2): one [N, w]×[w, w] matmul per block instead of two, the residual added by the same
        addmm, and c folded into the FiLM shift (λ⊙(h + c) + β = λ⊙h + (β + λ⊙c)). The function and the
        gradients of W1, b1, W2, b2 are those of the two-layer block; only the rounding differs.
        ``dtype`` (e.g. bfloat16) runs the whole trunk, weights and activations, in that precision.
        ``reuse_input``: ``h`` is a temporary the caller drops; without autograd the FiLM, activation and
        residual updates then run in place on it (same values, bit for bit: the same kernels write into
        an existing buffer), sparing a fresh [N, w] tensor per op, the bulk of a large encode's time.
        """
        if dtype is not None:
            h = h.to(dtype)
            scales = None if scales is None else [s.to(dtype) for s in scales]
            shifts = None if shifts is None else [s.to(dtype) for s in shifts]
        film = scales is not None
        if film and (len(scales) != self.num_sites or shifts is None or len(shifts) != self.num_sites):
            raise ValueError(f"FiLM needs {self.num_sites} scales and shifts")
        inplace = reuse_input and not torch.is_grad_enabled() and h.is_contiguous()
        site = 0

        def act(pre: Tensor, bias: Tensor | None = None, keep: bool = False) -> Tensor:
            """swish(λ⊙(pre + bias) + β) of this site; ``keep`` leaves pre intact (the residual reads it)."""
            nonlocal site
            overwrite = inplace and not keep
            if film:
                shift = shifts[site] if bias is None else torch.addcmul(shifts[site], scales[site], bias)
                # in place only where λ, β broadcast to pre's own shape (not the pairwise [K, K] case)
                fits = torch.broadcast_shapes(pre.shape, shift.shape, scales[site].shape) == pre.shape
                out = pre if (overwrite and fits) else None
                pre = torch.addcmul(shift, scales[site], pre, out=out)
                site += 1
            elif bias is not None:
                pre = pre.add_(bias) if overwrite else pre + bias
            fresh = film or bias is not None  # pre is now this site's own temporary, whatever ``keep``
            return F.silu(pre, inplace=inplace and (fresh or overwrite))

        x = act(h)
        for inner, outer in zip(self.inner, self.outer):
            weight, bias = (t.to(h.dtype) for t in _block_product(inner, outer))
            a = act(x, keep=True) if (film and self.film_inner) else F.silu(x)
            flat, a = x.reshape(-1, self.width), a.reshape(-1, self.width)
            if inplace and x.is_contiguous():  # flat is a view of x: the residual sum overwrites x
                flat = flat.addmm_(a, weight.t())
            else:
                flat = torch.addmm(flat, a, weight.t())  # x + a Wᵀ
            x = act(flat.reshape(x.shape), bias)
        return F.linear(x, self.output.weight.to(x.dtype), self.output.bias.to(x.dtype))


def _block_product(inner: nn.Linear, outer: nn.Linear) -> tuple[Tensor, Tensor]:
    """W = W2 W1 and c = W2 b1 + b2 of a block with no nonlinearity between its two layers."""
    return outer.weight @ inner.weight, torch.addmv(outer.bias, outer.weight, inner.bias)


class _ChunkScratch(threading.local):
    """The two [rows, width] work buffers of :class:`FrozenEncoder`'s CPU chunks, kept per thread.

    Reused from call to call: fresh 2 MB buffers per call cost 1.0–1.4 ms of a cold 50k-row query
    (paired in one process; pages faulted in again and cache-cold, 25–150 minor faults per call on this
    VM). One pair per thread, so concurrent encodes in different threads never share them;
    2 × rows × width floats stay held.
    """

    buffers: tuple[Tensor, Tensor] | None = None

    def get(self, rows: int, width: int, like: Tensor) -> tuple[Tensor, Tensor]:
        """Buffers of at least ``rows`` rows (to slice) and ``width`` columns, in ``like``'s dtype, device."""
        b = self.buffers
        if (b is None or b[0].shape[0] < rows or b[0].shape[1] != width or b[0].dtype != like.dtype
                or b[0].device != like.device):
            # normal tensors even when first made under inference_mode: inference tensors could not be
            # written in place by a later call outside it
            with torch.inference_mode(False):
                b = self.buffers = (like.new_empty(rows, width), like.new_empty(rows, width))
        return b


_CHUNK_SCRATCH = _ChunkScratch()


@dataclass(frozen=True, eq=False)
class FrozenBlock:
    """One residual block at a fixed Δ: x ← swish(scale⊙(x + a Wᵀ) + shift), a = swish(x) or, with
    ``inner`` = (λ, β), swish(λ⊙x + β). ``shift`` holds the block's bias c (scale⊙c + β)."""

    weight_t: Tensor  # (W2 W1)ᵀ [w, w]: no nonlinearity between the two layers
    inner: tuple[Tensor, Tensor] | None
    scale: Tensor | None
    shift: Tensor


@dataclass(frozen=True, eq=False)  # tensors have no truth value: compare encoders by identity
class FrozenEncoder:
    """ψ (ψ_Δ at one Δ) as plain inference weights: ``FrozenEncoder(x)`` for x [N, d_in] → [N, d_out].

    Made by :meth:`ResidualMLP.freeze`; computes what the encoder computes at that Δ, equal up to float
    rounding, without autograd. Freezing once per Δ does the Δ-only work once (the FiLM generator, the
    block products W2 W1, the FiLM shifts): a planner keeps one per queried Δ and encodes both the
    held-out set and every query's endpoints with it.

    How, and why (CPU, 50k rows, width 64, 2 threads): rows go in chunks of ``rows`` (8192) through
    two [rows, width] buffers, the same ones from call to call (per thread, ``_ChunkScratch``): the
    one-piece trunk allocates, faults in and streams a fresh 12.8 MB tensor through DRAM per op (≈ 35 ms
    against ≈ 21 ms). The input site's FiLM is folded into the input layer (λ⊙(W x + b) + β =
    (λW) x + (λ⊙b + β)), and the [N, d_out] output is computed transposed, Wₒ hᵀ into a [d_out, N]
    buffer (MKL's [N, 64] × [64, 4] is ≈ 2× slower than [4, 64] × [64, N]), so the result is that
    buffer's transpose, a column-major [N, d_out] view: the nearest-neighbour index takes it as it is
    (its squared norms and distance matmul read the d_out columns as contiguous rows);
    ``ResidualMLP.forward`` hands callers a row-major copy. Off the CPU it runs in one piece.
    """

    w_in: Tensor  # [d_in, w]
    b_in: Tensor  # [w]
    blocks: tuple[FrozenBlock, ...]
    w_out: Tensor  # [d_out, w]
    b_out: Tensor  # [d_out, 1]
    rows: int = 8192

    def __call__(self, x: Tensor) -> Tensor:
        if x.dim() != 2 or x.shape[1] != self.w_in.shape[0]:
            raise ValueError(f"frozen encoder expects inputs [N, {self.w_in.shape[0]}], got {tuple(x.shape)}")
        with torch.no_grad():
            n_rows = x.shape[0]
            width = self.w_in.shape[1]
            out_t = x.new_empty(self.w_out.shape[0], n_rows)
            if self.rows and x.device.type == "cpu":
                rows = max(1, min(self.rows, n_rows))
                h_buf, a_buf = _CHUNK_SCRATCH.get(rows, width, x)  # a 2-row call keeps larger ones
            else:
                rows = max(1, n_rows)
                h_buf, a_buf = x.new_empty(rows, width), x.new_empty(rows, width)
            for start in range(0, n_rows, rows):
                chunk = x[start : start + rows]
                n = chunk.shape[0]
                h, a = h_buf[:n], a_buf[:n]
                torch.addmm(self.b_in, chunk, self.w_in, out=h)
                F.silu(h, inplace=True)
                for block in self.blocks:
                    if block.inner is not None:
                        torch.addcmul(block.inner[1], block.inner[0], h, out=a)
                        F.silu(a, inplace=True)
                    else:
                        torch.ops.aten.silu.out(h, out=a)
                    h.addmm_(a, block.weight_t)  # h + a Wᵀ: the residual sum, in place
                    if block.scale is not None:
                        torch.addcmul(block.shift, block.scale, h, out=h)
                    else:
                        h.add_(block.shift)
                    F.silu(h, inplace=True)
                torch.addmm(self.b_out, self.w_out, h.t(), out=out_t[:, start : start + n])
            return out_t.t()
