"""VAE parity against diffusers' AutoencoderKLTemporalDecoder (random weights, tiny config)."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from dreamitate_jax.video import vae as V


from tests.helpers import rel_l2 as _rel  # noqa: E402  (torch runs single-threaded: tests/conftest.py)


TINY = dict(
    in_channels=3,
    out_channels=3,
    down_block_types=["DownEncoderBlock2D"] * 2,
    block_out_channels=[32, 64],
    layers_per_block=2,
    latent_channels=4,
    sample_size=32,
)


@pytest.fixture(scope="module")
def ref_vae(tmp_path_factory):
    torch = pytest.importorskip("torch")
    diffusers = pytest.importorskip("diffusers")
    torch.manual_seed(0)
    m = diffusers.AutoencoderKLTemporalDecoder(**TINY).eval()
    # Perturb every parameter so constant initialisations (GroupNorm 1/0, mix_factor 0,
    # zero biases) cannot hide a swapped or mis-transposed tensor.
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, p in m.named_parameters():
            p.add_(0.2 * torch.randn(p.shape, generator=g) * (1.0 if p.ndim <= 1 else p.std().clamp(min=1e-3)))
    d = tmp_path_factory.mktemp("vae")
    m.save_pretrained(d, safe_serialization=True)
    return m, str(d)


@pytest.mark.parity
def test_encoder_matches_diffusers(ref_vae):
    torch = pytest.importorskip("torch")
    m, d = ref_vae
    cfg, params = V.load_vae(d)
    assert cfg.block_out_channels == (32, 64) and cfg.scaling_factor == pytest.approx(0.18215)
    rng = np.random.default_rng(0)
    x = rng.uniform(-1, 1, size=(3, 32, 40, 3)).astype(np.float32)  # (N, H, W, 3)
    with torch.no_grad():
        post = m.encode(torch.from_numpy(x).permute(0, 3, 1, 2)).latent_dist
        ref_mean = post.mean.permute(0, 2, 3, 1).numpy()
        ref_logvar = post.logvar.permute(0, 2, 3, 1).numpy()
    mean, logvar = jax.jit(lambda p, a: V.encode(p, cfg, a))(params, jnp.asarray(x))
    assert mean.shape == (3, 16, 20, 4)
    assert _rel(mean, ref_mean) <= 1e-4
    assert _rel(logvar, ref_logvar) <= 1e-4
    # sampling uses exp(logvar / 2) as the std
    s = V.posterior_sample(jax.random.PRNGKey(0), mean, logvar)
    eps = (np.asarray(s) - ref_mean) / np.exp(0.5 * ref_logvar)
    assert abs(eps.mean()) < 0.1 and abs(eps.std() - 1.0) < 0.1


@pytest.mark.parity
def test_temporal_decoder_chunked_matches_diffusers(ref_vae):
    torch = pytest.importorskip("torch")
    m, d = ref_vae
    cfg, params = V.load_vae(d)
    rng = np.random.default_rng(1)
    T, chunk = 5, 2
    lat = rng.normal(size=(1, T, 8, 12, 4)).astype(np.float32) * 0.18215  # scaled diffusion latents
    # reference: diffusers' SVD decode_latents loop (decode_chunk_size=2)
    z = torch.from_numpy(lat[0]).permute(0, 3, 1, 2) / 0.18215
    outs = []
    with torch.no_grad():
        for i in range(0, T, chunk):
            zz = z[i : i + chunk]
            outs.append(m.decode(zz, num_frames=zz.shape[0]).sample)
    ref = torch.cat(outs).permute(0, 2, 3, 1).numpy()[None]
    out = jax.jit(lambda p, a: V.decode_diffusion_latents(p, cfg, a, chunk=chunk))(params, jnp.asarray(lat))
    assert out.shape == (1, T, 16, 24, 3)
    assert _rel(out, ref) <= 1e-4
    # the chunk matters (temporal convs see one chunk): diffusers' whole-clip decode differs
    with torch.no_grad():
        whole = m.decode(z, num_frames=T).sample.permute(0, 2, 3, 1).numpy()[None]
    assert _rel(whole, ref) > 1e-3


def test_converter_refuses_bad_state_dict(ref_vae):
    pytest.importorskip("torch")
    m, d = ref_vae
    cfg = V.VAEConfig.from_diffusers_config(TINY)
    sd = {k: v.numpy() for k, v in m.state_dict().items()}
    V.convert_vae_state_dict(sd, cfg)  # complete dict converts
    missing = dict(sd)
    missing.pop("encoder.conv_in.weight")
    with pytest.raises(ValueError, match="missing"):
        V.convert_vae_state_dict(missing, cfg)
    extra = dict(sd, **{"encoder.bogus.weight": np.zeros(3, np.float32)})
    with pytest.raises(ValueError, match="unexpected"):
        V.convert_vae_state_dict(extra, cfg)
    bad = dict(sd, **{"quant_conv.weight": np.zeros((8, 8, 3, 3), np.float32)})
    with pytest.raises(ValueError, match="shape"):
        V.convert_vae_state_dict(bad, cfg)


def test_svd_config_values():
    c = V.VAEConfig.svd()
    assert c.block_out_channels == (128, 256, 512, 512)
    assert c.latent_channels == 4 and c.layers_per_block == 2 and c.downsample_factor == 8
    assert c.scaling_factor == 0.18215
    with pytest.raises(ValueError, match="block_out_channels"):
        V.VAEConfig(block_out_channels=(48,))


@pytest.mark.parity
def test_svd_config_param_count_matches_diffusers():
    torch = pytest.importorskip("torch")
    diffusers = pytest.importorskip("diffusers")
    with torch.device("meta"):
        m = diffusers.AutoencoderKLTemporalDecoder(
            down_block_types=["DownEncoderBlock2D"] * 4, block_out_channels=[128, 256, 512, 512],
            layers_per_block=2, latent_channels=4)
    n_ref = sum(p.numel() for p in m.parameters())
    n_ours = sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(V.vae_param_shapes(V.VAEConfig.svd())))
    assert n_ours == n_ref == 97_742_847


@pytest.mark.parity
def test_reconstruct_uint8_matches_diffusers_round_trip(ref_vae):
    """uint8 clip -> posterior mean -> temporal decode (chunks of 2) -> uint8, against diffusers'
    encode(...).latent_dist.mode() and decode(num_frames=chunk) on the same weights."""
    torch = pytest.importorskip("torch")
    m, d = ref_vae
    cfg, params = V.load_vae(d)
    T, chunk = 4, 2
    frames = np.random.default_rng(2).integers(0, 256, size=(1, T, 32, 40, 3), dtype=np.uint8)
    x = torch.from_numpy(frames[0].astype(np.float32) / 127.5 - 1.0).permute(0, 3, 1, 2)
    with torch.no_grad():
        z = m.encode(x).latent_dist.mode()
        y = torch.cat([m.decode(z[i:i + chunk], num_frames=chunk).sample for i in range(0, T, chunk)])
    ref = np.clip(np.round((y.permute(0, 2, 3, 1).numpy() + 1.0) * 127.5), 0, 255).astype(np.uint8)[None]
    got = np.asarray(jax.jit(lambda p, f: V.reconstruct_uint8(p, cfg, f, chunk=chunk))(params, jnp.asarray(frames)))
    assert got.dtype == np.uint8 and got.shape == frames.shape
    diff = np.abs(got.astype(int) - ref.astype(int))
    assert diff.max() <= 1 and (diff > 0).mean() < 0.01, (diff.max(), (diff > 0).mean())
    with pytest.raises(ValueError, match="reconstruct_uint8"):
        V.reconstruct_uint8(params, cfg, jnp.asarray(frames[0]))
