"""experiments/denoise_by_sigma.py: its error measure by hand, and the whole script on a tiny
random pack, where a UNet whose output layer is zero must score exactly the ``skip`` predictor
(D = c_skip x) at every noise level."""
import dataclasses
import importlib.util
import json

import jax
import numpy as np
import pytest

from test_checkpoint import ROOT, make_episodes  # tests/video is on sys.path (rootdir conftest, prepend)

spec = importlib.util.spec_from_file_location("denoise_by_sigma", ROOT / "experiments" / "denoise_by_sigma.py")
dbs = importlib.util.module_from_spec(spec)
spec.loader.exec_module(dbs)


def test_relative_errors_by_hand():
    x0 = np.zeros((2, 3, 1, 1, 1))
    x0[:, 0] = 1.0  # frame 0: energy 2
    x0[:, 1:] = 2.0  # frames 1-2: energy 16
    d = x0.copy()
    d[0, 0] = 0.0  # frame-0 error 1
    d[1, 2] = 1.0  # rest error 1
    r = dbs.relative_errors(d, x0)
    assert r["first"] == pytest.approx(1 / 2) and r["rest"] == pytest.approx(1 / 16)
    assert r["all"] == pytest.approx(2 / 18)
    assert np.isnan(dbs.relative_errors(d, np.zeros_like(x0))["all"])
    with pytest.raises(ValueError, match="shapes differ"):
        dbs.relative_errors(d[:1], x0)
    assert np.allclose(dbs.static_prediction(np.ones((1, 2)), 0.5), 0.5)


@pytest.mark.slow
def test_zero_output_unet_scores_the_skip_predictor(tmp_path):
    from dreamitate_jax.video import modelpack as MP
    from dreamitate_jax.video import pipeline as P
    from dreamitate_jax.video import train_cli

    data = make_episodes(tmp_path / "data", n=2)
    cfg = train_cli.model_config("tiny", 32, 16)
    params = P.random_pipeline_params(cfg, jax.random.PRNGKey(0))
    co = params["unet"]["conv_out"]
    params["unet"]["conv_out"] = jax.tree_util.tree_map(np.zeros_like, co)
    info = dict(width=32, height=16, fps_id=6, motion_bucket_id=200, task="push_shape")
    MP.save_pack(tmp_path / "pack", cfg, params, info=info, dtype="float32")
    out = tmp_path / "out"
    sigmas = [0.05, 700.0]
    assert dbs.main(["--checkpoint", str(tmp_path / "pack"), "--data", str(data), "--n", "2", "--batch", "2",
                     "--sigmas", *map(str, sigmas), "--out", str(out)]) == 0
    res = json.loads((out / "denoise_by_sigma.json").read_text())
    assert res["n"] == 2 and [r["sigma"] for r in res["rows"]] == sigmas
    assert res["view"] == [0] * 13 + [1] * 12
    for r in res["rows"]:
        for k in ("first", "rest", "all"):
            assert r["model"][k] == pytest.approx(r["skip"][k], rel=1e-5), (r["sigma"], k)
        assert len(r["model_per_frame"]) == 25
    # the skip predictor by hand: E||c_skip (x0 + s n) - x0||^2 / ||x0||^2 -> 1 as s -> inf
    assert res["rows"][-1]["skip"]["all"] == pytest.approx(1.0, abs=1e-3)

    with pytest.raises(ValueError, match="--sigmas"):
        dbs.main(["--checkpoint", str(tmp_path / "pack"), "--data", str(data), "--sigmas", "0", "--out", str(out)])


def test_bad_counts_are_refused(tmp_path):
    with pytest.raises(ValueError, match="--n and --batch"):
        dbs.main(["--checkpoint", "x", "--data", "y", "--n", "0", "--out", str(tmp_path)])
