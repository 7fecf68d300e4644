import os
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import numpy as np
import pytest

from dreamitate_jax.data import clips, episode as ep, loader as ld

from _data_helpers import small_rig, synthetic_frames, world_tool_poses

REPO = Path(__file__).resolve().parents[2]
W, H = 24, 14  # 768:448 aspect, tiny
SPEC = clips.ClipSpec(clip_duration_s=2.0, fps=6)


@pytest.fixture(scope="module")
def episode_root(tmp_path_factory):
    """Seven tiny episodes (64x36, 12 fps, 25 frames: 2 s) and one failed demonstration."""
    root = tmp_path_factory.mktemp("episodes")
    rig = small_rig(64, 36)
    for i in range(8):
        f1 = synthetic_frames(25, 36, 64, 1, seed=i)
        f2 = synthetic_frames(25, 36, 64, 2, seed=100 + i)
        poses = ep.make_tool_poses(["pusher"], world_tool_poses(25, 1, i), rig)
        ep.write_episode(root / f"ep_{i:03d}", f1, f2, rig, fps=12.0, task="push_shape",
                         seed=i, success=i != 7, tool_poses=poses)
    return root


def _loader(root, **kw):
    eps = ep.list_episodes(root).complete
    args = dict(width=W, height=H, batch_size=3, seed=0, spec=SPEC, prefetch=2, workers=1,
                process_index=0, process_count=1)
    args.update(kw)
    return ld.ClipLoader(eps, **args)


def _take(loader, n):
    out = []
    with loader:
        for b in loader:
            out.append(b)
            if len(out) == n:
                break
    return out


def test_batch_positions_are_per_epoch_permutations():
    n, B = 7, 3
    seen = np.concatenate([ld.batch_positions(s, B, n, seed=5)[0] for s in range(7)])  # 21 = 3 epochs
    epochs = np.concatenate([ld.batch_positions(s, B, n, seed=5)[1] for s in range(7)])
    np.testing.assert_array_equal(epochs, np.repeat([0, 1, 2], 7))
    for e in range(3):
        chunk = seen[7 * e: 7 * e + 7]
        assert sorted(chunk) == list(range(7))
        np.testing.assert_array_equal(chunk, np.random.default_rng([5, e]).permutation(7))
    assert not np.array_equal(seen[:7], seen[7:14])  # reshuffled each epoch
    other = np.concatenate([ld.batch_positions(s, B, n, seed=6)[0] for s in range(7)])
    assert not np.array_equal(seen, other)
    # two processes' halves make up the single-process global batch
    full = ld.batch_positions(4, 4, n, seed=1)[0]
    halves = [ld.batch_positions(4, 4, n, seed=1, process_index=p, process_count=2)[0] for p in (0, 1)]
    np.testing.assert_array_equal(np.concatenate(halves), full)
    unshuffled = np.concatenate([ld.batch_positions(s, B, n, seed=0, shuffle=False)[0] for s in range(3)])
    np.testing.assert_array_equal(unshuffled, [0, 1, 2, 3, 4, 5, 6, 0, 1])


def test_batches_are_the_right_clips_and_deterministic(episode_root):
    a = _take(_loader(episode_root), 5)
    b = _take(_loader(episode_root), 5)
    loader = _loader(episode_root)
    assert loader.n_episodes == 7  # the failed demonstration (success false) is dropped
    assert [p.name for p in loader.episodes] == [f"ep_{i:03d}" for i in range(7)]
    for s, (x, y) in enumerate(zip(a, b)):
        assert x.step == y.step == s
        assert x.arrays.keys() == y.arrays.keys()
        for k in x.arrays:
            np.testing.assert_array_equal(x.arrays[k], y.arrays[k])
        idx, epochs = ld.batch_positions(s, 3, 7, seed=0)
        np.testing.assert_array_equal(x.arrays["episode_index"], idx)
        np.testing.assert_array_equal(x.arrays["epoch"], epochs)
        for j, i in enumerate(idx):  # each entry is episode i's clip
            ref = clips.clip_from_episode(loader.episodes[i], SPEC, W, H)
            np.testing.assert_array_equal(x.arrays["frames"][j], ref.frames)
            np.testing.assert_array_equal(x.arrays["cond_images"][j], ref.cond_images)
    f = a[0].arrays
    assert f["frames"].shape == (3, 25, H, W, 3) and f["frames"].dtype == np.uint8
    assert f["cond_images"].shape == (3, 2, H, W, 3)
    assert f["K"].shape == (3, 2, 3, 3) and f["T_world_cam"].shape == (3, 2, 4, 4)
    np.testing.assert_array_equal(f["fps_id"], [6, 6, 6])
    np.testing.assert_array_equal(f["motion_bucket_id"], [200, 200, 200])
    np.testing.assert_array_equal(f["source_index"][0], list(range(0, 25, 2)) + list(range(2, 25, 2)))
    c = _take(_loader(episode_root, seed=1), 1)[0]
    assert not np.array_equal(c.arrays["episode_index"], a[0].arrays["episode_index"])


def test_resume_equals_the_tail_of_a_full_run(episode_root):
    full = _take(_loader(episode_root, max_steps=8), 100)
    assert [b.step for b in full] == list(range(8))  # max_steps ends the iteration
    k = 5
    tail = _take(_loader(episode_root, start_step=k, max_steps=8), 100)
    assert [b.step for b in tail] == [5, 6, 7]
    for x, y in zip(full[k:], tail):
        for key in x.arrays:
            np.testing.assert_array_equal(x.arrays[key], y.arrays[key])
    # next_step is what a checkpoint records
    loader = _loader(episode_root)
    with loader:
        it = iter(loader)
        next(it), next(it)
        assert loader.next_step == 2


def test_workers_cache_and_poses(episode_root, tmp_path):
    plain = _take(_loader(episode_root), 3)
    threaded = _take(_loader(episode_root, workers=3, with_poses=True), 3)
    cached1 = _take(_loader(episode_root, cache_dir=tmp_path / "cache"), 3)
    n_cached = len(os.listdir(tmp_path / "cache"))
    cached2 = _take(_loader(episode_root, cache_dir=tmp_path / "cache"), 3)
    assert n_cached == 7  # 9 positions cover all 7 episodes
    for group in (threaded, cached1, cached2):
        for x, y in zip(plain, group):
            for key in x.arrays:
                np.testing.assert_array_equal(x.arrays[key], y.arrays[key])
    poses = threaded[0].arrays["tool_T_cam1"]
    assert poses.shape == (3, 25, 1, 4, 4)
    i = threaded[0].arrays["episode_index"][0]
    info = ep.open_episode(episode_root / f"ep_{i:03d}")
    src = threaded[0].arrays["source_index"][0]
    np.testing.assert_allclose(poses[0], info.tool_poses.T_cam1_tool[src].astype(np.float32))


def test_clean_shutdown_and_error_propagation(episode_root, tmp_path):
    before = threading.active_count()
    loader = _loader(episode_root, prefetch=1)
    it = iter(loader)
    next(it)
    assert loader._thread is not None and loader._thread.is_alive()
    loader.close()
    assert loader._thread is None and threading.active_count() == before

    # an episode whose video breaks after construction: the producer's error reaches us
    root = tmp_path / "eps"
    root.mkdir()
    rig = small_rig(64, 36)
    for i in range(2):
        f = synthetic_frames(25, 36, 64, seed=i)
        ep.write_episode(root / f"e{i}", f, f, rig, fps=12.0, task="push_shape", success=True)
    loader = _loader(root, batch_size=2, shuffle=False)
    data = (root / "e1" / "cam2.mp4").read_bytes()
    (root / "e1" / "cam2.mp4").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"e1/cam2\.mp4"):
        next(iter(loader))
    assert loader._thread is None and threading.active_count() == before
    with pytest.raises(StopIteration):
        next(loader)


def test_constructor_validates(episode_root, tmp_path):
    with pytest.raises(ValueError, match="no usable episodes"):
        ld.ClipLoader([], width=W, height=H, batch_size=2, process_index=0, process_count=1)
    with pytest.raises(ValueError, match="not divisible by the process count"):
        _loader(episode_root, batch_size=3, process_count=2)
    d = tmp_path / "real"
    d.mkdir()
    rig = small_rig(64, 36)
    from dreamitate_jax.data import video_io

    video_io.write_video(d / "cam1.mp4", synthetic_frames(13, 36, 64, 1), 6.0)
    video_io.write_video(d / "cam2.mp4", synthetic_frames(13, 36, 64, 2), 6.0)
    rig.save(d / "rig.json")
    with pytest.raises(ValueError, match=r"real: no meta.json"):
        ld.ClipLoader([d], width=W, height=H, batch_size=1, process_index=0, process_count=1)
    with pytest.raises(ValueError, match=r"tool_poses.npz: missing"):
        ld.ClipLoader([d], width=W, height=H, batch_size=1, spec=SPEC, with_poses=True,
                      process_index=0, process_count=1)
    # a real recording with an explicit spec works
    b = _take(ld.ClipLoader([d], width=W, height=H, batch_size=2, spec=SPEC,
                            process_index=0, process_count=1), 1)[0]
    assert b.arrays["frames"].shape == (2, 25, H, W, 3)


def test_batches_shard_over_a_data_mesh(episode_root):
    """4 fake CPU devices in a subprocess: a global batch of 4 lands one clip per device."""
    script = textwrap.dedent(f"""
        import numpy as np, jax
        from jax.sharding import Mesh, NamedSharding, PartitionSpec as P
        from dreamitate_jax.data import ClipLoader, ClipSpec, list_episodes, shard_batch
        assert jax.device_count() == 4, jax.devices()
        mesh = Mesh(np.array(jax.devices()), ("data",))
        eps = list_episodes({str(episode_root)!r}).complete
        with ClipLoader(eps, width={W}, height={H}, batch_size=4, seed=3, spec=ClipSpec(2.0, 6),
                        max_steps=2) as loader:
            for batch in loader:
                g = shard_batch(batch.arrays, mesh)
                for k, v in batch.arrays.items():
                    assert g[k].shape == v.shape, (k, g[k].shape)
                    assert g[k].sharding.is_equivalent_to(
                        NamedSharding(mesh, P("data", *[None] * (v.ndim - 1))), v.ndim), k
                    np.testing.assert_array_equal(np.asarray(g[k]), v)
                    for sh in g[k].addressable_shards:
                        assert sh.data.shape[0] == 1
                        np.testing.assert_array_equal(np.asarray(sh.data), v[sh.index])
                f = jax.jit(lambda x: x.astype(np.float32).mean(axis=(1, 2, 3, 4)))(g["frames"])
                np.testing.assert_allclose(np.asarray(f), batch.arrays["frames"].mean(axis=(1, 2, 3, 4)), rtol=1e-5)
        try:
            shard_batch({{"x": np.zeros((3, 2))}}, mesh)
        except ValueError as e:
            assert "does not divide" in str(e)
        else:
            raise AssertionError("indivisible batch accepted")
        print("SHARDED-OK")
    """)
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS="--xla_force_host_platform_device_count=4")
    r = subprocess.run([sys.executable, "-c", script], cwd=REPO, env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "SHARDED-OK" in r.stdout


def test_loader_without_frames_packs_each_clip_once(episode_root, monkeypatch):
    """frames=False: the same batches minus 'frames', every clip packed once and then served
    from memory (three epochs of 7 clips, 7 packs); collate refuses a mix."""
    full = _take(_loader(episode_root), 7)
    calls = []
    real = ld.clips_mod.clip_from_episode
    monkeypatch.setattr(ld.clips_mod, "clip_from_episode", lambda *a, **k: calls.append(1) or real(*a, **k))
    light = _take(_loader(episode_root, frames=False), 7)
    assert len(calls) == 7
    for x, y in zip(full, light):
        assert set(x.arrays) - set(y.arrays) == {"frames"}
        for k, v in y.arrays.items():
            np.testing.assert_array_equal(v, x.arrays[k])
    # load_full (LatentCache.fill's read) packs a clip once for its frames and the batches both
    calls.clear()
    lo = _loader(episode_root, frames=False)
    assert lo.load_full(2).frames is not None and lo.load_clip(2).frames is None and len(calls) == 1
    lo.use_frames()
    assert lo.load_clip(2).frames is not None and len(calls) == 2
    clip = full[0].arrays
    with_f = _loader(episode_root).load_clip(0)
    with pytest.raises(ValueError, match="some clips have frames"):
        ld.collate([with_f, with_f._replace(frames=None)])
    assert "frames" in clip and clip["frames"].shape[1:] == (25, H, W, 3)


def test_validated_infos_load_as_their_paths_do(episode_root, tmp_path, monkeypatch):
    """ClipLoader takes ``list_episodes(root).infos`` without opening an episode again, and packs
    the same batches as from the folders; train-video's selection hands it those infos, filtered
    by split."""
    from dreamitate_jax.video import train_cli

    listing = ep.list_episodes(episode_root)
    from_paths = _take(_loader(episode_root), 2)
    opened = []
    real_open = ep.open_episode
    monkeypatch.setattr(ep, "open_episode", lambda p: opened.append(p) or real_open(p))
    args = dict(width=W, height=H, batch_size=3, seed=0, spec=SPEC, prefetch=2, workers=1, process_index=0,
                process_count=1)
    from_infos = _take(ld.ClipLoader(list(listing.infos), **args), 2)
    assert opened == []
    for a, b in zip(from_paths, from_infos):
        assert a.arrays.keys() == b.arrays.keys()
        for k in a.arrays:
            np.testing.assert_array_equal(a.arrays[k], b.arrays[k], err_msg=k)
    monkeypatch.setattr(ep, "open_episode", real_open)

    # split selection: meta extra.split "train" / "test" / unset
    root = tmp_path / "split"
    rig = small_rig(64, 36)
    for i, split in enumerate(("train", "test", None)):
        f = synthetic_frames(13, 36, 64, 1, seed=i)
        ep.write_episode(root / f"ep_{i}", f, f, rig, fps=6.0, task="push_shape", seed=i,
                         extra={} if split is None else {"split": split})
    names = lambda infos: [i.path.name for i in infos]
    assert names(train_cli._select_episodes(str(root), "train")[0]) == ["ep_0", "ep_2"]
    assert names(train_cli._select_episodes(str(root), "test")[0]) == ["ep_1", "ep_2"]
    assert names(train_cli._select_episodes(str(root), "all")[0]) == ["ep_0", "ep_1", "ep_2"]
    assert names(train_cli._select_episodes(str(root), "val")[0]) == ["ep_2"]
    import shutil

    shutil.rmtree(root / "ep_2")
    with pytest.raises(ValueError, match="no complete episodes with split 'val'"):
        train_cli._select_episodes(str(root), "val")
