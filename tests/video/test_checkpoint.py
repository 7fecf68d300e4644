"""Checkpoints: round trip, keep-last-k, config guard, and SIGKILL-then-resume == uninterrupted."""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "experiments" / "train_video.py"
# fast CPU compiles for the subprocesses; every run uses the same flags (same executables)
FAST_XLA = "--xla_backend_optimization_level=0 --xla_llvm_disable_expensive_passes=true"


def _frames(n, h, w, view, seed):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    ph = rng.uniform(0, 6.28, 3)
    out = np.empty((n, h, w, 3), np.uint8)
    for t in range(n):
        out[t, ..., 0] = 120 + 80 * np.sin(xx / w * 6.28 + 0.4 * t + ph[0])
        out[t, ..., 1] = 110 + 70 * np.cos(yy / h * 6.28 + 0.3 * t * view + ph[1])
        out[t, ..., 2] = 100 + 60 * np.sin((xx + yy) / (w + h) * 6.28 + ph[2])
    return out


def make_episodes(root: Path, n: int = 3, w: int = 32, h: int = 18, frames: int = 14):
    from dreamitate_jax.camera import StereoRig
    from dreamitate_jax.data import episode as ep

    rig = StereoRig.paper_default()
    rig = rig.replace(cam1=rig.cam1.resize(w, h), cam2=rig.cam2.resize(w, h))
    for i in range(n):
        ep.write_episode(root / f"ep{i}", _frames(frames, h, w, 1, i), _frames(frames, h, w, 2, 100 + i), rig,
                         fps=6.0, task="push_shape", objects=["A"], seed=i, success=True, extra={"split": "train"})
    return root


def _env():
    env = dict(os.environ)
    env["XLA_FLAGS"] = FAST_XLA
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _xla_cache(tmp_path: Path) -> Path:
    """The suite's persistent compilation cache ($DREAMITATE_JAX_CACHE, tests/conftest.py) for the
    training subprocesses, so that a rerun loads their executables instead of compiling them (the
    key covers program, flags and devices); a folder in ``tmp_path`` when that cache is off. Within
    one test every run reads what the first compiled either way (same flags, same executables)."""
    from dreamitate_jax.jaxcache import default_cache_dir

    d = default_cache_dir()
    return d if d is not None else tmp_path / "xla_cache"


def _restore_raw(step_dir: Path):
    import orbax.checkpoint as ocp

    with ocp.StandardCheckpointer() as c:
        return c.restore(step_dir / "state")


def _leaves(tree):
    return jax.tree_util.tree_flatten_with_path(tree)[0]


# --------------------------------------------------------------------------- in-process


def _small_state(seed=0, trainable="attention"):
    from dreamitate_jax.video import train as T

    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    params = {
        "unet": {
            "down_blocks_0": {"attentions_0": {"transformer_blocks_0": {"attn1": {"to_q": {"kernel": jax.random.normal(k[0], (4, 4))}}},
                                               "proj_in": {"kernel": jax.random.normal(k[1], (4, 4))}}},
            "conv_in": {"kernel": jax.random.normal(k[2], (3, 3, 2, 4)), "bias": jnp.zeros(4)},
        },
        "vae": {"w": jax.random.normal(k[3], (5,))},
        "embedder": {"w": jnp.ones(3)},
    }
    return T.init_train_state(params, T.TrainConfig(trainable=trainable, ema_decay=0.9))


def test_checkpointer_round_trip_keep_and_guard(tmp_path):
    from dreamitate_jax.video import checkpoint as C

    st = _small_state()
    # perturb the optimizer state / step so the round trip is not of zeros
    st = st.replace(step=jnp.asarray(7, jnp.int32),
                    opt_state=jax.tree_util.tree_map(lambda x: x + 0.25 if x.dtype == jnp.float32 else x + 3, st.opt_state))
    cfg = {"pipeline": {"unet": "tiny"}, "train": {"lr": 1e-5}}
    ck = C.Checkpointer(tmp_path / "ck", every=2, keep=2, async_save=False)
    assert ck.maybe_save(1, st, loader_step=1, config=cfg) is False  # not a multiple of every
    for s in (2, 4, 6):
        assert ck.maybe_save(s, st.replace(step=jnp.asarray(s, jnp.int32)), loader_step=s + 100, config=cfg)
    assert ck.all_steps() == [4, 6]  # keep-last-2
    template = _small_state(seed=1)  # other values, same structure
    got, meta = ck.restore(template, check_config=cfg)
    assert meta["loader_step"] == 106 and meta["step"] == 6
    assert int(got.step) == 6
    want = _leaves(st.replace(step=jnp.asarray(6, jnp.int32)))
    have = _leaves(got)
    assert [p for p, _ in want] == [p for p, _ in have]
    for (p, a), (_, b) in zip(want, have):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=jax.tree_util.keystr(p))
    with pytest.raises(ValueError, match="pipeline"):
        ck.restore(template, check_config={"pipeline": {"unet": "svd"}})
    with pytest.raises(ValueError, match="no checkpoint of step 2"):
        ck.restore(template, step=2)
    # a state of another structure (all UNet params trainable) is refused with the folder named
    with pytest.raises(ValueError, match=str(tmp_path / "ck")):
        ck.restore(_small_state(trainable="all"))
    ck.close()


# --------------------------------------------------------------------------- SIGKILL + resume


@pytest.mark.slow
def test_sigkill_and_resume_matches_uninterrupted(tmp_path):
    data = make_episodes(tmp_path / "data")
    cache = _xla_cache(tmp_path)
    common = [
        sys.executable, str(SCRIPT), "--task", "push_shape", "--config", "tiny", "--data", str(data),
        "--steps", "6", "--batch-size", "2", "--checkpoint-every", "2", "--log-every", "1",
        "--sample-every", "0", "--compilation-cache", str(cache), "--no-progress", "--lr", "1e-3",
        "--workers", "1", "--trainable", "attention", "--train-embedder", "no",  # the paper's setting
    ]
    env = _env()
    a = tmp_path / "A"
    r = subprocess.run(common + ["--out", str(a), "--keep", "3"], env=env, capture_output=True, text=True,
                       timeout=400)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "done: step 6" in r.stdout
    # the 3 clips' latents are encoded before step 1 (what the resumed runs rebuild), and all 6
    # steps read them from the cache, with batches that carry no frames
    assert "latent cache: 3 of 3 clips encoded" in r.stdout and "batches carry no frames" in r.stdout, r.stdout
    assert "latent cache: 3 clips" in r.stdout and "12 clips read from it, 3 encoded" in r.stdout, r.stdout
    # the step compiled on a thread beside the fill, into the persistent cache the first step reads
    assert "train step compiled beside the fill: " in r.stdout, r.stdout
    assert "train step compiled beside the fill: failed" not in r.stdout, r.stdout
    assert sorted(int(p.name) for p in (a / "checkpoints").iterdir() if p.name.isdigit()) == [2, 4, 6]
    assert list((a / "tb").glob("events.out.tfevents.*"))

    # B: starts from A's step-2 checkpoint (saves B an initialisation), trains, and is SIGKILLed
    # right after its step-4 checkpoint commits, in the middle of step 5
    b = tmp_path / "B"
    (b / "checkpoints").mkdir(parents=True)
    shutil.copytree(a / "checkpoints" / "2", b / "checkpoints" / "2")
    # B's output goes to a file, not a pipe: a pipe nobody reads fills up (64 KiB) and stalls the
    # run when it logs much (with JAX_LOG_COMPILES=1 it never reached its step-4 checkpoint)
    log_b = tmp_path / "B.log"
    with open(log_b, "w") as fh:
        p = subprocess.Popen(common + ["--out", str(b), "--debug-step-sleep", "1.0"], env=env, stdout=fh,
                             stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.time() + 300
        while not (b / "checkpoints" / "4").is_dir():  # orbax renames the tmp folder on commit
            assert p.poll() is None, log_b.read_text()
            assert time.time() < deadline, "no checkpoint appeared:\n" + log_b.read_text()[-4000:]
            time.sleep(0.05)
        time.sleep(0.3)
        p.send_signal(signal.SIGKILL)
        p.wait(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    out_b = log_b.read_text()
    assert p.returncode == -signal.SIGKILL
    assert f"resumed from {b / 'checkpoints' / '2'}" in out_b, out_b
    committed = sorted(int(q.name) for q in (b / "checkpoints").iterdir() if q.name.isdigit())
    assert committed == [2, 4], committed  # killed mid-run, before step 6

    # C: resume B's run to the end
    r = subprocess.run(common + ["--out", str(b)], env=env, capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"resumed from {b / 'checkpoints' / '4'}" in r.stdout, r.stdout
    assert "done: step 6" in r.stdout

    ref = _restore_raw(a / "checkpoints" / "6")
    got = _restore_raw(b / "checkpoints" / "6")
    lr, lg = _leaves(ref), _leaves(got)
    assert len(lr) == len(lg) > 10
    assert [q for q, _ in lr] == [q for q, _ in lg]
    n_changed = 0
    init = _restore_raw(a / "checkpoints" / "4")
    for (q, x), (_, y), (_, z) in zip(lr, lg, _leaves(init)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=jax.tree_util.keystr(q))
        n_changed += not np.array_equal(np.asarray(x), np.asarray(z))
    assert n_changed > 10  # training moved the params between step 4 and 6 (the comparison is not vacuous)


def test_train_video_cli_rejects_bad_arguments(tmp_path):
    sys.path.insert(0, str(ROOT / "experiments"))
    try:
        import train_video
    finally:
        sys.path.pop(0)
    base = ["--task", "push_shape", "--out", str(tmp_path / "o")]
    with pytest.raises(ValueError, match="--init"):
        train_video.main(base + ["--config", "svd", "--data", str(tmp_path)])
    with pytest.raises(ValueError, match="--data: .*nope is not a folder"):
        train_video.main(base + ["--config", "tiny", "--data", str(tmp_path / "nope")])
    with pytest.raises(ValueError, match="no complete episodes"):
        train_video.main(base + ["--config", "tiny", "--data", str(tmp_path)])
    with pytest.raises(ValueError, match="task"):
        train_video.main(["--task", "juggling", "--config", "tiny", "--data", str(tmp_path), "--out", str(tmp_path)])
    with pytest.raises(ValueError, match="only --config svd"):
        train_video.main(base + ["--config", "tiny", "--init", str(tmp_path), "--data", str(tmp_path)])
    # the test config at the small model's size: refused before any allocation (it was a 278 GB
    # out-of-memory error inside the first VAE step)
    with pytest.raises(ValueError, match="tiny is a test config .* 192x112 .* 21504 latent pixels"):
        train_video.main(base + ["--config", "tiny", "--width", "192", "--height", "112", "--data", str(tmp_path)])


def test_train_video_frozen_vae_pack_time_budget_and_export(tmp_path):
    """--vae (a trained VAE pack stays frozen), --deadline (stops with a checkpoint, as
    --max-seconds does through the same branch; resuming
    from a checkpoint is the SIGKILL test's), --export (a loadable bf16 model pack of the
    trained weights)."""
    import dataclasses

    import ml_dtypes

    from dreamitate_jax.video import modelpack as MP
    from dreamitate_jax.video import pipeline as P
    from dreamitate_jax.video import train_cli
    from dreamitate_jax.video.weights import flatten_params

    data = make_episodes(tmp_path / "data", n=2)
    base = train_cli.model_config("tiny", 8, 8)
    vcfg = dataclasses.replace(base.vae, scaling_factor=0.7)
    vae_params = P.init_pipeline_params(base, jax.random.PRNGKey(42))["vae"]
    MP.save_pack(tmp_path / "vae", dataclasses.replace(base, vae=vcfg), {"vae": vae_params}, dtype="float32")
    args = ["--task", "push_shape", "--config", "tiny", "--data", str(data), "--out", str(tmp_path / "run"),
            "--vae", str(tmp_path / "vae"), "--steps", "3", "--batch-size", "2", "--checkpoint-every", "100",
            "--sample-every", "0", "--no-progress", "--workers", "1", "--sync-checkpoints", "--lr", "0.05",
            "--compilation-cache", str(_xla_cache(tmp_path))]
    # one run: stops after its first step (a deadline long past) with a checkpoint, then exports. In a
    # subprocess (the script form of ``train_cli.main``) with the SIGKILL test's fast-compile XLA
    # flags: the in-process run compiled the train step at full optimisation (~2.5x slower)
    # --export-every 1: the pack is also written at step 1 before the stop (what a run cut off with its
    # machine leaves to fetch); the final export then replaces it
    r = subprocess.run([sys.executable, str(SCRIPT)] + args + ["--deadline", "1", "--export", str(tmp_path / "pack"),
                                                               "--export-every", "1"],
                       env=_env(), capture_output=True, text=True, timeout=400)
    assert r.returncode == 0, r.stdout + r.stderr
    periodic, final = f"step 1: exported {tmp_path / 'pack'}", f"exported model pack {tmp_path / 'pack'}"
    assert periodic in r.stdout and final in r.stdout and r.stdout.index(periodic) < r.stdout.index(final), r.stdout
    assert sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir() if p.name.isdigit()) == ["1"]
    cfg, params, info = MP.load_model(tmp_path / "pack")
    assert cfg.vae.scaling_factor == 0.7 and info["train_steps"] == 1 and info["task"] == "push_shape"
    for k, v in flatten_params(vae_params).items():  # frozen: exactly the given VAE (bf16-stored)
        ref = np.asarray(v).astype(ml_dtypes.bfloat16).astype(np.float32)
        np.testing.assert_array_equal(np.asarray(flatten_params(params["vae"])[k]), ref, err_msg=k)
    fresh = flatten_params(P.init_pipeline_params(cfg, jax.random.PRNGKey(0))["unet"])
    moved = sum(not np.allclose(np.asarray(flatten_params(params["unet"])[k]), np.asarray(v), atol=1e-2)
                for k, v in fresh.items())
    assert moved > 10  # the UNet trained (seed-0 init vs exported weights)


def test_train_video_stops_on_a_non_finite_loss_without_saving_it(tmp_path):
    """lr 1e30 blows the params up after step 1: step 2's loss is not finite. The run stops there
    with a clear error; the step-1 checkpoint stays the latest, and nothing is exported."""
    data = make_episodes(tmp_path / "data", n=2)
    args = [sys.executable, str(SCRIPT), "--task", "push_shape", "--config", "tiny", "--data", str(data),
            "--out", str(tmp_path / "run"), "--steps", "3", "--batch-size", "2", "--checkpoint-every", "1",
            "--log-every", "100", "--sample-every", "0", "--no-progress", "--workers", "1", "--sync-checkpoints",
            "--lr", "1e30", "--warmup-steps", "0", "--export", str(tmp_path / "pack")]
    r = subprocess.run(args, env=_env(), capture_output=True, text=True, timeout=400)
    assert r.returncode != 0, r.stdout + r.stderr
    assert "FloatingPointError: train-video: " in r.stderr and "at step 2; nothing saved" in r.stderr, r.stderr[-3000:]
    assert "The last checkpoint is step 1" in r.stderr
    assert sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir() if p.name.isdigit()) == ["1"]
    assert not (tmp_path / "pack").exists()
