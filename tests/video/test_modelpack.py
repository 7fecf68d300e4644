"""Model packs: configs and params round-trip; bad packs give clear errors."""
import json

import jax
import ml_dtypes
import numpy as np
import pytest

from dreamitate_jax.video import modelpack as M
from dreamitate_jax.video import pipeline as P
from dreamitate_jax.video.train_cli import model_config
from dreamitate_jax.video.weights import flatten_params


@pytest.fixture(scope="module")
def tiny():
    cfg = model_config("tiny", 8, 8)
    return cfg, P.init_pipeline_params(cfg, jax.random.PRNGKey(0))


def test_config_roundtrip_small_and_svd():
    for cfg in (model_config("small", 192, 112), P.PipelineConfig.svd_xt(), model_config("tiny", 8, 8)):
        d = json.loads(json.dumps(M.config_to_dict(cfg)))
        assert M.config_from_dict(d) == cfg


def test_pack_roundtrip_bf16_and_fp32(tmp_path, tiny):
    cfg, params = tiny
    info = dict(task="push_shape", width=8, height=8, fps=6)
    files = M.save_pack(tmp_path / "pack", cfg, params, info=info, max_file_bytes=4096)
    assert len(files) > 2  # split into several safetensors files
    cfg2, p2, info2 = M.load_model(tmp_path / "pack")
    assert cfg2 == cfg and info2["task"] == "push_shape" and info2["motion_bucket_id"] == 200
    a, b = flatten_params(params), flatten_params(p2)
    assert set(a) == set(b)
    for k in a:  # bf16 storage = round-to-nearest-even of the fp32 value (ml_dtypes reference)
        ref = np.asarray(a[k]).astype(ml_dtypes.bfloat16).astype(np.float32)
        np.testing.assert_array_equal(np.asarray(b[k]), ref, err_msg=k)
    M.save_pack(tmp_path / "pack", cfg, params, dtype="float32")  # replaces atomically
    _, p3, _ = M.load_pack(tmp_path / "pack")
    for k, v in flatten_params(p3).items():
        np.testing.assert_array_equal(np.asarray(v), np.asarray(a[k]))
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_bad_packs(tmp_path, tiny):
    cfg, params = tiny
    with pytest.raises(ValueError, match="not a model pack"):
        M.load_pack(tmp_path)
    with pytest.raises(ValueError, match="must be a folder"):
        M.load_model(tmp_path / "nope")
    M.save_pack(tmp_path / "p", cfg, params)
    meta = json.loads((tmp_path / "p" / "pipeline.json").read_text())
    first = meta["params"]["files"][0]
    (tmp_path / "p" / first).rename(tmp_path / "p" / "moved.safetensors")
    with pytest.raises(ValueError, match="is missing"):
        M.load_pack(tmp_path / "p")
    (tmp_path / "p" / "moved.safetensors").rename(tmp_path / "p" / first)
    meta["pipeline"]["unet"]["block_out_channels"] = [64]
    (tmp_path / "p" / "pipeline.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="do not match"):
        M.load_pack(tmp_path / "p")
    bad = dict(params, vae=jax.tree_util.tree_map(lambda x: x * np.nan, params["vae"]))
    with pytest.raises(ValueError, match="not finite"):
        M.save_pack(tmp_path / "q", cfg, bad)
    assert not (tmp_path / "q").exists()


def test_partial_pack_holds_one_network(tmp_path, tiny):
    cfg, params = tiny
    M.save_pack(tmp_path / "vae", cfg, {"vae": params["vae"]}, dtype="float32")
    cfg2, p2, _ = M.load_pack(tmp_path / "vae")
    assert set(p2) == {"vae"} and cfg2.vae == cfg.vae
    for k, v in flatten_params(p2["vae"]).items():
        np.testing.assert_array_equal(np.asarray(v), np.asarray(flatten_params(params["vae"])[k]))
    with pytest.raises(ValueError, match="not a whole video model"):
        M.load_model(tmp_path / "vae")
