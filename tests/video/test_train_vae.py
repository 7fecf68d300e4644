"""The small-VAE trainer: loss terms against analytic values, it learns, the latent scale."""
import jax
import jax.numpy as jnp
import numpy as np

from dreamitate_jax.video import train_vae as TV
from dreamitate_jax.video import vae as V

VCFG = V.VAEConfig(block_out_channels=(8, 8), layers_per_block=1, latent_channels=4, norm_num_groups=8)

# jitted once at module scope (one XLA program each instead of op-by-op dispatch, which compiles a
# small program per primitive and shape); the functions and their results are the same
init_params = jax.jit(V.init_params, static_argnums=0, static_argnames=("image_hw", "frames"))
init_vae_state = jax.jit(TV.init_vae_state, static_argnums=(0, 2))
vae_loss = jax.jit(TV.vae_loss, static_argnums=(1, 4))
encode = jax.jit(V.encode, static_argnums=1)
decode = jax.jit(V.decode, static_argnums=1)


def _clip(seed=0, b=2, t=4, h=16, w=16):
    rng = np.random.default_rng(seed)
    base = rng.integers(0, 255, (b, 1, h // 4, w // 4, 3)).repeat(4, 2).repeat(4, 3)
    return np.broadcast_to(base, (b, t, h, w, 3)).astype(np.uint8).copy()


def test_loss_terms_match_analytic():
    params = init_params(VCFG, jax.random.PRNGKey(1), image_hw=(4, 4), frames=1)
    fr = _clip()
    key = jax.random.PRNGKey(3)
    cfg = TV.VAETrainConfig(kl_weight=0.0, grad_weight=0.0, decode_chunk=None)
    _, m = vae_loss(params, VCFG, fr, key, cfg)
    # recompute the reconstruction from the same posterior sample, by hand in numpy
    x = fr.astype(np.float64) / 127.5 - 1.0
    mean, logvar = encode(params, VCFG, jnp.asarray(x.reshape((-1,) + x.shape[2:]), jnp.float32))
    mean, logvar = np.asarray(mean, np.float64), np.asarray(logvar, np.float64)
    eps = np.asarray(jax.random.normal(key, mean.shape), np.float64)
    z = mean + np.exp(logvar / 2) * eps
    xh = np.asarray(decode(params, VCFG, jnp.asarray(z.reshape((2, 4) + z.shape[1:]), jnp.float32)), np.float64)
    np.testing.assert_allclose(float(m["l1"]), np.abs(xh - x).mean(), rtol=1e-4)
    gh = np.abs(np.diff(xh, axis=2) - np.diff(x, axis=2)).mean()
    gw = np.abs(np.diff(xh, axis=3) - np.diff(x, axis=3)).mean()
    np.testing.assert_allclose(float(m["grad_l1"]), 0.5 * (gh + gw), rtol=1e-4)
    # KL(N(m, s^2) || N(0, 1)) = log(1/s) + (s^2 + m^2)/2 - 1/2 per element, summed, per frame
    s = np.exp(logvar / 2)
    kl = (np.log(1 / s) + (s ** 2 + mean ** 2) / 2 - 0.5).sum() / 8
    np.testing.assert_allclose(float(m["kl"]), kl, rtol=1e-4)
    mse = ((xh - x) / 2) ** 2
    np.testing.assert_allclose(float(m["psnr"]), -10 * np.log10(mse.mean()), rtol=1e-4)


def test_training_reduces_reconstruction_error_and_scale_whitens():
    cfg = TV.VAETrainConfig(lr=3e-3, warmup_steps=5, steps=60, decode_chunk=2)
    state = init_vae_state(VCFG, jax.random.PRNGKey(0), cfg)
    step = TV.make_vae_step(VCFG, cfg)
    fr = jnp.asarray(_clip(1))
    l1 = []
    for i in range(cfg.steps):
        state, m = step(state, fr, jax.random.PRNGKey(i))
        l1.append(float(m["l1"]))
    assert np.mean(l1[-5:]) < 0.5 * np.mean(l1[:3]), (l1[:3], l1[-5:])
    scale = TV.latent_scale(state.params, VCFG, [np.asarray(fr)])
    x = np.asarray(fr, np.float32) / 127.5 - 1
    mean, _ = encode(state.params, VCFG, jnp.asarray(x.reshape((-1,) + x.shape[2:])))
    np.testing.assert_allclose(np.std(np.asarray(mean, np.float64) * scale), 1.0, rtol=1e-3)


def test_train_vae_history_ends_at_the_last_step():
    """A run shorter than ``log_every`` (a time budget that ends early) still reports its step
    count and metrics: the last step is always in the history."""
    from types import SimpleNamespace

    cfg = TV.VAETrainConfig(lr=3e-3, warmup_steps=2, steps=3, decode_chunk=2)
    batches = [SimpleNamespace(arrays={"frames": _clip(i)}) for i in range(5)]
    logs = []
    params, vcfg, hist = TV.train_vae(batches, VCFG, cfg, jax.random.PRNGKey(0), log=logs.append, log_every=50)
    assert [h["step"] for h in hist] == [3] and np.isfinite(hist[-1]["psnr"]) and len(logs) == 1
    assert vcfg.scaling_factor > 0


def test_adam_moments_are_configurable_and_checked():
    import pytest

    assert TV.VAETrainConfig().b1 == 0.5 and TV.VAETrainConfig().b2 == 0.9  # LDM's autoencoder setting
    for bad in (dict(b1=1.0), dict(b2=-0.1)):
        with pytest.raises(ValueError, match="b1, b2"):
            TV.VAETrainConfig(**bad)
    # b1 = 0 makes Adam's first update exactly -lr * sign(g) (bias-corrected, eps aside)
    cfg = TV.VAETrainConfig(lr=1e-2, warmup_steps=0, b1=0.0, b2=0.99, grad_clip=None)
    tx = TV._tx(cfg)
    p = {"w": jnp.ones((3,))}
    g = {"w": jnp.asarray([2.0, -0.5, 1e-3])}
    upd, _ = tx.update(g, tx.init(p), p)
    np.testing.assert_allclose(np.asarray(upd["w"]), -1e-2 * np.sign(np.asarray(g["w"])), rtol=1e-4)


def test_center_output_bias_starts_the_decoder_at_the_data_mean_colour():
    params = init_params(VCFG, jax.random.PRNGKey(1), image_hw=(4, 4), frames=1)
    fr = _clip(2) // 8  # a dark clip, as the black table is
    x = fr.astype(np.float64) / 127.5 - 1.0

    def decoded_mean(p):
        mean, _ = encode(p, VCFG, jnp.asarray(x.reshape((-1,) + x.shape[2:]), jnp.float32))
        y = V.decode(p, VCFG, mean.reshape((2, 4) + mean.shape[1:]), chunk=2)
        return np.asarray(y, np.float64).mean(axis=(0, 1, 2, 3))

    before = decoded_mean(params)
    p2 = TV.center_output_bias(params, VCFG, fr, decode_chunk=2)
    np.testing.assert_allclose(decoded_mean(p2), x.mean(axis=(0, 1, 2, 3)), atol=1e-5)
    assert np.max(np.abs(before - x.mean(axis=(0, 1, 2, 3)))) > 0.1  # it had something to fix
    # only that bias changed, and the input params are untouched
    flat = lambda p: {jax.tree_util.keystr(k): np.asarray(v) for k, v in jax.tree_util.tree_flatten_with_path(p)[0]}
    a, b = flat(params), flat(p2)
    changed = [k for k in a if not np.array_equal(a[k], b[k])]
    assert len(changed) == 1 and "time_conv_out" in changed[0] and "bias" in changed[0]
    np.testing.assert_allclose(b[changed[0]] - a[changed[0]], x.mean(axis=(0, 1, 2, 3)) - before, atol=1e-5)


class _Batches:
    """A loader that is a pure function of the step (as ClipLoader is), started at ``start_step``."""

    def __init__(self, start_step=0, max_steps=8):
        from types import SimpleNamespace

        self.next_step, self._max = start_step, max_steps
        self._ns = SimpleNamespace

    def make_batch(self, k):
        return self._ns(arrays={"frames": _clip(k)})

    def __iter__(self):
        while self.next_step < self._max:
            self.next_step += 1
            yield self.make_batch(self.next_step - 1)


def test_train_vae_resumes_exactly_and_refuses_a_mismatch(tmp_path):
    """A run stopped at step 3 (its budget) and resumed to step 6 from its checkpoint ends with the
    params, optimiser state and latent scale of an uninterrupted 6-step run; a loader started at
    the wrong step, and a checkpoint of another model, are refused."""
    import pytest

    from dreamitate_jax.video.checkpoint import Checkpointer

    cfg = TV.VAETrainConfig(lr=3e-3, warmup_steps=2, steps=6, decode_chunk=2)
    key = jax.random.PRNGKey(5)
    fixed = [_clip(k) for k in range(2)]
    p_ref, v_ref, h_ref = TV.train_vae(_Batches(), VCFG, cfg, key, log=lambda s: None, log_every=1,
                                       scale_batches=fixed)
    assert h_ref[-1]["stopped"] == "steps" and h_ref[-1]["step"] == 6

    with Checkpointer(tmp_path / "ck", every=100, keep=2, async_save=False) as ck:
        _, _, h1 = TV.train_vae(_Batches(), VCFG, dataclasses_replace(cfg, steps=3), key, log=lambda s: None,
                                checkpointer=ck, scale_batches=fixed)
        assert h1[-1]["stopped"] == "steps" and ck.all_steps() == [3]  # saved when the loop ended
        with pytest.raises(ValueError, match="start_step=3"):
            TV.train_vae(_Batches(0), VCFG, cfg, key, checkpointer=ck, log=lambda s: None)
        logs = []
        p2, v2, h2 = TV.train_vae(_Batches(3), VCFG, cfg, key, log=logs.append, log_every=1, checkpointer=ck,
                                  scale_batches=fixed)
        assert any("resumed" in s for s in logs) and [h["step"] for h in h2] == [4, 5, 6]
        assert ck.all_steps() == [3, 6]
    flat = lambda p: [np.asarray(x) for x in jax.tree_util.tree_leaves(p)]
    for a, b in zip(flat(p_ref), flat(p2), strict=True):
        np.testing.assert_array_equal(a, b)
    assert v2.scaling_factor == v_ref.scaling_factor
    np.testing.assert_allclose(h2[-1]["loss"], h_ref[-1]["loss"], rtol=0)
    with Checkpointer(tmp_path / "ck", every=100, keep=2, async_save=False) as ck:
        with pytest.raises(ValueError, match="different model"):
            TV.train_vae(_Batches(6), dataclasses_replace(VCFG, latent_channels=8), cfg, key, checkpointer=ck)


def test_train_vae_stops_between_steps_on_sigint_and_saves(tmp_path):
    """``timeout -s INT`` (how a GPU call is bounded) ends the loop after the step in flight,
    with a checkpoint of that step; a later run resumes from it."""
    import signal

    from dreamitate_jax.video.checkpoint import Checkpointer

    cfg = TV.VAETrainConfig(lr=3e-3, warmup_steps=2, steps=8, decode_chunk=2)

    def log(line):
        if line.startswith("vae step 2 "):
            signal.raise_signal(signal.SIGINT)

    # the handler the loop must put back: Python's default, or SIG_IGN where the test process was
    # started in the background of a shell without job control (SIGINT ignored from the start)
    before = signal.getsignal(signal.SIGINT)
    with Checkpointer(tmp_path / "ck", every=100, keep=2, async_save=False) as ck:
        _, _, hist = TV.train_vae(_Batches(), VCFG, cfg, jax.random.PRNGKey(0), log=log, log_every=1,
                                  checkpointer=ck)
        assert hist[-1]["stopped"] == "sigint" and hist[-1]["step"] == 2 and ck.all_steps() == [2]
    assert signal.getsignal(signal.SIGINT) is before  # the handler is put back


def dataclasses_replace(cfg, **kw):
    import dataclasses

    return dataclasses.replace(cfg, **kw)


def test_foreground_weighted_loss_matches_numpy():
    """``fg_weight``: the L1 and edge terms become means weighted by 1 + w * chroma (chroma =
    (max - min) / 2 of RGB in [-1, 1]); recomputed here in numpy from the same posterior sample.
    With w = 0 the loss is the plain one."""
    params = init_params(VCFG, jax.random.PRNGKey(1), image_hw=(4, 4), frames=1)
    fr = _clip(4)
    key = jax.random.PRNGKey(2)
    cfg = TV.VAETrainConfig(kl_weight=0.0, grad_weight=0.5, decode_chunk=None, fg_weight=9.0)
    loss, m = vae_loss(params, VCFG, fr, key, cfg)
    x = fr.astype(np.float64) / 127.5 - 1.0
    mean, logvar = encode(params, VCFG, jnp.asarray(x.reshape((-1,) + x.shape[2:]), jnp.float32))
    z = np.asarray(mean, np.float64) + np.exp(np.asarray(logvar, np.float64) / 2) * np.asarray(
        jax.random.normal(key, mean.shape), np.float64)
    xh = np.asarray(decode(params, VCFG, jnp.asarray(z.reshape((2, 4) + z.shape[1:]), jnp.float32)), np.float64)
    w = 1.0 + 9.0 * (x.max(-1) - x.min(-1)) / 2.0  # (B, T, H, W)
    assert w.max() > 5.0 and w.min() < 3.0  # the clip has colourful and grey pixels
    e = np.abs(xh - x).sum(-1)  # per pixel, summed over channels
    rec = (w * e).sum() / (3 * w.sum())
    eh = np.abs(np.diff(xh, axis=2) - np.diff(x, axis=2)).sum(-1)
    ew = np.abs(np.diff(xh, axis=3) - np.diff(x, axis=3)).sum(-1)
    wh, ww = np.maximum(w[:, :, 1:], w[:, :, :-1]), np.maximum(w[:, :, :, 1:], w[:, :, :, :-1])
    rec_g = 0.5 * ((wh * eh).sum() / (3 * wh.sum()) + (ww * ew).sum() / (3 * ww.sum()))
    np.testing.assert_allclose(float(m["l1_weighted"]), rec, rtol=1e-4)
    np.testing.assert_allclose(float(loss), rec + 0.5 * rec_g, rtol=1e-4)
    np.testing.assert_allclose(float(m["l1"]), np.abs(xh - x).mean(), rtol=1e-4)  # reported unweighted
    loss0, m0 = vae_loss(params, VCFG, fr, key, TV.VAETrainConfig(kl_weight=0.0, grad_weight=0.5, decode_chunk=None))
    np.testing.assert_allclose(float(loss0), float(m0["l1"]) + 0.5 * float(m0["grad_l1"]), rtol=1e-6)


def test_frame_window_covers_the_clip_and_depends_on_the_step_only():
    fr = np.arange(2 * 25).reshape(2, 25)[..., None]
    starts = set()
    for step in range(200):
        w = TV.frame_window(fr, 3, step)
        assert w.shape == (2, 3, 1)
        o = int(w[0, 0, 0])
        np.testing.assert_array_equal(w[:, :, 0], fr[:, o:o + 3, 0])  # consecutive frames, same for the batch
        np.testing.assert_array_equal(TV.frame_window(fr, 3, step), w)  # a pure function of the step
        starts.add(o)
    assert starts == set(range(23))  # every start 0..22 occurs (so frames past the view switch too)
    assert TV.frame_window(fr, None, 5) is fr and TV.frame_window(fr, 25, 5) is fr
