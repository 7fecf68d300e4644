"""Entry points for a real two-camera rig (no simulator): generate a stereo video, track the tool.

``dreamitate generate`` reads the two camera images and the rig. It applies the paper's
preprocessing to both: a centre crop to the model's aspect, then an INTER_AREA resize. It then
generates the 25-frame packed stereo video with a checkpoint and writes three files:

* ``video.mp4``: frame 0 = camera 1's input; frames ``1..split-1`` = camera 1; frames
  ``split..T-1`` = camera 2 (the paper's packing, 13 + 12);
* ``video.rig.json``: the rig at the model resolution (the intrinsics after the crop/resize);
* ``video.json``: the packing (``num_frames``, ``split``), the fps and the generation settings.

``dreamitate track`` reads that triple (or any packed video with a rig).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .camera import StereoRig, atomic_write_text, crop_resize_image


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


def generate_from_images(cam1: str, cam2: str, rig_path: str, checkpoint: str, out: str, size=(768, 448),
                         steps: int = 30, guidance: float = 1.0, seed: int = 0, fps: int = 6,
                         motion_bucket_id: int = 200, cond_aug: float = 0.02) -> dict:
    import jax

    from .data.video_io import write_video
    from .video import pipeline as pl

    rig = StereoRig.load(rig_path)
    im1, im2 = read_image_rgb(cam1), read_image_rgb(cam2)
    im1, im2, rig_m = prepare_stereo_pair(im1, im2, rig, size, sources=(cam1, cam2))
    ck = Path(checkpoint)
    if not ck.is_dir():
        raise ValueError(f"{ck}: checkpoint must be a folder (a diffusers SVD pipeline with unet/, vae/, image_encoder/)")
    cfg, params = pl.load_pipeline(str(ck))
    f = cfg.vae.downsample_factor
    if size[0] % f or size[1] % f:
        raise ValueError(f"size {size[0]}x{size[1]}: must be divisible by the VAE factor {f}")
    frames = pl.generate_jit(params, cfg, im1, im2, jax.random.PRNGKey(seed), num_steps=steps, guidance=guidance,
                             fps_id=fps, motion_bucket_id=motion_bucket_id, cond_aug=cond_aug)
    frames = np.asarray(frames)
    out = Path(out)
    if not np.all(np.isfinite(frames)):
        raise ValueError(f"{ck}: generation produced non-finite frames")
    write_video(out, frames, fps=fps)
    rig_m.save(out.with_suffix(".rig.json"))
    info = {"video": out.name, "rig": out.with_suffix(".rig.json").name, "num_frames": cfg.num_frames, "split": cfg.split,
            "fps": fps, "size": list(size), "steps": steps, "guidance": guidance, "seed": seed,
            "motion_bucket_id": motion_bucket_id, "cond_aug": cond_aug, "checkpoint": str(ck),
            "packing": "frame 0 = camera-1 input; frames 1..split-1 camera 1; frames split..T-1 camera 2"}
    atomic_write_text(out.with_suffix(".json"), json.dumps(info, indent=2))
    return info
