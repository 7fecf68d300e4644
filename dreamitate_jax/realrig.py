"""Entry points for a real two-camera rig (no simulator): generate a stereo video, track the tool.

``dreamitate generate`` reads the two camera images and the rig. It applies the paper's
preprocessing to both: a centre crop to the model's aspect, then an INTER_AREA resize. It then
generates the 25-frame packed stereo video with a checkpoint (a model pack or a diffusers SVD
folder, :func:`dreamitate_jax.video.modelpack.load_model`) and writes:

* ``video.mp4``: frame 0 = camera 1's input; frames ``1..split-1`` = camera 1; frames
  ``split..T-1`` = camera 2 (the paper's packing, 13 + 12);
* ``video.rig.json``: the rig at the model resolution (the intrinsics after the crop/resize);
* ``video.json``: the packing (``num_frames``, ``split``), the fps and the generation settings;
* ``video.cam1.png``, ``video.cam2.png``: the two conditioning images at the model resolution
  (the empty scene: the tracker's background subtraction needs camera 2's, which the packed
  video does not contain).

``dreamitate track`` reads those files (or any packed video with its rig: without
``video.json`` it assumes 25 frames split 13 / 12 at 6 fps; without ``video.cam2.png`` camera
2's background is the per-pixel median of its frames) and writes the tool trajectory in camera
1 -- and in the robot base, given ``T_base_cam1`` -- with per-frame scores and valid flags.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .camera import StereoRig, atomic_write_bytes, atomic_write_text, crop_resize_image


def read_image_rgb(path) -> np.ndarray:
    """Read an 8-bit colour image as ``(H, W, 3)`` RGB uint8; ``ValueError`` naming the file otherwise."""
    import cv2

    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such image file")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: not a readable image")
    return np.ascontiguousarray(img[..., ::-1])


def parse_size(text: str) -> tuple[int, int]:
    """``"768x448"`` -> ``(768, 448)``."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"size {text!r}: expected WIDTHxHEIGHT, e.g. 768x448") from None
    if w <= 0 or h <= 0:
        raise ValueError(f"size {text!r}: width and height must be positive")
    return w, h


def prepare_stereo_pair(img1: np.ndarray, img2: np.ndarray, rig: StereoRig, size: tuple[int, int],
                        sources=("cam1", "cam2")) -> tuple[np.ndarray, np.ndarray, StereoRig]:
    """Check the images against the rig, then crop/resize both to ``size``. Returns the two images and the model-resolution rig."""
    for img, intr, src in ((img1, rig.cam1, sources[0]), (img2, rig.cam2, sources[1])):
        if (img.shape[1], img.shape[0]) != (intr.width, intr.height):
            raise ValueError(f"{src}: image is {img.shape[1]}x{img.shape[0]} but the rig's intrinsics are for "
                             f"{intr.width}x{intr.height}")
    w, h = size
    return crop_resize_image(img1, w, h), crop_resize_image(img2, w, h), rig.crop_resize(w, h)


def generate_from_images(cam1: str, cam2: str, rig_path: str, checkpoint: str, out: str, size=None,
                         steps: int | None = None, guidance: float = 1.0, seed: int = 0, fps: int | None = None,
                         motion_bucket_id: int | None = None, cond_aug: float = 0.02) -> dict:
    """Generate the packed stereo video for two camera images (see the module doc).

    ``checkpoint``: a model pack (``dreamitate_jax.video.modelpack``, e.g.
    ``assets/checkpoints/push_shape_small``) or a diffusers SVD folder. ``size``, ``steps``,
    ``fps`` and ``motion_bucket_id`` default to the checkpoint's ``info`` (a diffusers folder:
    the paper's 768x448, 30 steps, 6 fps, 200). Besides ``out`` it writes ``<out>.rig.json``,
    ``<out>.json`` and the two conditioning images at the model resolution,
    ``<out>.cam1.png`` / ``<out>.cam2.png`` (the empty scene: the tracker's background)."""
    import cv2
    import jax

    from .data.video_io import write_video
    from .video import pipeline as pl
    from .video.modelpack import load_model

    rig = StereoRig.load(rig_path)
    im1, im2 = read_image_rgb(cam1), read_image_rgb(cam2)
    ck = Path(checkpoint)
    if not ck.is_dir():
        raise ValueError(f"{ck}: checkpoint must be a folder (a model pack with pipeline.json, or a diffusers SVD "
                         "pipeline with unet/, vae/, image_encoder/)")
    cfg, params, info = load_model(ck)
    size = tuple(size) if size is not None else (int(info["width"]), int(info["height"]))
    steps = int(steps if steps is not None else info.get("num_steps", 30))
    fps = int(fps if fps is not None else info.get("fps_id", info.get("fps", 6)))
    motion_bucket_id = int(motion_bucket_id if motion_bucket_id is not None else info.get("motion_bucket_id", 200))
    f = cfg.vae.downsample_factor
    if size[0] % f or size[1] % f:
        raise ValueError(f"size {size[0]}x{size[1]}: must be divisible by the VAE factor {f}")
    im1, im2, rig_m = prepare_stereo_pair(im1, im2, rig, size, sources=(cam1, cam2))
    frames = pl.generate_jit(params, cfg, im1, im2, jax.random.PRNGKey(seed), num_steps=steps, guidance=guidance,
                             fps_id=fps, motion_bucket_id=motion_bucket_id, cond_aug=cond_aug)
    frames = np.asarray(frames)
    out = Path(out)
    if not np.all(np.isfinite(frames)):
        raise ValueError(f"{ck}: generation produced non-finite frames")
    write_video(out, frames, fps=fps)
    rig_m.save(out.with_suffix(".rig.json"))
    inputs = []
    for view, im in (("cam1", im1), ("cam2", im2)):
        p = out.with_suffix(f".{view}.png")
        ok, buf = cv2.imencode(".png", np.ascontiguousarray(im[..., ::-1]))
        if not ok:
            raise ValueError(f"{p}: PNG encoding failed")
        atomic_write_bytes(p, buf.tobytes())
        inputs.append(p.name)
    info_out = {"video": out.name, "rig": out.with_suffix(".rig.json").name, "inputs": inputs,
                "num_frames": cfg.num_frames, "split": cfg.split, "fps": fps, "size": list(size), "steps": steps,
                "guidance": guidance, "seed": seed, "motion_bucket_id": motion_bucket_id, "cond_aug": cond_aug,
                "checkpoint": str(ck),
                "packing": "frame 0 = camera-1 input; frames 1..split-1 camera 1; frames split..T-1 camera 2"}
    atomic_write_text(out.with_suffix(".json"), json.dumps(info_out, indent=2))
    return info_out




# ----------------------------------------------------------------------------- dreamitate track

DEFAULT_PACKING = dict(num_frames=25, split=13, fps=6.0)


def parse_rgb(text: str | None):
    """``"242,217,25"`` -> (242, 217, 25); several colours separated by ``;`` (a tool with parts
    of other colours, its own first: ``"38,204,63;38,89,242"``) -> a tuple of such triples; None
    stays None."""
    if text is None:
        return None
    cols = []
    for part in str(text).split(";"):
        try:
            vals = tuple(int(v) for v in part.split(","))
        except ValueError:
            raise ValueError(f"--tool-rgb {text!r}: expected R,G,B integers in 0..255 (colours separated by ;)") from None
        if len(vals) != 3 or not all(0 <= v <= 255 for v in vals):
            raise ValueError(f"--tool-rgb {text!r}: expected three integers R,G,B in 0..255 per colour")
        cols.append(vals)
    return cols[0] if len(cols) == 1 else tuple(cols)


def load_base_extrinsic(path) -> np.ndarray:
    """Camera 1 in the robot-base frame, ``T_base_cam1 (4, 4)``, from a JSON file: either
    ``{"T_base_cam1": [[4 x 4]]}`` or a bare 4x4 list."""
    from .camera import _check_pose

    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except OSError as e:
        raise ValueError(f"{path}: cannot read the base extrinsic ({e.strerror})") from None
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: invalid JSON ({e.msg} at line {e.lineno})") from None
    if isinstance(d, dict):
        if "T_base_cam1" not in d:
            raise ValueError(f"{path}: T_base_cam1: missing (expected {{\"T_base_cam1\": 4x4}} or a bare 4x4 list)")
        d = d["T_base_cam1"]
    try:
        T = np.asarray(d, np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"{path}: T_base_cam1: expected a 4x4 array of numbers") from None
    return _check_pose(T, f"{path}: T_base_cam1")


def read_packed_video(video_path, rig: StereoRig, packing=None):
    """Read a packed stereo video -> ``(frames1, frames2, background1, background2, packing)``.

    ``packing``: dict(num_frames, split, fps); default ``<video>.json`` (written by
    ``dreamitate generate``) or, without it, 25 / 13 at 6 fps. Frames ``1..split-1`` are
    camera 1 and ``split..T-1`` camera 2; the backgrounds (empty scene) are the conditioning
    images ``<video>.cam1/cam2.png`` when present, else frame 0 for camera 1 and the
    per-pixel median of the camera-2 frames for camera 2."""
    from .data.video_io import read_video

    video_path = Path(video_path)
    if not video_path.is_file():
        raise ValueError(f"{video_path}: no such video file")
    meta_path = video_path.with_suffix(".json")
    pk = dict(DEFAULT_PACKING)
    names = None
    if packing is not None:
        pk.update(packing)
    elif meta_path.is_file():
        try:
            meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as e:
            raise ValueError(f"{meta_path}: invalid JSON ({e.msg} at line {e.lineno})") from None
        if not isinstance(meta, dict):
            raise ValueError(f"{meta_path}: expected a JSON object")
        for k in ("num_frames", "split", "fps"):
            if k in meta:
                v = meta[k]
                if isinstance(v, bool) or not isinstance(v, (int, float)) or v <= 0:
                    raise ValueError(f"{meta_path}: {k}: expected a positive number, got {v!r}")
                pk[k] = v
        names = meta.get("inputs")
    n, split = int(pk["num_frames"]), int(pk["split"])
    if not 1 < split < n or n - split != split - 1:
        raise ValueError(f"{meta_path}: num_frames {n} / split {split}: the two views must have equal length "
                         "(num_frames = 2 * split - 1)")
    frames, info = read_video(video_path)
    if len(frames) != n:
        raise ValueError(f"{video_path}: {len(frames)} frames, but the packing says num_frames = {n}")
    W, H = info.width, info.height
    for cam_name, cam in (("cam1", rig.cam1), ("cam2", rig.cam2)):
        if (int(cam.width), int(cam.height)) != (W, H):
            raise ValueError(f"rig {cam_name}: intrinsics are for {cam.width}x{cam.height} but the video is {W}x{H} "
                             "(use the .rig.json that dreamitate generate wrote beside the video)")
    f1, f2 = frames[1:split], frames[split:]
    bg1, bg2 = frames[0], None
    if names:
        bgs = []
        for nm in names[:2]:
            p = video_path.parent / str(nm)
            bgs.append(read_image_rgb(p) if p.is_file() else None)
        if bgs[0] is not None and bgs[0].shape == frames[0].shape:
            bg1 = bgs[0]
        if len(bgs) > 1 and bgs[1] is not None and bgs[1].shape == frames[0].shape:
            bg2 = bgs[1]
    how = "input image"
    if bg2 is None:
        bg2 = np.median(f2, axis=0).astype(np.uint8)
        how = "median of the camera-2 frames (no camera-2 input image beside the video)"
    return f1, f2, bg1, bg2, dict(num_frames=n, split=split, fps=float(pk["fps"]), background2=how)


def track_video(video: str, rig_path: str, mesh_path: str, units: str, out: str, tool_rgb=None,
                base_extrinsic: str | None = None, config=None, symmetry: int = 1) -> dict:
    """``dreamitate track``: track the tool through a packed stereo video; write ``out`` (npz)
    and ``out`` with ``.json`` (trajectory in camera 1, in the robot base when
    ``base_extrinsic`` is given, per-frame scores and valid flags). ``symmetry``: the tool's
    n-fold rotational symmetry about its z axis (the default tracker settings use it, see
    ``policy.dreamitate.default_track_config``). Returns the JSON dict."""
    import io

    from .tracking.mesh import load_mesh
    from .tracking.track import track_stereo_video

    rig = StereoRig.load(rig_path)
    mesh = load_mesh(mesh_path, units)
    T_base_cam1 = load_base_extrinsic(base_extrinsic) if base_extrinsic is not None else None
    out = Path(out)
    if out.suffix != ".npz":
        raise ValueError(f"--out {out}: expected a .npz path (the .json is written beside it)")
    f1, f2, bg1, bg2, pk = read_packed_video(video, rig)
    if config is None:
        from .policy.dreamitate import default_track_config

        # several colours: the tool's own and its accents' (choose the poses by colour too)
        config = default_track_config(f1.shape[2], f1.shape[1], symmetry=symmetry,
                                      accents=tool_rgb is not None and np.ndim(tool_rgb) == 2)
    res = track_stereo_video(f1, f2, rig, mesh, tool_rgb, config=config, background1=bg1, background2=bg2)
    T_c1 = np.asarray(res.T_cam1_tool, np.float64)
    valid = np.asarray(res.valid, bool)
    score = np.asarray(res.score, np.float64)
    t = (np.arange(len(T_c1)) + 1) / pk["fps"]
    arrays = dict(T_cam1_tool=T_c1, score=score, score_views=np.asarray(res.score_views, np.float64), valid=valid,
                  time_s=t, fps=np.float64(pk["fps"]))
    doc = dict(format="dreamitate-track", version=1, video=str(video), rig=str(rig_path), mesh=str(mesh_path),
               units=units, frames=int(len(T_c1)), fps=pk["fps"], split=pk["split"], background2=pk["background2"],
               n_valid=int(valid.sum()), time_s=t.tolist(), valid=valid.tolist(), score=score.round(4).tolist(),
               T_cam1_tool=T_c1.round(6).tolist())
    if T_base_cam1 is not None:
        T_b = T_base_cam1[None] @ T_c1
        arrays["T_base_tool"] = T_b
        arrays["T_base_cam1"] = T_base_cam1
        doc["T_base_tool"] = T_b.round(6).tolist()
        doc["T_base_cam1"] = T_base_cam1.tolist()
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(out, buf.getvalue())
    atomic_write_text(out.with_suffix(".json"), json.dumps(doc, indent=1))
    return doc
