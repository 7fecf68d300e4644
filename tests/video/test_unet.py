"""Parity of our flax SVD UNet with diffusers' UNetSpatioTemporalConditionModel (CPU, fp32).

The reference is a small random-weight diffusers model saved with ``save_pretrained`` and
loaded through ``dreamitate_jax.video.weights.load_unet``. All its params are perturbed with
``torch.randn`` (diffusers initialises the alpha mixers to 0.5, norms to 1/0 and some
projections to zero; left like that, whole branches would be invisible to the test).
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import flax.linen as nn
import jax.numpy as jnp
import numpy as np
import pytest

from dreamitate_jax.video import weights
from dreamitate_jax.video.unet import SpatioTemporalUNet, UNetConfig, count_params, param_shapes

SVD_PARAMS = 1_524_623_082


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / np.linalg.norm(b))


@pytest.fixture(scope="module")
def ref(tmp_path_factory):
    torch = pytest.importorskip("torch")
    diffusers = pytest.importorskip("diffusers")
    torch.manual_seed(0)
    cfg = UNetConfig.tiny()
    model = diffusers.UNetSpatioTemporalConditionModel(**cfg.to_diffusers_config()).eval()
    with torch.no_grad():
        for name, p in model.named_parameters():
            # vectors (norm affines, biases, mix factors) get a large kick, matrices a small one
            p.add_(torch.randn_like(p) * (0.5 if p.ndim <= 1 else 0.1))
    d = tmp_path_factory.mktemp("tiny_unet")
    model.save_pretrained(d, safe_serialization=True)
    cfg, params = weights.load_unet(d)
    return model, str(d), cfg, params


def _inputs(rng, B, T, H, W, L, D, per_frame):
    x = rng.standard_normal((B, T, 8, H, W)).astype(np.float32)           # torch layout (B,T,C,H,W)
    ts = rng.uniform(-2.0, 2.0, (B,)).astype(np.float32)                  # c_noise = ln(sigma)/4
    shape = (B, T, L, D) if per_frame else (B, L, D)
    ctx = rng.standard_normal(shape).astype(np.float32)
    ids = np.stack([rng.integers(3, 30, B), rng.integers(1, 255, B), rng.uniform(0, 0.2, B)], 1).astype(np.float32)
    return x, ts, ctx, ids


def _torch_ref(model, x, ts, ctx_shared, ids, per_frame_ctx=None, temporal_per_frame=False):
    """diffusers forward. With per_frame_ctx (B,T,L,D), every block gets the per-frame
    encoder_hidden_states (B*T, L, D) (as sgm's VideoUNet gets them); with
    temporal_per_frame, the temporal blocks' attn2 also uses each frame's own context."""
    import torch

    hooks, swapped = [], []
    if per_frame_ctx is not None:
        B, T, L, D = per_frame_ctx.shape
        pf = torch.from_numpy(per_frame_ctx)
        flat = pf.reshape(B * T, L, D)

        def pre(mod, args, kwargs):
            kwargs = dict(kwargs)
            if "encoder_hidden_states" in kwargs:
                kwargs["encoder_hidden_states"] = flat
            return args, kwargs

        blocks = list(model.down_blocks) + [model.mid_block] + list(model.up_blocks)
        for blk in blocks:
            if getattr(blk, "has_cross_attention", False):
                hooks.append(blk.register_forward_pre_hook(pre, with_kwargs=True))

        if temporal_per_frame:
            class PerFrameAttn(torch.nn.Module):
                def __init__(self, inner):
                    super().__init__()
                    self.inner = inner

                def forward(self, hidden_states, encoder_hidden_states=None, **kw):
                    n, t, c = hidden_states.shape                 # (B*HW, T, C), b-major
                    hw = n // B
                    q = hidden_states.reshape(n * t, 1, c)
                    kv = pf[:, None].expand(B, hw, T, L, D).reshape(n * t, L, D)
                    return self.inner(q, encoder_hidden_states=kv).reshape(n, t, c)

            for mod in model.modules():
                if type(mod).__name__ == "TransformerSpatioTemporalModel":
                    for tb in mod.temporal_transformer_blocks:
                        swapped.append((tb, tb.attn2))
                        tb.attn2 = PerFrameAttn(tb.attn2)
    try:
        with torch.no_grad():
            out = model(torch.from_numpy(x), torch.from_numpy(ts), torch.from_numpy(ctx_shared),
                        torch.from_numpy(ids)).sample
    finally:
        for h in hooks:
            h.remove()
        for tb, a in swapped:
            tb.attn2 = a
    return out.numpy().transpose(0, 1, 3, 4, 2)                          # -> (B,T,H,W,C)


@functools.lru_cache(maxsize=None)
def _jitted(cfg):
    # -O0 backend: halves XLA:CPU compile time of the test model; numerics unchanged
    return jax.jit(SpatioTemporalUNet(cfg).apply, compiler_options={"xla_backend_optimization_level": 0})


def _ours(cfg, params, x, ts, ctx, ids):
    f = _jitted(cfg)
    return np.asarray(f({"params": params}, jnp.asarray(x.transpose(0, 1, 3, 4, 2)), ts, ctx, ids))


@pytest.mark.parity
def test_config_and_shared_context_parity(ref):
    """load_unet reproduces the config; shared (B, L, D) context, L=3: matches diffusers."""
    model, d, cfg, params = ref
    assert cfg == UNetConfig.tiny()
    assert count_params(params) == sum(p.numel() for p in model.parameters())
    x, ts, ctx, ids = _inputs(np.random.default_rng(1), B=2, T=5, H=8, W=8, L=3, D=32, per_frame=False)
    want = _torch_ref(model, x, ts, ctx, ids)
    got = _ours(cfg, params, x, ts, ctx, ids)
    assert got.shape == (2, 5, 8, 8, 4) and got.dtype == np.float32
    assert _rel(got, want) <= 1e-4, _rel(got, want)


@pytest.mark.parity
def test_per_frame_context_first_frame_parity(ref):
    """Per-frame (B, T, L, D) context in the default mode equals diffusers/sgm fed per-frame
    encoder_hidden_states (temporal layers see frame 0's context); with all frames' contexts
    equal it equals diffusers' shared-context output."""
    model, d, cfg, params = ref
    assert cfg.temporal_context == "first_frame"
    x, ts, ctx, ids = _inputs(np.random.default_rng(2), B=2, T=5, H=8, W=8, L=3, D=32, per_frame=True)
    want = _torch_ref(model, x, ts, ctx[:, 0], ids, per_frame_ctx=ctx)
    got = _ours(cfg, params, x, ts, ctx, ids)
    assert _rel(got, want) <= 1e-4, _rel(got, want)
    # the per-frame contexts must matter (else the check above proves nothing)
    shared = _torch_ref(model, x, ts, ctx[:, 0], ids)
    assert _rel(shared, want) > 1e-2

    same = np.broadcast_to(ctx[:, :1], ctx.shape).copy()
    got_same = _ours(cfg, params, x, ts, same, ids)
    assert _rel(got_same, shared) <= 1e-4, _rel(got_same, shared)


@pytest.mark.parity
def test_per_frame_temporal_mode_odd_size_remat_parity(ref):
    """temporal_context='per_frame' (each frame's temporal cross-attention uses its own
    context) vs diffusers with its temporal attn2 fed per frame; H, W = 7, 6 (not a multiple
    of the downsampling factor -> diffusers' forced upsample size), L = 1, remat=True."""
    model, d, _, _ = ref
    cfg, params = weights.load_unet(d, temporal_context="per_frame", remat=True)
    x, ts, ctx, ids = _inputs(np.random.default_rng(3), B=1, T=4, H=7, W=6, L=1, D=32, per_frame=True)
    want = _torch_ref(model, x, ts, ctx[:, 0], ids, per_frame_ctx=ctx, temporal_per_frame=True)
    got = _ours(cfg, params, x, ts, ctx, ids)
    assert got.shape == (1, 4, 7, 6, 4)
    assert _rel(got, want) <= 1e-4, _rel(got, want)
    first = _torch_ref(model, x, ts, ctx[:, 0], ids, per_frame_ctx=ctx)
    assert _rel(first, want) > 1e-3
    # the remat config also traces under grad (training path), without running it
    loss = lambda p: jnp.sum(SpatioTemporalUNet(cfg).apply(  # noqa: E731
        {"params": p}, jnp.zeros((1, 2, 4, 4, 8)), jnp.zeros((1,)), jnp.zeros((1, 2, 1, 32)), jnp.zeros((1, 3))))
    g = jax.eval_shape(jax.grad(loss), params)
    assert jax.tree_util.tree_structure(g) == jax.tree_util.tree_structure(params)


@pytest.mark.parity
@pytest.mark.parametrize("temporal_conv", ["matmul", "conv", "gemm"])
def test_fast_norm_and_temporal_conv_variants_parity(ref, temporal_conv):
    """The speed variants (one-pass GroupNorm variance, the 3x1x1 temporal convs as matmuls or
    as 3-D convs, the form before TemporalConv2D, or as one GEMM to the three taps' outputs) load
    the same weights and still match diffusers."""
    model, d, _, _ = ref
    cfg, params = weights.load_unet(d, fast_norm=True, temporal_conv=temporal_conv)
    x, ts, ctx, ids = _inputs(np.random.default_rng(4), B=1, T=5, H=8, W=8, L=3, D=32, per_frame=False)
    want = _torch_ref(model, x, ts, ctx, ids)
    got = _ours(cfg, params, x, ts, ctx, ids)
    assert _rel(got, want) <= 1e-4, _rel(got, want)


@pytest.mark.parity
def test_temporal_attention_kernel_parity(ref):
    """``temporal_attention="pallas"``: the temporal transformers' self-attention as one Pallas
    kernel over the frames-major (B, T, H*W, C) activations (its interpreter on this CPU; T = 5
    frames are padded to 8 inside the kernel) loads the same weights and matches diffusers."""
    model, d, _, _ = ref
    cfg, params = weights.load_unet(d, temporal_attention="pallas")
    x, ts, ctx, ids = _inputs(np.random.default_rng(5), B=1, T=5, H=8, W=8, L=3, D=32, per_frame=False)
    want = _torch_ref(model, x, ts, ctx, ids)
    got = _ours(cfg, params, x, ts, ctx, ids)
    assert _rel(got, want) <= 1e-4, _rel(got, want)


@pytest.mark.parity
@pytest.mark.parametrize("geglu", ["xla", "pallas", "split"])
def test_one_token_context_parity(ref, geglu):
    """SVD's context is one CLIP token (L = 1): every cross-attention output is that token's value,
    and our UNet projects the one row before broadcasting it. Checked against diffusers, shared
    and per-frame, with every GEGLU implementation (the fused Pallas kernel runs in Pallas'
    interpreter here; "split" is the projection as two GEMMs)."""
    model, d, _, _ = ref
    cfg, params = weights.load_unet(d, geglu=geglu)
    rng = np.random.default_rng(7)
    x, ts, ctx, ids = _inputs(rng, B=2, T=3, H=6, W=8, L=1, D=32, per_frame=False)
    want = _torch_ref(model, x, ts, ctx, ids)
    got = _ours(cfg, params, x, ts, ctx, ids)
    assert _rel(got, want) <= 1e-4, _rel(got, want)
    pf = rng.standard_normal((2, 3, 1, 32)).astype(np.float32)
    want = _torch_ref(model, x, ts, pf[:, 0], ids, per_frame_ctx=pf)
    got = _ours(cfg, params, x, ts, pf, ids)
    assert _rel(got, want) <= 1e-4, _rel(got, want)


@pytest.mark.parity
def test_fused_qkv_switch_parity(ref, monkeypatch):
    """unet.FUSED_QKV (a benchmark switch: self-attention's q, k, v as one matmul of the three
    kernels side by side) keeps the param tree, takes two matmuls out of every self-attention
    and still matches diffusers."""
    from dreamitate_jax.video import unet as unet_mod

    model, d, cfg, params = ref
    x, ts, ctx, ids = _inputs(np.random.default_rng(5), B=1, T=3, H=8, W=8, L=3, D=32, per_frame=False)
    want = _torch_ref(model, x, ts, ctx, ids)
    xin = jnp.asarray(x.transpose(0, 1, 3, 4, 2))
    m = SpatioTemporalUNet(cfg)

    def n_dots():
        jaxpr = jax.make_jaxpr(lambda p: m.apply({"params": p}, xin, ts, ctx, ids))(params)
        return str(jaxpr).count("dot_general[")

    plain = n_dots()
    monkeypatch.setattr(unet_mod, "FUSED_QKV", True)
    fused = n_dots()
    got = np.asarray(jax.jit(lambda p: m.apply({"params": p}, xin, ts, ctx, ids))(params))
    assert _rel(got, want) <= 1e-4, _rel(got, want)
    shapes = jax.eval_shape(lambda: m.init(jax.random.PRNGKey(0), xin, ts, ctx, ids))["params"]
    assert jax.tree_util.tree_structure(shapes) == jax.tree_util.tree_structure(params)
    n_self = sum(1 for path, _ in jax.tree_util.tree_flatten_with_path(params)[0]
                 if "attn1" in jax.tree_util.keystr(path) and "to_k" in jax.tree_util.keystr(path))
    assert n_self > 0 and plain - fused == 2 * n_self, (plain, fused, n_self)


def test_gelu_exact_matches_torch_and_erfc_form():
    """The GEGLU's GELU (erf form, fp32) is torch's exact GELU and flax's erfc form to float
    rounding, over the range where GELU is neither 0 nor x."""
    torch = pytest.importorskip("torch")
    from dreamitate_jax.video.unet import gelu_exact
    x = np.linspace(-8, 8, 20001, dtype=np.float32)
    got = np.asarray(gelu_exact(jnp.asarray(x)))
    want = torch.nn.functional.gelu(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(got, want, rtol=0, atol=2e-6)
    np.testing.assert_allclose(got, np.asarray(nn.gelu(jnp.asarray(x), approximate=False)), rtol=0, atol=2e-6)
    assert gelu_exact(jnp.asarray(x, jnp.bfloat16)).dtype == jnp.float32


def test_svd_param_count():
    """svd()/svd_xt() have exactly SVD's 1,524,623,082 params (jax.eval_shape, nothing allocated)."""
    n = count_params(param_shapes(UNetConfig.svd()))
    assert n == SVD_PARAMS
    assert UNetConfig.svd_xt().num_frames == 25 and dataclasses.replace(UNetConfig.svd_xt(), num_frames=14) == \
        UNetConfig.svd()


@pytest.mark.parity
def test_svd_param_count_matches_diffusers_meta():
    """diffusers' own SVD-config model (on the meta device: no memory) has the same count and
    from_diffusers_config() of its config gives our svd_xt() architecture."""
    torch = pytest.importorskip("torch")
    diffusers = pytest.importorskip("diffusers")
    with torch.device("meta"):
        m = diffusers.UNetSpatioTemporalConditionModel(num_frames=25, sample_size=96)
    assert sum(p.numel() for p in m.parameters()) == SVD_PARAMS
    assert UNetConfig.from_diffusers_config(dict(m.config)) == UNetConfig.svd_xt()


def test_bf16_compute_traces_with_fp32_params():
    """dtype=bfloat16 keeps params fp32 and returns fp32 (B, T, H, W, C_out)."""
    cfg = UNetConfig.tiny(dtype="bfloat16")
    p = param_shapes(cfg)
    assert {x.dtype for x in jax.tree_util.tree_leaves(p)} == {jnp.dtype(jnp.float32)}
    out = jax.eval_shape(SpatioTemporalUNet(cfg).apply, {"params": p}, jnp.zeros((2, 3, 8, 8, 8)),
                         jnp.zeros((2,)), jnp.zeros((2, 3, 1, 32)), jnp.zeros((2, 3)))
    assert out.shape == (2, 3, 8, 8, 4) and out.dtype == jnp.float32


def test_bad_inputs_raise():
    cfg = UNetConfig.tiny()
    p = param_shapes(cfg)
    m = SpatioTemporalUNet(cfg)
    ok = dict(sample=jnp.zeros((1, 2, 8, 8, 8)), timesteps=jnp.zeros((1,)), context=jnp.zeros((1, 1, 32)),
              added_time_ids=jnp.zeros((1, 3)))
    for field, bad in [("sample", jnp.zeros((1, 2, 8, 8, 5))), ("context", jnp.zeros((1, 3, 1, 32))),
                       ("context", jnp.zeros((1, 1, 16))), ("added_time_ids", jnp.zeros((1, 2))),
                       ("timesteps", jnp.zeros((3,)))]:
        kw = dict(ok, **{field: bad})
        with pytest.raises(ValueError, match=field):
            jax.eval_shape(lambda kw=kw: m.apply({"params": p}, **kw))
    with pytest.raises(ValueError, match="num_attention_heads"):
        UNetConfig.tiny(num_attention_heads=(3, 4))
    with pytest.raises(ValueError, match="_class_name"):
        UNetConfig.from_diffusers_config({"_class_name": "UNet2DConditionModel"})


def test_auto_temporal_attention_is_the_kernel_on_gpu_only_and_never_in_training(monkeypatch):
    """``temporal_attention="auto"`` (the default) traces the Pallas kernel where the backend is a
    GPU and XLA's attention elsewhere; the train step turns "auto" into "xla" (the kernel is not
    partitioned over a data mesh, and its backward pass is XLA's anyway)."""
    from dreamitate_jax.video import train as TR
    from dreamitate_jax.video import unet as U
    from types import SimpleNamespace

    blk = U.TemporalBasicTransformerBlock(heads=2, dim_head=16, temporal_attention="auto")
    x, ctx = jnp.zeros((1, 5, 8, 32)), jnp.zeros((1, 1, 1, 32))
    p = blk.init(jax.random.PRNGKey(0), x, ctx)

    def has_kernel():
        return "pallas_call" in str(jax.make_jaxpr(lambda p: blk.apply(p, x, ctx))(p))

    assert not has_kernel()                                   # this CPU
    monkeypatch.setattr(U.jax, "default_backend", lambda: "gpu")
    assert has_kernel()                                       # traced only: nothing is compiled for a GPU
    assert UNetConfig().temporal_attention == "auto" and UNetConfig().fast_norm
    pcfg = SimpleNamespace(unet=UNetConfig.tiny())            # _unet_cfg reads the pipeline's .unet only
    assert TR._unet_cfg(pcfg, TR.TrainConfig()).temporal_attention == "xla"
    pinned = SimpleNamespace(unet=UNetConfig.tiny(temporal_attention="pallas"))
    assert TR._unet_cfg(pinned, TR.TrainConfig()).temporal_attention == "pallas"


def test_auto_attention_routes_what_cudnn_training_refuses_to_xla(monkeypatch):
    """On a GPU, "auto" gives cuDNN the spatial attention of the full SVD step (even lengths of 84
    tokens and more) and XLA the temporal attention (T = 25 frames: odd, which cuDNN's training
    path refuses -- jax 0.11.2 raised it when the backward pass of a rematerialised block was
    built, past the forward-time fallback -- and short, which XLA runs faster)."""
    from dreamitate_jax.video import unet as U

    monkeypatch.setattr(U.jax, "default_backend", lambda: "gpu")
    pick = functools.partial(U._resolve_attention_impl, "auto", jnp.bfloat16, 64)
    for hw in (5376, 1344, 336, 84):  # 56x96 latents and their three halvings
        assert pick(hw, hw) == "cudnn"
    assert pick(25, 25) == "xla"      # temporal, 25 frames
    assert pick(14, 14) == "xla"      # temporal, 14 frames (SVD): short
    assert pick(65, 65) == "xla"      # odd
    assert pick(128, 25) == "xla"     # odd query length
    assert U._resolve_attention_impl("auto", jnp.float32, 64, 128, 128) == "xla"  # fp32: no flash kernel
    assert U._resolve_attention_impl("cudnn", jnp.bfloat16, 64, 25, 25) == "cudnn"  # asked for: as asked
    monkeypatch.setattr(U, "CUDNN_MIN_KV_LEN", 0)
    assert pick(14, 14) == "cudnn" and pick(25, 25) == "xla"


def test_mgpu_attention_takes_the_shapes_its_kernel_does(monkeypatch):
    """"mgpu" (the Mosaic GPU flash-attention kernel, a benchmark option) is picked on a GPU for
    the full SVD step's top spatial level only (5,376 tokens; bf16, head dim 64; queries in pairs
    of 64-blocks, keys by 128 where they divide, else 64), "auto" for the rest; on a CPU it is
    "auto" throughout, so an attention layer built with it gives the default's output exactly."""
    from dreamitate_jax.video import unet as U

    bf = jnp.bfloat16
    assert U.mgpu_attention_blocks(5376, 5376, 64, bf) == (64, 128)
    assert U.mgpu_attention_blocks(1344, 1344, 64, bf) is None  # 10.5 pairs of query blocks
    assert U.mgpu_attention_blocks(1408, 1344, 64, bf) == (64, 64)
    assert U.mgpu_attention_blocks(336, 336, 64, bf) is None  # 336 = 2.6 x 128
    assert U.mgpu_attention_blocks(5376, 5376, 64, jnp.float32) is None
    assert U.mgpu_attention_blocks(5376, 5376, 80, bf) is None
    assert U.mgpu_attention_blocks(5376, 5376, 256, bf) is None
    assert U.mgpu_attention_blocks(5376, 100, 64, bf) is None
    with monkeypatch.context() as mp:  # the benchmark's tuning switches
        mp.setattr(U, "MGPU_PAD_Q", True)
        assert U.mgpu_attention_blocks(1344, 1344, 64, bf) == (64, 64)  # queries padded to 1,408
        assert U.mgpu_attention_blocks(100, 128, 64, bf) is None  # shorter than two query blocks
        mp.setattr(U, "MGPU_BLOCK_KV", 64)
        mp.setattr(U, "MGPU_BLOCK_Q", 128)
        assert U.mgpu_attention_blocks(5376, 5376, 64, bf) == (128, 64)
    pick = functools.partial(U._resolve_attention_impl, "mgpu", bf, 64)
    assert pick(84, 84) == "xla"  # CPU: "auto"
    monkeypatch.setattr(U.jax, "default_backend", lambda: "gpu")
    assert pick(5376, 5376) == "mgpu" and pick(1344, 1344) == "cudnn"
    assert pick(336, 336) == "cudnn" and pick(25, 25) == "xla"  # as "auto"
    monkeypatch.undo()

    x = jnp.asarray(np.random.default_rng(3).standard_normal((2, 128, 64)), jnp.float32)
    a = U.Attention(heads=2, dim_head=32)
    p = a.init(jax.random.PRNGKey(0), x)["params"]
    want = a.apply({"params": p}, x)
    got = U.Attention(heads=2, dim_head=32, impl="mgpu").apply({"params": p}, x)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    with pytest.raises(ValueError, match="attention_impl"):
        UNetConfig.tiny(attention_impl="flash")


def test_shifted_group_norm_is_one_pass_and_exact_where_the_plain_one_pass_cancels():
    """``fast_norm``'s GroupNorm (:class:`ShiftedGroupNorm`) has ``nn.GroupNorm``'s params and
    output, also on activations whose mean dwarfs their spread (mean 100, std 0.1: E[x^2] -
    E[x]^2 in fp32 loses most digits of the variance there, flax's ``use_fast_variance``); and
    its gradients equal the two-pass GroupNorm's."""
    import flax.linen as nn

    from dreamitate_jax.video import unet as U

    rng = np.random.default_rng(5)
    x = jnp.asarray(100.0 + 0.1 * rng.standard_normal((2, 3, 4, 5, 16)), jnp.float32)
    two = nn.GroupNorm(num_groups=4, epsilon=1e-6, use_fast_variance=False)
    p = two.init(jax.random.PRNGKey(0), x)
    p = jax.tree_util.tree_map(lambda a: a + jnp.asarray(rng.standard_normal(a.shape), a.dtype), p)
    ours = U.ShiftedGroupNorm(4, 1e-6)
    assert jax.tree_util.tree_structure(ours.init(jax.random.PRNGKey(0), x)) == jax.tree_util.tree_structure(p)
    x64 = np.asarray(x, np.float64).reshape(2, -1, 4, 4)  # the float64 reference of the same input
    y64 = (x64 - x64.mean((1, 3), keepdims=True)) / np.sqrt(x64.var((1, 3), keepdims=True) + 1e-6)
    want = y64.reshape(x.shape) * np.asarray(p["params"]["scale"]) + np.asarray(p["params"]["bias"])
    np.testing.assert_allclose(np.asarray(two.apply(p, x)), want, rtol=0, atol=2e-3)  # two passes
    got = np.asarray(ours.apply(p, x))
    assert np.linalg.norm(got - want) / np.linalg.norm(want) < 1e-4
    plain = np.asarray(nn.GroupNorm(num_groups=4, epsilon=1e-6, use_fast_variance=True).apply(p, x))
    assert np.linalg.norm(plain - want) / np.linalg.norm(want) > 1e-2  # the failure it avoids
    loss = lambda m: (lambda pp, xx: jnp.sum(jnp.sin(m.apply(pp, xx))))
    g_want = jax.grad(loss(two), argnums=(0, 1))(p, x)
    g_got = jax.grad(loss(ours), argnums=(0, 1))(p, x)
    for a, b in zip(jax.tree_util.tree_leaves(g_got), jax.tree_util.tree_leaves(g_want)):
        assert np.linalg.norm(np.asarray(a) - np.asarray(b)) <= 1e-3 * np.linalg.norm(np.asarray(b)) + 1e-6
    with pytest.raises(ValueError, match="groups"):
        U.ShiftedGroupNorm(5, 1e-6).init(jax.random.PRNGKey(0), x)
