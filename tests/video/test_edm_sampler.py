"""EDM preconditioning, training loss, stereo conditioning and the Euler sampler.

References: analytic EDM / v-scaling formulas, and diffusers' EulerDiscreteScheduler
configured as SVD's (stabilityai/stable-video-diffusion-img2vid-xt scheduler_config.json).
"""

import numpy as np
import pytest

import jax
import jax.numpy as jnp

from dreamitate_jax.video import edm, sampler


from tests.helpers import rel_l2 as _rel  # noqa: E402  (torch runs single-threaded: tests/conftest.py)


def _svd_scheduler():
    diffusers = pytest.importorskip("diffusers")
    return diffusers.EulerDiscreteScheduler(
        num_train_timesteps=1000, beta_start=0.00085, beta_end=0.012, beta_schedule="scaled_linear",
        prediction_type="v_prediction", interpolation_type="linear", use_karras_sigmas=True,
        sigma_min=0.002, sigma_max=700.0, timestep_spacing="leading", timestep_type="continuous",
        steps_offset=1, final_sigmas_type="zero",
    )


# a small fixed "UNet" F(sample, c_noise, context, added_time_ids), mirrored in numpy/torch and jax
B, T, H, W, C, L, D = 2, 5, 4, 6, 4, 3, 8
_r = np.random.default_rng(0)
A = _r.normal(size=(2 * C, C)).astype(np.float32) * 0.5
BV = _r.normal(size=(C,)).astype(np.float32)
CM = _r.normal(size=(D, C)).astype(np.float32) * 0.3
IV = _r.normal(size=(3, C)).astype(np.float32) * 0.01


def f_jax(params, inp, t, ctx, ids):
    a, bv, cm, iv = params
    t = jnp.broadcast_to(t, (inp.shape[0],))
    if ctx.ndim == 3:
        ctx = ctx[:, None]
    h = inp @ a + t[:, None, None, None, None] * bv + (ctx.mean(2) @ cm)[:, :, None, None, :] \
        + (ids @ iv)[:, None, None, None, :]
    return jnp.tanh(h)


def f_torch(inp, t, ctx, ids):
    import torch

    a, bv, cm, iv = (torch.from_numpy(v) for v in (A, BV, CM, IV))
    t = t.reshape(-1).expand(inp.shape[0])
    h = inp @ a + t[:, None, None, None, None] * bv + (ctx.mean(2) @ cm)[:, :, None, None, :] \
        + (ids @ iv)[:, None, None, None, :]
    return torch.tanh(h)


def _inputs():
    r = np.random.default_rng(1)
    noise = r.normal(size=(B, T, H, W, C)).astype(np.float32)
    concat = r.normal(size=(B, T, H, W, C)).astype(np.float32)
    ctx = r.normal(size=(B, T, L, D)).astype(np.float32)
    ids = np.tile(np.array([[6.0, 127.0, 0.02]], np.float32), (B, 1))
    return noise, concat, ctx, ids


def test_preconditioning_constants():
    s = np.array([0.002, 0.1, 1.0, 7.5, 700.0], np.float32)
    cs, co, ci, cn = (np.asarray(v) for v in edm.preconditioning(s))
    np.testing.assert_allclose(cs, 1 / (s.astype(np.float64) ** 2 + 1), rtol=1e-6)
    np.testing.assert_allclose(co, -s / np.sqrt(s.astype(np.float64) ** 2 + 1), rtol=1e-6)
    np.testing.assert_allclose(ci, 1 / np.sqrt(s.astype(np.float64) ** 2 + 1), rtol=1e-6)
    np.testing.assert_allclose(cn, np.log(s.astype(np.float64)) / 4, rtol=1e-6, atol=1e-7)
    # EDM identities with sigma_data = 1: c_skip + c_out^2 = 1 (unit-variance target), c_in^2 (s^2 + 1) = 1
    np.testing.assert_allclose(cs + co**2, 1.0, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(edm.loss_weight(s)), (s.astype(np.float64) ** 2 + 1) / s.astype(np.float64) ** 2, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(edm.loss_weight(s)) * co**2, 1.0, rtol=1e-5)


@pytest.mark.parity
def test_denoiser_matches_diffusers_v_prediction():
    torch = pytest.importorskip("torch")
    sch = _svd_scheduler()
    sch.set_timesteps(30)
    noise, concat, ctx, ids = _inputs()
    i = 7
    sigma = float(sch.sigmas[i])
    t = sch.timesteps[i]
    assert float(t) == pytest.approx(float(edm.c_noise(jnp.float32(sigma))), rel=1e-6)  # timestep = ln(sigma) / 4
    x = noise * sigma
    xt = torch.from_numpy(x)
    inp = torch.cat([sch.scale_model_input(xt, t), torch.from_numpy(concat)], dim=-1)
    out = f_torch(inp, t, torch.from_numpy(ctx), torch.from_numpy(ids))
    ref = sch.step(out, t, xt).pred_original_sample.numpy()
    cond = edm.Conditioning(jnp.asarray(concat), jnp.asarray(ctx), jnp.asarray(ids))
    d = edm.denoise(f_jax, (A, BV, CM, IV), jnp.asarray(x), jnp.full((B,), sigma), cond)
    assert _rel(d, ref) <= 1e-5


@pytest.mark.parity
def test_karras_sigmas_match_diffusers():
    pytest.importorskip("torch")
    sch = _svd_scheduler()
    sch.set_timesteps(30)
    ours = sampler.karras_sigmas(30)
    assert ours.shape == (31,) and ours[-1] == 0.0
    np.testing.assert_allclose(ours, sch.sigmas.numpy(), rtol=1e-6)
    assert ours[0] == pytest.approx(700.0, rel=1e-6) and ours[-2] == pytest.approx(0.002, rel=1e-5)
    assert float(sch.init_noise_sigma) == pytest.approx(float(np.sqrt(1 + ours[0] ** 2)), rel=1e-6)


@pytest.mark.parity
@pytest.mark.parametrize("guidance", [1.0, 2.0, (1.0, 2.5)])
def test_sampler_matches_diffusers_step_by_step(guidance):
    torch = pytest.importorskip("torch")
    noise, concat, ctx, ids = _inputs()
    n = 30
    # reference: the denoising loop of diffusers' StableVideoDiffusionPipeline with its scheduler
    sch = _svd_scheduler()
    sch.set_timesteps(n)
    if isinstance(guidance, tuple):
        gmin, gmax = guidance
    else:
        gmin = gmax = guidance
    do_cfg = gmax > 1.0
    g = torch.linspace(gmin, gmax, T)[None, :, None, None, None]
    lat = torch.from_numpy(noise) * sch.init_noise_sigma
    cat = torch.from_numpy(concat)
    c = torch.from_numpy(ctx)
    ids_t = torch.from_numpy(ids)
    if do_cfg:  # unconditional half first: zero embedding and zero concat latent
        cat = torch.cat([torch.zeros_like(cat), cat])
        c = torch.cat([torch.zeros_like(c), c])
        ids_t = torch.cat([ids_t, ids_t])
    traj = []
    for t in sch.timesteps:
        inp = torch.cat([lat] * 2) if do_cfg else lat
        inp = torch.cat([sch.scale_model_input(inp, t), cat], dim=-1)
        out = f_torch(inp, t, c, ids_t)
        if do_cfg:
            u, co = out.chunk(2)
            out = u + g * (co - u)
        lat = sch.step(out, t, lat).prev_sample
        traj.append(lat.numpy())
    cond = edm.Conditioning(jnp.asarray(concat), jnp.asarray(ctx), jnp.asarray(ids))
    run = jax.jit(lambda nz: sampler.sample(f_jax, (A, BV, CM, IV), nz, cond, num_steps=n, guidance=guidance,
                                            return_trajectory=True))
    x, xs = run(jnp.asarray(noise))
    assert xs.shape == (n, B, T, H, W, C)
    errs = [_rel(xs[i], traj[i]) for i in range(n)]
    assert max(errs) <= 1e-4, errs
    assert _rel(x, traj[-1]) <= 1e-4


@pytest.mark.parametrize("guidance,batch", [(1.0, B), (None, B), (2.0, 2 * B), ((1.0, 2.5), 2 * B)])
def test_model_calls_per_step(guidance, batch):
    noise, concat, ctx, ids = _inputs()
    calls = []

    def counted(params, inp, t, c, i):
        jax.debug.callback(lambda bs: calls.append(int(bs)), jnp.int32(inp.shape[0]))
        return f_jax(params, inp, t, c, i)

    cond = edm.Conditioning(jnp.asarray(concat), jnp.asarray(ctx), jnp.asarray(ids))
    out = jax.jit(lambda nz: sampler.sample(counted, (A, BV, CM, IV), nz, cond, num_steps=7, guidance=guidance))(
        jnp.asarray(noise))
    jax.block_until_ready(out)
    jax.effects_barrier()
    assert calls == [batch] * 7  # one model call per step; CFG 1.0 never runs the unconditional half


def test_edm_loss_is_unit_weight_v_mse_and_zero_for_oracle():
    noise, concat, ctx, ids = _inputs()
    x0 = jnp.asarray(noise[:, :, :, :, :C] * 0.7)
    cond = edm.Conditioning(jnp.asarray(concat), jnp.asarray(ctx), jnp.asarray(ids))
    key = jax.random.PRNGKey(3)
    loss_fn = lambda p, k: edm.edm_loss(f_jax, p, x0, cond, k)  # noqa: E731
    loss, g = jax.jit(jax.value_and_grad(loss_fn))((A, BV, CM, IV), key)
    loss = float(loss)
    # gradients flow to the network params
    assert all(float(jnp.abs(v).max()) > 0 for v in g)

    # independent computation: same draws, v-target MSE (one sigma per clip)
    def draws(k):
        ks, kn = jax.random.split(k)
        return jax.random.normal(ks, (B,)), jax.random.normal(kn, x0.shape)

    z, n = (np.asarray(a, np.float64) for a in jax.jit(draws)(key))
    sig = np.exp(1.0 + 1.6 * z)
    x = np.asarray(x0, np.float64) + sig[:, None, None, None, None] * n
    s5 = sig[:, None, None, None, None]
    inp = np.concatenate([x / np.sqrt(s5**2 + 1), concat], -1).astype(np.float32)
    F = np.asarray(jax.jit(f_jax)((A, BV, CM, IV), jnp.asarray(inp), jnp.asarray(np.log(sig) / 4, jnp.float32),
                                  jnp.asarray(ctx), jnp.asarray(ids)), np.float64)
    v = (np.asarray(x0, np.float64) - x / (s5**2 + 1)) / (-s5 / np.sqrt(s5**2 + 1))
    assert loss == pytest.approx(float(np.mean((F - v) ** 2)), rel=1e-4)

    # an oracle network that outputs the v-target has zero loss
    def oracle(params, inp, t, c, i):
        s = jnp.exp(4 * t)[:, None, None, None, None]
        xx = inp[..., :C] * jnp.sqrt(s**2 + 1)
        return (x0 - xx / (s**2 + 1)) / (-s / jnp.sqrt(s**2 + 1))

    assert float(jax.jit(lambda k: edm.edm_loss(oracle, None, x0, cond, k))(key)) < 1e-8


def test_sigma_sampling_statistics():
    s = edm.sample_sigmas(jax.random.PRNGKey(0), (200_000,), 1.0, 1.6)
    ls = np.log(np.asarray(s, np.float64))
    assert abs(ls.mean() - 1.0) < 0.02 and abs(ls.std() - 1.6) < 0.02


def test_stereo_conditioning_and_dropout():
    r = np.random.default_rng(5)
    v1 = r.normal(size=(2, 4, 6, 4)).astype(np.float32)
    v2 = r.normal(size=(2, 4, 6, 4)).astype(np.float32)
    out = np.asarray(edm.stereo_conditioning(jnp.asarray(v1), jnp.asarray(v2), 25, 13))
    ref = np.concatenate([np.repeat(v1[:, None], 13, 1), np.repeat(v2[:, None], 12, 1)], 1)
    np.testing.assert_array_equal(out, ref)
    np.testing.assert_array_equal(np.asarray(edm.view_of_frame(7, (2, 5))), [0, 0, 1, 1, 1, 2, 2])
    tok = np.stack([np.full((1, 3), k, np.float32) for k in range(3)], 1)  # (1, V=3, 3)
    np.testing.assert_array_equal(np.asarray(edm.per_frame_views(jnp.asarray(tok), 7, (2, 5)))[0, :, 0],
                                  [0, 0, 1, 1, 1, 2, 2])
    with pytest.raises(ValueError):
        edm.view_of_frame(5, (5,))
    # dropout: independent per clip, rate ~0.1 each
    n = 20000
    cond = edm.Conditioning(jnp.ones((n, 1, 1, 1, 1)), jnp.ones((n, 1, 1)), jnp.zeros((n, 3)))
    dc = edm.conditioning_dropout(jax.random.PRNGKey(0), cond, 0.1, 0.1)
    dcat = np.asarray(dc.concat).reshape(n) == 0
    dctx = np.asarray(dc.context).reshape(n) == 0
    assert abs(dcat.mean() - 0.1) < 0.01 and abs(dctx.mean() - 0.1) < 0.01
    assert abs((dcat & dctx).mean() - 0.01) < 0.004  # independent
    aug = edm.noise_augment(jax.random.PRNGKey(1), jnp.zeros((100_000,)), 0.02)
    assert abs(float(aug.std()) - 0.02) < 5e-4
    u = edm.unconditional(edm.Conditioning(jnp.asarray(v1[:, None]), jnp.ones((2, 1, 3)), jnp.ones((2, 3))))
    assert float(jnp.abs(u.concat).max()) == 0 and float(jnp.abs(u.context).max()) == 0
    assert float(u.added_time_ids.min()) == 1.0
