"""Train-step benchmark: our JAX step vs diffusers + PyTorch doing the same step, in one run.

The step (both frameworks): frozen VAE encoder on the 25 frames (posterior sample x 0.18215)
and on the 2 conditioning frames (mode), frozen CLIP image embedding of the clean conditioning
frames, EDM loss (one log-normal sigma per clip, v-scaling preconditioning) of the UNet,
backward for the trainable subset only, global-norm clipping, Adam. bf16 compute with fp32
params on GPU (torch: autocast bf16; JAX: UNet compute dtype bf16); gradient checkpointing of
every UNet block on both sides (torch: ``enable_gradient_checkpointing()``; JAX:
``remat="blocks"``).

    python benchmarks/train_step.py                  # full SVD-XT, batch 1 x 25 x 768x448, GPU
    python benchmarks/train_step.py --small          # tiny config, CPU-sized
    python benchmarks/train_step.py --skip-torch     # JAX only

Per trainable subset (``attention``, ``all``) it prints step time (median of ``--steps``
after ``--warmup``) and peak device memory, and for JAX also the compiled program's FLOPs and
temp memory, beside the same numbers for a *naive* masked step (gradients of the whole UNet,
then ``optax.multi_transform`` zeroing the frozen part). The split-tree step asks for weight
gradients of the trainable leaves only. XLA's dead-code elimination can prune the frozen ones
from the naive program too, since they feed nothing but the zeroing: on the tiny config (CPU,
``attention``, no remat) the two programs' FLOPs and temp memory agree within 0.05%.
Prints one JSON line per measurement (``--json FILE`` appends each as soon as it exists), with
the worker's set-up times (``init_s``; JAX also ``lower_s``, ``compile_s``) and ``worker_s``.
Each measurement runs in its own process whose progress (set-up phases, every step's time) is
streamed to stderr; ``--worker-timeout S`` bounds one measurement and ``--frameworks`` picks
and orders them, so a run under a time limit still says where each measurement got to.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# The torch worker starts JAX's GPU backend too (to pick its device): JAX must not take 75% of
# the card up front there; the JAX worker's peak is read from its allocator's statistics.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")


def _configs(small: bool):
    from dreamitate_jax.video import embedder as E, pipeline as P, vae as V
    from dreamitate_jax.video.unet import UNetConfig

    if small:
        pcfg = P.PipelineConfig(UNetConfig.tiny(num_frames=25, cross_attention_dim=16), V.VAEConfig.tiny(),
                                E.CLIPVisionConfig.tiny())
        return pcfg, 32, 32
    return P.PipelineConfig.svd_xt(), 768, 448


def _batch(b, w, h, seed=0):
    import numpy as np

    rng = np.random.default_rng(seed)
    return {
        "frames": rng.integers(0, 256, (b, 25, h, w, 3), dtype=np.uint8),
        "cond_images": rng.integers(0, 256, (b, 2, h, w, 3), dtype=np.uint8),
        "view": np.array([[0] * 13 + [1] * 12] * b, np.int32),
        "fps_id": np.full(b, 6, np.int32),
        "motion_bucket_id": np.full(b, 200, np.int32),
    }


def _flops(compiled):
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):
        ca = ca[0] if ca else {}
    return float(ca.get("flops", float("nan"))) if ca else float("nan")


def _naive_step(pcfg, tcfg):
    """Full-tree gradient + multi_transform mask: what the split-tree step avoids."""
    import jax
    import optax

    from dreamitate_jax.video import train as T

    loss_fn = T.make_loss_fn(pcfg, tcfg)

    def step(params, opt_state, frozen_rest, batch, key, mask, tx):
        k_enc, k_loss = jax.random.split(key)
        x0, cond = T.encode_batch(frozen_rest, pcfg, tcfg, batch, k_enc)
        loss, g = jax.value_and_grad(lambda u: loss_fn({"unet": u}, frozen_rest, x0, cond, batch, k_loss))(params)
        upd, opt_state = tx.update(g, opt_state, params)
        return optax.apply_updates(params, upd), opt_state, loss

    return step


def _log(msg: str) -> None:
    """Progress on stderr: the parent streams it live, so a run cut short still shows where it was."""
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def bench_jax(pcfg, tcfg, batch, steps, warmup, naive=True):
    import jax

    from dreamitate_jax.video import pipeline as P, train as T

    t0 = time.perf_counter()
    # random values of the right shapes in one program per network (the modules' own init
    # compiles for minutes at full size; a step's time does not depend on the values)
    params = jax.block_until_ready(P.random_pipeline_params(pcfg, jax.random.PRNGKey(0)))
    res = {"init_s": round(time.perf_counter() - t0, 1)}
    _log(f"jax: random params in {res['init_s']} s")
    if naive:
        mask = T.trainable_mask(params["unet"], tcfg.trainable)
        tx = T.make_optimizer(tcfg, mask)
        rest = {"vae": params["vae"], "embedder": params["embedder"]}
        naive_fn = _naive_step(pcfg, tcfg)
        ost = jax.eval_shape(tx.init, params["unet"])
        c = jax.jit(lambda p, o, r, b, k: naive_fn(p, o, r, b, k, mask, tx)).lower(
            params["unet"], ost, rest, batch, jax.random.PRNGKey(0)).compile()
        ma = c.memory_analysis()
        res["naive_flops"] = _flops(c)
        res["naive_temp_bytes"] = int(getattr(ma, "temp_size_in_bytes", -1)) if ma is not None else -1
        del c, ost, rest, mask, tx, naive_fn
    # the state takes the param arrays themselves (no copy, nothing else holds them)
    state = T.init_train_state(params, tcfg)
    del params
    step = T.make_train_step(pcfg, tcfg)
    key = T.step_key(state)
    t0 = time.perf_counter()
    lowered = step.lower(state, batch, key)
    res["lower_s"] = round(time.perf_counter() - t0, 1)
    _log(f"jax: step traced and lowered in {res['lower_s']} s; compiling")
    t0 = time.perf_counter()
    compiled = lowered.compile()
    res["compile_s"] = round(time.perf_counter() - t0, 1)
    _log(f"jax: step compiled in {res['compile_s']} s")
    del lowered
    ma = compiled.memory_analysis()
    res["flops"] = _flops(compiled)
    res["temp_bytes"] = int(getattr(ma, "temp_size_in_bytes", -1)) if ma is not None else -1
    res["trainable_params"] = T.count_leaves(state.params)
    times = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        state, m = compiled(state, batch, T.step_key(state))
        jax.block_until_ready(m["loss"])
        dt = time.perf_counter() - t0
        _log(f"jax: step {i + 1} of {warmup + steps}: {dt * 1e3:.1f} ms{' (warm-up)' if i < warmup else ''}")
        if i >= warmup:
            times.append(dt)
    res["step_s"] = statistics.median(times)
    res["loss"] = float(m["loss"])
    dev = jax.devices()[0]
    stats = dev.memory_stats() if hasattr(dev, "memory_stats") else None
    res["peak_bytes"] = int(stats.get("peak_bytes_in_use", -1)) if stats else -1
    res["device"] = str(dev.device_kind)
    return res


def bench_torch(pcfg, tcfg, batch, steps, warmup, small):
    import diffusers
    import torch

    from _diffusers_ref import diffusers_modules

    dev = "cuda" if torch.cuda.is_available() else "cpu"
    torch.manual_seed(0)
    t_init = time.perf_counter()
    unet, vae, clip = diffusers_modules(pcfg.unet, pcfg.vae, pcfg.embedder)
    unet, vae, clip = unet.to(dev), vae.to(dev).eval(), clip.to(dev).eval()
    init_s = round(time.perf_counter() - t_init, 1)
    _log(f"torch: random modules on {dev} in {init_s} s")
    e = pcfg.embedder
    for m in (vae, clip):
        m.requires_grad_(False)
    if tcfg.remat != "none":
        unet.enable_gradient_checkpointing()
    names = {n for n, mod in unet.named_modules() if isinstance(mod, diffusers.models.attention_processor.Attention)}
    train = []
    for n, p in unet.named_parameters():
        on = tcfg.trainable == "all" or any(n.startswith(a + ".") for a in names)
        p.requires_grad_(on)
        if on:
            train.append(p)
    opt = torch.optim.Adam(train, lr=tcfg.lr, betas=(tcfg.b1, tcfg.b2), eps=tcfg.eps)
    use_bf16 = dev == "cuda"
    frames = torch.tensor(batch["frames"], device=dev).permute(0, 1, 4, 2, 3).float() / 127.5 - 1
    cond = torch.tensor(batch["cond_images"], device=dev).permute(0, 1, 4, 2, 3).float() / 127.5 - 1
    b, t = frames.shape[:2]
    view = torch.tensor(batch["view"], device=dev).long()
    ids = torch.tensor([[6.0, 200.0, 0.02]] * b, device=dev)

    def one():
        with torch.no_grad(), torch.autocast(dev, torch.bfloat16, enabled=use_bf16):
            lat = vae.encode(frames.flatten(0, 1)).latent_dist.sample() * 0.18215
            cfl = cond.flatten(0, 1)
            clat = vae.encode(cfl + 0.02 * torch.randn_like(cfl)).latent_dist.mode()
            s224 = torch.nn.functional.interpolate(cfl, (e.image_size, e.image_size), mode="bicubic",
                                                   align_corners=True)
            emb = clip(pixel_values=s224).image_embeds
        x0 = lat.float().view(b, t, *lat.shape[1:])
        clat = clat.float().view(b, 2, *clat.shape[1:])
        concat = torch.stack([clat[i, view[i]] for i in range(b)])
        ctx = emb.float().view(b, 2, 1, -1)[:, 0]  # diffusers' UNet takes one context per clip
        sigma = torch.exp(1.0 + 1.6 * torch.randn(b, device=dev)).view(b, 1, 1, 1, 1)
        xt = x0 + sigma * torch.randn_like(x0)
        c_in, c_skip, c_out = 1 / torch.sqrt(sigma**2 + 1), 1 / (sigma**2 + 1), -sigma / torch.sqrt(sigma**2 + 1)
        with torch.autocast(dev, torch.bfloat16, enabled=use_bf16):
            out = unet(torch.cat([c_in * xt, concat], 2), 0.25 * torch.log(sigma.view(b)),
                       encoder_hidden_states=ctx, added_time_ids=ids).sample
        d = c_skip * xt + c_out * out.float()
        loss = ((sigma**2 + 1) / sigma**2 * (d - x0) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        if tcfg.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_(train, tcfg.grad_clip)
        opt.step()
        return loss

    if dev == "cuda":
        torch.cuda.reset_peak_memory_stats()
    times = []
    for i in range(warmup + steps):
        if dev == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        loss = one()
        if dev == "cuda":
            torch.cuda.synchronize()
        dt = time.perf_counter() - t0
        _log(f"torch: step {i + 1} of {warmup + steps}: {dt * 1e3:.1f} ms{' (warm-up)' if i < warmup else ''}")
        if i >= warmup:
            times.append(dt)
    res = {"step_s": statistics.median(times), "loss": float(loss.detach()), "init_s": init_s,
           "trainable_params": sum(p.numel() for p in train)}
    res["peak_bytes"] = int(torch.cuda.max_memory_allocated()) if dev == "cuda" else -1
    res["device"] = torch.cuda.get_device_name() if dev == "cuda" else "cpu"
    del unet, vae, clip, opt
    if dev == "cuda":
        torch.cuda.empty_cache()
    return res


def _measure(args, framework: str, which: str) -> dict:
    import jax

    from dreamitate_jax.video import train as T

    pcfg, w, h = _configs(args.small)
    on_gpu = jax.default_backend() == "gpu"
    tcfg = T.TrainConfig(width=w, height=h, batch_size=args.batch, trainable=which, lr=1e-5,
                         remat=args.remat or ("none" if args.small else "blocks"),
                         compute_dtype="bfloat16" if on_gpu else None)
    batch = _batch(args.batch, w, h)
    r = {"framework": framework, "trainable": which, "config": "small" if args.small else "svd_xt",
         "batch": args.batch, "size": f"{w}x{h}", "frames": 25, "remat": tcfg.remat}
    if framework == "jax":
        r.update(bench_jax(pcfg, tcfg, batch, args.steps, args.warmup,
                           naive=args.naive == "yes" or (args.naive == "auto" and args.small)))
    else:
        r.update(bench_torch(pcfg, tcfg, batch, args.steps, args.warmup, args.small))
    return r


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--small", action="store_true", help="tiny config at 32x32 (CPU)")
    p.add_argument("--skip-torch", action="store_true")
    p.add_argument("--trainable", nargs="+", default=["attention", "all"])
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--batch", type=int, default=1)
    p.add_argument("--remat", default=None, help="default: blocks (full config), none (--small)")
    p.add_argument("--naive", choices=("auto", "yes", "no"), default="auto",
                   help="also compile the naive full-gradient masked step (auto: only with --small)")
    p.add_argument("--json", default=None, help="append the JSON lines to this file")
    p.add_argument("--frameworks", nargs="+", choices=("jax", "torch+diffusers"), default=["jax", "torch+diffusers"],
                   help="which measurements, in this order, per trainable subset")
    p.add_argument("--worker-timeout", type=float, default=None, help="seconds one measurement may take")
    p.add_argument("--worker", default=None, help=argparse.SUPPRESS)  # "framework:trainable", one measurement
    args = p.parse_args(argv)

    if args.worker:
        framework, which = args.worker.split(":")
        print("RESULT " + json.dumps(_measure(args, framework, which)), flush=True)
        return 0
    # every measurement in its own process: clean peak-memory counters, and JAX and torch never
    # share the GPU (JAX would preallocate it). Each worker's stderr (its progress) is streamed
    # live and each row is appended to --json as soon as it exists, so a run stopped by a time
    # limit keeps what it measured.
    import collections
    import os
    import subprocess
    import threading

    passthrough = [a for a in (argv if argv is not None else sys.argv[1:]) if not a.startswith("--json")]
    if args.json:
        passthrough = [a for a in passthrough if a != args.json]
    frameworks = [f for f in args.frameworks if not (args.skip_torch and f != "jax")]
    rows = []
    for which in args.trainable:
        for framework in frameworks:
            cmd = [sys.executable, os.path.abspath(__file__), *passthrough, "--worker", f"{framework}:{which}"]
            t0 = time.perf_counter()
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            tail, out_lines = collections.deque(maxlen=40), []

            def _forward(stream=proc.stderr, tail=tail):
                for line in stream:
                    tail.append(line)
                    sys.stderr.write(line)
                    sys.stderr.flush()

            # both pipes drained by threads (communicate() would race the forwarder for stderr)
            readers = [threading.Thread(target=_forward, daemon=True),
                       threading.Thread(target=lambda: out_lines.extend(proc.stdout), daemon=True)]
            for t in readers:
                t.start()
            try:
                proc.wait(timeout=args.worker_timeout)
                err = None if proc.returncode == 0 else f"worker exited with {proc.returncode}"
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
                err = f"timed out after {args.worker_timeout:.0f} s"
            except KeyboardInterrupt:
                proc.kill()
                proc.wait()
                print(json.dumps({"framework": framework, "trainable": which, "error": "interrupted",
                                  "after_s": round(time.perf_counter() - t0, 1)}), flush=True)
                return 130
            for t in readers:
                t.join(timeout=5)
            out = "".join(out_lines)
            lines = [ln for ln in (out or "").splitlines() if ln.startswith("RESULT ")]
            if err is None and lines:
                row = json.loads(lines[-1][len("RESULT "):])
            else:
                row = {"framework": framework, "trainable": which, "error": err or "no RESULT line",
                       "stderr_tail": "".join(tail)[-2000:]}
            row["worker_s"] = round(time.perf_counter() - t0, 1)
            print(json.dumps(row), flush=True)
            rows.append(row)
            if args.json:
                with open(args.json, "a") as f:
                    f.write(json.dumps(row) + "\n")
    return 0 if all("error" not in r for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
