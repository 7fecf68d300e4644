"""The Pallas kernels (their interpreter on this CPU): the fused GEGLU against the same function in
XLA ops and against torch's GEGLU (diffusers' formula: h * gelu(gate), [h | gate] = x W + b); the
temporal attention against torch's scaled_dot_product_attention over the frame axis."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dreamitate_jax.video.kernels import (geglu_matmul, geglu_reference, temporal_attention,
                                          temporal_attention_reference)


def _data(M, K, F, seed=0):
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((M, K)).astype(np.float32)
    w = (rng.standard_normal((K, 2 * F)) / np.sqrt(K)).astype(np.float32)
    b = rng.standard_normal((2 * F,)).astype(np.float32)
    return x, w, b


@pytest.mark.parametrize("M", [128, 200])  # a multiple of bm, and one that is padded
def test_geglu_matmul_matches_torch(M):
    torch = pytest.importorskip("torch")
    x, w, b = _data(M, 64, 96)
    got = np.asarray(geglu_matmul(jnp.asarray(x), jnp.asarray(w), jnp.asarray(b), blocks=(64, 32, 32, 4, 3)))
    hg = torch.from_numpy(x) @ torch.from_numpy(w) + torch.from_numpy(b)
    h, g = hg.chunk(2, dim=-1)
    want = (h * torch.nn.functional.gelu(g)).numpy()
    assert got.shape == (M, 96)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)


def test_geglu_matmul_leading_dims_bf16_and_grad():
    x, w, b = _data(2 * 3 * 20, 32, 64, seed=1)
    x4 = jnp.asarray(x.reshape(2, 3, 20, 32))
    xb = x4.astype(jnp.bfloat16)
    got = geglu_matmul(xb, jnp.asarray(w), jnp.asarray(b), blocks=(32, 32, 16, 4, 3))
    assert got.shape == (2, 3, 20, 64) and got.dtype == jnp.bfloat16
    want = geglu_reference(xb, jnp.asarray(w), jnp.asarray(b))
    np.testing.assert_allclose(np.asarray(got, np.float32), np.asarray(want, np.float32), rtol=1e-2, atol=1e-2)

    def loss(f):
        return lambda x, w, b: jnp.sum(jnp.sin(f(x, w, b)))

    fused = jax.grad(loss(lambda x, w, b: geglu_matmul(x, w, b, blocks=(32, 32, 16, 4, 3))), (0, 1, 2))
    ref = jax.grad(loss(geglu_reference), (0, 1, 2))
    args = (x4, jnp.asarray(w), jnp.asarray(b))
    for a, c in zip(fused(*args), ref(*args)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=1e-4, atol=1e-4)


def test_geglu_matmul_bad_shapes():
    x, w, b = _data(16, 32, 64)
    with pytest.raises(ValueError, match="expected x"):
        geglu_matmul(jnp.asarray(x), jnp.asarray(w[:, :-1]), jnp.asarray(b[:-1]))
    with pytest.raises(ValueError, match="must divide"):
        geglu_matmul(jnp.asarray(x), jnp.asarray(w), jnp.asarray(b), blocks=(16, 48, 32, 4, 3))


def test_erf_kernel_approx_matches_scipy():
    from scipy.special import erf

    from dreamitate_jax.video.kernels import erf_kernel_approx

    x = np.concatenate([np.linspace(-6, 6, 20001), np.random.default_rng(1).standard_normal(5000) * 3])
    got = np.asarray(erf_kernel_approx(jnp.asarray(x, jnp.float32)), np.float64)
    # A&S's 1.5e-7 plus fp32 rounding of 1 - t p(t) exp(-x^2) (largest near |x| = 0.2)
    assert np.max(np.abs(got - erf(x.astype(np.float32).astype(np.float64)))) < 1e-6
    neg = np.asarray(erf_kernel_approx(jnp.asarray(-x, jnp.float32)), np.float64)
    np.testing.assert_array_equal(neg, -got)  # odd


def _qkv(B, T, S, C, seed=0):
    rng = np.random.default_rng(seed)
    return tuple(rng.standard_normal((B, T, S, C)).astype(np.float32) for _ in range(3))


@pytest.mark.parametrize("T,group", [(25, 1), (8, 1), (25, 4)])  # SVD's 25 frames (padded to 32 in the kernel),
def test_temporal_attention_matches_torch(T, group):  # a power of two; 4 pixels per block-diagonal dot
    torch = pytest.importorskip("torch")
    B, S, C, heads = 2, 32, 64, 4
    q, k, v = _qkv(B, T, S, C)
    got = np.asarray(temporal_attention(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), heads,
                                        blocks=(16, 4, 2, group)))
    # torch: (B, T, S, heads, D) -> (B, S, heads, T, D), attention over T
    to = lambda a: torch.from_numpy(a).reshape(B, T, S, heads, C // heads).permute(0, 2, 3, 1, 4)  # noqa: E731
    want = torch.nn.functional.scaled_dot_product_attention(to(q), to(k), to(v))
    want = want.permute(0, 3, 1, 2, 4).reshape(B, T, S, C).numpy()
    assert got.shape == (B, T, S, C)
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-5)
    ref = np.asarray(temporal_attention_reference(jnp.asarray(q), jnp.asarray(k), jnp.asarray(v), heads))
    np.testing.assert_allclose(ref, want, rtol=2e-5, atol=2e-5)


def test_temporal_attention_bf16_and_grad():
    q, k, v = (jnp.asarray(a) for a in _qkv(1, 5, 16, 32, seed=1))
    got = temporal_attention(q.astype(jnp.bfloat16), k.astype(jnp.bfloat16), v.astype(jnp.bfloat16), 2)
    assert got.dtype == jnp.bfloat16
    want = temporal_attention_reference(q, k, v, 2)
    np.testing.assert_allclose(np.asarray(got, np.float32), np.asarray(want), rtol=3e-2, atol=3e-2)

    def loss(f):
        return lambda q, k, v: jnp.sum(jnp.sin(f(q, k, v, 2)))

    g1 = jax.grad(loss(temporal_attention), (0, 1, 2))(q, k, v)
    g2 = jax.grad(loss(temporal_attention_reference), (0, 1, 2))(q, k, v)
    for a, c in zip(g1, g2):
        np.testing.assert_allclose(np.asarray(a), np.asarray(c), rtol=1e-5, atol=1e-5)


def test_temporal_attention_block_shrinks_to_divide_the_pixels():
    q, k, v = (jnp.asarray(a) for a in _qkv(1, 5, 24, 32, seed=2))   # 24 pixels: blocks of 16 become 8
    got = temporal_attention(q, k, v, 2, blocks=(16, 4, 2))
    np.testing.assert_allclose(np.asarray(got), np.asarray(temporal_attention_reference(q, k, v, 2)),
                               rtol=2e-5, atol=2e-5)


def test_temporal_attention_bad_shapes():
    q, k, v = (jnp.asarray(a) for a in _qkv(1, 5, 16, 32))
    with pytest.raises(ValueError, match="expected three"):
        temporal_attention(q, k[:, :4], v, 2)
    with pytest.raises(ValueError, match="divisible by heads"):
        temporal_attention(q, k, v, 3)
    with pytest.raises(ValueError, match="powers of two"):
        temporal_attention(q[..., :24], k[..., :24], v[..., :24], 2)
