"""``dreamitate track`` on a synthetic packed stereo video: the tool rendered by MuJoCo along
known poses, packed as ``dreamitate generate`` packs (frame 0 camera-1 empty scene, 12
camera-1 frames, 12 camera-2 frames), written as mp4 with its rig, video.json and input
images. Bad inputs give one clear error. (The tracked trajectory of the demonstrator's push
against its known poses, in camera 1 and in the robot base, is
``tests/policy/test_dreamitate.py::test_track_cli_recovers_known_poses``: it shares that
video with the policy's known-good-video test.)"""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from dreamitate_jax import cli
from dreamitate_jax import evaluate as ev
from dreamitate_jax.camera import StereoRig
from dreamitate_jax.data.video_io import write_video
from dreamitate_jax.realrig import read_packed_video, track_video
from dreamitate_jax.sim import tools
from dreamitate_jax.sim.demonstrator import scene_key
from dreamitate_jax.sim.tasks import push_shape as ps

W, H = 192, 112


def _write_packed(folder, with_inputs=True):
    """A packed video with its files: the tool alone along a scripted push over a still scene."""
    rig = StereoRig.paper_default().crop_resize(W, H)
    sc = ps.make_scene(scene_key(7), "test", rig=rig)
    T = ps.expert_trajectory(sc.meta, hz=3.0, push_speed=0.1)[:12]
    T = np.concatenate([T, np.repeat(T[-1:], 12 - len(T), 0)], 0)
    video, bgs = ev.render_tool_clip(sc, T)
    folder.mkdir(parents=True, exist_ok=True)
    vp = folder / "video.mp4"
    write_video(vp, video, fps=6)
    rig.save(folder / "video.rig.json")
    meta = dict(num_frames=25, split=13, fps=6)
    if with_inputs:
        meta["inputs"] = ["video.cam1.png", "video.cam2.png"]
        for name, im in zip(meta["inputs"], bgs):
            cv2.imwrite(str(folder / name), im[..., ::-1])
    (folder / "video.json").write_text(json.dumps(meta))
    return vp, rig, T


def test_read_packed_video_defaults_and_backgrounds(tmp_path):
    vp, rig, _ = _write_packed(tmp_path, with_inputs=False)
    (tmp_path / "video.json").unlink()  # no metadata: 25 / 13 at 6 fps assumed
    f1, f2, bg1, bg2, pk = read_packed_video(vp, rig)
    assert f1.shape == f2.shape == (12, H, W, 3) and pk["fps"] == 6.0 and pk["split"] == 13
    assert "median" in pk["background2"]
    assert bg1.shape == bg2.shape == (H, W, 3)


def test_track_bad_inputs(tmp_path, capsys):
    vp, rig, _ = _write_packed(tmp_path / "gen")
    rigp = tmp_path / "gen" / "video.rig.json"
    mesh = str(tools.tool_mesh_path("pusher"))
    out = str(tmp_path / "t.npz")
    with pytest.raises(ValueError, match="nope.obj: mesh file does not exist"):
        track_video(str(vp), str(rigp), str(tmp_path / "nope.obj"), "m", out)
    bad = tmp_path / "gen" / "broken.mp4"
    bad.write_bytes(vp.read_bytes()[: len(vp.read_bytes()) // 2])
    with pytest.raises(ValueError, match="broken.mp4"):
        track_video(str(bad), str(rigp), mesh, "m", out)
    full = tmp_path / "full_rig.json"
    StereoRig.paper_default().save(full)
    with pytest.raises(ValueError, match="1280x720 but the video is 192x112"):
        track_video(str(vp), str(full), mesh, "m", out)
    (tmp_path / "gen" / "video.json").write_text(json.dumps(dict(num_frames=25, split=10)))
    with pytest.raises(ValueError, match="equal length"):
        track_video(str(vp), str(rigp), mesh, "m", out)
    with pytest.raises(ValueError, match="expected a .npz"):
        track_video(str(vp), str(rigp), mesh, "m", str(tmp_path / "t.txt"))
    # through the CLI: one line, exit code 2, nothing written
    rc = cli.main(["track", "--video", str(vp), "--rig", str(full), "--mesh", mesh, "--units", "mm", "--out", out])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("dreamitate track: error:") and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "t.npz").exists() and not list(tmp_path.glob(".t.npz*"))


@pytest.mark.slow
def test_generate_with_a_model_pack_then_read_back(tmp_path, capsys):
    """``dreamitate generate --checkpoint PACK``: the model's size and settings come from the
    pack's info; the outputs (video, model-resolution rig, video.json, the two input images)
    are what ``dreamitate track`` reads."""
    import jax

    from dreamitate_jax.camera import crop_resize_image
    from dreamitate_jax.video import pipeline as pl
    from dreamitate_jax.video.modelpack import save_pack
    from dreamitate_jax.video.train_cli import model_config

    w, h = 32, 16
    pcfg = model_config("tiny", w, h)
    save_pack(tmp_path / "pack", pcfg, pl.init_pipeline_params(pcfg, jax.random.PRNGKey(0)),
              info=dict(task="push_shape", width=w, height=h, fps=6, fps_id=6, motion_bucket_id=200, num_steps=2))
    rig = StereoRig.paper_default()
    rig.save(tmp_path / "rig.json")
    rng = np.random.default_rng(0)
    ims = [rng.integers(0, 256, (720, 1280, 3), dtype=np.uint8) for _ in range(2)]
    for name, im in zip(("a.png", "b.png"), ims):
        cv2.imwrite(str(tmp_path / name), im[..., ::-1])
    out = tmp_path / "gen" / "video.mp4"
    out.parent.mkdir()
    rc = cli.main(["generate", "--cam1", str(tmp_path / "a.png"), "--cam2", str(tmp_path / "b.png"), "--rig",
                   str(tmp_path / "rig.json"), "--checkpoint", str(tmp_path / "pack"), "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    meta = json.loads(out.with_suffix(".json").read_text())
    assert meta["size"] == [w, h] and meta["steps"] == 2 and meta["num_frames"] == 25 and meta["split"] == 13
    rig_m = StereoRig.load(out.with_suffix(".rig.json"))
    # the model-resolution intrinsics: centre crop 1280x720 -> 1280x640 at y0 = 40, then / 40
    assert (rig_m.cam1.width, rig_m.cam1.height) == (w, h)
    np.testing.assert_allclose([rig_m.cam1.fx, rig_m.cam1.cy], [910 / 40, (360 - 40 + 0.5) / 40 - 0.5], atol=1e-4)
    for name, im in zip(meta["inputs"], ims):
        png = cv2.imread(str(out.parent / name))[..., ::-1]
        np.testing.assert_array_equal(png, crop_resize_image(im, w, h))
    f1, f2, bg1, bg2, pk = read_packed_video(out, rig_m)
    assert f1.shape == (12, h, w, 3) and pk["background2"] == "input image"
    np.testing.assert_array_equal(bg2, crop_resize_image(ims[1], w, h))


def test_demo_names_a_missing_checkpoint(tmp_path, capsys):
    rc = cli.main(["demo", "--checkpoint", str(tmp_path / "push_shape_small"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "push_shape_small is missing" in err and len(err.strip().splitlines()) == 1


def test_demo_uses_the_shipped_model_and_oracle_takes_none(tmp_path, capsys):
    """With no ``push_shape_small`` in the repository the demo's model is the shipped
    ``push_shape_small_wip`` (a real model pack); ``--oracle`` with a checkpoint is refused."""
    from dreamitate_jax import demo

    ck = demo.default_checkpoint()
    repo = Path(cli.__file__).resolve().parents[1]
    want = "push_shape_small" if (repo / demo.DEFAULT_CHECKPOINT).is_dir() else "push_shape_small_wip"
    assert ck.name == want and (ck / "pipeline.json").is_file()
    rc = cli.main(["demo", "--oracle", "--checkpoint", str(ck), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "--oracle runs without a model" in err


def test_oracle_demo_runs_the_harness(tmp_path, monkeypatch, capsys):
    """``dreamitate demo --oracle`` end to end through the harness, with the demonstrator's clip
    and the tracker replaced by stand-ins (a black dream that tracks nowhere): each scene's plan
    is flagged, not executed, and the demo still writes its trials and prints them. (Session 45:
    the harness's content digest of the checkpoint refused the demo's "oracle:" label, so the
    oracle demo stopped at its first scene.)"""
    from dreamitate_jax.policy import dreamitate as dp
    from dreamitate_jax.policy import oracle
    from dreamitate_jax.tracking.track import TrackResult

    class _Demo:
        metrics = {"iou": 1.0}

    monkeypatch.setattr(oracle, "demonstration_clip",
                        lambda seed, w, h, **k: (np.zeros((25, h, w, 3), np.uint8), np.tile(np.eye(4), (12, 1, 1)),
                                                 _Demo()))

    def lost(f1, f2, rig, bg1, bg2):
        n = len(f1)
        T = np.tile(np.eye(4), (n, 1, 1))
        return TrackResult(T, T, T, T, np.zeros(n), np.zeros((n, 2)), np.zeros((n, 2), bool), np.zeros(n, bool))

    monkeypatch.setattr(dp, "make_track_fn", lambda *a, **k: lost)
    rc = cli.main(["demo", "--oracle", "--trials", "1", "--out", str(tmp_path / "o")])
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "ORACLE DREAMS" in out and "flagged: tracking" in out, out
    rec = json.loads((tmp_path / "o" / "seed_0" / "trials" / "trial_00000.json").read_text())
    assert rec["rollouts"][0]["chunks"][0]["usable"] is False


def test_tool_rgb_takes_one_colour_or_several():
    """``--tool-rgb``: one R,G,B colour, or a tool's colours separated by ``;`` (its own first:
    the two-tone scooper's green, then its lining's blue, as the policy gives them); malformed
    refused."""
    from dreamitate_jax.policy import dreamitate as dp
    from dreamitate_jax.realrig import parse_rgb

    assert parse_rgb(None) is None and parse_rgb("242,217,25") == (242, 217, 25)
    assert len(dp.tool_rgb("scooper")) == 3  # one colour
    scooper = dp.tool_rgb(tools.two_tone_scooper())
    assert parse_rgb(";".join(",".join(str(v) for v in c) for c in scooper)) == scooper and len(scooper) == 2
    for bad in ("1,2", "1,2,3;", "300,0,0", "a,b,c", "1,2,3;4,5"):
        with pytest.raises(ValueError, match="--tool-rgb"):
            parse_rgb(bad)
