"""Hand-fused GPU kernels for the video UNet (Pallas, Triton backend).

``temporal_attention(q, k, v, heads)``: the temporal transformers' self-attention over the frames
of every pixel, read and written in the UNet's frames-major (B, T, H*W, C) layout (section below).
The UNet's default on GPU since 2026-12-25: 2.8-3.1 ms off the full SVD step on an H100.

``geglu_matmul(x, w, b)`` computes diffusers' GEGLU, ``h * gelu(gate)`` with ``[h | gate] = x @ w + b``,
in one kernel. XLA runs it as a cuBLAS GEMM that writes the (M, 2F) projection to memory, then an
elementwise kernel that reads it back and writes the (M, F) result. At SVD's top level (134,400
tokens, F = 1,280) that is 1.4 GB of traffic per feed-forward that the product itself does not need;
the UNet has 15 such feed-forwards per level. Here each program computes one (bm, bn) tile of both
halves (two fp32 accumulators over the same x tile), adds the biases, applies the exact GELU and
writes only the (bm, bn) tile of the result.

The backward pass (``jax.custom_vjp``) recomputes the same function with XLA ops and
differentiates that, so the kernel can be used in training too.

On a backend other than GPU the kernel runs in Pallas' interpreter (tests); the UNet uses it only
when asked (``UNetConfig.geglu="pallas"``).

Measured on an H100 (2026-12-23, benchmarks/RESULTS.md): in the full SVD step it is *slower*
than XLA's cuBLAS GEMM + fused GELU, 117.9 against 109.1 ms, although it removes the ~9 ms of
GELU passes: its Triton GEMM (~180 TFLOP/s at the top level's K = 320) loses more than that
to cuBLAS. Hence not the default; it is the starting point for a faster epilogue-fused GEMM.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

# (bm, bn, bk, num_warps, num_stages); the benchmark can override it per run. The best of the
# block sweep on an H100 at three of SVD's four feed-forward shapes (benchmarks/RESULTS.md).
GEGLU_BLOCKS = (128, 128, 64, 8, 3)


def geglu_reference(x, w, b, out_dtype=None):
    """The same function in XLA ops, fp32 accumulation and epilogue: the kernel's reference and its
    backward pass. x (..., K), w (K, 2F), b (2F,) -> (..., F)."""
    out_dtype = out_dtype or x.dtype
    hg = jax.lax.dot_general(x, w.astype(x.dtype), (((x.ndim - 1,), (0,)), ((), ())),
                             preferred_element_type=jnp.float32) + b.astype(jnp.float32)
    h, g = jnp.split(hg, 2, axis=-1)
    return (h * gelu_exact(g)).astype(out_dtype)


def gelu_exact(x):
    """The exact (erf) GELU, x * (1 + erf(x / sqrt 2)) / 2, in fp32 (torch's formula).

    ``nn.gelu(approximate=False)`` computes the same through ``erfc``, which XLA expands into
    both of its branches (a polynomial and an exp-based tail) at every element: on an H100 the
    GEGLU elementwise kernels of the full SVD step took ~15 ms of 123 (benchmarks/RESULTS.md).
    ``erf`` is a single rational approximation, so the kernel is bound by memory instead."""
    x = x.astype(jnp.float32)
    return 0.5 * x * (1.0 + jax.lax.erf(x * np.float32(0.7071067811865476)))


# Abramowitz & Stegun 7.1.26: erf(x) = 1 - t (a1 + t (a2 + ... + t a5)) exp(-x^2), t = 1 / (1 + p x),
# x >= 0, odd extension; |error| <= 1.5e-7. Pallas' Triton lowering has no erf primitive.
_AS_P = np.float32(0.3275911)
_AS_A = tuple(np.float32(a) for a in (0.254829592, -0.284496736, 1.421413741, -1.453152027, 1.061405429))


def erf_kernel_approx(x):
    """erf in ops every Pallas backend lowers (exp, division, polynomials), fp32, |error| <= 1.5e-7."""
    x = x.astype(jnp.float32)
    ax = jnp.abs(x)
    t = 1.0 / (1.0 + _AS_P * ax)
    poly = _AS_A[4]
    for a in _AS_A[3::-1]:
        poly = a + t * poly
    y = 1.0 - t * poly * jnp.exp(-ax * ax)
    return jnp.where(x < 0, -y, y)


def _gelu_kernel(g):
    return 0.5 * g * (1.0 + erf_kernel_approx(g * np.float32(0.7071067811865476)))


def _kernel(x_ref, wh_ref, wg_ref, bh_ref, bg_ref, o_ref, *, k_steps: int, bk: int):
    from jax.experimental import pallas as pl

    bm, bn = o_ref.shape

    def body(i, accs):
        acc_h, acc_g = accs
        xs = x_ref[:, pl.ds(i * bk, bk)]
        acc_h += jnp.dot(xs, wh_ref[pl.ds(i * bk, bk), :], preferred_element_type=jnp.float32)
        acc_g += jnp.dot(xs, wg_ref[pl.ds(i * bk, bk), :], preferred_element_type=jnp.float32)
        return acc_h, acc_g

    zero = jnp.zeros((bm, bn), jnp.float32)
    acc_h, acc_g = jax.lax.fori_loop(0, k_steps, body, (zero, zero))
    h = acc_h + bh_ref[...].astype(jnp.float32)[None, :]
    g = acc_g + bg_ref[...].astype(jnp.float32)[None, :]
    o_ref[...] = (h * _gelu_kernel(g)).astype(o_ref.dtype)


def _pallas_geglu(x2, w, b, blocks, interpret: bool):
    from jax.experimental import pallas as pl

    M, K = x2.shape
    F = w.shape[1] // 2
    bm, bn, bk, warps, stages = blocks
    bn = min(bn, F)
    bk = min(bk, K)
    if F % bn or K % bk:
        raise ValueError(f"geglu_matmul: blocks bn={bn}, bk={bk} must divide F={F}, K={K}")
    Mp = -(-M // bm) * bm
    if Mp != M:  # rows past the end are computed on zeros and dropped
        x2 = jnp.pad(x2, ((0, Mp - M), (0, 0)))
    nj = F // bn
    kw = {}
    if not interpret:
        from jax.experimental.pallas import triton as plgpu

        kw["compiler_params"] = plgpu.CompilerParams(num_warps=warps, num_stages=stages)
    out = pl.pallas_call(
        functools.partial(_kernel, k_steps=K // bk, bk=bk),
        out_shape=jax.ShapeDtypeStruct((Mp, F), x2.dtype),
        grid=(Mp // bm, nj),
        in_specs=[
            pl.BlockSpec((bm, K), lambda i, j: (i, 0)),
            pl.BlockSpec((K, bn), lambda i, j: (0, j)),        # the h half of w
            pl.BlockSpec((K, bn), lambda i, j: (0, j + nj)),   # the gate half
            pl.BlockSpec((bn,), lambda i, j: (j,)),
            pl.BlockSpec((bn,), lambda i, j: (j + nj,)),
        ],
        out_specs=pl.BlockSpec((bm, bn), lambda i, j: (i, j)),
        interpret=interpret,
        **kw,
    )(x2, w, w, b, b)
    return out[:M] if Mp != M else out


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def _geglu(x, w, b, blocks, interpret):
    lead = x.shape[:-1]
    out = _pallas_geglu(x.reshape(-1, x.shape[-1]), w.astype(x.dtype), b, blocks, interpret)
    return out.reshape(lead + (out.shape[-1],))


def _geglu_fwd(x, w, b, blocks, interpret):
    return _geglu(x, w, b, blocks, interpret), (x, w, b)


def _geglu_bwd(blocks, interpret, res, g):
    x, w, b = res
    _, vjp = jax.vjp(geglu_reference, x, w, b)
    return vjp(g)


_geglu.defvjp(_geglu_fwd, _geglu_bwd)


def geglu_matmul(x, w, b, *, blocks=None, interpret: bool | None = None):
    """Fused GEGLU: ``h * gelu(gate)``, ``[h | gate] = x @ w + b``, exact (erf) GELU, fp32
    accumulation and epilogue, result in x's dtype.

    x (..., K); w (K, 2F), cast to x's dtype; b (2F,). ``blocks`` = (bm, bn, bk, num_warps,
    num_stages), default :data:`GEGLU_BLOCKS`; ``interpret`` defaults to True off GPU.
    Differentiable (the backward pass differentiates :func:`geglu_reference`)."""
    if w.ndim != 2 or w.shape[0] != x.shape[-1] or w.shape[1] % 2 or b.shape != (w.shape[1],):
        raise ValueError(f"geglu_matmul: x {x.shape}, w {w.shape}, b {b.shape}: expected x (..., K), "
                         "w (K, 2F), b (2F,)")
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    return _geglu(x, w, b, tuple(blocks or GEGLU_BLOCKS), bool(interpret))


# ---------------------------------------------------------------------------------------------
# Temporal self-attention in the frames-major layout
# ---------------------------------------------------------------------------------------------
#
# The SVD UNet's temporal transformer attends over the T frames of every pixel: for each (pixel,
# head), a (T x T) softmax of T = 25 queries and keys of 64 dims. Its activations are (B, T, S, C),
# frames major, so XLA's attention first transposes q, k and v to (B * S, heads, T, D) for batched
# GEMMs of 25 x 64 matrices, and transposes the output back. This kernel reads the (T, D) slice of
# each (pixel, head) straight from the (B, T, S, C) tensors (T rows of D contiguous elements) and
# writes the output in the same layout: q, k and v are read once, the output written once, and
# nothing else reaches memory. One program takes ``block_s`` pixels of one head; frames are padded
# to the next power of two inside the kernel (masked loads and stores), not in memory.

TATTN_BLOCKS = (16, 4, 2, 1)   # (pixels per program, num_warps, num_stages, pixels per dot)


def temporal_attention_reference(q, k, v, heads: int):
    """XLA form of :func:`temporal_attention`: q, k, v (B, T, S, C) -> (B, T, S, C), softmax over T
    per (batch, pixel, head), logits scaled by 1/sqrt(C / heads), fp32 softmax."""
    B, T, S, C = q.shape
    D = C // heads
    sh = lambda a: a.reshape(B, T, S, heads, D)  # noqa: E731
    logits = jnp.einsum("btshd,bushd->bshtu", sh(q), sh(k), preferred_element_type=jnp.float32)
    p = jax.nn.softmax(logits * np.float32(1.0 / np.sqrt(D)), axis=-1)
    o = jnp.einsum("bshtu,bushd->btshd", p.astype(v.dtype), sh(v), preferred_element_type=jnp.float32)
    return o.reshape(B, T, S, C).astype(q.dtype)


def _tattn_kernel(q_ref, k_ref, v_ref, o_ref, *, T: int, scale: float, group: int):
    """One program: ``bs`` pixels of one head, ``group`` pixels per pair of dots. With group G > 1
    the G pixels' (Tp, D) slices are stacked into (Tp G, D) operands and the (Tp G)^2 logits are
    masked to the block diagonal (a key counts only for queries of its own pixel): G times the
    FLOPs of the G separate products, in dots large enough to keep the tensor cores busy."""
    from jax.experimental import pallas as pl
    from jax.experimental.pallas import triton as plgpu

    Tp, bs, D = q_ref.shape
    G = group
    if G == 1:
        rows = (jnp.arange(Tp) < T)[:, None]           # (Tp, 1): the real frames
        valid = (jnp.arange(Tp) < T)[None, :]          # keys that exist
    else:
        rows = (jnp.arange(Tp) < T)[:, None, None]     # (Tp, 1, 1)
        r = jnp.arange(Tp * G)                         # row / column r is frame r // G of pixel r % G
        valid = ((r[:, None] % G) == (r[None, :] % G)) & ((r[None, :] // G) < T)

    def body(i, carry):
        idx = (slice(None), i, slice(None)) if G == 1 else (slice(None), pl.ds(i * G, G), slice(None))
        q, k, v = (plgpu.load(ref.at[idx], mask=rows, other=0.0) for ref in (q_ref, k_ref, v_ref))
        if G > 1:
            q, k, v = (a.reshape(Tp * G, D) for a in (q, k, v))
        s = jax.lax.dot_general(q, k, (((1,), (1,)), ((), ())), preferred_element_type=jnp.float32)
        s = jnp.where(valid, s * np.float32(scale), -jnp.inf)
        m = jnp.max(s, axis=1, keepdims=True)
        e = jnp.exp(s - m)
        denom = jnp.sum(e, axis=1, keepdims=True)
        o = jnp.dot(e.astype(v.dtype), v, preferred_element_type=jnp.float32) / denom
        if G > 1:
            o = o.reshape(Tp, G, D)
        plgpu.store(o_ref.at[idx], o.astype(o_ref.dtype), mask=rows)
        return carry

    jax.lax.fori_loop(0, bs // G, body, 0)


def _pallas_tattn(q, k, v, heads: int, blocks, interpret: bool):
    from jax.experimental import pallas as pl

    B, T, S, C = q.shape
    D = C // heads
    bs, warps, stages, group = (tuple(blocks) + (1,))[:4]
    if D & (D - 1) or bs < 1 or bs & (bs - 1) or group < 1 or group & (group - 1):
        raise ValueError(f"temporal_attention: head dim {D}, block_s {bs} and group {group} must be powers of two")
    while S % bs:  # the largest power of two <= block_s that divides the pixels (1 at worst)
        bs //= 2
    group = min(group, bs)
    Tp = 1 << max(T - 1, 0).bit_length()
    kw = {}
    if not interpret:
        from jax.experimental.pallas import triton as plgpu

        kw["compiler_params"] = plgpu.CompilerParams(num_warps=warps, num_stages=stages)
    spec = pl.BlockSpec((None, Tp, bs, D), lambda b, s, h: (b, 0, s, h))
    return pl.pallas_call(
        functools.partial(_tattn_kernel, T=T, scale=1.0 / np.sqrt(D), group=group),
        out_shape=jax.ShapeDtypeStruct((B, T, S, C), q.dtype),
        grid=(B, S // bs, heads),
        in_specs=[spec, spec, spec],
        out_specs=spec,
        interpret=interpret,
        **kw,
    )(q, k, v)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4, 5))
def _tattn(q, k, v, heads, blocks, interpret):
    return _pallas_tattn(q, k, v, heads, blocks, interpret)


def _tattn_fwd(q, k, v, heads, blocks, interpret):
    return _tattn(q, k, v, heads, blocks, interpret), (q, k, v)


def _tattn_bwd(heads, blocks, interpret, res, g):
    q, k, v = res
    _, vjp = jax.vjp(lambda a, b, c: temporal_attention_reference(a, b, c, heads), q, k, v)
    return vjp(g)


_tattn.defvjp(_tattn_fwd, _tattn_bwd)


def temporal_attention(q, k, v, heads: int, *, blocks=None, interpret: bool | None = None):
    """Self-attention over the frame axis of (B, T, S, C) tensors, in one Pallas kernel.

    For every batch b, pixel s and head h: ``softmax(q_h k_h^T / sqrt(D)) v_h`` over the T frames,
    with ``q_h = q[b, :, s, h*D:(h+1)*D]`` (T, D), D = C / heads. Returns (B, T, S, C) in q's dtype;
    fp32 logits and softmax. D must be a power of two. ``blocks`` = (pixels per program, a power of
    two, lowered until it divides S; num_warps; num_stages; optionally pixels per dot, a power of
    two, see ``_tattn_kernel``), default :data:`TATTN_BLOCKS`;
    ``interpret`` defaults to True off GPU. Differentiable (the backward pass
    differentiates :func:`temporal_attention_reference`)."""
    if q.ndim != 4 or k.shape != q.shape or v.shape != q.shape or q.shape[-1] % heads:
        raise ValueError(f"temporal_attention: q {q.shape}, k {k.shape}, v {v.shape}, heads {heads}: expected "
                         "three (B, T, S, C) tensors with C divisible by heads")
    if interpret is None:
        interpret = jax.default_backend() != "gpu"
    return _tattn(q, k, v, int(heads), tuple(blocks or TATTN_BLOCKS), bool(interpret))
