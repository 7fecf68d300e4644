"""Detection on a synthetic scene with a known tool polygon, a skin-coloured hand blob and a shadow."""
import cv2
import numpy as np
import pytest

from dreamitate_jax.tracking.detect import DetectConfig, color_mask, detect_tool, detect_video, skin_mask

W, H = 200, 120
TOOL_RGB = (40, 70, 200)
SKIN = (224, 172, 140)
TOOL_POLY = np.array([[40, 50], [150, 30], [156, 46], [46, 68]], np.int32)


def _scene(skin_table=False):
    rng = np.random.default_rng(0)
    base = (160, 130, 100) if skin_table else (120, 125, 130)  # the first one is skin-coloured in YCrCb
    bg = np.clip(np.array(base)[None, None] + rng.normal(0, 3, (H, W, 3)), 0, 255).astype(np.uint8)
    img = bg.copy()
    cv2.fillPoly(img, [TOOL_POLY], TOOL_RGB)
    cv2.ellipse(img, (70, 58), (16, 12), 20, 0, 360, SKIN, -1)  # the hand holding the handle
    shadow = np.zeros((H, W), np.uint8)
    cv2.circle(shadow, (150, 95), 14, 1, -1)  # a cast shadow: darker, same chromaticity
    img[shadow > 0] = (img[shadow > 0] * 0.6).astype(np.uint8)
    tool = np.zeros((H, W), np.uint8)
    cv2.fillPoly(tool, [TOOL_POLY], 1)
    hand = np.zeros((H, W), np.uint8)
    cv2.ellipse(hand, (70, 58), (16, 12), 20, 0, 360, 1, -1)
    return img, bg, tool.astype(bool) & ~hand.astype(bool), hand.astype(bool)


def _iou(a, b):
    return (a & b).sum() / (a | b).sum()


def test_skin_thresholds_vs_bt601():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, (64, 64, 3)).astype(np.uint8)
    r, g, b = [img[..., k].astype(np.float64) for k in range(3)]
    y = 0.299 * r + 0.587 * g + 0.114 * b  # ITU-R BT.601, OpenCV's YCrCb scaling
    cr = (r - y) * 0.713 + 128
    cb = (b - y) * 0.564 + 128
    ref = (cr >= 133) & (cr <= 173) & (cb >= 77) & (cb <= 127)
    got = skin_mask(img)
    assert (got != ref).mean() < 0.01  # rounding at the box borders only
    assert skin_mask(np.array([[SKIN]], np.uint8))[0, 0]


@pytest.mark.parametrize("skin_table", [False, True])
def test_background_subtraction_skin_and_shadow(skin_table):
    img, bg, tool, hand = _scene(skin_table)
    d = detect_tool(img, bg)
    assert d.found
    band = cv2.dilate(hand.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0  # 4 px around the hand
    assert _iou(d.mask & ~band, tool & ~band) > 0.95
    assert (d.mask & ~tool).sum() <= 3  # nothing but tool
    assert d.ignore[tool & ~d.mask].all()  # tool pixels given up next to the hand are unknown, not background
    assert (d.mask & hand).sum() == 0  # the hand is removed ...
    assert d.ignore[hand].mean() > 0.95  # ... and marked unknown, not background
    assert d.mask[95, 150] == 0 and d.ignore[95, 150] == 0  # the shadow is background
    ys, xs = np.nonzero(tool)
    np.testing.assert_allclose(d.bbox, [xs.min() - 0.5, ys.min() - 0.5, xs.max() + 0.5, ys.max() + 0.5], atol=1.5)


def test_color_segmentation():
    img, bg, tool, hand = _scene()
    cm = color_mask(img, TOOL_RGB)
    assert _iou(cm, tool) > 0.95
    band = cv2.dilate(hand.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    d = detect_tool(img, None, tool_rgb=np.array(TOOL_RGB) / 255.0)  # no background at all
    assert d.found and _iou(d.mask & ~band, tool & ~band) > 0.95
    # a distractor of another colour in the foreground is rejected when the colour is given
    img2 = img.copy()
    cv2.rectangle(img2, (160, 80), (190, 110), (30, 200, 40), -1)
    d2 = detect_tool(img2, bg, tool_rgb=TOOL_RGB)
    assert _iou(d2.mask & ~band, tool & ~band) > 0.95 and d2.mask[95, 175] == 0 and d2.ignore[95, 175]


def test_a_tool_of_two_colours():
    """A tool with an accent (the scooper's lining), given as (K, 3) colours with its own first:
    the mask is the first colour's part; the accent's pixels are ``accent`` and unknown
    (``ignore``), never tool -- so is a new object of the accent's colour (a bowl the beans
    uncover); a distractor of neither colour is unknown but not accent; ``color_mask`` of
    several colours is the union of each one's; bad colour arrays are refused."""
    img, bg, tool, hand = _scene()
    ACCENT = (40, 190, 60)
    accent = np.zeros((H, W), np.uint8)
    cv2.fillPoly(accent, [np.array([[120, 36], [150, 30], [156, 46], [126, 52]], np.int32)], 1)
    accent = accent.astype(bool) & tool
    img[accent] = ACCENT  # green on the blue tool's end
    cv2.rectangle(img, (160, 80), (190, 110), (200, 40, 160), -1)  # a distractor of neither colour
    cv2.rectangle(img, (10, 90), (30, 110), ACCENT, -1)  # a new object of the accent's colour
    both = np.array([TOOL_RGB, ACCENT])
    cm = color_mask(img, both)
    np.testing.assert_array_equal(cm, color_mask(img, TOOL_RGB) | color_mask(img, both[1]))
    band = cv2.dilate(hand.astype(np.uint8), np.ones((9, 9), np.uint8)) > 0
    d = detect_tool(img, bg, tool_rgb=both / 255.0)  # floats in [0, 1] as well
    one = detect_tool(img, bg, tool_rgb=TOOL_RGB)
    np.testing.assert_array_equal(d.mask, one.mask)  # the silhouette is the first colour's
    assert d.found and _iou(d.mask & ~band, tool & ~accent & ~band) > 0.9 and d.mask[accent].mean() < 0.05
    core = cv2.erode(accent.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    assert d.accent[core].all() and (d.ignore | ~d.accent).all()  # accent pixels are unknown
    assert d.accent[95:106, 15:26].all() and not d.mask[90:111, 10:31].any()  # the new object
    assert d.ignore[95, 175] and not d.accent[95, 175]
    assert not one.accent.any()
    for bad in ([[1, 2]], np.zeros((0, 3)), [[300, 0, 0]], [[np.nan, 0, 0]]):
        with pytest.raises(ValueError, match="tool_rgb"):
            color_mask(img, bad)


def test_empty_scene_and_bad_input():
    img, bg, _, _ = _scene()
    masks, ignore, boxes, found, accent = detect_video(np.stack([bg, img, bg]))
    assert not accent.any()
    assert found.tolist() == [False, True, False]
    assert masks[0].sum() == 0
    with pytest.raises(ValueError, match="uint8"):
        detect_tool(img.astype(np.float32), bg)
    with pytest.raises(ValueError, match="background"):
        detect_tool(img, None)
    with pytest.raises(ValueError, match="differ"):
        detect_tool(img, bg[:10])
    assert DetectConfig().cr_range == (133, 173) and DetectConfig().cb_range == (77, 127)


def test_foreground_matches_the_per_pixel_formula_and_threads_change_nothing():
    """The foreground (changed and not a shadow) against the formula written per pixel over the
    whole image in float64, on random images with darkened (shadow-like) and recoloured patches;
    and a video detected on 1 and on 4 threads gives the same arrays."""
    from dreamitate_jax.tracking.detect import foreground_mask

    cfg = DetectConfig()
    rng = np.random.default_rng(0)
    for _ in range(10):
        bg = rng.integers(20, 256, (40, 50, 3), dtype=np.uint8)
        img = bg.astype(np.float64) * rng.uniform(0.3, 1.0, (40, 50, 1))  # shadows of every depth
        img[rng.uniform(size=(40, 50)) < 0.3] = rng.integers(0, 256, 3)  # changed colours
        img = np.clip(img + rng.integers(-3, 4, img.shape), 0, 255).astype(np.uint8)
        a, b = img.astype(np.float64), bg.astype(np.float64)
        sa, sb = a.sum(-1) + 1.0, b.sum(-1) + 1.0
        chroma = np.abs(a / sa[..., None] - b / sb[..., None]).max(-1)
        shadow = (sa / sb >= cfg.shadow_lo) & (sa / sb <= cfg.shadow_hi) & (chroma <= cfg.shadow_chroma)
        ref = (np.abs(a - b).max(-1) > cfg.diff_thresh) & ~shadow
        got = foreground_mask(img, bg, cfg)
        assert 0.05 < ref.mean() < 0.6 and shadow.mean() > 0.05
        # float32 against float64: only pixels on a threshold may differ
        assert np.mean(got != ref) < 1e-3, np.mean(got != ref)
    img, bg = _scene()[:2]
    frames = np.stack([bg, img, np.roll(img, 7, axis=1), np.roll(img, -5, axis=0)])
    one, four = detect_video(frames, workers=1), detect_video(frames, workers=4)
    assert all(np.array_equal(x, y) for x, y in zip(one, four))
    assert one[3][1:].all()


YELLOW = np.array([242, 217, 26])  # the pusher's colour
FACE_A = np.array([[40, 40], [120, 34], [121, 50], [41, 56]])  # slanted edges: rim pixels of every coverage


def _two_face_tool(shade, face_b, hand=None, s=4):
    """A yellow tool with a lit face ``FACE_A`` and a face ``face_b`` at ``shade`` of its colour on
    a dark grey table, optionally a skin-coloured hand ellipse ``(centre, axes)``, drawn at ``s``x
    and area-downscaled (so rim pixels are partly covered). Returns ``(img, bg, coverage of the
    tool, coverage of face_b, hand coverage)``, coverages per pixel from the ``s``x drawing."""
    big_bg = np.empty((H * s, W * s, 3), np.float64)
    big_bg[:] = (20, 20, 22)
    big = big_bg.copy()
    fa, fb = FACE_A * s, np.asarray(face_b) * s
    cv2.fillPoly(big, [fa], YELLOW.tolist())
    cv2.fillPoly(big, [fb], (YELLOW * shade).tolist())
    cov, cov_b, cov_h = (np.zeros((H * s, W * s)) for _ in range(3))
    cv2.fillPoly(cov, [fa, fb], 1.0)
    cv2.fillPoly(cov_b, [fb], 1.0)
    if hand is not None:
        (cx, cy), (ax, ay) = hand
        cv2.ellipse(big, (cx * s, cy * s), (ax * s, ay * s), 0, 0, 360, SKIN, -1)
        cv2.ellipse(cov_h, (cx * s, cy * s), (ax * s, ay * s), 0, 0, 360, 1.0, -1)
    down = lambda a: cv2.resize(a, (W, H), interpolation=cv2.INTER_AREA)
    img, bg = np.round(down(big)).astype(np.uint8), np.round(down(big_bg)).astype(np.uint8)
    return img, bg, down(cov), down(cov_b), down(cov_h)


def test_shaded_faces_of_a_warm_tool_and_its_rim():
    """A yellow tool (the pusher's colour) with a lit and a shaded face on a dark table, drawn at
    4x and area-downscaled (so its rim pixels are partly covered), held by a skin-coloured hand.
    The shaded face's colour lies inside the YCrCb skin box; it is tool all the same (same hue
    and saturation), so it is in the mask and not given up as unknown. The rim pixels covered
    less than half -- which changed, but fail the colour test -- are background, not unknown.
    Reference: the tool's coverage per pixel from the 4x OpenCV drawing."""
    img, bg, cov, cov_b, cov_h = _two_face_tool(0.45, [[41, 56], [121, 50], [118, 60], [44, 66]],
                                                hand=((150, 48), (22, 14)))  # the hand, off the tool's end
    hand = cov_h > 0
    assert skin_mask(np.round(YELLOW * 0.45)[None, None].astype(np.uint8))[0, 0]  # the premise
    d = detect_tool(img, bg, tool_rgb=tuple(YELLOW))
    ref = cov > 0.5  # (the shaded face's half-covered rim is as dark as a shadow: left out)
    assert _iou(d.mask, ref) > 0.97, _iou(d.mask, ref)
    assert d.mask[cov_b > 0.99].mean() > 0.97  # the shaded face (morphology rounds its corners)
    rim = (cov > 0) & (cov < 0.5)
    assert rim.sum() > 40 and not d.ignore[rim].any()  # the rim is background
    assert (d.mask & hand).sum() == 0 and d.ignore[hand & ~d.mask].mean() > 0.95  # the hand: unknown


def test_deep_shade_keeps_the_tools_saturation_a_mixed_rim_does_not():
    """A yellow tool whose far face is in deep shade (25% of its colour: below ``shade_frac``, as
    the pusher's paddle and the shaft's dark side are in MuJoCo's renders) on a dark grey table,
    drawn at 4x and area-downscaled. Shading scales RGB and keeps the saturation; a rim pixel
    mixed with the grey table loses it. So the deep face is tool (with ``deep_shade_frac`` off
    it is lost: background next to the mask, which shrinks the fitted silhouette), while rim
    pixels covered less than 30% -- of either face -- stay out. Reference: the 4x drawing's
    coverage per pixel."""
    img, bg, cov, cov_b, _ = _two_face_tool(0.25, [[41, 56], [121, 50], [118, 62], [44, 68]])
    cfg = DetectConfig()
    assert cfg.deep_shade_frac < 0.25 < cfg.shade_frac  # the premise: only the new rule admits the face
    d = detect_tool(img, bg, tool_rgb=tuple(YELLOW))
    inner_b = cov_b > 0.99
    assert inner_b.sum() > 300 and d.mask[inner_b].mean() > 0.97  # the deep face (morphology rounds corners)
    assert _iou(d.mask, cov > 0.5) > 0.95, _iou(d.mask, cov > 0.5)
    mixed = (cov > 0) & (cov < 0.3)
    assert mixed.sum() > 40 and not d.mask[mixed].any()  # rims covered less than 30%: out
    off = detect_tool(img, bg, tool_rgb=tuple(YELLOW), cfg=DetectConfig(deep_shade_frac=None))
    assert off.mask[inner_b].mean() < 0.3  # without the rule the deep face is lost
    # colour segmentation alone (no background) follows the same rule
    cm = color_mask(img, tuple(YELLOW))
    assert cm[inner_b].mean() > 0.97 and cm[(cov == 0)].mean() < 0.01


def test_the_foreground_crop_changes_nothing():
    """``detect_tool`` runs everything after the foreground test on the foreground's box grown by
    the morphology's reach; the result must be the whole frame's bit for bit: the synthetic
    scenes (with and without a tool colour, a skin-coloured table), a tool cut by the image's
    edge, two blobs far apart (one crop spans both), a frame changed everywhere, an unchanged
    frame, and coarser morphology."""
    img, bg, _, _ = _scene()
    img_s, bg_s, _, _ = _scene(skin_table=True)
    far = img.copy()
    far[5:20, 180:195] = TOOL_RGB  # a second blob in the far corner
    yellow, bg_y, _, _, _ = _two_face_tool(0.3, [[41, 56], [121, 50], [122, 60], [42, 66]], hand=((60, 50), (12, 9)))
    cases = [(img, bg), (img_s, bg_s), (np.roll(img, 150, axis=1), bg), (np.roll(img, -45, axis=0), bg),
             (far, bg), (yellow, bg_y), (255 - bg, bg), (bg.copy(), bg)]
    cfgs = [DetectConfig(), DetectConfig(open_px=7, close_px=9, skin_dilate=4, rim_px=2)]
    for cfg in cfgs:
        for k, (im, b) in enumerate(cases):
            for rgb in (None, TOOL_RGB, YELLOW):
                a = detect_tool(im, b, rgb, cfg)
                ref = detect_tool(im, b, rgb, cfg, crop=False)
                for name, x, y in zip(a._fields, a, ref):
                    assert np.array_equal(x, y), (k, rgb, name)
    # not vacuous: the tool is found, and the crop (clipped to the frame) is smaller than the frame
    from dreamitate_jax.tracking.detect import _reach, foreground_mask

    a = detect_tool(img, bg, TOOL_RGB)
    assert a.found and a.mask.sum() > 500
    x, y, w, h = cv2.boundingRect(foreground_mask(img, bg).view(np.uint8))
    r = _reach(DetectConfig())
    crop = (min(x + w + r, W) - max(x - r, 0)) * (min(y + h + r, H) - max(y - r, 0))
    assert crop < 0.85 * W * H, crop
