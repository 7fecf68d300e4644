"""The fused GEGLU kernel (Pallas; its interpreter on this CPU) against the same function in XLA ops
and against torch's GEGLU (diffusers' formula: h * gelu(gate), [h | gate] = x W + b)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dreamitate_jax.video.kernels import geglu_matmul, geglu_reference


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
