"""The train step on 1 and 4 devices, against diffusers + PyTorch.

One subprocess (``XLA_FLAGS=--xla_force_host_platform_device_count=4``) takes one train step
on the same global batch three ways -- 1 device, 4-way data parallel, 2 x 2 data x FSDP
(params / optimizer state / EMA sharded) -- and dumps inputs and results. The tests check:

* the 1-device step == the same EDM step written in PyTorch on diffusers'
  ``UNetSpatioTemporalConditionModel`` (converted weights, per-frame stereo context, global-norm
  clipping active, ``torch.optim.Adam``): loss, gradient norm, every updated param;
* data parallel and FSDP == 1 device;
* the ``attention`` mask changed exactly the attention params, and the EMA is ``d*old + (1-d)*new``;
* param sharding specs (in-process).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

from dreamitate_jax.video import sharding as S

ROOT = Path(__file__).resolve().parents[2]
FAST_XLA = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"
LR, EPS, CLIP, EMA = 3e-3, 0.05, 0.02, 0.5

WORKER = r"""
import importlib.util, json, sys
import jax, jax.numpy as jnp, numpy as np
from dreamitate_jax.video import edm, embedder as E, pipeline as P, sharding as S, train as T, vae as V, weights as W

root, out_dir = sys.argv[1], sys.argv[2]
LR, EPS, CLIP, EMA = (float(x) for x in sys.argv[3:7])
assert jax.device_count() == 4, jax.devices()
# the suite's persistent compilation cache ($DREAMITATE_JAX_CACHE, tests/conftest.py): a rerun loads
# the three steps' executables instead of compiling them again. Safe: JAX's cache key covers the
# lowered program (its shardings included), the compile options with the device assignment, the
# devices and XLA_FLAGS, so each of the 1-device / dp4 / dp2 x fsdp2 steps only ever gets its own
# executable back.
from dreamitate_jax.jaxcache import enable_compilation_cache
enable_compilation_cache()
spec = importlib.util.spec_from_file_location("tv", root + "/experiments/train_video.py")
tv = importlib.util.module_from_spec(spec); spec.loader.exec_module(tv)
tiny = tv.model_config("tiny", 8, 8)
ucfg, uparams = W.load_unet(out_dir + "/unet")
pcfg = P.PipelineConfig(ucfg, tiny.vae, tiny.embedder)
k1, k2 = jax.random.split(jax.random.PRNGKey(1))
params = {"unet": uparams, "vae": V.init_params(pcfg.vae, k1, (8, 8), 1), "embedder": E.init_embedder(pcfg.embedder, k2)}
tcfg = T.TrainConfig(width=8, height=8, batch_size=4, lr=LR, eps=EPS, grad_clip=CLIP, ema_decay=EMA, trainable="attention")
B = 4
rng = np.random.default_rng(0)
batch = {
    "frames": rng.integers(0, 256, (B, 25, 8, 8, 3), dtype=np.uint8),
    "cond_images": rng.integers(0, 256, (B, 2, 8, 8, 3), dtype=np.uint8),
    "view": np.array([[0] * 13 + [1] * 12] * B, np.int32),
    "fps_id": np.array([6, 5, 6, 5], np.int32),
    "motion_bucket_id": np.array([200, 127, 200, 60], np.int32),
}
MIN = 256  # shard small leaves too, so that the tiny model really is split

def flat(tree):
    return {"/".join(str(getattr(k, "key", k)) for k in p): np.asarray(v) for p, v in jax.tree_util.tree_flatten_with_path(tree)[0]}

def fresh():
    # a copy: the step donates its input state, which aliases the params it was built from
    return T.init_train_state(jax.tree_util.tree_map(jnp.copy, params), tcfg, jax.random.PRNGKey(7))

def run(data, fsdp):
    mesh = S.make_mesh(data, fsdp, devices=jax.devices()[: data * fsdp])
    state = S.shard_tree(fresh(), mesh, MIN)
    sh = S.tree_shardings(state, mesh, MIN)
    step = T.make_train_step(pcfg, tcfg, out_shardings=(sh, S.replicated(mesh)))
    gb = S.shard_batch(batch, mesh)
    new, m = step(state, gb, T.step_key(state))
    leaves = jax.tree_util.tree_leaves(new)
    assert all(x.sharding == s for x, s in zip(leaves, jax.tree_util.tree_leaves(sh)))
    assert gb["frames"].sharding.shard_shape(gb["frames"].shape)[0] == B // (data * fsdp)
    n_sharded = sum(1 for x in leaves if not x.sharding.is_fully_replicated)
    return new, {k: float(v) for k, v in m.items()}, n_sharded

out = {}
state0 = fresh()
np.savez(out_dir + "/before.npz", **flat(T.full_params(state0)))
out["mask"] = {k: bool(v) for k, v in flat(T.pipeline_mask(T.full_params(state0), "attention")).items()}
# the loss inputs, derived from the step key exactly as train_step does
k_enc, k_loss = jax.random.split(T.step_key(state0))
x0, cond = jax.jit(lambda fr, b, k: T.encode_batch(fr, pcfg, tcfg, b, k))(state0.frozen, batch, k_enc)
k_sig, k_noise = jax.random.split(k_loss)
np.savez(out_dir + "/inputs.npz", x0=x0, concat=cond.concat, context=cond.context, ids=cond.added_time_ids,
         sigma=edm.sample_sigmas(k_sig, (B,), tcfg.edm.p_mean, tcfg.edm.p_std),
         noise=jax.random.normal(k_noise, x0.shape, jnp.float32))
del state0
for name, (d, f) in {"one": (1, 1), "dp4": (4, 1), "dp2_fsdp2": (2, 2)}.items():
    new, m, n_sh = run(d, f)
    np.savez(out_dir + f"/{name}.npz", **flat(T.full_params(new)))
    if name == "one":
        np.savez(out_dir + "/ema.npz", **flat(new.ema_params))
    out[name] = {"metrics": m, "n_sharded": n_sh}
json.dump(out, open(out_dir + "/out.json", "w"))
"""


@pytest.fixture(scope="module")
def steps(tmp_path_factory):
    torch = pytest.importorskip("torch")
    diffusers = pytest.importorskip("diffusers")
    sys.path.insert(0, str(ROOT / "experiments"))
    try:
        import train_video
    finally:
        sys.path.pop(0)
    d = tmp_path_factory.mktemp("steps")
    ucfg = train_video.model_config("tiny", 8, 8).unet
    torch.manual_seed(0)
    model = diffusers.UNetSpatioTemporalConditionModel(**ucfg.to_diffusers_config())
    with torch.no_grad():  # move every param off diffusers' init (zeros / ones / 0.5 mixers)
        for p in model.parameters():
            p.add_(torch.randn_like(p) * (0.3 if p.ndim <= 1 else 0.05))
    model.save_pretrained(d / "unet", safe_serialization=True)
    env = dict(os.environ)
    env["XLA_FLAGS"] = FAST_XLA + " --xla_force_host_platform_device_count=4"
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    r = subprocess.run([sys.executable, "-c", WORKER, str(ROOT), str(d), str(LR), str(EPS), str(CLIP), str(EMA)],
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr[-4000:]
    res = {"dir": d, "model": model, "out": json.loads((d / "out.json").read_text())}
    for name in ("before", "one", "dp4", "dp2_fsdp2", "ema", "inputs"):
        res[name] = dict(np.load(d / f"{name}.npz"))
    return res


def _att_prefixes(model):
    from diffusers.models.attention_processor import Attention

    from dreamitate_jax.video import weights

    return {weights.torch_key_to_flax_path(n) for n, m in model.named_modules() if n and isinstance(m, Attention)}


def _under(path, prefixes):
    return any(path[: len(p)] == p for p in prefixes)


@pytest.mark.slow
@pytest.mark.parity
def test_one_device_step_matches_diffusers_torch(steps):
    import torch

    from dreamitate_jax.video import weights

    model, inp, out = steps["model"], steps["inputs"], steps["out"]
    B, Tn = inp["x0"].shape[:2]
    tt = lambda a: torch.tensor(np.asarray(a, np.float32))  # noqa: E731
    to_t = lambda a: tt(a).permute(0, 1, 4, 2, 3)  # (B,T,H,W,C) -> (B,T,C,H,W)  # noqa: E731
    s = tt(inp["sigma"]).view(B, 1, 1, 1, 1)
    x0 = to_t(inp["x0"])
    xt = x0 + s * to_t(inp["noise"])
    c_skip, c_out, c_in = 1 / (s**2 + 1), -s / torch.sqrt(s**2 + 1), 1 / torch.sqrt(s**2 + 1)
    c_noise = 0.25 * torch.log(tt(inp["sigma"]))
    att = _att_prefixes(model)
    train = []
    for name, p in model.named_parameters():
        on = _under(weights.torch_key_to_flax_path(name), att)
        p.requires_grad_(on)
        train.append(p) if on else None
    opt = torch.optim.Adam(train, lr=LR, betas=(0.9, 0.999), eps=EPS)
    ctx = inp["context"]  # (B, T, L, D): per-frame (stereo) tokens
    assert not np.array_equal(ctx[:, 0], ctx[:, -1]) or np.all(ctx[:, 0] == 0)
    # diffusers gets per-frame context as (B*T, L, D) in every cross-attention block (what
    # sgm's VideoUNet receives); its temporal blocks then attend to the first frame's tokens
    flat_ctx = tt(ctx).reshape(B * Tn, *ctx.shape[2:])

    def pre(mod, args, kwargs):
        kwargs = dict(kwargs)
        if "encoder_hidden_states" in kwargs:
            kwargs["encoder_hidden_states"] = flat_ctx
        return args, kwargs

    hooks = [blk.register_forward_pre_hook(pre, with_kwargs=True)
             for blk in list(model.down_blocks) + [model.mid_block] + list(model.up_blocks)
             if getattr(blk, "has_cross_attention", False)]
    try:
        x_in = torch.cat([c_in * xt, to_t(inp["concat"])], dim=2)
        pred = model(x_in, c_noise, encoder_hidden_states=tt(ctx[:, 0]), added_time_ids=tt(inp["ids"])).sample
    finally:
        for h in hooks:
            h.remove()
    d = c_skip * xt + c_out * pred
    loss = ((s**2 + 1) / s**2 * (d - x0) ** 2).reshape(B, -1).mean(dim=1).mean()
    loss.backward()
    total = float(torch.nn.utils.clip_grad_norm_(train, CLIP))
    opt.step()

    m = out["one"]["metrics"]
    assert m["loss"] == pytest.approx(float(loss.detach()), rel=2e-5)
    assert m["grad_norm"] == pytest.approx(total, rel=1e-4)
    assert total > 2 * CLIP  # clipping was active
    assert m["lr"] == pytest.approx(LR)
    before, one = steps["before"], steps["one"]
    ref = {k: v.detach().numpy() for k, v in model.state_dict().items()}
    unflat = lambda fl: {tuple(k.split("/")): v for k, v in fl.items() if k.startswith("unet/")}  # noqa: E731
    from flax import traverse_util

    new_t = weights.unet_to_torch_state_dict(traverse_util.unflatten_dict({k[1:]: v for k, v in unflat(one).items()}))
    old_t = weights.unet_to_torch_state_dict(traverse_util.unflatten_dict({k[1:]: v for k, v in unflat(before).items()}))
    assert new_t.keys() == ref.keys()
    n_moved = 0
    for k, v in ref.items():
        moved = _under(weights.torch_key_to_flax_path(k.rsplit(".", 1)[0]), att)
        if not moved:
            assert np.array_equal(new_t[k], old_t[k]) and np.array_equal(v, old_t[k]), k
            continue
        n_moved += 1
        np.testing.assert_allclose(np.asarray(new_t[k]) - old_t[k], v - old_t[k], rtol=2e-3, atol=LR * 1e-3, err_msg=k)
    assert n_moved == len(train) > 20


@pytest.mark.slow
def test_data_parallel_and_fsdp_equal_one_device(steps):
    out, one = steps["out"], steps["one"]
    assert out["one"]["n_sharded"] == 0 and out["dp4"]["n_sharded"] == 0
    assert out["dp2_fsdp2"]["n_sharded"] > 20  # params, Adam moments and EMA really are split
    for name in ("dp4", "dp2_fsdp2"):
        other = steps[name]
        assert other.keys() == one.keys()
        for k in one:
            np.testing.assert_allclose(other[k], one[k], rtol=1e-5, atol=1e-7, err_msg=f"{name}: {k}")
        for m in ("loss", "grad_norm", "param_norm"):
            assert out[name]["metrics"][m] == pytest.approx(out["one"]["metrics"][m], rel=1e-5)


@pytest.mark.slow
def test_attention_mask_changes_only_attention_params_and_ema(steps):
    from dreamitate_jax.video import weights

    before, one, mask = steps["before"], steps["one"], steps["out"]["mask"]
    changed = {k for k in one if not np.array_equal(one[k], before[k])}
    want = {k for k, m in mask.items() if m}
    # independent reference: the params of diffusers' Attention modules
    att = _att_prefixes(steps["model"])
    ref = {k for k in one if k.startswith("unet/") and _under(tuple(k.split("/")[1:]), att)}
    assert want == ref and len(ref) > 20
    # the tiny embedder gives L = 1 context token: cross-attention (attn2) then outputs
    # to_out(to_v(context)) whatever q and k are, so attn2's to_q / to_k get exactly zero
    # gradient (and no Adam step); every other attention leaf moves, nothing else does
    still = {k for k in want if "/attn2/to_q/" in k or "/attn2/to_k/" in k}
    assert still and changed == want - still, sorted((want - still) ^ changed)[:5]
    ema = steps["ema"]  # over the trainable leaves: d * old + (1 - d) * new
    assert {"unet/" + k.split("unet/", 1)[1] for k in ema} == want
    d = min(EMA, 1.0 / 10.0)  # step 0 of the EMA warm-up, (1 + t) / (10 + t)
    for k, v in ema.items():
        np.testing.assert_allclose(v, d * before[k] + (1 - d) * one[k], rtol=1e-6, atol=1e-7, err_msg=k)


def test_param_spec_rules():
    assert S.param_spec((1280, 640), 4) == P("fsdp", None)  # the largest divisible dim
    assert S.param_spec((640, 1280), 4) == P(None, "fsdp")
    assert S.param_spec((3, 3, 320, 640), 8) == P(None, None, None, "fsdp")
    assert S.param_spec((3, 3, 4, 321), 8, min_shard_size=1) == P()  # nothing divisible
    assert S.param_spec((64,), 4) == P()  # below min_shard_size
    assert S.param_spec((), 4, min_shard_size=0) == P()
    assert S.param_spec((1024, 1024), 1) == P()
    with pytest.raises(ValueError, match="divide"):
        S.make_mesh(fsdp=3, devices=[object()] * 4)
