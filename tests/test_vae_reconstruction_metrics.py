"""experiments/vae_reconstruction.py's metrics against OpenCV and by hand."""
import importlib.util
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("vae_reconstruction", ROOT / "experiments" / "vae_reconstruction.py")
vr = importlib.util.module_from_spec(spec)
spec.loader.exec_module(vr)


def test_psnr_matches_opencv_and_masks():
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (2, 16, 24, 3), dtype=np.uint8)
    b = np.clip(a.astype(int) + rng.integers(-20, 21, a.shape), 0, 255).astype(np.uint8)
    want = cv2.PSNR(a.reshape(32, 24, 3), b.reshape(32, 24, 3))
    assert abs(vr.psnr(a, b) - want) < 1e-9
    m = np.zeros(a.shape, bool)
    m[:, 4:8, 4:12] = True
    d = (a[m].astype(float) - b[m]) ** 2
    assert abs(vr.psnr(a, b, m) - 10 * np.log10(255 ** 2 / d.mean())) < 1e-9
    assert vr.psnr(a, a) == float("inf") and np.isnan(vr.psnr(a, b, np.zeros(a.shape, bool)))


def test_mask_iou():
    x = np.zeros((4, 4), bool)
    y = np.zeros((4, 4), bool)
    x[:2] = True
    y[1:3] = True
    assert vr.mask_iou(x, y) == 4 / 12 and np.isnan(vr.mask_iou(x & False, y & False))
