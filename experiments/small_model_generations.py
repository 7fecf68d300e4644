"""How well the small video model's dreams end where the demonstrator's tool ended (P5).

For each held-out push-shape test episode (``dreamitate collect --split test``), the model
generates a stereo video from the episode's first frames (camera 1 and 2, the loader's exact
preprocessing); the tool is tracked in the generated video with the P6 tracker; the last frame
with a valid track gives the dreamed tool's final position, which is compared with the
demonstrator's tool at that time (``tool_poses.npz``, world frame). A scene counts as a hit
when the two are within ``--radius`` (2 cm). Scenes whose dream cannot be tracked (no valid
frame) count as misses and are listed. Writes ``OUT/generations.json`` and a PNG strip of the
first ``--strips`` generated stereo videos (row pairs: camera 1, camera 2; first column the
conditioning image).

    python experiments/small_model_generations.py --checkpoint assets/checkpoints/push_shape_small \\
        --data data/push_test --n 32 --out out/p5_generations

``--data`` may also be the training episodes: the same measure on training clips (a multi-step
episode gives one clip per recorded step) says how well the model fits what it saw, beside the
test split's held-out shapes. A clip is compared at its last frame where the dream's tool is
tracked and the demonstrator's tool is in the scene (it is parked out of view between steps).

The same measurement on two references that need no UNet, to tell where a miss comes from:
``--source real`` tracks the test clips themselves (as the loader packs them at the model's size:
the ceiling the tracker allows), ``--source vae --checkpoint VAE_PACK`` tracks their round trip
through a VAE (train_small_push.py's ``OUT/vae`` or a whole pack: the ceiling any UNet on that
VAE can reach, since the UNet's output goes through the same decoder).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _finite_or_none(x) -> float | None:
    """Strict JSON has no Infinity."""
    return float(x) if np.isfinite(x) else None


def _vae_round_trip(cfg, vae_params, frames: np.ndarray, batch: int) -> np.ndarray:
    """``frames (N, T, h, w, 3) uint8`` through the pack's VAE (``vae.reconstruct_uint8``), ``batch`` clips at a time."""
    import jax
    import jax.numpy as jnp

    from dreamitate_jax.video import vae as V

    vp = jax.tree_util.tree_map(jnp.asarray, vae_params)
    recon = jax.jit(V.reconstruct_uint8, static_argnums=(1, 3))
    return np.concatenate([np.asarray(recon(vp, cfg.vae, jnp.asarray(frames[i:i + batch]), cfg.decode_chunk))
                           for i in range(0, len(frames), batch)])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--checkpoint", default=None, help="model pack (--source generate) or a pack with a VAE (--source vae)")
    p.add_argument("--source", choices=("generate", "vae", "real"), default="generate",
                   help="what is tracked: the model's dreams, the VAE round trip of the test clips, or the clips")
    p.add_argument("--size", default="192x112", help="clip size WxH for --source real")
    p.add_argument("--data", required=True, help="test episodes")
    p.add_argument("--n", type=int, default=32)
    p.add_argument("--out", required=True)
    p.add_argument("--radius", type=float, default=0.02, help="hit radius (m)")
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--strips", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--guidance", type=float, default=1.0,
                   help="constant classifier-free guidance scale (1.0: no unconditional pass; the released "
                        "Dreamitate code samples with 2.0). Constant, not SVD's per-frame ramp: the stereo "
                        "clip's frames are camera 1 then camera 2, so a ramp would guide the views unequally")
    p.add_argument("--noise-scale", type=float, default=1.0,
                   help="scale of the sampler's initial noise (1.0: the pipeline's own draw, exactly; below 1: "
                        "a lower-temperature sample, fewer and more typical pushes)")
    a = p.parse_args(argv)
    from dreamitate_jax.jaxcache import enable_compilation_cache

    enable_compilation_cache()  # the tracker compiles for ~1 min on a CPU; reruns load it

    import cv2
    import jax

    from dreamitate_jax.camera import atomic_write_text
    from dreamitate_jax.data import episode as ep
    from dreamitate_jax.data.clips import task_spec
    from dreamitate_jax.data.loader import ClipLoader
    from dreamitate_jax.policy import dreamitate as dp
    from dreamitate_jax.sim import tools
    from dreamitate_jax.sim.demonstrator import PARK_POS
    from dreamitate_jax.tracking.mesh import load_mesh
    from dreamitate_jax.video import modelpack as MP
    from dreamitate_jax.video import pipeline as P
    from dreamitate_jax.video.train_cli import _strip

    if not np.isfinite(a.guidance):
        raise ValueError(f"--guidance: expected a finite scale, got {a.guidance}")
    if not (np.isfinite(a.noise_scale) and a.noise_scale > 0):
        raise ValueError(f"--noise-scale: expected a positive scale, got {a.noise_scale}")
    if a.source != "real" and not a.checkpoint:
        raise ValueError(f"--source {a.source} needs --checkpoint")
    if a.source == "generate":
        cfg, params, info = MP.load_model(a.checkpoint)
        w, h, s = int(info["width"]), int(info["height"]), cfg.split
    elif a.source == "vae":
        cfg, params, info = MP.load_pack(a.checkpoint)
        if "vae" not in params:
            raise ValueError(f"{a.checkpoint}: the pack holds no VAE (parts {sorted(params)})")
        w, h, s = int(info.get("width", 192)), int(info.get("height", 112)), cfg.split
    else:
        try:
            w, h = (int(v) for v in a.size.lower().split("x"))
        except ValueError:
            raise ValueError(f"--size: expected WxH, got {a.size!r}") from None
        cfg, info, s = None, {}, P.PipelineConfig.split  # the packed clip's layout (camera 1: frames 0..s-1)
    listing = ep.list_episodes(a.data)
    paths = listing.complete[: a.n]
    if len(paths) < a.n:
        print(f"warning: only {len(paths)} complete episodes in {a.data}", flush=True)
    loader = ClipLoader(paths, width=w, height=h, batch_size=len(paths), seed=0, spec=task_spec("push_shape"),
                        shuffle=False, workers=4, success_only=False)
    arr = loader.make_batch(0).arrays
    # a multi-step episode (collect --steps K) holds one clip per recorded step: clip i of the
    # batch comes from episode episode_index[i], starting at clip_starts[clip_index[i]]
    clip_eps = [Path(loader.infos[int(k)].path) for k in arr["episode_index"]]
    clip_start_s = [float(loader.clips[int(c)][1]) for c in arr["clip_index"]]
    loader.close()
    cond = arr["cond_images"]  # (N, 2, h, w, 3)
    t0 = time.time()
    if a.source == "real":
        vids = np.asarray(arr["frames"])
    elif a.source == "vae":
        vids = _vae_round_trip(cfg, params["vae"], np.asarray(arr["frames"]), a.batch)
    else:
        vids = []
        for i in range(0, len(paths), a.batch):
            key = jax.random.fold_in(jax.random.PRNGKey(a.seed), i)
            c1, c2 = cond[i:i + a.batch, 0], cond[i:i + a.batch, 1]
            noise = None
            if a.noise_scale != 1.0:  # the pipeline's own draw (its key split), scaled
                f = cfg.vae.downsample_factor
                shape = (len(c1), cfg.num_frames, h // f, w // f, cfg.vae.latent_channels)
                noise = a.noise_scale * jax.random.normal(jax.random.split(key)[1], shape, jax.numpy.float32)
            v = P.generate_jit(params, cfg, c1, c2, key,
                               num_steps=int(info.get("num_steps", 30)), fps_id=int(info["fps_id"]),
                               motion_bucket_id=int(info["motion_bucket_id"]), guidance=a.guidance, noise=noise)
            vids.append(np.asarray(jax.device_get(v)))
        vids = np.concatenate(vids)
    gen_s = time.time() - t0

    # the policy's tracker (settings for frames of this size)
    track = dp.make_track_fn(load_mesh(tools.tool_mesh_path("pusher"), "m"), dp.tool_rgb("pusher"), size=(w, h), tool="pusher")
    rows, t1 = [], time.time()
    for i, path in enumerate(clip_eps):
        e = ep.read_episode(path)
        rig = e.rig.crop_resize(w, h)
        vid = vids[i]
        f1 = np.concatenate([vid[:1], vid[1:s]])  # frame 0 = the scene (background)
        f2 = np.concatenate([cond[i, 1][None], vid[s:]])
        tr = track(f1, f2, rig, f1[0], f2[0])
        valid = np.asarray(tr.valid)[1:]
        idx = arr["source_index"][i, 1:s]  # source frame of each tracked step
        T_w_c1 = np.asarray(rig.T_world_cam1)
        row = dict(episode=path.name, clip_start_s=clip_start_s[i], valid_frames=int(valid.sum()))
        # the demonstrator's tool in the scene at that frame: in a multi-step episode it is parked
        # (PARK_POS, 5 m up) between steps, so a clip's last frames may have no reference
        demo_T = e.tool_poses.T_world_tool[np.asarray(idx, int), 0]
        present = demo_T[:, 2, 3] < PARK_POS[2] - 1.0
        row["demo_frames"] = int(present.sum())
        if (valid & present).any():
            k = int(np.nonzero(valid & present)[0][-1])
            T_dream = T_w_c1 @ np.asarray(tr.T_cam1_tool)[1 + k]
            T_demo = demo_T[k]
            row.update(dist_m=float(np.linalg.norm(T_dream[:3, 3] - T_demo[:3, 3])), frame=int(1 + k),
                       dream_xyz=[round(float(x), 4) for x in T_dream[:3, 3]],
                       demo_xyz=[round(float(x), 4) for x in T_demo[:3, 3]])
        row["hit"] = bool(row.get("dist_m", np.inf) <= a.radius)
        rows.append(row)
    track_s = time.time() - t1
    hits = sum(r["hit"] for r in rows)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    tracked = [r["dist_m"] for r in rows if "dist_m" in r]
    res = dict(source=a.source, checkpoint=None if a.checkpoint is None else str(a.checkpoint), n=len(rows), radius_m=a.radius,
               guidance=a.guidance if a.source == "generate" else None,
               noise_scale=a.noise_scale if a.source == "generate" else None, hit_fraction=hits / max(len(rows), 1),
               untracked=[r["episode"] for r in rows if r["valid_frames"] == 0],
               # an untracked dream counts as infinitely far; a median past them is written as null
               median_dist_m=_finite_or_none(np.median([r.get("dist_m", np.inf) for r in rows])) if rows else None,
               median_dist_tracked_m=_finite_or_none(np.median(tracked)) if tracked else None,
               generate_s=round(gen_s, 2), track_s=round(track_s, 2), device=jax.devices()[0].device_kind,
               per_episode=rows)
    atomic_write_text(out / "generations.json", json.dumps(res, indent=1))
    strips = [_strip(cond[i], vids[i], s) for i in range(min(a.strips, len(rows)))]
    if strips:
        img = np.concatenate([np.pad(st, ((0, 6), (0, 0), (0, 0))) for st in strips])
        tmp = out / ".generations.tmp.png"
        cv2.imwrite(str(tmp), img[..., ::-1])
        tmp.replace(out / "generations.png")
    print(json.dumps({k: v for k, v in res.items() if k != "per_episode"}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
