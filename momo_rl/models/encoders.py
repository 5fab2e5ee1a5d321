"""The residual MLP encoder ψ of IvI, with optional FiLM modulation of its pre-activations (MoMo)."""

from __future__ import annotations

from collections.abc import Sequence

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
        # the input layer's output is this call's own temporary: without autograd the trunk may overwrite it
        return self.trunk(self.input(x), scales, shifts, reuse_input=True)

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
            weight = (outer.weight @ inner.weight).to(h.dtype)
            bias = torch.addmv(outer.bias, outer.weight, inner.bias).to(h.dtype)
            a = act(x, keep=True) if (film and self.film_inner) else F.silu(x)
            flat, a = x.reshape(-1, self.width), a.reshape(-1, self.width)
            if inplace and x.is_contiguous():  # flat is a view of x: the residual sum overwrites x
                flat = flat.addmm_(a, weight.t())
            else:
                flat = torch.addmm(flat, a, weight.t())  # x + a Wᵀ
            x = act(flat.reshape(x.shape), bias)
        return F.linear(x, self.output.weight.to(x.dtype), self.output.bias.to(x.dtype))
