"""The whole generation pipeline against diffusers' StableVideoDiffusionPipeline (tiny random models)."""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from dreamitate_jax.video import pipeline as P


from tests.helpers import rel_l2 as _rel  # noqa: E402  (torch runs single-threaded: tests/conftest.py)


T, HW, STEPS = 5, 16, 4


@pytest.fixture(scope="module")
def ref_pipe(tmp_path_factory):
    torch = pytest.importorskip("torch")
    diffusers = pytest.importorskip("diffusers")
    transformers = pytest.importorskip("transformers")
    from dreamitate_jax.video.unet import UNetConfig

    torch.manual_seed(0)
    ucfg = UNetConfig.tiny(num_frames=T)
    unet = diffusers.UNetSpatioTemporalConditionModel(**ucfg.to_diffusers_config())
    vae = diffusers.AutoencoderKLTemporalDecoder(
        down_block_types=["DownEncoderBlock2D"] * 2, block_out_channels=[32, 64], layers_per_block=1, latent_channels=4)
    clip = transformers.CLIPVisionModelWithProjection(transformers.CLIPVisionConfig(
        hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4, image_size=224,
        patch_size=32, projection_dim=ucfg.cross_attention_dim, hidden_act="gelu"))
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():  # move every param off its constant init
        for m in (unet, vae, clip):
            for p in m.parameters():
                p.add_(0.1 * torch.randn(p.shape, generator=g) * (1.0 if p.ndim <= 1 else p.std().clamp(min=1e-3)))
    sch = diffusers.EulerDiscreteScheduler(
        num_train_timesteps=1000, beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear",
        prediction_type="v_prediction", interpolation_type="linear", use_karras_sigmas=True,
        sigma_min=0.002, sigma_max=700.0, timestep_spacing="leading", timestep_type="continuous", steps_offset=1)
    pipe = diffusers.StableVideoDiffusionPipeline(
        vae=vae.eval(), image_encoder=clip.eval(), unet=unet.eval(), scheduler=sch,
        feature_extractor=transformers.CLIPImageProcessor())
    d = tmp_path_factory.mktemp("svd")
    pipe.save_pretrained(d, safe_serialization=True)
    return pipe, str(d)


def _diffusers_video(pipe, img, noise):
    """diffusers' pipeline on ``img`` from the latent ``noise (1, T, h, w, 4)``, per-frame guidance
    1.0 -> 2.5, no conditioning noise: (T, H, W, 3) in [0, 1]."""
    import torch
    from PIL import Image

    with torch.no_grad():
        ref = pipe(Image.fromarray(img), height=HW, width=HW, num_frames=T, num_inference_steps=STEPS,
                   min_guidance_scale=1.0, max_guidance_scale=2.5, fps=7, motion_bucket_id=127,
                   noise_aug_strength=0.0, decode_chunk_size=2,
                   latents=torch.from_numpy(noise).permute(0, 1, 4, 2, 3), output_type="pt").frames
    return ref.permute(0, 1, 3, 4, 2).numpy()[0]


@pytest.mark.parity
@pytest.mark.slow
def test_generate_matches_diffusers_pipeline(ref_pipe):
    pytest.importorskip("PIL.Image")

    pipe, d = ref_pipe
    cfg, params = P.load_pipeline(d, num_frames=T, split=3, decode_chunk=2)
    img = np.random.default_rng(0).integers(0, 256, size=(HW, HW, 3), dtype=np.uint8)
    noise = np.random.default_rng(1).normal(size=(1, T, HW // 2, HW // 2, 4)).astype(np.float32)
    ref = _diffusers_video(pipe, img, noise)
    # the same image for both views == diffusers' single-image conditioning
    out = P.generate_jit(params, cfg, img, img, jax.random.PRNGKey(0), num_steps=STEPS, guidance=(1.0, 2.5),
                         fps_id=6, motion_bucket_id=127, cond_aug=0.0, noise=jnp.asarray(noise), output="float")
    assert out.shape == (T, HW, HW, 3)
    assert _rel(out, ref) <= 1e-4
    u8 = P.frames_to_uint8(out)  # what output="uint8" returns
    assert u8.dtype == jnp.uint8
    assert np.abs(np.asarray(u8, np.int32) - np.round(ref * 255).astype(np.int32)).max() <= 1


@pytest.mark.parity
def test_generate_with_the_temporal_attention_kernel_matches_diffusers(ref_pipe):
    """The whole generation with the temporal-attention kernel (what ``temporal_attention="auto"``
    runs on a GPU; here Pallas' interpreter): inside the sampler's scan, with guidance's doubled
    batch, it matches diffusers' pipeline as the XLA path does."""
    import dataclasses

    pytest.importorskip("PIL.Image")

    pipe, d = ref_pipe
    cfg, params = P.load_pipeline(d, num_frames=T, split=3, decode_chunk=2)
    cfg = dataclasses.replace(cfg, unet=dataclasses.replace(cfg.unet, temporal_attention="pallas"))
    img = np.random.default_rng(3).integers(0, 256, size=(HW, HW, 3), dtype=np.uint8)
    noise = np.random.default_rng(4).normal(size=(1, T, HW // 2, HW // 2, 4)).astype(np.float32)
    ref = _diffusers_video(pipe, img, noise)
    run = lambda p: P.generate(p, cfg, img, img, jax.random.PRNGKey(0), num_steps=STEPS,  # noqa: E731
                               guidance=(1.0, 2.5), fps_id=6, motion_bucket_id=127, cond_aug=0.0,
                               noise=jnp.asarray(noise), output="float")
    assert "pallas_call" in str(jax.make_jaxpr(run)(params))  # the kernel is what runs (not a fallback)
    out = jax.jit(run)(params)
    assert _rel(out, ref) <= 1e-4


@pytest.mark.parity
def test_stereo_conditioning_follows_views(ref_pipe):
    torch = pytest.importorskip("torch")
    Image = pytest.importorskip("PIL.Image")

    pipe, d = ref_pipe
    cfg, params = P.load_pipeline(d, num_frames=T, split=3, decode_chunk=2)
    r = np.random.default_rng(2)
    im1 = r.integers(0, 256, size=(HW, HW, 3), dtype=np.uint8)
    im2 = r.integers(0, 256, size=(HW, HW, 3), dtype=np.uint8)
    cond = jax.jit(lambda p, a, b: P.build_conditioning(p, cfg, a, b, jax.random.PRNGKey(0), cond_aug=0.0))(
        params, P.images_to_unit_range(im1)[None], P.images_to_unit_range(im2)[None])
    with torch.no_grad():
        refs = []
        for im in (im1, im2):
            emb = pipe._encode_image(Image.fromarray(im), "cpu", 1, False)[:, 0].numpy()  # (1, D)
            x = pipe.video_processor.preprocess(Image.fromarray(im), height=HW, width=HW)
            lat = pipe.vae.encode(x).latent_dist.mode().permute(0, 2, 3, 1).numpy()  # unscaled
            refs.append((emb, lat))
    view = [0, 0, 0, 1, 1]
    for t in range(T):
        emb, lat = refs[view[t]]
        assert _rel(cond.context[0, t, 0], emb[0]) <= 1e-4
        assert _rel(cond.concat[0, t], lat[0]) <= 1e-4
    np.testing.assert_allclose(np.asarray(cond.added_time_ids), [[6.0, 127.0, 0.0]])
    # training targets: scaled posterior mode of every frame
    clip = np.stack([im1, im2, im1]).astype(np.float32)[None] / 127.5 - 1.0  # (1, 3, H, W, 3)
    z = P.encode_video(params, cfg, jnp.asarray(clip))
    with torch.no_grad():
        zr = pipe.vae.encode(torch.from_numpy(clip[0]).permute(0, 3, 1, 2)).latent_dist.mode()
    assert _rel(z[0], zr.permute(0, 2, 3, 1).numpy() * 0.18215) <= 1e-4


def test_generate_rejects_bad_inputs():
    from dreamitate_jax.video import embedder, vae
    from dreamitate_jax.video.unet import UNetConfig

    with pytest.raises(ValueError, match="cross_attention_dim"):
        P.PipelineConfig(UNetConfig.tiny(), vae.VAEConfig.tiny(), embedder.SmallImageEncoderConfig(context_dim=7))
    with pytest.raises(ValueError, match="split"):
        P.PipelineConfig(UNetConfig.tiny(), vae.VAEConfig.tiny(),
                         embedder.SmallImageEncoderConfig(context_dim=32), num_frames=5, split=5)



@pytest.mark.parity
def test_cli_generate_real_rig(ref_pipe, tmp_path):
    """`dreamitate generate` on two camera images: crops/resizes with the rig, writes the packed video + its rig."""
    import cv2

    from dreamitate_jax.camera import Intrinsics, StereoRig
    from dreamitate_jax.cli import main
    from dreamitate_jax.data.video_io import read_video

    _, d = ref_pipe
    rig = StereoRig.paper_default()
    small = Intrinsics(80.0, 80.0, 40.0, 22.5, 80, 45)
    rig = rig.replace(cam1=small, cam2=small)
    rig.save(tmp_path / "rig.json")
    rng = np.random.default_rng(3)
    for name in ("a.png", "b.png"):
        cv2.imwrite(str(tmp_path / name), rng.integers(0, 256, (45, 80, 3), dtype=np.uint8))
    out = tmp_path / "video.mp4"
    argv = ["generate", "--cam1", str(tmp_path / "a.png"), "--cam2", str(tmp_path / "b.png"), "--rig", str(tmp_path / "rig.json"),
            "--checkpoint", d, "--out", str(out), "--size", "32x16", "--steps", "2"]
    assert main(argv) == 0
    frames, _ = read_video(out)
    assert frames.shape == (25, 16, 32, 3)  # the paper packing: 13 camera-1 + 12 camera-2 frames
    rig_m = StereoRig.load(tmp_path / "video.rig.json")
    np.testing.assert_allclose(np.asarray(rig_m.cam1.K), np.asarray(small.crop_resize(32, 16).K), atol=1e-5)
    # bad input: image size not the rig's -> one clear error, exit code 2
    cv2.imwrite(str(tmp_path / "c.png"), rng.integers(0, 256, (40, 80, 3), dtype=np.uint8))
    argv[2] = str(tmp_path / "c.png")
    assert main(argv) == 2


def test_random_pipeline_params_match_init_shapes():
    """The benchmarks' cheap params have init_pipeline_params' exact tree, shapes and dtypes."""
    from dreamitate_jax.video import embedder as E, vae as V
    from dreamitate_jax.video.unet import UNetConfig

    pcfg = P.PipelineConfig(UNetConfig.tiny(num_frames=T, cross_attention_dim=16), V.VAEConfig.tiny(), E.CLIPVisionConfig.tiny())
    want = jax.eval_shape(lambda k: P.init_pipeline_params(pcfg, k), jax.random.PRNGKey(0))
    got = P.pipeline_param_shapes(pcfg)
    assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(want)
    assert all(jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda a, b: (a.shape, a.dtype) == (b.shape, b.dtype), got, want)))


def test_fill_random_follows_the_leaf_names():
    shapes = {"conv": {"kernel": jax.ShapeDtypeStruct((3, 3, 64, 32), jnp.float32),
                       "bias": jax.ShapeDtypeStruct((32,), jnp.float32)},
              "norm": {"scale": jax.ShapeDtypeStruct((32,), jnp.bfloat16)},
              "mix_factor": jax.ShapeDtypeStruct((1,), jnp.float32),
              "pos": {"embedding": jax.ShapeDtypeStruct((50, 64), jnp.float32)},
              "steps": jax.ShapeDtypeStruct((2,), jnp.int32)}
    p = P._fill_random(shapes, jax.random.PRNGKey(3))
    k = np.asarray(p["conv"]["kernel"])
    assert k.shape == (3, 3, 64, 32) and abs(k.std() * np.sqrt(3 * 3 * 64) - 1) < 0.05 and abs(k.mean()) < 0.01
    np.testing.assert_array_equal(np.asarray(p["conv"]["bias"]), 0)
    assert p["norm"]["scale"].dtype == jnp.bfloat16 and np.all(np.asarray(p["norm"]["scale"], np.float32) == 1)
    np.testing.assert_array_equal(np.asarray(p["mix_factor"]), 0.5)
    e = np.asarray(p["pos"]["embedding"])
    assert abs(e.std() - 0.02) < 0.003
    # the kernel and the embedding come from disjoint slices of the draw
    assert abs(np.corrcoef(k.ravel()[:3200], e.ravel())[0, 1]) < 0.1
    assert p["steps"].dtype == jnp.int32 and np.all(np.asarray(p["steps"]) == 0)


def test_random_pipeline_params_have_init_shapes():
    from dreamitate_jax.video import embedder as E, vae as V
    from dreamitate_jax.video.unet import UNetConfig

    pcfg = P.PipelineConfig(UNetConfig.tiny(num_frames=T, cross_attention_dim=16), V.VAEConfig.tiny(), E.CLIPVisionConfig.tiny())
    got = jax.eval_shape(lambda k: P.random_pipeline_params(pcfg, k), jax.random.PRNGKey(0))
    want = jax.eval_shape(lambda k: P.init_pipeline_params(pcfg, k), jax.random.PRNGKey(0))
    assert jax.tree_util.tree_structure(got) == jax.tree_util.tree_structure(want)
    assert all(jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda a, b: (a.shape, a.dtype) == (b.shape, b.dtype), got, want)))
