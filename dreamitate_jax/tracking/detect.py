"""Headless tool detection: the paper's initialisation (Appendix D / Sec. 4) without a person.

Pipeline for one RGB frame (``(H, W, 3) uint8``, **RGB** channel order) against the clip's first
frame (the empty scene; in a generated video, the input image):

1. **Foreground** by background subtraction: a pixel is foreground when its largest per-channel
   absolute difference to the background exceeds ``diff_thresh`` (0..255) -- unless it looks like
   a **shadow** (darker than the background by a factor in ``[shadow_lo, shadow_hi]`` with the
   chromaticity unchanged within ``shadow_chroma``), which cast shadows of the hand and tool are.
2. **Hand removal** by skin colour in YCrCb: ``Cr in [133, 173]`` and ``Cb in [77, 127]``
   (the classic Chai & Ngan skin box, OpenCV's YCrCb scaling 0..255), restricted to the
   foreground (wooden tables are skin-coloured), opened with a 3x3 kernel (drops the thin
   skin-coloured rims where an orange tool blends into the table) and dilated by
   ``skin_dilate`` pixels so the hand's own anti-aliased rim goes with it. With a chromatic
   tool colour given, a pixel of the tool's hue and saturation is not skin: the shaded faces of
   a warm-coloured tool (the yellow pusher's, at 45% of its brightness) fall inside the box.
3. **Colour segmentation** when the tool's RGB is known: pixels within ``hue_tol`` degrees of the
   tool's hue with saturation within ``sat_tol`` of it and value from ``min(v - val_tol,
   shade_frac * v)`` (faces in shade) to ``v + val_tol`` of the tool's value ``v``; darker,
   down to ``deep_shade_frac * v`` (faces in deep shade: the pusher's paddle and the dark side of
   its shaft render at 20-30% of its colour), only with a saturation within
   ``deep_shade_sat_tol`` of the tool's -- shading scales RGB and keeps the saturation, while a
   rim pixel mixed with a grey or dark table loses it, so a deep-shaded face is told from a
   partly covered rim (for an achromatic tool, saturation < 0.25 -- hue is meaningless -- only
   value and low saturation are tested). The tool mask is then foreground AND colour (AND NOT
   skin, unless the tool itself is skin-coloured). A tool with parts of other colours (the
   two-tone scooper's lining) is given as ``(K, 3)`` colours, its own first: the mask is the first
   colour's; changed pixels of the others are the tool's *accent* -- unknown for the
   silhouette (a bowl of the lining's colour, uncovered as the beans leave it, must not become
   tool) but evidence for a colour check (:mod:`.track`'s ``color_select``).
4. **Morphological clean-up** (opening then closing with elliptical kernels of diameter
   ``open_px`` / ``close_px``),
   **largest connected component**, plus any other component at least ``keep_frac`` of its area
   or touching the hand (the hand often cuts the tool in two).

Outputs a :class:`Detection` with the tool mask, an *ignore* mask (foreground that is not tool:
the hand and other moving things -- unknown for render-and-compare, neither tool nor
background; accent pixels are in it too), the accent mask, the tool's box and a found flag. The
tool's own rim -- changed pixels within ``rim_px`` of the mask that fail the pixel test (covered by less than about half) -- is
background, not unknown: unknown pixels around the mask let the fitted silhouette grow for free
(at 192x112 the tracked pusher sat ~2 mm closer to the cameras than the truth).
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import NamedTuple, Optional, Sequence

import cv2
import numpy as np

__all__ = ["DetectConfig", "Detection", "skin_mask", "color_mask", "foreground_mask", "detect_tool",
           "detect_video", "tool_colours"]


@dataclass(frozen=True)
class DetectConfig:
    diff_thresh: int = 30
    shadow_lo: float = 0.35
    shadow_hi: float = 0.92
    shadow_chroma: float = 0.04
    cr_range: tuple = (133, 173)
    cb_range: tuple = (77, 127)
    skin_dilate: int = 2
    hue_tol: float = 20.0
    sat_tol: float = 0.35
    val_tol: float = 0.45
    shade_frac: Optional[float] = 0.35
    deep_shade_frac: Optional[float] = 0.15
    deep_shade_sat_tol: float = 0.1
    rim_px: int = 1
    open_px: int = 3
    close_px: int = 5
    keep_frac: float = 0.2
    min_area: int = 30


class Detection(NamedTuple):
    """``mask (H, W) bool`` tool pixels; ``ignore (H, W) bool`` non-tool foreground (hand etc.);
    ``bbox (4,) float32 = (u0, v0, u1, v1)`` of the mask in the camera convention's continuous
    coordinates (pixel ``c`` spans ``[c - 0.5, c + 0.5]``); ``found`` whether a tool blob of at
    least ``min_area`` pixels was seen; ``accent (H, W) bool`` pixels of the tool's other colours
    (a subset of ``ignore``; all False for a one-colour tool)."""

    mask: np.ndarray
    ignore: np.ndarray
    bbox: np.ndarray
    found: bool
    accent: np.ndarray


def _check_image(img, name: str) -> np.ndarray:
    img = np.asarray(img)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"{name}: expected an (H, W, 3) uint8 RGB image, got {img.shape} {img.dtype}")
    return img


def skin_mask(img, cfg: DetectConfig = DetectConfig()) -> np.ndarray:
    """``(H, W) bool`` skin pixels of an RGB uint8 image by the YCrCb box of ``cfg``."""
    ycc = cv2.cvtColor(_check_image(img, "skin_mask image"), cv2.COLOR_RGB2YCrCb)
    cr, cb = ycc[..., 1], ycc[..., 2]
    return (cr >= cfg.cr_range[0]) & (cr <= cfg.cr_range[1]) & (cb >= cfg.cb_range[0]) & (cb <= cfg.cb_range[1])


def _rgb_to_hsv01(rgb) -> np.ndarray:
    """RGB uint8 ``(..., 3)`` -> HSV with H in degrees [0, 360), S and V in [0, 1] (cv2 float path)."""
    a = np.asarray(rgb, np.float32).reshape(-1, 1, 3) / 255.0
    hsv = cv2.cvtColor(a, cv2.COLOR_RGB2HSV)  # float input: H in [0, 360], S, V in [0, 1]
    return hsv.reshape(np.shape(rgb)[:-1] + (3,))


def tool_colours(tool_rgb) -> np.ndarray:
    """``(K, 3) float64`` in 0..255 of a tool's colour ``(3,)`` or colours ``(K, 3)`` (a tool with
    accents: the two-tone scooper's lining), given in 0..255 or all as floats in [0, 1]."""
    c = np.asarray(tool_rgb, np.float64)
    if c.ndim == 1:
        c = c[None]
    if c.ndim != 2 or c.shape[1] != 3 or len(c) == 0:
        raise ValueError(f"tool_rgb: expected an RGB triple or (K, 3) colours, got shape {np.shape(tool_rgb)}")
    if not np.all(np.isfinite(c)) or c.min() < 0 or c.max() > 255:
        raise ValueError(f"tool_rgb: colours must be finite, in 0..255 or [0, 1]; got {c.tolist()}")
    return c * 255.0 if c.max() <= 1.0 else c


def _hue_sat_match(hsv, tool_hsv, cfg: DetectConfig) -> np.ndarray:
    """The hue and saturation half of :func:`color_mask` (a chromatic tool only): what shading,
    which scales a surface's RGB, leaves alone."""
    th, ts, _ = tool_hsv
    dh = np.abs(hsv[..., 0] - th)
    dh = np.minimum(dh, 360.0 - dh)
    s = hsv[..., 1]
    return (dh <= cfg.hue_tol) & (np.abs(s - ts) <= cfg.sat_tol) & (s >= 0.15)


def color_mask(img, tool_rgb, cfg: DetectConfig = DetectConfig(), hsv=None) -> np.ndarray:
    """``(H, W) bool`` pixels whose HSV colour is near ``tool_rgb`` -- one colour ``(3,)`` or any
    of several ``(K, 3)`` (0..255 or floats in [0, 1]); ``hsv``: the image's
    :func:`_rgb_to_hsv01`, when the caller has it already."""
    img = _check_image(img, "color_mask image")
    hsv = _rgb_to_hsv01(img) if hsv is None else hsv
    s, v = hsv[..., 1], hsv[..., 2]
    out = np.zeros(img.shape[:2], bool)
    for c in tool_colours(tool_rgb):
        th, ts, tv = _rgb_to_hsv01(c.astype(np.float32))
        if ts < 0.25:  # achromatic colour: hue undefined
            out |= (np.abs(v - tv) <= cfg.val_tol) & (s <= max(0.25, ts + 0.15))
            continue
        lo = tv - cfg.val_tol if cfg.shade_frac is None else min(tv - cfg.val_tol, cfg.shade_frac * tv)
        hs = _hue_sat_match(hsv, (th, ts, tv), cfg)
        out |= hs & (v >= lo) & (v <= tv + cfg.val_tol)
        if cfg.deep_shade_frac is not None:
            out |= hs & (v >= cfg.deep_shade_frac * tv) & (v < lo) & (s >= ts - cfg.deep_shade_sat_tol)
    return out


def foreground_mask(img, background, cfg: DetectConfig = DetectConfig()) -> np.ndarray:
    """``(H, W) bool`` pixels that differ from ``background`` and are not shadows of it."""
    img = _check_image(img, "foreground image")
    bg = _check_image(background, "background image")
    if img.shape != bg.shape:
        raise ValueError(f"foreground: image {img.shape} and background {bg.shape} differ in shape")
    d = cv2.absdiff(img, bg)
    diff = np.maximum(np.maximum(d[..., 0], d[..., 1]), d[..., 2]) > cfg.diff_thresh
    # the shadow test only where the image changed (a few % of the pixels), channels first:
    # numpy's sums and maxima over a trailing axis of 3 were 3x slower (the same values)
    idx = np.flatnonzero(diff)
    a = img.reshape(-1, 3)[idx].astype(np.float32).T  # (3, N)
    b = bg.reshape(-1, 3)[idx].astype(np.float32).T
    sa, sb = a[0] + a[1] + a[2] + 1.0, b[0] + b[1] + b[2] + 1.0
    ratio = sa / sb
    c = np.abs(a / sa - b / sb)
    chroma = np.maximum(np.maximum(c[0], c[1]), c[2])
    shadow = (ratio >= cfg.shadow_lo) & (ratio <= cfg.shadow_hi) & (chroma <= cfg.shadow_chroma)
    out = diff.reshape(-1).copy()
    out[idx[shadow]] = False
    return out.reshape(diff.shape)


def _kernel(px: int):
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1)) if px > 0 else None


def _reach(cfg: DetectConfig) -> int:
    """How far (px) any output of :func:`_detect_in` can lie from the foreground, plus how far
    any of its morphological steps looks: a crop this much larger than the foreground's box
    gives exactly the whole frame's result (every mask is empty outside the foreground's box
    grown by the dilations, and no erosion near the crop's edge then sees a set pixel)."""
    grow = 2 + max(cfg.skin_dilate, 0) + 2 + max(cfg.rim_px, 0)  # skin: open, dilate; near-hand; rim
    look = 2 * max(cfg.open_px // 2, 1) + 2 * (cfg.close_px // 2) + 2 * 1  # opening, closing, skin opening
    return 2 * (grow + look) + 2


def detect_tool(img, background=None, tool_rgb: Optional[Sequence[float]] = None,
                cfg: DetectConfig = DetectConfig(), crop: bool = True) -> Detection:
    """Detect the tool in ``img (H, W, 3) uint8 RGB`` (see the module docstring).

    ``background`` is the empty scene (``None``: colour segmentation only, needs ``tool_rgb``).
    With a background, everything after the foreground test runs on the foreground's bounding
    box grown by :func:`_reach` (``crop``; the result is the same as on the whole frame, which
    ``crop=False`` computes: the tool and the hand are a small part of a 768x448 frame).
    """
    img = _check_image(img, "detect_tool image")
    if background is None and tool_rgb is None:
        raise ValueError("detect_tool: needs a background image, a tool_rgb, or both")
    H, W = img.shape[:2]
    if background is None:
        return _detect_in(img, None, tool_rgb, cfg)
    fg = foreground_mask(img, background, cfg)
    if not crop:
        return _detect_in(img, fg, tool_rgb, cfg)
    x, y, w, h = cv2.boundingRect(fg.view(np.uint8))
    if w == 0:  # nothing changed: nothing found
        z = np.zeros((H, W), bool)
        return Detection(mask=z, ignore=z.copy(), bbox=_centre_box(W, H), found=False, accent=z.copy())
    r = _reach(cfg)
    x0, y0, x1, y1 = max(x - r, 0), max(y - r, 0), min(x + w + r, W), min(y + h + r, H)
    d = _detect_in(np.ascontiguousarray(img[y0:y1, x0:x1]), np.ascontiguousarray(fg[y0:y1, x0:x1]), tool_rgb, cfg)

    def paste(m):
        out = np.zeros((H, W), bool)
        out[y0:y1, x0:x1] = m
        return out

    bbox = d.bbox + np.array([x0, y0, x0, y0], np.float32) if d.found else _centre_box(W, H)
    return Detection(mask=paste(d.mask), ignore=paste(d.ignore), bbox=bbox, found=d.found, accent=paste(d.accent))


def _centre_box(W: int, H: int) -> np.ndarray:
    return np.array([W / 2 - 0.5, H / 2 - 0.5, W / 2 + 0.5, H / 2 + 0.5], np.float32)


def _detect_in(img, fg, tool_rgb, cfg: DetectConfig) -> Detection:
    """:func:`detect_tool` after the foreground test: ``fg`` its mask, or None without a
    background (every pixel a candidate)."""
    H, W = img.shape[:2]
    cand = np.ones((H, W), bool) if fg is None else fg.copy()
    skin = skin_mask(img, cfg)
    if fg is not None:
        skin &= fg  # only moving skin is a hand (wooden tables are skin-coloured too)
    hsv = None
    colours = None if tool_rgb is None else tool_colours(tool_rgb)
    if colours is not None:
        hsv = _rgb_to_hsv01(img)
        for c in colours:
            thsv = _rgb_to_hsv01(c.astype(np.float32))
            if thsv[1] < 0.25:
                continue
            # the shaded faces of a warm-coloured tool (a yellow one's darker faces) fall inside the
            # YCrCb skin box; a pixel with the tool's hue and saturation is tool, not hand (a 192x112
            # render of the yellow pusher lost its paddle and shaft to the skin mask otherwise)
            idx = np.flatnonzero(skin)  # (few pixels: only these are tested)
            skin.flat[idx[_hue_sat_match(hsv.reshape(-1, 3)[idx], thsv, cfg)]] = False
    # opening drops thin skin-coloured rims (anti-aliased edges of orange/red tools)
    skin = cv2.morphologyEx(skin.astype(np.uint8), cv2.MORPH_OPEN, _kernel(1)) > 0
    if cfg.skin_dilate > 0:
        skin = cv2.dilate(skin.astype(np.uint8), _kernel(cfg.skin_dilate)) > 0
    remove_skin = True
    if colours is not None:
        c8 = np.clip(np.round(colours[:1]), 0, 255).astype(np.uint8).reshape(1, 1, 3)
        remove_skin = not bool(skin_mask(c8, cfg)[0, 0])  # a skin-coloured tool: keep skin
        cand &= color_mask(img, colours[0], cfg, hsv)
    if remove_skin:
        cand &= ~skin
    m = cand.astype(np.uint8)
    pixel_test = cand  # before the clean-up
    if cfg.open_px > 0:
        m = cv2.morphologyEx(m, cv2.MORPH_OPEN, _kernel(max(cfg.open_px // 2, 1)))
    if cfg.close_px > 0:
        m = cv2.morphologyEx(m, cv2.MORPH_CLOSE, _kernel(cfg.close_px // 2))
    if remove_skin:
        m &= ~skin  # closing must not grow the tool back into the hand
    n, labels, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        mask = np.zeros((H, W), bool)
    else:
        areas = stats[1:, cv2.CC_STAT_AREA]
        big = areas.max()
        keep = (areas >= cfg.keep_frac * big) & (areas >= cfg.min_area)
        if remove_skin and skin.any():
            # pieces of the tool that the hand cut off touch the hand: keep them too
            near_hand = cv2.dilate(skin.astype(np.uint8), _kernel(2)) > 0
            touching = np.zeros(n, bool)
            touching[np.unique(labels[near_hand])] = True
            keep |= touching[1:] & (areas >= cfg.min_area)
        lut = np.zeros(n, bool)
        lut[1:] = keep
        mask = lut[labels]
    m8 = mask.view(np.uint8)
    found = cv2.countNonZero(m8) >= cfg.min_area
    accent = np.zeros((H, W), bool)
    if colours is not None and len(colours) > 1:
        accent = color_mask(img, colours[1:], cfg, hsv) & ~mask
        if fg is not None:
            accent &= fg
        if remove_skin:
            accent &= ~skin
    if fg is not None:
        ignore = fg & ~mask
        if cfg.rim_px > 0 and found:
            # the tool's own anti-aliased rim -- pixels next to the mask that changed but fail the
            # pixel test (partly covered: mixed with the table) -- is background, not unknown: left
            # unknown, it let the fitted silhouette grow outwards for free
            rim = (cv2.dilate(m8, np.ones((2 * cfg.rim_px + 1,) * 2, np.uint8)) > 0) & ~mask & ~pixel_test
            ignore &= ~(rim & ~skin & ~accent) if remove_skin else ~(rim & ~accent)
    else:
        ignore = skin & ~mask if remove_skin else np.zeros((H, W), bool)
    if remove_skin:
        ignore |= skin & ~mask  # the hand occludes: unknown, not background
    ignore |= accent
    if found:
        x, y, w, h = cv2.boundingRect(m8)  # of the nonzero pixels
        bbox = np.array([x - 0.5, y - 0.5, x + w - 0.5, y + h - 0.5], np.float32)
    else:
        bbox = _centre_box(W, H)
    return Detection(mask=mask, ignore=ignore, bbox=bbox, found=found, accent=accent)


def detect_video(frames, background=None, tool_rgb=None, cfg: DetectConfig = DetectConfig(),
                 workers: Optional[int] = None):
    """:func:`detect_tool` on every frame of ``frames (T, H, W, 3) uint8``; ``background`` defaults
    to ``frames[0]``. Returns a :class:`Detection` of the frames' stacked ``mask (T,H,W), ignore
    (T,H,W), bbox (T,4), found (T,), accent (T,H,W)``.
    Frames are detected on ``workers`` threads (default: up to 8, one per core; OpenCV and most
    of numpy release the GIL); the result does not depend on it."""
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8:
        raise ValueError(f"detect_video: frames must be (T, H, W, 3) uint8, got {frames.shape} {frames.dtype}")
    if background is None:
        background = frames[0]
    n = min(len(frames), workers if workers is not None else min(8, os.cpu_count() or 1))
    if n > 1:
        with ThreadPoolExecutor(n) as ex:
            dets = list(ex.map(lambda f: detect_tool(f, background, tool_rgb, cfg), frames))
    else:
        dets = [detect_tool(f, background, tool_rgb, cfg) for f in frames]
    return Detection(*(np.stack([d[i] for d in dets]) for i in range(len(Detection._fields))))
