"""How well a trained small VAE reconstructs held-out push-shape clips (the P5 VAE stage).

The UNet can only dream what the frozen VAE can decode, and the tracker needs the tool's thin
outline: so besides the whole-frame PSNR this reports the PSNR inside the tool's own pixels
(the tool's colour segmentation of the *input* frame, dilated by 2 px) and the IoU of the
tool's colour mask in the input and in the reconstruction. Clips come from test episodes
through the training loader's exact preprocessing (packed 25-frame stereo clips); each is
encoded to the posterior mean and decoded with the pipeline's decode chunk.

    python experiments/vae_reconstruction.py --vae runs/push_small/vae --data data/push_test \\
        --clips 16 --out out/vae_check

Writes ``OUT/vae_reconstruction.json`` (per clip and overall) and ``OUT/vae_strip.png`` (input
rows above reconstruction rows, camera 1 then camera 2, every other frame).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def psnr(a, b, mask=None) -> float:
    """PSNR in dB of two uint8 images / stacks (peak 255), optionally over ``mask`` pixels only."""
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2
    if mask is not None:
        m = np.asarray(mask, bool)
        if not m.any():
            return float("nan")
        d = d[m]
    mse = float(np.mean(d))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0 ** 2 / mse)


def mask_iou(a, b) -> float:
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    u = np.logical_or(a, b).sum()
    return float("nan") if u == 0 else float(np.logical_and(a, b).sum() / u)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--vae", required=True, help="a model pack holding the VAE (train_small_push.py's OUT/vae, or a full pack)")
    p.add_argument("--data", required=True, help="held-out episodes (dreamitate collect --split test)")
    p.add_argument("--clips", type=int, default=16)
    p.add_argument("--out", required=True)
    p.add_argument("--tool", default="pusher")
    p.add_argument("--batch", type=int, default=4)
    a = p.parse_args(argv)

    import cv2
    import jax
    import jax.numpy as jnp

    from dreamitate_jax.camera import atomic_write_bytes, atomic_write_text
    from dreamitate_jax.data.clips import task_spec
    from dreamitate_jax.data.loader import ClipLoader
    from dreamitate_jax.policy import dreamitate as dp
    from dreamitate_jax.tracking.detect import color_mask
    from dreamitate_jax.video import modelpack as MP
    from dreamitate_jax.video import train_cli
    from dreamitate_jax.video import vae as V

    if a.clips < 1 or a.batch < 1:
        raise ValueError("--clips and --batch must be >= 1")
    pcfg, params, info = MP.load_pack(a.vae)
    if "vae" not in params:
        raise ValueError(f"{a.vae}: the pack holds no VAE (parts {sorted(params)})")
    vcfg, vp = pcfg.vae, jax.tree_util.tree_map(jnp.asarray, params["vae"])
    W, H = int(info.get("width", 192)), int(info.get("height", 112))
    episodes, _ = train_cli._select_episodes(a.data, "all")
    spec = task_spec("push_shape")
    loader = ClipLoader(episodes, width=W, height=H, batch_size=a.batch, seed=0, spec=spec,
                        max_steps=(a.clips + a.batch - 1) // a.batch, workers=2, prefetch=2, shuffle=False)

    recon_jit = jax.jit(V.reconstruct_uint8, static_argnums=(1, 3))
    recon = lambda frames: recon_jit(vp, vcfg, frames, pcfg.decode_chunk)

    rgb = dp.tool_rgb(a.tool)
    kernel = np.ones((5, 5), np.uint8)
    rows, t0, first = [], time.time(), None
    try:
        for batch in loader:
            fr = np.asarray(batch.arrays["frames"])
            out = np.asarray(recon(jnp.asarray(fr)))
            for x, y in zip(fr, out):
                if len(rows) >= a.clips:
                    break
                m_in = np.stack([color_mask(f, rgb) for f in x])
                m_out = np.stack([color_mask(f, rgb) for f in y])
                near = np.stack([cv2.dilate(m.astype(np.uint8), kernel) > 0 for m in m_in])
                rows.append(dict(psnr=psnr(x, y), psnr_tool=psnr(x, y, np.repeat(near[..., None], 3, -1)),
                                 tool_px=int(m_in.sum()), tool_iou=mask_iou(m_in, m_out)))
                if first is None:
                    first = (x, y)
            if len(rows) >= a.clips:
                break
    finally:
        loader.close()
    if not rows:
        raise ValueError(f"{a.data}: no clips")
    fin = lambda k: [r[k] for r in rows if np.isfinite(r[k])]
    summary = dict(vae=str(a.vae), data=str(a.data), clips=len(rows), width=W, height=H,
                   vae_steps=info.get("vae_steps"), train_psnr=info.get("vae_psnr"),
                   psnr_mean=float(np.mean(fin("psnr"))), psnr_tool_mean=float(np.mean(fin("psnr_tool"))) if fin("psnr_tool") else None,
                   tool_iou_mean=float(np.mean(fin("tool_iou"))) if fin("tool_iou") else None,
                   seconds=time.time() - t0, per_clip=rows)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    x, y = first
    split = pcfg.split
    sel = lambda v: np.concatenate([v[:split:2], v[split::2]], 0)
    strip = np.concatenate([np.concatenate(list(sel(x)), 1), np.concatenate(list(sel(y)), 1)], 0)
    ok, png = cv2.imencode(".png", np.ascontiguousarray(strip[..., ::-1]))
    if not ok:
        raise ValueError(f"{out}: cannot encode the PNG strip")
    atomic_write_bytes(out / "vae_strip.png", png.tobytes())
    atomic_write_text(out / "vae_reconstruction.json", json.dumps(summary, indent=1))
    print(json.dumps({k: v for k, v in summary.items() if k != "per_clip"}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
