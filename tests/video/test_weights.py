"""Checkpoint IO and torch -> flax conversion (dreamitate_jax.video.weights)."""

from __future__ import annotations

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dreamitate_jax.video import weights
from dreamitate_jax.video.unet import UNetConfig, param_shapes


# ---------------------------------------------------------------------------------------
# kernel layouts, checked against torch's own ops
# ---------------------------------------------------------------------------------------


@pytest.mark.parity
def test_kernel_transposes_match_torch_ops():
    torch = pytest.importorskip("torch")
    F = torch.nn.functional
    g = torch.Generator().manual_seed(0)
    # Linear
    w, b, x = torch.randn(5, 3, generator=g), torch.randn(5, generator=g), torch.randn(4, 3, generator=g)
    want = F.linear(x, w, b).numpy()
    got = x.numpy() @ weights.torch_to_flax_kernel(w.numpy()) + b.numpy()
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    dn = lambda n: ("N" + "DHW"[3 - n:] + "C", "DHW"[3 - n:] + "IO", "N" + "DHW"[3 - n:] + "C")  # noqa: E731
    # Conv1d / Conv2d / Conv3d (3x1x1 temporal kernel as in SVD), padding 1 along the first axis
    for n, wshape, xshape, pad in [
        (1, (6, 4, 3), (2, 4, 9), [(1, 1)]),
        (2, (6, 4, 3, 2), (2, 4, 7, 5), [(1, 1), (0, 0)]),
        (3, (6, 4, 3, 1, 1), (2, 4, 5, 3, 3), [(1, 1), (0, 0), (0, 0)]),
    ]:
        w = torch.randn(*wshape, generator=g)
        x = torch.randn(*xshape, generator=g)
        conv = {1: F.conv1d, 2: F.conv2d, 3: F.conv3d}[n]
        want = conv(x, w, padding=tuple(p[0] for p in pad)).numpy()
        xn = np.moveaxis(x.numpy(), 1, -1)
        k = weights.torch_to_flax_kernel(w.numpy())
        got = jax.lax.conv_general_dilated(xn, k, (1,) * n, pad, dimension_numbers=dn(n))
        np.testing.assert_allclose(np.moveaxis(np.asarray(got), -1, 1), want, rtol=1e-4, atol=1e-4)
        np.testing.assert_array_equal(weights.flax_to_torch_kernel(k), w.numpy())


def test_key_renaming():
    f = weights.torch_key_to_flax_path
    assert f("down_blocks.0.attentions.1.transformer_blocks.0.attn1.to_out.0.weight") == (
        "down_blocks_0", "attentions_1", "transformer_blocks_0", "attn1", "to_out_0", "weight")
    assert f("up_blocks.2.upsamplers.0.conv.bias") == ("up_blocks_2", "upsamplers_0", "conv", "bias")
    assert f("mid_block.attentions.0.transformer_blocks.0.ff.net.0.proj.weight")[-4:] == (
        "ff", "net_0", "proj", "weight")
    assert f("time_embedding.linear_1.weight") == ("time_embedding", "linear_1", "weight")


# ---------------------------------------------------------------------------------------
# safetensors IO vs the safetensors library
# ---------------------------------------------------------------------------------------


@pytest.mark.parity
def test_load_safetensors_matches_library(tmp_path):
    torch = pytest.importorskip("torch")
    from safetensors.torch import save_file

    g = torch.Generator().manual_seed(0)
    t = {
        "a.weight": torch.randn(3, 4, generator=g),
        "b": torch.randn(2, 3, 4, 5, generator=g).to(torch.bfloat16),
        "c": torch.randn(7, generator=g).to(torch.float16),
        "d": torch.arange(6, dtype=torch.int64).reshape(2, 3),
        "e": torch.zeros(0, 3),
    }
    p = tmp_path / "x.safetensors"
    save_file(t, str(p), metadata={"k": "v"})
    got = weights.load_safetensors(p)
    assert set(got) == set(t)
    for k, v in t.items():
        assert got[k].shape == tuple(v.shape)
        np.testing.assert_array_equal(np.asarray(got[k], np.float64), v.to(torch.float64).numpy())
    assert str(got["b"].dtype) == "bfloat16"
    # and our writer's output (bf16 / fp16 / int64 / empty) reads back identically in the library
    from safetensors.torch import load_file

    q = tmp_path / "y.safetensors"
    weights.save_safetensors(got, q)
    again = load_file(str(q))
    assert set(again) == set(t)
    for k, v in t.items():
        assert again[k].dtype == v.dtype and torch.equal(again[k], v)


def test_save_safetensors_readable_by_library_and_atomic(tmp_path):
    from safetensors.numpy import load_file

    rng = np.random.default_rng(0)
    params = {"conv": {"kernel": rng.standard_normal((3, 3, 2, 4)).astype(np.float32),
                       "bias": rng.standard_normal(4).astype(np.float32)},
              "mix": {"mix_factor": np.array([0.25], np.float32)}, "n": np.arange(5, dtype=np.int32)}
    p = tmp_path / "params.safetensors"
    weights.save_params_safetensors(params, p, metadata={"config": "tiny"})
    lib = load_file(str(p))
    assert set(lib) == {"conv/kernel", "conv/bias", "mix/mix_factor", "n"}
    np.testing.assert_array_equal(lib["conv/kernel"], params["conv"]["kernel"])
    back = weights.load_params_safetensors(p, template=params)
    np.testing.assert_array_equal(back["mix"]["mix_factor"], params["mix"]["mix_factor"])
    np.testing.assert_array_equal(back["n"], params["n"])
    assert os.listdir(tmp_path) == ["params.safetensors"]          # no temp file left behind
    # a failed write leaves the old file untouched and no partial file
    before = p.read_bytes()
    with pytest.raises(ValueError, match="'bad'"):
        weights.save_params_safetensors({"bad": np.array(["x"])}, p)
    assert p.read_bytes() == before and os.listdir(tmp_path) == ["params.safetensors"]
    with pytest.raises(ValueError, match="conv/bias"):
        weights.load_params_safetensors(p, template={**params, "conv": {"kernel": params["conv"]["kernel"],
                                                                          "bias": np.zeros(5)}})


def test_bad_safetensors_files_raise(tmp_path):
    p = tmp_path / "junk.safetensors"
    p.write_bytes(b"\x05\x00\x00\x00\x00\x00\x00\x00{bad}")
    with pytest.raises(ValueError, match="junk.safetensors"):
        weights.load_safetensors(p)
    hdr = json.dumps({"w": {"dtype": "F32", "shape": [4], "data_offsets": [0, 16]}}).encode()
    p.write_bytes(len(hdr).to_bytes(8, "little") + hdr + b"\x00" * 8)           # truncated data
    with pytest.raises(ValueError, match="'w'"):
        weights.load_safetensors(p)
    with pytest.raises(ValueError, match="no such"):
        weights.load_safetensors(tmp_path / "missing.safetensors")
    with pytest.raises(ValueError, match="config.json"):
        weights.load_unet(tmp_path)


# ---------------------------------------------------------------------------------------
# UNet conversion: diffusers folders (single file, sharded, pipeline root), errors
# ---------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_diffusers(tmp_path_factory):
    torch = pytest.importorskip("torch")
    diffusers = pytest.importorskip("diffusers")
    torch.manual_seed(0)
    model = diffusers.UNetSpatioTemporalConditionModel(**UNetConfig.tiny().to_diffusers_config())
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn_like(p) * 0.1)
    root = tmp_path_factory.mktemp("svd")
    model.save_pretrained(root / "unet", safe_serialization=True)
    sharded = tmp_path_factory.mktemp("sharded")
    model.save_pretrained(sharded, safe_serialization=True, max_shard_size="300KB")
    import copy
    half = tmp_path_factory.mktemp("fp16")
    copy.deepcopy(model).half().save_pretrained(half, safe_serialization=True, variant="fp16")
    return model, root, sharded, half


def _torch_leaf(t):
    """Independent layout rule, written with torch.permute: Linear/ConvNd -> flax."""
    if t.ndim == 2:
        return t.t().numpy()
    if t.ndim >= 3:
        return t.permute(*range(2, t.ndim), 1, 0).contiguous().numpy()
    return t.numpy()


@pytest.mark.parity
def test_load_unet_single_sharded_and_root(tiny_diffusers):
    model, root, sharded, half = tiny_diffusers
    assert (sharded / "diffusion_pytorch_model.safetensors.index.json").exists()
    assert len(list(sharded.glob("*.safetensors"))) > 1
    cfg1, p1 = weights.load_unet(root)                       # pipeline root -> unet/
    cfg2, p2 = weights.load_unet(sharded)                    # sharded folder
    assert cfg1 == cfg2 == UNetConfig.tiny()
    f1, f2 = weights.flatten_params(p1), weights.flatten_params(p2)
    assert set(f1) == set(f2) == set(weights.flatten_params(param_shapes(cfg1)))
    sd = model.state_dict()
    for k, t in sd.items():
        parts = weights.torch_key_to_flax_path(k)
        name = "/".join(parts[:-1])
        leaf = {"weight": "kernel" if t.ndim >= 2 else "scale", "bias": "bias", "mix_factor": "mix_factor"}[parts[-1]]
        np.testing.assert_array_equal(np.asarray(f1[f"{name}/{leaf}"]), _torch_leaf(t))
        np.testing.assert_array_equal(np.asarray(f2[f"{name}/{leaf}"]), _torch_leaf(t))
    # an fp16-variant-only folder (as on the hub) is found and upcast to fp32 params
    assert [f.name for f in half.glob("*.safetensors")] == ["diffusion_pytorch_model.fp16.safetensors"]
    cfg3, p3 = weights.load_unet(half)
    f3 = weights.flatten_params(p3)
    k = "down_blocks.0.attentions.0.transformer_blocks.0.attn1.to_q.weight"
    got = np.asarray(f3["down_blocks_0/attentions_0/transformer_blocks_0/attn1/to_q/kernel"])
    assert got.dtype == np.float32
    np.testing.assert_array_equal(got, _torch_leaf(sd[k].half().float()))
    # and back: our params -> a state dict diffusers accepts strictly, bit-identical
    back = weights.unet_to_torch_state_dict(p1)
    import torch
    missing, unexpected = model.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in back.items()},
                                                strict=True)
    assert not missing and not unexpected
    for k, t in sd.items():
        np.testing.assert_array_equal(back[k], t.numpy())


@pytest.mark.parity
def test_conversion_errors_name_the_key(tiny_diffusers, tmp_path):
    from safetensors.torch import save_file

    model, root, _, _ = tiny_diffusers
    sd = {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()}
    cfg_text = (root / "unet" / "config.json").read_text()

    def folder(name, state):
        d = tmp_path / name
        d.mkdir()
        (d / "config.json").write_text(cfg_text)
        save_file(state, str(d / "diffusion_pytorch_model.safetensors"))
        return d

    key = "down_blocks.0.attentions.0.temporal_transformer_blocks.0.attn2.to_k.weight"
    missing = {k: v for k, v in sd.items() if k != key}
    with pytest.raises(ValueError, match=r"missing.*temporal_transformer_blocks_0/attn2/to_k/kernel"):
        weights.load_unet(folder("missing", missing))

    wrong = dict(sd)
    wrong["up_blocks.1.resnets.0.temporal_res_block.conv1.weight"] = \
        wrong["up_blocks.1.resnets.0.temporal_res_block.conv1.weight"][:, :, :1].contiguous()
    with pytest.raises(ValueError, match=r"shape mismatch.*'up_blocks\.1\.resnets\.0\.temporal_res_block\.conv1\.weight'"):
        weights.load_unet(folder("wrong", wrong))

    extra = dict(sd)
    extra["mid_block.attentions.0.bogus.weight"] = sd["conv_in.bias"].clone()
    with pytest.raises(ValueError, match=r"unexpected.*'mid_block\.attentions\.0\.bogus\.weight'"):
        weights.load_unet(folder("extra", extra))

    cfg = json.loads(cfg_text)
    cfg["down_block_types"] = ["CrossAttnDownBlock2D", "DownBlockSpatioTemporal"]
    d = folder("badcfg", sd)
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match="down_block_types"):
        weights.load_unet(d)


def test_convert_state_dict_generic():
    """The generic converter on a small hand-made template (Dense + Conv + norm)."""
    rng = np.random.default_rng(0)
    tmpl = {"proj": {"kernel": jax.ShapeDtypeStruct((3, 5), jnp.float32), "bias": jax.ShapeDtypeStruct((5,), jnp.float32)},
            "blocks_0": {"conv": {"kernel": jax.ShapeDtypeStruct((3, 3, 2, 4), jnp.float32)},
                         "norm": {"scale": jax.ShapeDtypeStruct((4,), jnp.float32)}}}
    sd = {"proj.weight": rng.standard_normal((5, 3)).astype(np.float16),
          "proj.bias": rng.standard_normal(5).astype(np.float32),
          "blocks.0.conv.weight": rng.standard_normal((4, 2, 3, 3)).astype(np.float32),
          "blocks.0.norm.weight": rng.standard_normal(4).astype(np.float32),
          "blocks.0.norm.num_batches_tracked": np.zeros((), np.int64)}
    out = weights.convert_state_dict(sd, tmpl, ignore=lambda k: k.endswith("num_batches_tracked"))
    assert out["proj"]["kernel"].dtype == np.float32
    np.testing.assert_array_equal(out["proj"]["kernel"], sd["proj.weight"].astype(np.float32).T)
    np.testing.assert_array_equal(out["blocks_0"]["conv"]["kernel"], sd["blocks.0.conv.weight"].transpose(2, 3, 1, 0))
    np.testing.assert_array_equal(out["blocks_0"]["norm"]["scale"], sd["blocks.0.norm.weight"])
    with pytest.raises(ValueError, match="num_batches_tracked"):
        weights.convert_state_dict(sd, tmpl, source="x")


@pytest.mark.parity
def test_full_svd_state_dict_maps_onto_svd_params():
    """Every key/shape of diffusers' full-size SVD UNet (built on the meta device; the arrays
    are zero-stride views, so nothing is allocated) converts onto UNetConfig.svd_xt()."""
    torch = pytest.importorskip("torch")
    diffusers = pytest.importorskip("diffusers")
    with torch.device("meta"):
        m = diffusers.UNetSpatioTemporalConditionModel(num_frames=25)
    sd = {k: np.broadcast_to(np.float32(0), tuple(v.shape)) for k, v in m.state_dict().items()}
    cfg = UNetConfig.from_diffusers_config(dict(m.config))
    out = weights.convert_state_dict(sd, param_shapes(cfg), source="svd-meta")
    assert len(weights.flatten_params(out)) == len(sd)
    assert sum(int(np.prod(v.shape)) for v in weights.flatten_params(out).values()) == 1_524_623_082
