"""CLIP image tower + SVD preprocessing against transformers / diffusers (random weights)."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from dreamitate_jax.video import embedder as E


from tests.helpers import rel_l2 as _rel  # noqa: E402  (torch runs single-threaded: tests/conftest.py)


def _tiny_clip(tmp_path, act):
    torch = pytest.importorskip("torch")
    transformers = pytest.importorskip("transformers")
    c = transformers.CLIPVisionConfig(
        hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4,
        image_size=28, patch_size=14, projection_dim=16, hidden_act=act,
    )
    torch.manual_seed(0)
    m = transformers.CLIPVisionModelWithProjection(c).eval()
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():  # perturb the constant inits (LayerNorm 1/0, zero biases)
        for p in m.parameters():
            p.add_(0.3 * torch.randn(p.shape, generator=g) * (1.0 if p.ndim <= 1 else p.std().clamp(min=1e-3)))
    d = tmp_path / f"clip_{act}"
    m.save_pretrained(d, safe_serialization=True)
    return m, str(d)


@pytest.mark.parity
@pytest.mark.parametrize("act", ["gelu", "quick_gelu"])
def test_clip_matches_transformers(tmp_path, act):
    torch = pytest.importorskip("torch")
    m, d = _tiny_clip(tmp_path, act)
    cfg, params = E.load_clip_vision(d)
    assert cfg.hidden_act == act and cfg.projection_dim == 16
    x = np.random.default_rng(0).normal(size=(3, 28, 28, 3)).astype(np.float32)  # preprocessed pixels
    with torch.no_grad():
        ref = m(pixel_values=torch.from_numpy(x).permute(0, 3, 1, 2))
    out = jax.jit(lambda p, a: E.clip_forward(p, cfg, a))(params, jnp.asarray(x))
    assert out["image_embeds"].shape == (3, 16)
    assert _rel(out["image_embeds"], ref.image_embeds.numpy()) <= 1e-4
    assert _rel(out["last_hidden_state"], ref.last_hidden_state.numpy()) <= 1e-4


@pytest.mark.parity
@pytest.mark.parametrize("hw", [(448, 768), (150, 200), (40, 30)])  # Dreamitate size, downscale, upscale
def test_preprocessing_matches_svd_pipeline(hw):
    torch = pytest.importorskip("torch")
    pytest.importorskip("diffusers")
    transformers = pytest.importorskip("transformers")
    from diffusers.pipelines.stable_video_diffusion.pipeline_stable_video_diffusion import _resize_with_antialiasing

    img = np.random.default_rng(2).uniform(-1, 1, size=(1,) + hw + (3,)).astype(np.float32)
    t = torch.from_numpy(img).permute(0, 3, 1, 2)
    r = (_resize_with_antialiasing(t, (224, 224)) + 1.0) / 2.0
    proc = transformers.CLIPImageProcessor()  # OpenAI CLIP mean/std defaults
    ref = proc(images=r, do_normalize=True, do_center_crop=False, do_resize=False, do_rescale=False,
               return_tensors="np").pixel_values.transpose(0, 2, 3, 1)
    ours = jax.jit(E.preprocess_for_clip)(jnp.asarray(img))
    assert ours.shape == (1, 224, 224, 3)
    assert _rel(ours, ref) <= 2e-6


def test_vit_h14_config_and_bad_state_dict(tmp_path):
    c = E.CLIPVisionConfig.vit_h14()
    assert (c.hidden_size, c.num_hidden_layers, c.num_attention_heads, c.intermediate_size) == (1280, 32, 16, 5120)
    assert (c.patch_size, c.image_size, c.projection_dim, c.hidden_act) == (14, 224, 1024, "gelu")
    assert c.num_positions == 257
    cfg = E.CLIPVisionConfig.tiny()
    with pytest.raises(ValueError, match="missing"):
        E.convert_clip_state_dict({}, cfg)
    with pytest.raises(ValueError, match="hidden_act"):
        E.CLIPVisionConfig(hidden_act="relu6")


def test_small_encoder_tokens_and_grads():
    cfg = E.SmallImageEncoderConfig(channels=(8, 16), context_dim=12, grid=2, image_size=16)
    p = E.init_embedder(cfg, jax.random.PRNGKey(0))
    img = jax.random.uniform(jax.random.PRNGKey(1), (3, 16, 16, 3), minval=-1, maxval=1)
    fwd = jax.jit(lambda q, x: E.embed_images(q, cfg, x))
    tok = fwd(p, img)
    assert tok.shape == (3, 4, 12)
    # the tokens depend on the image
    tok2 = fwd(p, img.at[:, :8, :8].set(0.9))
    assert float(jnp.abs(tok2 - tok).max()) > 1e-3
    # trainable: a loss on the tokens has non-zero grads for every layer
    g = jax.jit(jax.grad(lambda q: jnp.sum(fwd(q, img) ** 2)))(p)
    assert all(float(jnp.abs(x).max()) > 0 for x in jax.tree_util.tree_leaves(g))
    with pytest.raises(ValueError):
        E.embed_images(p, cfg, img[..., :2])


@pytest.mark.parity
def test_vit_h14_param_count_matches_transformers():
    torch = pytest.importorskip("torch")
    transformers = pytest.importorskip("transformers")
    c = E.CLIPVisionConfig.vit_h14()
    with torch.device("meta"):
        m = transformers.CLIPVisionModelWithProjection(transformers.CLIPVisionConfig(
            hidden_size=c.hidden_size, intermediate_size=c.intermediate_size, num_hidden_layers=c.num_hidden_layers,
            num_attention_heads=c.num_attention_heads, image_size=c.image_size, patch_size=c.patch_size,
            projection_dim=c.projection_dim, hidden_act=c.hidden_act))
    n_ref = sum(p.numel() for p in m.parameters())
    n_ours = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(E.clip_param_shapes(c)))
    assert n_ours == n_ref
