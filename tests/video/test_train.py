"""The trainable masks against diffusers' module classes, the optimizer / schedule against
analytic values and a hand-written Adam, configs, and the TensorBoard event writer.

(The train step itself is compared with diffusers + PyTorch in ``test_sharding.py``, whose one
subprocess also runs the data-parallel and FSDP steps on the same inputs.)"""

from __future__ import annotations

import importlib.util
import struct
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dreamitate_jax.video import train as T, weights
from dreamitate_jax.video.unet import UNetConfig, param_shapes

ROOT = Path(__file__).resolve().parents[2]


def _script():
    spec = importlib.util.spec_from_file_location("train_video_script", ROOT / "experiments" / "train_video.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _flat_paths(tree):
    return {tuple(str(getattr(k, "key", k)) for k in p): v for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


def _diffusers_module_prefixes(model, classes):
    """Flax path prefixes of every diffusers module that is an instance of ``classes``."""
    out = set()
    for name, m in model.named_modules():
        if name and isinstance(m, classes):
            out.add(weights.torch_key_to_flax_path(name))
    return out


def _under(path, prefixes):
    return any(path[: len(p)] == p for p in prefixes)


# --------------------------------------------------------------------------- masks


@pytest.mark.parametrize("ucfg", [UNetConfig.tiny(), UNetConfig.tiny(layers_per_block=(2, 1), transformer_layers_per_block=(1, 2))],
                         ids=["tiny", "tiny-deeper"])
def test_masks_match_diffusers_module_classes(ucfg):
    torch = pytest.importorskip("torch")
    diffusers = pytest.importorskip("diffusers")
    from diffusers.models.attention import TemporalBasicTransformerBlock
    from diffusers.models.attention_processor import Attention
    from diffusers.models.resnet import AlphaBlender, TemporalResnetBlock
    from diffusers.models.transformers.transformer_temporal import TransformerSpatioTemporalModel

    torch.manual_seed(0)
    model = diffusers.UNetSpatioTemporalConditionModel(**ucfg.to_diffusers_config())
    params = param_shapes(ucfg)
    flat = _flat_paths(params)
    n_torch = sum(p.numel() for p in model.parameters())
    assert T.count_leaves(params) == n_torch

    def check(which, prefixes):
        mask = _flat_paths(T.trainable_mask(params, which))
        want = {p for p in flat if _under(p, prefixes)}
        got = {p for p, m in mask.items() if m}
        assert got == want, (which, sorted(got ^ want)[:5])
        # and in scalars: the same count as the torch params of those modules
        n = sum(p.numel() for name, p in model.named_parameters() if _under(weights.torch_key_to_flax_path(name), prefixes))
        assert sum(int(np.prod(flat[p].shape)) for p in got) == n
        return got

    att = check("attention", _diffusers_module_prefixes(model, (Attention,)))
    assert any("temporal_transformer_blocks_0" in p for p in att) and any("transformer_blocks_0" in p for p in att)
    check("transformer", _diffusers_module_prefixes(model, (TransformerSpatioTemporalModel,)))
    temporal = _diffusers_module_prefixes(model, (TemporalResnetBlock, TemporalBasicTransformerBlock, AlphaBlender))
    temporal |= {weights.torch_key_to_flax_path(n) for n, _ in model.named_modules() if n.endswith("time_pos_embed")}
    check("temporal", temporal)
    assert all(_flat_paths(T.trainable_mask(params, "all")).values())
    with pytest.raises(ValueError, match="which"):
        T.trainable_mask(params, "lora")


def test_split_merge_and_pipeline_mask():
    params = {"unet": {"a": {"attentions_0": {"transformer_blocks_0": {"attn1": {"to_q": {"kernel": np.ones((2, 2))}}}}},
                       "conv_in": {"kernel": np.zeros(3)}},
              "vae": {"w": np.ones(4)}, "embedder": {"w": np.ones(5)}}
    for train_emb in (False, True):
        mask = T.pipeline_mask(params, "attention", train_emb)
        tr, fr = T.split_params(params, mask)
        assert T.count_leaves(tr) == 4 + 5 * train_emb and T.count_leaves(fr) == 3 + 4 + 5 * (not train_emb)
        back = T.merge_params(tr, fr)
        assert jax.tree_util.tree_structure(back) == jax.tree_util.tree_structure(params)
    with pytest.raises(ValueError, match="missing 'vae'"):
        T.pipeline_mask({"unet": params["unet"], "embedder": {}}, "all")
    with pytest.raises(ValueError, match="both trees"):
        T.merge_params(tr, tr)


# --------------------------------------------------------------------------- optimizer


def test_schedule_and_masked_optimizer_against_hand_adam():
    cfg = T.TrainConfig(lr=2e-3, warmup_steps=4, schedule="cosine", steps=14, end_lr_factor=0.1, grad_clip=0.5)
    sched = T.make_schedule(cfg)
    for k in range(4):
        assert float(sched(k)) == pytest.approx(2e-3 * k / 4, rel=1e-6)
    for k in (4, 9, 14):  # cosine from lr to 0.1 lr over the 10 post-warmup steps
        c = 0.5 * (1 + np.cos(np.pi * (k - 4) / 10))
        assert float(sched(k)) == pytest.approx(2e-3 * (0.1 + 0.9 * c), rel=1e-5)

    # multi_transform with a mask == Adam (by hand) on the True leaves, zero elsewhere
    rng = np.random.default_rng(0)
    params = {"a": jnp.asarray(rng.normal(size=(3,)), jnp.float32), "b": jnp.asarray(rng.normal(size=(2, 2)), jnp.float32)}
    mask = {"a": True, "b": False}
    cfg = T.TrainConfig(lr=1e-2, grad_clip=0.5, b1=0.9, b2=0.99, eps=1e-6)
    tx = T.make_optimizer(cfg, mask)
    st = tx.init(params)
    m = v = np.zeros(3)
    for t in range(1, 4):
        g = {"a": jnp.asarray(rng.normal(size=(3,)) * 2, jnp.float32), "b": jnp.ones((2, 2))}
        upd, st = tx.update(g, st, params)
        ga = np.asarray(g["a"], np.float64)
        ga = ga * min(1.0, 0.5 / np.linalg.norm(ga))  # clipping sees only the trainable leaves
        m = 0.9 * m + 0.1 * ga
        v = 0.99 * v + 0.01 * ga**2
        ref = -1e-2 * (m / (1 - 0.9**t)) / (np.sqrt(v / (1 - 0.99**t)) + 1e-6)
        np.testing.assert_allclose(np.asarray(upd["a"]), ref, rtol=1e-5, atol=1e-9)
        np.testing.assert_array_equal(np.asarray(upd["b"]), 0.0)


def test_train_config_presets_and_validation():
    c = T.TrainConfig.paper("push-shape")
    assert (c.width, c.height, c.lr, c.batch_size, c.steps, c.fps_id, c.motion_bucket_id) == (768, 448, 1e-5, 4, 17408, 6, 200)
    s = T.TrainConfig.paper("scooping")
    assert (s.steps, s.fps_id) == (16384, 5)
    assert T.TrainConfig.from_json(c.to_json()) == c
    with pytest.raises(ValueError, match="trainable"):
        T.TrainConfig(trainable="lora")
    with pytest.raises(ValueError, match="task"):
        T.TrainConfig.paper("juggling")
    with pytest.raises(ValueError, match="remat"):
        T.TrainConfig(remat="everything")
    with pytest.raises(ValueError, match="unknown TrainConfig fields"):
        T.TrainConfig.from_json({"lr": 1e-4, "momentum": 0.9})


# --------------------------------------------------------------------------- event files


def test_event_writer_records(tmp_path):
    # CRC-32C check value of the standard ("123456789" -> 0xE3069283), both implementations
    assert T._crc32c(b"123456789") == 0xE3069283
    with T.EventWriter(tmp_path) as w:
        w.scalars(3, {"loss": 0.5, "lr": 1e-5}, wall_time=10.0)
    data = Path(w.path).read_bytes()
    recs, i = [], 0
    while i < len(data):
        (n,) = struct.unpack("<Q", data[i:i + 8])
        assert struct.unpack("<I", data[i + 8:i + 12])[0] == T._masked_crc(data[i:i + 8])
        payload = data[i + 12:i + 12 + n]
        assert struct.unpack("<I", data[i + 12 + n:i + 16 + n])[0] == T._masked_crc(payload)
        recs.append(payload)
        i += 16 + n
    assert len(recs) == 2 and b"brain.Event:2" in recs[0]
    # decode the scalar event with the protobuf runtime (independent of our encoder)
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fd = descriptor_pb2.FileDescriptorProto(name="ev.proto", package="t")
    v = fd.message_type.add(name="Value")
    v.field.add(name="tag", number=1, type=9, label=1)
    v.field.add(name="simple_value", number=2, type=2, label=1)
    s = fd.message_type.add(name="Summary")
    s.field.add(name="value", number=1, type=11, label=3, type_name=".t.Value")
    e = fd.message_type.add(name="Event")
    e.field.add(name="wall_time", number=1, type=1, label=1)
    e.field.add(name="step", number=2, type=3, label=1)
    e.field.add(name="file_version", number=3, type=9, label=1)
    e.field.add(name="summary", number=5, type=11, label=1, type_name=".t.Summary")
    pool = descriptor_pool.DescriptorPool()
    pool.Add(fd)
    Event = message_factory.GetMessageClass(pool.FindMessageTypeByName("t.Event"))
    ev = Event.FromString(recs[1])
    assert ev.step == 3 and ev.wall_time == 10.0
    vals = {x.tag: x.simple_value for x in ev.summary.value}
    assert vals["loss"] == pytest.approx(0.5) and vals["lr"] == pytest.approx(1e-5)
    assert Event.FromString(recs[0]).file_version == "brain.Event:2"


# --------------------------------------------------------------------------- remat / dtype options trace


@pytest.mark.parametrize("remat,dtype", [("blocks", None), ("dots_with_no_batch_dims_saveable", "bfloat16")])
def test_remat_and_bf16_steps_trace(remat, dtype):
    """The full config's options build a step of the right structure (abstractly: no compile)."""
    pcfg = _script().model_config("tiny", 8, 8)
    tcfg = T.TrainConfig(width=8, height=8, batch_size=1, trainable="attention", remat=remat, compute_dtype=dtype)
    state = T.abstract_train_state(pcfg, tcfg)
    batch = {
        "frames": jax.ShapeDtypeStruct((1, 25, 8, 8, 3), jnp.uint8),
        "cond_images": jax.ShapeDtypeStruct((1, 2, 8, 8, 3), jnp.uint8),
        "view": jax.ShapeDtypeStruct((1, 25), jnp.int32),
        "fps_id": jax.ShapeDtypeStruct((1,), jnp.int32),
        "motion_bucket_id": jax.ShapeDtypeStruct((1,), jnp.int32),
    }
    step = T.make_train_step(pcfg, tcfg, jit=False)
    new, m = jax.eval_shape(step, state, batch, jax.ShapeDtypeStruct((2,), jnp.uint32))
    assert jax.tree_util.tree_structure(new) == jax.tree_util.tree_structure(state)
    assert all(a.dtype == jnp.float32 for a in jax.tree_util.tree_leaves(new.params))  # fp32 master params
    assert set(m) == {"loss", "grad_norm", "lr", "param_norm"}
    jaxpr = str(jax.make_jaxpr(step)(state, batch, jax.ShapeDtypeStruct((2,), jnp.uint32)))
    assert ("remat" in jaxpr or "checkpoint" in jaxpr)
    if dtype == "bfloat16":
        assert "bf16" in jaxpr


def test_ema_decay_warms_up_then_holds():
    """(1 + t) / (10 + t) below ``ema_decay``, then ``ema_decay``; off: constant. A constant 0.999
    would leave 0.999 ** 1000 = 37% of the random init in the EMA of a 1000-step run."""
    tcfg = T.TrainConfig(ema_decay=0.999)
    for t, want in ((0, 0.1), (10, 11 / 20), (90, 0.91), (8990, 0.999), (10 ** 6, 0.999)):
        assert float(T.ema_decay_at(tcfg, t)) == pytest.approx(want, rel=1e-6), t
    flat = T.TrainConfig(ema_decay=0.999, ema_warmup=False)
    assert float(T.ema_decay_at(flat, 0)) == pytest.approx(0.999, rel=1e-7)
    # the init's weight left in the EMA after n steps: prod of the decays (here < 1e-3 at n = 1000)
    w = np.prod([float(T.ema_decay_at(tcfg, t)) for t in range(1000)])
    assert w < 1e-3 and 0.999 ** 1000 > 0.36
    with pytest.raises(ValueError, match="no EMA"):
        T.ema_decay_at(T.TrainConfig(ema_decay=None), 0)


# --------------------------------------------------------------------------- the latent cache


def test_latent_cache_matches_encoding_in_the_step_and_is_batch_independent():
    """The cached path (frames -> LatentCache -> latent_mean / latent_logvar) gives the step the
    same x0 and conditioning as encoding the frames inside it; a clip's latents do not depend on
    the batch it first came in; a full cache still answers (and counts the overflow)."""
    pcfg = _script().model_config("tiny", 8, 8)
    tcfg = T.TrainConfig(width=8, height=8, batch_size=2, trainable="all")
    from dreamitate_jax.video.pipeline import init_pipeline_params

    state = T.init_train_state(init_pipeline_params(pcfg, jax.random.PRNGKey(0)), tcfg, jax.random.PRNGKey(1))
    rng = np.random.default_rng(0)
    clips = rng.integers(0, 256, (4, 25, 8, 8, 3), dtype=np.uint8)

    def loader_batch(ids):
        return {"frames": clips[ids], "cond_images": clips[ids][:, [0, 13]], "clip_index": np.asarray(ids, np.int32),
                "view": np.tile((np.arange(25) >= 13).astype(np.int32), (len(ids), 1)),
                "fps_id": np.full(len(ids), 5, np.int32), "motion_bucket_id": np.full(len(ids), 200, np.int32)}

    cache = T.LatentCache(pcfg, tcfg)
    enc = jax.jit(lambda fr, b, k: T.encode_batch(fr, pcfg, tcfg, b, k))
    key = jax.random.PRNGKey(7)
    a = loader_batch([3, 1])
    cb = cache.batch(state.frozen["vae"], a)
    h, c = 8 // pcfg.vae.downsample_factor, pcfg.vae.latent_channels
    assert "frames" not in cb and cb["latent_mean"].shape == (2, 25, h, h, c)
    assert cache.stats() == dict(clips=2, mbytes=pytest.approx(2 * 2 * 25 * h * h * c * 4 / 1e6),
                                 hits=0, misses=2, overflow=0)
    x0_f, cond_f = enc(state.frozen, {k: a[k] for k in ("frames", "cond_images", "view", "fps_id", "motion_bucket_id")}, key)
    x0_c, cond_c = enc(state.frozen, cb, key)
    np.testing.assert_allclose(np.asarray(x0_c), np.asarray(x0_f), rtol=1e-5, atol=1e-5)
    for f, c in zip(cond_f, cond_c):
        np.testing.assert_allclose(np.asarray(c), np.asarray(f), rtol=1e-5, atol=1e-5)
    assert float(jnp.std(x0_f)) > 0.05  # not a vacuous comparison

    # clip 3 again, now second in a batch with a new clip: read from the cache, bit for bit the
    # same as encoding it in this batch from scratch
    b = loader_batch([0, 3])
    mean_b, logvar_b = cache.latents(state.frozen["vae"], b)
    assert cache.stats()["hits"] == 1 and cache.stats()["misses"] == 3
    np.testing.assert_array_equal(mean_b[1], cb["latent_mean"][0])
    fresh = T.LatentCache(pcfg, tcfg)
    mean_f, logvar_f = fresh.latents(state.frozen["vae"], b)
    np.testing.assert_array_equal(mean_f, mean_b)
    np.testing.assert_array_equal(logvar_f, logvar_b)

    # a cache with no room: the same answers, nothing kept
    full = T.LatentCache(pcfg, tcfg, max_bytes=0)
    np.testing.assert_array_equal(full.latents(state.frozen["vae"], b)[0], mean_b)
    assert full.stats()["clips"] == 0 and full.stats()["overflow"] == 2
    with pytest.raises(ValueError, match="clip_index"):
        cache.latents(state.frozen["vae"], {"frames": clips[:2]})
    with pytest.raises(ValueError, match="max_bytes"):
        T.LatentCache(pcfg, tcfg, max_bytes=-1)
    with pytest.raises(ValueError, match="latent_logvar"):
        T.encode_batch(state.frozen, pcfg, tcfg, dict(cb, latent_logvar=cb["latent_logvar"][:, :3]), key)


def test_latent_cache_fill_serves_batches_without_frames():
    """fill() encodes every clip of a loader up front, bit for bit what a draw would encode; a
    batch without frames is then answered from the cache, and a miss without frames is refused;
    a cache that cannot hold them all says so and stops encoding."""
    pcfg = _script().model_config("tiny", 8, 8)
    tcfg = T.TrainConfig(width=8, height=8, batch_size=2, trainable="all")
    from types import SimpleNamespace

    from dreamitate_jax.video.pipeline import init_pipeline_params

    vae = T.init_train_state(init_pipeline_params(pcfg, jax.random.PRNGKey(0)), tcfg, jax.random.PRNGKey(1)).frozen["vae"]
    clips = np.random.default_rng(1).integers(0, 256, (5, 25, 8, 8, 3), dtype=np.uint8)
    loader = SimpleNamespace(n_clips=5, batch_size=2, workers=2,
                             load_full=lambda i: SimpleNamespace(frames=clips[i]))
    cache = T.LatentCache(pcfg, tcfg)
    assert cache.fill(vae, loader)
    assert cache.stats()["clips"] == 5 and cache.stats()["misses"] == 5
    drawn = T.LatentCache(pcfg, tcfg)
    ids = np.asarray([4, 0], np.int32)
    want = drawn.latents(vae, {"frames": clips[ids], "clip_index": ids})
    got = cache.latents(vae, {"clip_index": ids})
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    assert cache.stats()["hits"] == 2
    with pytest.raises(ValueError, match="not cached"):
        T.LatentCache(pcfg, tcfg).latents(vae, {"clip_index": ids})
    one = cache.stats()["mbytes"] * 1e6 / 5
    small = T.LatentCache(pcfg, tcfg, max_bytes=2.5 * one)
    assert not small.fill(vae, loader)
    assert small.stats()["clips"] == 2 and small.stats()["misses"] == 4  # stopped after the second chunk


def test_placeholder_batch_lowers_the_step_the_cached_batches_run():
    """The batch train-video compiles the step with beside the latent cache's fill
    (``LatentCache.placeholder_batch``, no frames, zero latents) has the keys, shapes and dtypes
    of the cache's real batches, and lowers the train step to the same program: so the compile
    ahead is the one the first step then finds in the persistent cache."""
    pcfg = _script().model_config("tiny", 8, 8)
    tcfg = T.TrainConfig(width=8, height=8, batch_size=2, trainable="attention")
    from dreamitate_jax.video.pipeline import init_pipeline_params

    state = T.init_train_state(init_pipeline_params(pcfg, jax.random.PRNGKey(0)), tcfg, jax.random.PRNGKey(1))
    clips = np.random.default_rng(2).integers(0, 256, (2, 25, 8, 8, 3), dtype=np.uint8)
    arrays = {"frames": clips, "cond_images": clips[:, [0, 13]], "clip_index": np.asarray([1, 0], np.int32),
              "view": np.tile((np.arange(25) >= 13).astype(np.int32), (2, 1)),
              "fps_id": np.full(2, 5, np.int32), "motion_bucket_id": np.full(2, 200, np.int32)}
    cache = T.LatentCache(pcfg, tcfg)
    real = cache.batch(state.frozen["vae"], arrays)
    frameless = {k: v for k, v in arrays.items() if k != "frames"}
    ph = cache.placeholder_batch(state.frozen["vae"], frameless, (8, 8))
    assert cache.stats()["misses"] == 2  # the placeholder encoded nothing
    assert sorted(ph) == sorted(real)
    for k in real:
        assert ph[k].shape == real[k].shape and ph[k].dtype == real[k].dtype, k
    assert not ph["latent_mean"].any() and not ph["latent_logvar"].any()
    step = T.make_train_step(pcfg, tcfg)
    key = T.step_key(state)
    assert step.lower(state, ph, key).as_text() == step.lower(state, real, key).as_text()


def test_noise_level_flags_reach_the_train_config_and_its_json():
    """``train-video --p-mean/--p-std``: the EDM config of the run (other fields unchanged), kept
    through the config JSON a resume compares; bad values are refused before any work."""
    import dataclasses

    from dreamitate_jax.video import edm, train_cli

    parse = lambda *a: train_cli.build_parser().parse_args(["--task", "push_shape", "--data", "d", "--out", "o", *a])
    assert train_cli.edm_config_from_args(parse()) is None
    e = train_cli.edm_config_from_args(parse("--p-mean", "-1.2"))
    assert e == dataclasses.replace(edm.EDMConfig(), p_mean=-1.2, p_std=1.6)
    assert train_cli.edm_config_from_args(parse("--p-std", "1.2")).p_std == 1.2
    tcfg = T.TrainConfig.paper("push_shape", edm=e)
    assert T.TrainConfig.from_json(tcfg.to_json()).edm == e
    for bad in (("--p-std", "0"), ("--p-mean", "nan")):
        with pytest.raises(ValueError, match="p_std > 0"):
            train_cli.edm_config_from_args(parse(*bad))
    # the sampled noise levels follow the configuration: ln sigma has mean p_mean, sd p_std
    ls = np.log(np.asarray(edm.sample_sigmas(jax.random.PRNGKey(0), (20000,), e.p_mean, e.p_std)))
    assert abs(ls.mean() + 1.2) < 0.05 and abs(ls.std() - 1.6) < 0.05
