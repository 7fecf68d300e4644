"""The Diffusion Policy baseline against independent references.

* ResNet-18 trunk: transformers' ``ResNetModel`` (ResNet-18 layout) with its BatchNorms swapped
  for GroupNorms of ``channels // 16`` groups, as the original Diffusion Policy does.
* 1-D conditional UNet: LeRobot's port of the original ``ConditionalUnet1D`` (the wheel is
  installed without its dependencies by the Makefile; its module is loaded from the file with
  the few LeRobot modules it imports for other classes stubbed out).
* schedule and sampler: diffusers' ``DDIMScheduler`` as the original configures it.
"""
from __future__ import annotations

import importlib.machinery
import importlib.util
import json
import sys
import types
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dreamitate_jax.policy import diffusion_policy as dp

torch = pytest.importorskip("torch")


def _rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-12))


# ----------------------------------------------------------------------------- ResNet-18 vs transformers


def _hf_resnet18_gn(stem: int, widths, seed: int = 0):
    from transformers import ResNetConfig, ResNetModel

    torch.manual_seed(seed)
    m = ResNetModel(ResNetConfig(num_channels=3, embedding_size=stem, hidden_sizes=list(widths), depths=[2, 2, 2, 2],
                                 layer_type="basic", hidden_act="relu", downsample_in_first_stage=False)).eval()

    def swap(mod):
        for name, child in mod.named_children():
            if isinstance(child, torch.nn.BatchNorm2d):
                gn = torch.nn.GroupNorm(child.num_features // 16, child.num_features)
                with torch.no_grad():  # non-trivial affine params, so that their mapping is checked
                    gn.weight.uniform_(0.5, 1.5)
                    gn.bias.uniform_(-0.5, 0.5)
                setattr(mod, name, gn)
            else:
                swap(child)

    swap(m)
    return m


def _hf_to_torchvision_keys(sd):
    """transformers' ResNet names -> torchvision's (the layout our converter reads)."""
    out = {}
    for k, v in sd.items():
        n = k.replace("embedder.embedder.convolution", "conv1").replace("embedder.embedder.normalization", "bn1")
        if n.startswith("encoder.stages."):
            _, _, i, _, j, rest = n.split(".", 5)
            rest = (rest.replace("layer.0.convolution", "conv1").replace("layer.0.normalization", "bn1")
                    .replace("layer.1.convolution", "conv2").replace("layer.1.normalization", "bn2")
                    .replace("shortcut.convolution", "downsample.0").replace("shortcut.normalization", "downsample.1"))
            n = f"layer{int(i) + 1}.{j}.{rest}"
        out[n] = v.detach().numpy()
    return out


@pytest.mark.parity
@pytest.mark.parametrize("pool", ["avg", "none"])
def test_resnet18_matches_transformers_with_group_norm(pool):
    cfg = dp.DPConfig.small(pool=pool, width=80, height=48)
    ref = _hf_resnet18_gn(cfg.stem_width, cfg.resnet_widths)
    params = dp.convert_resnet_state_dict(_hf_to_torchvision_keys(ref.state_dict()), cfg)
    x = np.random.default_rng(0).normal(size=(2, 3, 43, 72)).astype(np.float32)
    with torch.no_grad():
        out = ref(torch.from_numpy(x))
    want = out.pooler_output.flatten(1) if pool == "avg" else out.last_hidden_state.flatten(1)
    got = dp.ResNet18(cfg.stem_width, cfg.resnet_widths, pool).apply({"params": params}, x.transpose(0, 2, 3, 1))
    assert got.shape == tuple(want.shape)
    assert _rel(got, want.numpy()) < 1e-4


def test_resnet_imagenet_checkpoint_keeps_convs_and_starts_norms_fresh():
    """A BatchNorm checkpoint (running stats present) gives its convolutions and fresh
    GroupNorms (scale 1, bias 0), as the original's replace_bn_with_gn after loading."""
    cfg = dp.DPConfig.small()
    tmpl = jax.eval_shape(lambda: dp.ResNet18(cfg.stem_width, cfg.resnet_widths).init(
        jax.random.PRNGKey(0), jnp.zeros((1, 32, 32, 3))))["params"]
    rng = np.random.default_rng(1)
    sd = {}
    from dreamitate_jax.video.weights import flatten_params, flax_to_torch_kernel
    for k, s in flatten_params(tmpl).items():
        tk = k.replace("/", ".").replace("layer1_", "layer1.").replace("layer2_", "layer2.").replace(
            "layer3_", "layer3.").replace("layer4_", "layer4.").replace("downsample_", "downsample.")
        if k.endswith("kernel"):
            sd[tk.replace("kernel", "weight")] = flax_to_torch_kernel(rng.normal(size=s.shape).astype(np.float32))
        elif k.endswith("scale"):
            base = tk[:-len("scale")]
            sd[base + "weight"] = rng.normal(size=s.shape).astype(np.float32)
            sd[base + "running_mean"] = np.zeros(s.shape, np.float32)
            sd[base + "running_var"] = np.ones(s.shape, np.float32)
            sd[base + "num_batches_tracked"] = np.zeros((), np.int64)
        else:
            sd[tk.replace("/", ".")] = rng.normal(size=s.shape).astype(np.float32)
    sd["fc.weight"] = np.zeros((10, cfg.resnet_widths[-1]), np.float32)
    sd["fc.bias"] = np.zeros((10,), np.float32)
    p = dp.convert_resnet_state_dict(sd, cfg)
    np.testing.assert_array_equal(p["layer2_0"]["conv1"]["kernel"],
                                  np.transpose(sd["layer2.0.conv1.weight"], (2, 3, 1, 0)))
    np.testing.assert_array_equal(p["layer2_0"]["downsample_1"]["scale"], 1.0)
    np.testing.assert_array_equal(p["bn1"]["bias"], 0.0)
    del sd["layer3.1.conv2.weight"]
    with pytest.raises(ValueError, match="layer3_1/conv2/kernel"):
        dp.convert_resnet_state_dict(sd, cfg)


# ----------------------------------------------------------------------------- UNet1D vs LeRobot


def _lerobot_modeling():
    """LeRobot's ``modeling_diffusion`` module, loaded from its file with the LeRobot modules it
    needs only for other classes (configs, hub mix-ins, constants) and torchvision stubbed."""
    spec = importlib.util.find_spec("lerobot")
    if spec is None or not spec.submodule_search_locations:
        raise RuntimeError("the parity tests need LeRobot's source: pip install --no-deps lerobot==0.4.4 einops "
                           "(the Makefile's test set-up does)")
    path = f"{list(spec.submodule_search_locations)[0]}/policies/diffusion/modeling_diffusion.py"
    import diffusers.schedulers.scheduling_ddim  # noqa: F401  (imported for real before torchvision is stubbed)
    import diffusers.schedulers.scheduling_ddpm  # noqa: F401
    import einops  # noqa: F401

    stubs = {}
    for name in ("lerobot", "lerobot.policies", "lerobot.policies.diffusion", "lerobot.utils"):
        m = types.ModuleType(name)
        m.__path__ = []
        stubs[name] = m
    for name, attrs in {
        "lerobot.policies.diffusion.configuration_diffusion": ["DiffusionConfig"],
        "lerobot.policies.pretrained": ["PreTrainedPolicy"],
        "lerobot.policies.utils": ["get_device_from_parameters", "get_dtype_from_parameters", "get_output_shape",
                                   "populate_queues"],
        "lerobot.utils.constants": ["ACTION", "OBS_ENV_STATE", "OBS_IMAGES", "OBS_STATE"],
        "torchvision": [],
    }.items():
        m = types.ModuleType(name)
        m.__spec__ = importlib.machinery.ModuleSpec(name, None)
        for a in attrs:
            setattr(m, a, torch.nn.Module if a == "PreTrainedPolicy" else object())
        stubs[name] = m
    with mock.patch.dict(sys.modules, stubs):
        s = importlib.util.spec_from_file_location("_lerobot_modeling_diffusion", path)
        mod = importlib.util.module_from_spec(s)
        s.loader.exec_module(mod)
    return mod


@pytest.mark.parity
@pytest.mark.parametrize("film_scale", [True, False])
def test_unet1d_matches_lerobot(film_scale):
    lr = _lerobot_modeling()
    cfg = dp.DPConfig.small(film_scale=film_scale)
    G = 2 * cfg.feature_dim
    ns = types.SimpleNamespace(down_dims=cfg.down_dims, kernel_size=cfg.kernel_size, n_groups=cfg.n_groups,
                               diffusion_step_embed_dim=cfg.step_embed_dim, use_film_scale_modulation=film_scale,
                               action_feature=types.SimpleNamespace(shape=(cfg.action_dim,)))
    torch.manual_seed(0)
    ref = lr.DiffusionConditionalUnet1d(ns, global_cond_dim=G).eval()
    with torch.no_grad():
        for m in ref.modules():
            if isinstance(m, torch.nn.GroupNorm):
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.5, 0.5)
    params = dp.convert_unet1d_state_dict({k: v.numpy() for k, v in ref.state_dict().items()}, cfg)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(3, cfg.horizon, cfg.action_dim)).astype(np.float32)
    t = np.array([0, 17, 99])
    c = rng.normal(size=(3, G)).astype(np.float32)
    with torch.no_grad():
        want = ref(torch.from_numpy(x), torch.from_numpy(t), global_cond=torch.from_numpy(c)).numpy()
    net = dp.ConditionalUnet1D(cfg.action_dim, cfg.down_dims, cfg.kernel_size, cfg.n_groups, cfg.step_embed_dim,
                               film_scale)
    got = net.apply({"params": params}, x, t, c)
    assert _rel(got, want) < 1e-4


# ----------------------------------------------------------------------------- schedule vs diffusers


def _diffusers_ddim(T=100):
    from diffusers import DDIMScheduler

    # the original's real-robot config
    return DDIMScheduler(num_train_timesteps=T, beta_start=1e-4, beta_end=0.02, beta_schedule="squaredcos_cap_v2",
                         clip_sample=True, set_alpha_to_one=True, steps_offset=0, prediction_type="epsilon")


@pytest.mark.parity
def test_schedule_and_forward_noise_match_diffusers():
    s = _diffusers_ddim()
    np.testing.assert_allclose(dp.squaredcos_betas(100), s.betas.numpy(), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(dp.alphas_cumprod(100), s.alphas_cumprod.numpy(), rtol=1e-5, atol=1e-7)
    rng = np.random.default_rng(0)
    x0, eps = rng.normal(size=(2, 4, 12, 9)).astype(np.float32)
    t = np.array([3, 99, 0, 50])
    want = s.add_noise(torch.from_numpy(x0), torch.from_numpy(eps), torch.from_numpy(t)).numpy()
    got = dp.add_noise(x0, eps, t, dp.alphas_cumprod(100))
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)


@pytest.mark.parity
@pytest.mark.parametrize("n", [100, 16, 10])
def test_ddim_sampler_matches_diffusers_step_by_step(n):
    s = _diffusers_ddim()
    s.set_timesteps(n)
    np.testing.assert_array_equal(dp.ddim_timesteps(100, n), s.timesteps.numpy())
    cfg = dp.DPConfig.small(num_inference_steps=n)
    W = np.random.default_rng(1).normal(size=(9, 9)).astype(np.float32) * 0.5

    def eps_np(x, t):  # any deterministic "model": the comparison is of the sampler
        return np.tanh(x @ W + 0.01 * t)

    x = np.random.default_rng(2).normal(size=(2, 12, 9)).astype(np.float32) * 1.5
    ref = torch.from_numpy(x.copy())
    for t in s.timesteps:
        e = torch.from_numpy(eps_np(ref.numpy(), int(t)).astype(np.float32))
        ref = s.step(e, t, ref).prev_sample
    got = dp.ddim_sample(lambda xx, tt: jnp.tanh(xx @ W + 0.01 * tt[:, None, None]), jnp.asarray(x), cfg)
    # float32 over up to 100 steps in two frameworks: relative L2 1e-5, no element off by 1e-4
    assert _rel(got, ref.numpy()) < 1e-5
    np.testing.assert_allclose(got, ref.numpy(), rtol=0, atol=1e-4)


# ----------------------------------------------------------------------------- actions, normaliser


def test_pose_encoding_round_trip_and_normalizer():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    R = Rotation.random(24, random_state=3).as_matrix().reshape(12, 2, 3, 3)
    T = np.tile(np.eye(4), (12, 2, 1, 1))
    T[..., :3, :3] = R
    T[..., :3, 3] = rng.normal(size=(12, 2, 3)) * 0.3
    a = dp.encode_poses(T)
    assert a.shape == (12, 18)
    np.testing.assert_allclose(a[:, 3:6], R[:, 0, :, 0], atol=1e-7)  # 6-D rotation = first two columns
    np.testing.assert_allclose(dp.decode_poses(a, 2), T, atol=1e-6)
    acts = rng.normal(size=(50, 12, 4)).astype(np.float32)
    acts[..., 2] = 0.25  # a constant dimension: centred, not scaled
    nz = dp.Normalizer.fit(acts)
    y = np.asarray(nz.normalize(acts))
    np.testing.assert_allclose(y[..., [0, 1, 3]].min((0, 1)), -1.0, atol=1e-6)
    np.testing.assert_allclose(y[..., [0, 1, 3]].max((0, 1)), 1.0, atol=1e-6)
    np.testing.assert_allclose(y[..., 2], 0.0, atol=1e-7)
    np.testing.assert_allclose(nz.unnormalize(y), acts, atol=1e-5)
    with pytest.raises(ValueError, match="non-finite"):
        dp.Normalizer.fit(np.full((3, 4), np.nan))


def test_ema_decay_follows_the_original_schedule():
    # 1 - (1 + step) ** -0.75 with step = optimisation step - 1, 0 until then, capped at 0.9999
    steps = np.array([0, 1, 2, 10, 10 ** 7])
    want = [0.0, 0.0, 1 - 2 ** -0.75, 1 - 10 ** -0.75, 0.9999]
    np.testing.assert_allclose(dp.ema_decay(steps), want, rtol=1e-6)


def test_config_refuses_bad_settings():
    with pytest.raises(ValueError, match="divisible by 4"):
        dp.DPConfig(horizon=10)
    with pytest.raises(ValueError, match="pool"):
        dp.DPConfig(pool="max")
    with pytest.raises(ValueError, match="GroupNorm"):
        dp.DPConfig.small(resnet_widths=(16, 32, 50, 64))


# ----------------------------------------------------------------------------- learning + the policy


def _tiny():
    return dp.DPConfig(width=32, height=32, crop_frac=0.875, stem_width=16, resnet_widths=(16, 16, 32, 32),
                       down_dims=(32, 64), kernel_size=3, n_groups=8, step_embed_dim=16, num_inference_steps=10)


def test_training_step_fits_and_denoises():
    """After 150 steps on one scene and its trajectory, the loss has fallen, the EMA trails the
    params, and the denoiser recovers a lightly noised trajectory far better than the noisy
    input does. (That the observation conditions the UNet is checked against LeRobot above;
    learning to *use* it takes much longer: with GroupNorm and global average pooling the
    randomly initialised encoders give nearly the same features for any image.)"""
    import functools

    import optax

    cfg = _tiny()
    ims = np.zeros((1, 2, 32, 32, 3), np.uint8)
    ims[0, :, 8:24, 8:24] = (255, 30, 30)
    h = np.linspace(-1, 1, cfg.horizon)
    tgt = np.stack([0.7 * h, 0.5 * np.sin(3 * h), -0.4 + 0.2 * h, 0.6 * h ** 2 - 0.3, 0.1 + 0 * h, -0.6 * h,
                    0.3 * np.cos(2 * h), 0.5 - h ** 2, 0.2 * h], -1)[None].astype(np.float32)
    tx = optax.adam(2e-3)  # a short run: constant lr (make_optimizer's cosine decay is for whole trainings)
    state = dp.init_train_state(cfg, jax.random.PRNGKey(0), tx)
    step = jax.jit(functools.partial(dp.train_step, cfg=cfg, tx=tx, ema=True))
    batch = dict(images=jnp.asarray(np.repeat(ims, 16, 0)), actions=jnp.asarray(np.repeat(tgt, 16, 0)))
    losses = []
    for i in range(150):
        state, m = step(state, batch, jax.random.PRNGKey(i))
        losses.append(float(m["loss"]))
    assert int(state.step) == 150
    assert np.mean(losses[-15:]) < 0.4 * np.mean(losses[:15]), (losses[:15], losses[-15:])
    assert all(np.all(np.isfinite(x)) for x in jax.tree.leaves(state.ema_params))
    assert not np.allclose(state.ema_params["unet"]["final_conv_1"]["kernel"],
                           state.params["unet"]["final_conv_1"]["kernel"])

    net = dp.DiffusionPolicyNet(cfg)
    ac = dp.alphas_cumprod(cfg.num_train_timesteps)
    cond = net.apply({"params": state.params}, dp.preprocess_images(jnp.asarray(ims), cfg),
                     method=dp.DiffusionPolicyNet.encode)
    t = 40
    eps = jax.random.normal(jax.random.PRNGKey(123), (8,) + tgt.shape[1:])
    tt = jnp.full((8,), t)
    xt = dp.add_noise(jnp.asarray(np.repeat(tgt, 8, 0)), eps, tt, ac)
    e = net.apply({"params": state.params}, xt, tt, jnp.repeat(cond, 8, 0), method=dp.DiffusionPolicyNet.denoise)
    est = (xt - np.sqrt(1 - ac[t]) * e) / np.sqrt(ac[t])
    naive = xt / np.sqrt(ac[t])
    assert np.abs(est - tgt).mean() < 0.5 * np.abs(naive - tgt).mean()


def test_policy_plans_in_the_world_frame_and_saves(tmp_path):
    from dreamitate_jax.camera import StereoRig
    from dreamitate_jax.policy.dreamitate import StereoObs

    cfg = dp.DPConfig(**{**dataclass_dict(_tiny()), "width": 48, "height": 28, "crop_frac": 0.9})
    params = dp.init_params(cfg, jax.random.PRNGKey(3))
    lo = np.array([-0.1, -0.1, 0.5] + [-1] * 6, np.float32)
    nz = dp.Normalizer(lo, lo + np.array([0.2, 0.2, 0.3] + [2] * 6, np.float32))
    pol = dp.DiffusionPolicy.from_parts(cfg, params, nz, tool="pusher")
    rig = StereoRig.paper_default().crop_resize(96, 56)
    rng = np.random.default_rng(0)
    obs = StereoObs(rng.integers(0, 255, (56, 96, 3), dtype=np.uint8),
                    rng.integers(0, 255, (56, 96, 3), dtype=np.uint8), rig)
    plan = pol.act(obs, jax.random.PRNGKey(5), samples=3)
    assert plan.T_cam1_tool.shape == (3, cfg.horizon, 4, 4) and plan.video.shape[1] == 0
    want = np.einsum("ij,stjk->stik", np.asarray(plan.rig.T_world_cam1), plan.T_cam1_tool)
    np.testing.assert_allclose(plan.T_world_tool, want, atol=1e-6)  # camera_to_world runs in float32
    R = plan.T_cam1_tool[..., :3, :3]
    np.testing.assert_allclose(np.einsum("stji,stjk->stik", R, R), np.broadcast_to(np.eye(3), R.shape), atol=1e-5)
    # positions come back in the normaliser's range (the sampler clips to [-1, 1])
    p = plan.T_cam1_tool[..., :3, 3]
    assert np.all(p >= nz.lo[:3] - 1e-5) and np.all(p <= nz.hi[:3] + 1e-5)
    assert plan.usable.dtype == bool and len(plan.reason) == 3
    assert not np.allclose(plan.T_cam1_tool[0], plan.T_cam1_tool[1])  # samples differ
    # a sample depends on its own key only
    again = pol.act_many([obs, obs], np.stack([np.asarray(jax.random.PRNGKey(9)), np.asarray(jax.random.PRNGKey(5))]),
                         samples=3)
    np.testing.assert_allclose(again[1].T_cam1_tool, plan.T_cam1_tool, atol=1e-4)  # batch size changes float32 rounding

    out = dp.save_policy(tmp_path / "dp", cfg, params, nz, info=dict(tool="pusher", fps=6.0))
    back = dp.DiffusionPolicy.from_checkpoint(out)
    np.testing.assert_allclose(back.act(obs, jax.random.PRNGKey(5), samples=3).T_cam1_tool, plan.T_cam1_tool,
                               atol=1e-6)
    doc = json.loads((out / "config.json").read_text())
    doc["normalizer"]["hi"] = doc["normalizer"]["hi"][:-1]
    (out / "config.json").write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="normalizer"):
        dp.load_policy(out)
    with pytest.raises(ValueError, match="not a diffusion-policy folder"):
        dp.load_policy(tmp_path)


def dataclass_dict(c):
    import dataclasses

    return {f.name: getattr(c, f.name) for f in dataclasses.fields(c)}
