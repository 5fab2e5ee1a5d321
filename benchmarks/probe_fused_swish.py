"""Probe, not library code: would a hand-written fused FiLM + swish CPU kernel bring a cold query under 20 ms?

    python benchmarks/probe_fused_swish.py --threads 2   # -> results/benchmarks/fused_swish_probe.json

The planner's cold query is dominated by ψ_Δ of the 50k held-out states, and that encode by
eleven swishes and five FiLM passes over [50k, 64] activations (``bench_planning.py``). This probe
JIT-compiles (``torch.utils.cpp_extension``, needs g++, ninja and AVX-512) one AVX-512 pass that does, per
block, h ← swish(λ⊙h + β) and a ← swish(h) in one read of h, with a faster exp (ATen's ``exp_u20``) and a
division-free reciprocal (``rcp14`` and a Newton step), and runs the frozen encoder's own weights
through it, interleaved with the library's :class:`~momo_rl.models.encoders.FrozenEncoder` on the same
inputs in the same process (the VM's speed drifts). It reports both medians and their largest difference.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

import torch

# bench_planning is a sibling module: on sys.path as this script's folder
from bench_planning import REPO, gemm_gflops, publish, support_states

from momo_rl.models.config import ModelConfig
from momo_rl.models.encoders import FrozenEncoder
from momo_rl.models.representation import make_representation
from momo_rl.runs import describe_machine

KERNEL = r"""
#include <torch/extension.h>
#include <ATen/Parallel.h>
#include <ATen/cpu/vec/vec.h>
#include <immintrin.h>

static inline __m512 swish16(__m512 x) {
  __m512 e = at::vec::Vectorized<float>(_mm512_sub_ps(_mm512_setzero_ps(), x)).exp_u20();
  __m512 d = _mm512_add_ps(_mm512_set1_ps(1.f), e);
  __m512 r = _mm512_rcp14_ps(d);
  r = _mm512_mul_ps(r, _mm512_fnmadd_ps(d, r, _mm512_set1_ps(2.f)));
  return _mm512_mul_ps(x, r);
}

// h <- swish(scale * h + shift) in place and, when with_a, a <- swish(h);
// h, a [rows, w] contiguous, w % 16 == 0
void film_swish_pair(torch::Tensor h, torch::Tensor scale, torch::Tensor shift, torch::Tensor a,
                     bool with_a) {
  const int64_t rows = h.size(0), w = h.size(1);
  float* hp = h.data_ptr<float>();
  float* ap = a.data_ptr<float>();
  const float* sc = scale.data_ptr<float>();
  const float* sh = shift.data_ptr<float>();
  at::parallel_for(0, rows, 256, [&](int64_t begin, int64_t end) {
    for (int64_t i = begin; i < end; ++i) {
      for (int64_t j = 0; j < w; j += 16) {
        __m512 pre = _mm512_fmadd_ps(_mm512_loadu_ps(sc + j), _mm512_loadu_ps(hp + i * w + j),
                                     _mm512_loadu_ps(sh + j));
        __m512 y = swish16(pre);
        _mm512_storeu_ps(hp + i * w + j, y);
        if (with_a) _mm512_storeu_ps(ap + i * w + j, swish16(y));
      }
    }
  });
}
"""


def fused_encode(enc: FrozenEncoder, x: torch.Tensor, ext: object, h_buf: torch.Tensor,
                 a_buf: torch.Tensor) -> torch.Tensor:
    """``enc(x)`` with each block's FiLM and both swishes in one fused pass (no inner FiLM), through the
    two given [rows, width] buffers (kept from call to call, as the library's encoder keeps its own)."""
    rows, width = h_buf.shape
    out_t = x.new_empty(enc.w_out.shape[0], x.shape[0])
    ones, zeros = torch.ones(width), torch.zeros(width)
    for start in range(0, x.shape[0], rows):
        chunk = x[start : start + rows]
        h, a = h_buf[: chunk.shape[0]], a_buf[: chunk.shape[0]]
        torch.addmm(enc.b_in, chunk, enc.w_in, out=h)
        ext.film_swish_pair(h, ones, zeros, a, True)  # h = swish(input pre-activation), a = swish(h)
        for i, block in enumerate(enc.blocks):
            h.addmm_(a, block.weight_t)
            # a = swish(h) feeds the next block: none after the last (11 swishes, as the library's)
            ext.film_swish_pair(h, block.scale, block.shift, a, i + 1 < len(enc.blocks))
        torch.addmm(enc.b_out, enc.w_out, h.t(), out=out_t[:, start : start + chunk.shape[0]])
    return out_t.t()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--support", type=int, default=50_000)
    p.add_argument("--repeats", type=int, default=41)
    p.add_argument("--out", default=str(REPO / "results" / "benchmarks" / "fused_swish_probe.json"))
    args = p.parse_args()
    capability = torch.backends.cpu.get_cpu_capability()
    if capability != "AVX512":
        sys.exit(f"this probe's kernel needs AVX-512; this CPU offers {capability}")
    from torch.utils.cpp_extension import load_inline

    ext = load_inline("momo_fused_swish_probe", cpp_sources=KERNEL, functions=["film_swish_pair"],
                      extra_cflags=["-O3", "-march=native", "-fopenmp", "-DCPU_CAPABILITY_AVX512"],
                      extra_ldflags=["-fopenmp"])
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    gemm_before = gemm_gflops("cpu")
    rep = make_representation(ModelConfig(kind="momo", latent_dim=4)).eval()
    obs, _ = support_states(args.support, 0, "cpu")
    enc = rep.encoder_at(0.5)
    if any(b.inner is not None or b.scale is None for b in enc.blocks):
        sys.exit("the probe covers the paper's MoMo encoder (FiLM at block outputs, none inside blocks)")
    buffers = torch.empty(enc.rows, enc.w_in.shape[1]), torch.empty(enc.rows, enc.w_in.shape[1])
    ref, fused = enc(obs), fused_encode(enc, obs, ext, *buffers)
    max_diff = (ref - fused).abs().max().item()
    library_ms, fused_ms = [], []
    for _ in range(args.repeats):
        paths = ((library_ms, lambda: enc(obs)), (fused_ms, lambda: fused_encode(enc, obs, ext, *buffers)))
        for runs, fn in paths:
            t = time.perf_counter()
            fn()
            runs.append((time.perf_counter() - t) * 1e3)
    result = {
        "machine": describe_machine("cpu"),
        "threads": torch.get_num_threads(),
        "support_states": args.support,
        "library_encode_ms": round(statistics.median(library_ms), 3),
        "fused_kernel_encode_ms": round(statistics.median(fused_ms), 3),
        "library_encode_ms_quartiles": [round(q, 3) for q in statistics.quantiles(library_ms, n=4)],
        "fused_kernel_encode_ms_quartiles": [round(q, 3) for q in statistics.quantiles(fused_ms, n=4)],
        "max_abs_difference": max_diff,
        "embedding_scale": round(ref.abs().max().item(), 4),
        "gemm_gflops_before_after": [round(gemm_before, 1), round(gemm_gflops("cpu"), 1)],
    }
    publish(result, args.out)


if __name__ == "__main__":
    main()
