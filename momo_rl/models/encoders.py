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

    # Inference on many rows on CPU goes in chunks of this many, through two reused [rows, width] buffers
    # (see :meth:`_inference_in_chunks`); 0 turns it off.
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
            return self._inference_in_chunks(x, scales, shifts, rows)
        # the input layer's output is this call's own temporary: without autograd the trunk may overwrite it
        return self.trunk(self.input(x), scales, shifts, reuse_input=True)

    def _shared(self, scales: Sequence[Tensor] | None, shifts: Sequence[Tensor] | None) -> bool:
        """No FiLM, or one (λ, β) per site shared by every row (a single Δ)."""
        if scales is None:
            return shifts is None
        return (shifts is not None and len(scales) == len(shifts) == self.num_sites
                and all(t.numel() == self.width for t in (*scales, *shifts)))

    def _inference_in_chunks(self, x: Tensor, scales: Sequence[Tensor] | None,
                             shifts: Sequence[Tensor] | None, rows: int) -> Tensor:
        """The trunk's ops, value for value, ``rows`` rows at a time into two reused buffers.

        Why: a 50k-row encode (the planner's support under a new Δ) is bound by memory, not by its
        [N, 64] × [64, 64] matmuls: each op of the one-piece trunk allocates and faults in a fresh
        12.8 MB tensor and streams it through DRAM. In 8192-row chunks the two [rows, width] buffers stay
        in cache and are allocated once (50k states, width 64, 2 threads: ≈ 22 ms against ≈ 35 ms).
        The same ops on the same values; only a matmul kernel's blocking (so its summation order) may
        change with the row count: equal up to float rounding (on that 50k benchmark, bit for bit).
        Not :meth:`trunk` per chunk with a scratch buffer: that recomputes the block products W2 W1 and
        the FiLM shifts for every chunk (measured: 23.2 against 20.5 ms per 50k encode under the profiler).
        """
        w = self.width
        film = scales is not None
        sc = [t.reshape(w) for t in scales] if film else None
        sh = [t.reshape(w) for t in shifts] if film else None
        blocks = []
        site = 1
        for inner, outer in zip(self.inner, self.outer):
            weight = (outer.weight @ inner.weight).t()
            bias = torch.addmv(outer.bias, outer.weight, inner.bias)
            inner_site = None
            if film and self.film_inner:
                inner_site, site = site, site + 1
            shift = torch.addcmul(sh[site], sc[site], bias) if film else bias
            blocks.append((weight, inner_site, site if film else None, shift))
            site += 1
        out = x.new_empty(x.shape[0], self.out_dim)
        h_buf, a_buf = x.new_empty(rows, w), x.new_empty(rows, w)
        w_in, w_out = self.input.weight.t(), self.output.weight.t()
        for start in range(0, x.shape[0], rows):
            chunk = x[start : start + rows]
            n = chunk.shape[0]
            h, a = h_buf[:n], a_buf[:n]
            torch.addmm(self.input.bias, chunk, w_in, out=h)
            if film:
                torch.addcmul(sh[0], sc[0], h, out=h)
            F.silu(h, inplace=True)
            for weight, inner_site, film_site, shift in blocks:
                if inner_site is not None:
                    torch.addcmul(sh[inner_site], sc[inner_site], h, out=a)
                    F.silu(a, inplace=True)
                else:
                    torch.ops.aten.silu.out(h, out=a)
                h.addmm_(a, weight)  # h + a Wᵀ: the residual sum, in place
                if film_site is not None:
                    torch.addcmul(shift, sc[film_site], h, out=h)
                else:
                    h.add_(shift)
                F.silu(h, inplace=True)
            torch.addmm(self.output.bias, h, w_out, out=out[start : start + n])
        return out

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
