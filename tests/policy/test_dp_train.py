"""Training the Diffusion Policy baseline: the dataset it builds from episodes, exact resume, export."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dreamitate_jax.camera import StereoRig
from dreamitate_jax.data import episode as ep
from dreamitate_jax.policy import diffusion_policy as dp
from dreamitate_jax.policy import dp_train


def _cfg():
    return dp.DPConfig(width=48, height=28, crop_frac=0.9, stem_width=16, resnet_widths=(16, 16, 32, 32),
                       down_dims=(32, 64), kernel_size=3, step_embed_dim=16, num_inference_steps=4)


def _write_episodes(root, n=3):
    """``n`` push-shape episodes, 13 frames at 6 fps (96x56): a coloured block whose place
    differs per episode, and a tool sliding along x at its own height."""
    rig = StereoRig.paper_default().crop_resize(96, 56)
    rng = np.random.default_rng(0)
    truth = []
    for i in range(n):
        f = np.zeros((13, 56, 96, 3), np.uint8)
        f[:, 10:30, 10 + 20 * i:30 + 20 * i] = rng.integers(60, 255, 3)
        T = np.tile(np.eye(4), (13, 1, 1, 1))
        T[:, 0, :3, 3] = np.stack([np.linspace(-0.1, 0.1, 13), np.full(13, 0.05 * i), np.full(13, 0.02 + 0.01 * i)], -1)
        ep.write_episode(root / f"ep_{i:06d}", f, f[:, ::-1].copy(), rig, fps=6.0, task="push_shape",
                         tool_poses=ep.make_tool_poses(["pusher"], T, rig))
        truth.append(np.linalg.inv(np.asarray(rig.T_world_cam1)) @ T[:, 0])
    return rig, np.stack(truth)


def test_dataset_holds_each_clip_first_pair_and_next_poses_in_camera_1(tmp_path):
    _, truth = _write_episodes(tmp_path / "data")
    ds = dp_train.load_dataset(tmp_path / "data", _cfg())
    assert len(ds) == 3 and ds.images.shape == (3, 2, 28, 48, 3) and ds.task == "push_shape" and ds.tool == "pusher"
    # the target: camera-1 poses of frames 1..12 (the packed clip's camera-1 frames)
    np.testing.assert_allclose(ds.T_cam1_tool[:, :, 0], truth[:, 1:13], atol=1e-5)
    assert not np.array_equal(ds.images[0], ds.images[1])
    with pytest.raises(ValueError, match="no complete episodes"):
        dp_train.load_dataset(tmp_path, _cfg())


def test_batches_are_a_pure_function_of_seed_and_step():
    a = [dp_train.batch_indices(3, s, 10, 4) for s in range(6)]
    b = [dp_train.batch_indices(3, s, 10, 4) for s in range(6)]
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert sorted(np.concatenate(a[:2]).tolist()) == sorted(set(np.concatenate(a[:2]).tolist()))  # no repeat in an epoch
    assert len(dp_train.batch_indices(0, 0, 3, 8)) == 8  # a dataset smaller than the batch


def test_interrupted_training_resumes_to_the_uninterrupted_params_and_exports(tmp_path):
    """A run cut after its step-15 checkpoint and resumed ends with the params of an uninterrupted
    run (that training lowers the loss and what a trained denoiser recovers is
    test_diffusion_policy's: here the steps only have to move the params)."""
    _write_episodes(tmp_path / "data")
    cfg = _cfg()
    kw = dict(steps=30, batch=6, lr=5e-3, warmup=5, every=15, log_every=5, progress=False)
    full_log = []
    full = dp_train.train(tmp_path / "data", tmp_path / "full", cfg, **kw, log=full_log.append)
    losses = [float(m.split("loss ")[1].split(",")[0]) for m in full_log if ": loss " in m]
    assert len(losses) == 6 and np.all(np.isfinite(losses)), losses

    class Stop(Exception):
        pass

    def stop_at_15(msg):
        if "step 15:" in msg:
            raise Stop

    with pytest.raises(Stop):
        dp_train.train(tmp_path / "data", tmp_path / "cut", cfg, **kw, log=stop_at_15)
    assert not (tmp_path / "cut" / "policy").exists()
    lines = []
    cut = dp_train.train(tmp_path / "data", tmp_path / "cut", cfg, **kw, log=lines.append)
    assert any("resumed at step 15" in m for m in lines)
    c1, p1, n1, i1 = dp.load_policy(full)
    c2, p2, n2, i2 = dp.load_policy(cut)
    assert c1 == c2 == cfg and i1 == i2 and i1["tool"] == "pusher" and i1["task"] == "push_shape"
    from dreamitate_jax.video.weights import flatten_params

    f1, f2 = flatten_params(p1), flatten_params(p2)
    assert f1.keys() == f2.keys()
    for k in f1:
        np.testing.assert_array_equal(np.asarray(f1[k]), np.asarray(f2[k]), err_msg=k)
    np.testing.assert_array_equal(n1.lo, n2.lo)
    # not vacuous: steps 16-30 moved the (EMA) params away from those of the step-15 checkpoint
    import jax

    from dreamitate_jax.video.checkpoint import Checkpointer

    tx, _ = dp_train._jitted_step(cfg, 5e-3, 30, 5)
    ck = Checkpointer(tmp_path / "cut" / "checkpoints", every=15, keep=2, async_save=False)
    at15, _ = ck.restore(dp.init_train_state(cfg, jax.random.PRNGKey(1), tx), step=15)
    ck.close()
    f15 = flatten_params(jax.device_get(at15.ema_params))
    assert sum(not np.allclose(np.asarray(f15[k]), np.asarray(f1[k])) for k in f1) > len(f1) // 2
    # the normaliser covers the dataset's actions
    acts = np.asarray(dp.encode_poses(dp_train.load_dataset(tmp_path / "data", cfg).T_cam1_tool))
    np.testing.assert_allclose(n1.lo, acts.reshape(-1, 9).min(0), atol=1e-6)
    # another model in the same folder is refused
    other = dp.DPConfig(**{**cfg.to_dict(), "down_dims": (32, 32)})
    with pytest.raises(ValueError, match="another model"):
        dp_train.train(tmp_path / "data", tmp_path / "cut", other, **kw, log=lambda m: None)
    assert json.loads((tmp_path / "full" / "run.json").read_text())["clips"] == 3


def test_evaluate_runs_the_baseline_in_the_harness(tmp_path, capsys):
    """`dreamitate evaluate --policy diffusion_policy` on one held-out scene with an untrained
    baseline: the harness plans, checks (an untrained model's jumpy plans are flagged and never
    executed), scores, and draws the figure without a video panel."""
    import jax

    from dreamitate_jax import evaluate as ev

    cfg = dp.DPConfig(width=192, height=112, stem_width=16, resnet_widths=(16, 16, 32, 32), down_dims=(32, 64),
                      kernel_size=3, step_embed_dim=16, num_inference_steps=4)
    lo = np.array([-0.15, -0.1, 0.6] + [-1] * 6, np.float32)
    nz = dp.Normalizer(lo, lo + np.array([0.3, 0.2, 0.3] + [2] * 6, np.float32))
    ck = dp.save_policy(tmp_path / "dp", cfg, dp.init_params(cfg, jax.random.PRNGKey(0)), nz,
                        info=dict(task="push_shape", tool="pusher", fps=6.0, target_overlay=True))
    out = tmp_path / "eval"
    assert ev.main(["--task", "push_shape", "--policy", "diffusion_policy", "--checkpoint", str(ck), "--out", str(out),
                    "--trials", "1", "--samples", "2", "--chunks", "1", "--no-progress", "--backend", "c"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert res["policy"] == "diffusion_policy" and res["trials"] == 1 and res["plans"] == 2
    assert 0.0 <= res["mIoU"] <= 1.0
    assert (out / "figures" / "trial_00000.png").stat().st_size > 0
    assert "[paper: 0.550 / 48.2 deg]" in capsys.readouterr().out
    with pytest.raises(ValueError, match="trained for task"):
        dp.save_policy(tmp_path / "dp2", cfg, dp.init_params(cfg, jax.random.PRNGKey(0)), nz, info=dict(task="sweeping"))
        ev.load_baseline(str(tmp_path / "dp2"), "push_shape")
