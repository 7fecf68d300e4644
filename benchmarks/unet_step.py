"""One denoiser step of the SVD UNet: ours (JAX, jit) vs diffusers eager and torch.compile.

Default: the full SVD config, batch 1, 25 frames at 768x448 (latents 96x56, i.e. sample
(B=1, 25, 56, 96, 8) NHWC), random weights, bf16 compute, shared (B, 1, 1024) context.
When torch/diffusers are importable (and not --skip-torch) both frameworks run the SAME
random weights (diffusers' init, converted through dreamitate_jax.video.weights), and the
script reports the relative L2 difference of their bf16 outputs as a sanity check.

Prints ms/step for each and appends one JSON line to --out (default
benchmarks/unet_step.jsonl). Achieved TFLOP/s uses XLA's cost analysis of our step (lowered
with XLA attention so that attention FLOPs are counted; cuDNN custom calls are opaque to it).

  python benchmarks/unet_step.py                      # full size, GPU
  python benchmarks/unet_step.py --small              # tiny config, runs on CPU in ~a minute
  python benchmarks/unet_step.py --skip-torch --iters 20
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime as _dt
import json
import os
import statistics
import sys
import time

# Two frameworks share one GPU: JAX must not grab 75% of it up front.
os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import flax.linen as nn  # noqa: E402
import numpy as np  # noqa: E402

from dreamitate_jax.video import kernels  # noqa: E402
from dreamitate_jax.video import unet as unet_mod  # noqa: E402
from dreamitate_jax.video import weights  # noqa: E402
from dreamitate_jax.video.unet import (  # noqa: E402
    SpatioTemporalUNet, UNetConfig, count_params, init_params, param_shapes)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--small", action="store_true", help="tiny config and size (CPU smoke run)")
    ap.add_argument("--batch", type=int, default=1, help="batch (2 = CFG with cond+uncond)")
    ap.add_argument("--frames", type=int, default=25)
    ap.add_argument("--height", type=int, default=448, help="pixel height (latent = /8)")
    ap.add_argument("--width", type=int, default=768, help="pixel width (latent = /8)")
    ap.add_argument("--iters", type=int, default=10, help="timed steps (median reported)")
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--dtype", default="bfloat16", choices=["bfloat16", "float16", "float32"])
    ap.add_argument("--param-dtype", default="bfloat16", choices=["bfloat16", "float32"],
                    help="storage dtype of OUR params for the timed run (torch runs its model in --dtype)")
    ap.add_argument("--attention", default="auto", choices=["auto", "xla", "cudnn"])
    ap.add_argument("--per-frame-context", action="store_true", help="(B, T, 1, D) context (Dreamitate stereo)")
    ap.add_argument("--skip-torch", action="store_true", help="time only ours")
    ap.add_argument("--skip-compile", action="store_true", help="skip torch.compile (eager only)")
    ap.add_argument("--compile-mode", default="default", help="torch.compile mode (default, max-autotune, ...)")
    ap.add_argument("--channels-last", action="store_true", help="torch model + input in channels_last")
    ap.add_argument("--profile", default=None, metavar="DIR",
                    help="also write a jax.profiler trace of 3 of our steps to DIR (TensorBoard / Perfetto)")
    ap.add_argument("--fast-norm", choices=["on", "off"], default=None,
                    help="UNetConfig.fast_norm (one-pass GroupNorm statistics; default: the config's, on)")
    ap.add_argument("--temporal-attention", choices=["auto", "xla", "pallas"], default="auto",
                    help="UNetConfig.temporal_attention")
    ap.add_argument("--temporal-conv", choices=["conv2d", "conv", "matmul"], default="conv2d",
                    help="UNetConfig.temporal_conv")
    ap.add_argument("--variants", nargs="*", default=[], metavar="V",
                    help="also time ours with these variants in the same run, parts joined by '+': fast_norm, "
                         "two_pass_norm, xla_tattn (the defaults before session 47), "
                         "matmul, conv2d, conv3d, xla_attention, erfc_gelu (the GEGLU's GELU through erfc, as "
                         "before), xla_short_attn (XLA attention for key sequences < 64, now the default), "
                         "cudnn_short_attn (cuDNN for them, where even), fused_qkv (self-attention's "
                         "q, k, v as one matmul), pallas_geglu (the fused Pallas GEGLU kernel), split_geglu (its "
                         "projection as two GEMMs), mgpu_attn (jax's Mosaic GPU flash-attention kernel where the shapes allow), "
                         "gbBMxBNxBKxWxS (that kernel's blocks, warps, stages, e.g. gb128x128x64x8x3), pallas_tattn "
                         "(the temporal self-attention as one Pallas kernel, UNetConfig.temporal_attention), "
                         "tbBSxWxS[xG] (its pixels per program, warps, stages, pixels per dot), tconv_gemm (the temporal convs as one "
                         "GEMM to the three taps, UNetConfig.temporal_conv='gemm')")
    ap.add_argument("--interleave", type=int, default=0, metavar="R",
                    help="after all builds, time the default and every variant again in R interleaved rounds "
                         "of --iters steps each (drift between variants averages out); medians over the rounds")
    ap.add_argument("--profile-top", type=int, default=0, metavar="N",
                    help="with --profile: print the N GPU kernels with the most time per step")
    ap.add_argument("--hlo-out", default=None, metavar="PATH",
                    help="write our compiled step's optimised HLO text (gzip) to PATH, to map profile kernels to ops")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)), "unet_step.jsonl"))
    return ap.parse_args(argv)


def _median_ms(fn, iters, warmup, sync):
    for _ in range(warmup):
        sync(fn())
    ts = []
    for _ in range(iters):
        t0 = time.perf_counter()
        sync(fn())
        ts.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(ts), ts


def _print_top_kernels(trace_dir: str, top: int, steps: int):
    """Sum the device-side events of the Perfetto trace in ``trace_dir`` by name; print the
    ``top`` names by time per step and the totals of a few kernel families."""
    import glob
    import gzip
    import re
    from collections import defaultdict

    files = sorted(glob.glob(os.path.join(trace_dir, "**", "perfetto_trace.json.gz"), recursive=True))
    if not files:
        print("no perfetto trace found", flush=True)
        return
    with gzip.open(files[-1], "rt") as f:
        ev = json.load(f)
    ev = ev["traceEvents"] if isinstance(ev, dict) else ev
    pname = {e["pid"]: e.get("args", {}).get("name", "") for e in ev if e.get("ph") == "M" and e.get("name") == "process_name"}
    dev = {p for p, n in pname.items() if "GPU" in n or "gpu" in n or "/device:" in n}
    if not dev:
        print(f"no device process in the trace; processes: {sorted(set(pname.values()))[:20]}", flush=True)
        return
    tot = defaultdict(float)
    for e in ev:
        if e.get("ph") == "X" and e.get("pid") in dev and "dur" in e:
            tot[e["name"]] += float(e["dur"]) / 1e3 / steps  # ms per step
    fam = defaultdict(float)
    pats = [("gemm/matmul", r"gemm|cublas|xmma|cutlass|matmul|dot"), ("conv", r"conv|implicit|wgrad|dgrad|fprop"),
            ("attention", r"fmha|flash|attention|cudnn.*sdpa|sdpa"), ("reduce fusion", r"reduce|reduction"),
            ("other fusion", r"fusion|loop|input_")]
    for name, ms in tot.items():
        for fam_name, pat in pats:
            if re.search(pat, name, re.I):
                fam[fam_name] += ms
                break
        else:
            fam["other"] += ms
    print(f"device time per step: {sum(tot.values()):.2f} ms over {len(tot)} kernel names; families: "
          + ", ".join(f"{k} {v:.2f}" for k, v in sorted(fam.items(), key=lambda kv: -kv[1])), flush=True)
    for name, ms in sorted(tot.items(), key=lambda kv: -kv[1])[:top]:
        print(f"  {ms:8.3f} ms  {name[:150]}", flush=True)


def main(argv=None):
    args = parse_args(argv)
    if args.small:
        cfg = UNetConfig.tiny()
        args.frames, args.height, args.width = min(args.frames, 6), 64, 96
        args.iters, args.warmup = min(args.iters, 3), 1
    else:
        cfg = UNetConfig.svd_xt()
    cfg = dataclasses.replace(cfg, dtype=args.dtype, attention_impl=args.attention,
                              temporal_conv=args.temporal_conv, temporal_attention=args.temporal_attention)
    if args.fast_norm is not None:
        cfg = dataclasses.replace(cfg, fast_norm=args.fast_norm == "on")
    B, T, H, W = args.batch, args.frames, args.height // 8, args.width // 8
    dev = jax.devices()[0]
    print(f"jax {jax.__version__} on {dev.platform}:{dev.device_kind}; "
          f"sample (B={B}, T={T}, H={H}, W={W}, C={cfg.in_channels}), compute {args.dtype}", flush=True)

    rng = np.random.default_rng(0)
    sample = rng.standard_normal((B, T, H, W, cfg.in_channels)).astype(np.float32)
    timesteps = np.full((B,), np.log(20.0) / 4, np.float32)          # c_noise at sigma = 20
    ctx_shape = (B, T, 1, cfg.cross_attention_dim) if args.per_frame_context else (B, 1, cfg.cross_attention_dim)
    context = rng.standard_normal(ctx_shape).astype(np.float32)
    ids = np.tile(np.array([[6.0, 127.0, 0.02]], np.float32), (B, 1))[:, :cfg.num_added_time_ids]

    torch_mod = None
    if not args.skip_torch:
        try:
            import torch
            import diffusers
            torch_mod = (torch, diffusers)
        except ImportError as e:
            print(f"torch/diffusers not importable ({e}); timing ours only", flush=True)

    # ---- weights: diffusers' random init (shared by both) or our own init -------------------
    t0 = time.perf_counter()
    tmodel = None
    if torch_mod is not None:
        torch, diffusers = torch_mod
        torch.manual_seed(0)
        tmodel = diffusers.UNetSpatioTemporalConditionModel(**cfg.to_diffusers_config()).eval()
        sd = {k: v.detach().float().numpy() for k, v in tmodel.state_dict().items()}
        params = weights.convert_state_dict(sd, param_shapes(cfg), source="diffusers random init")
        del sd
    else:
        params = init_params(cfg, jax.random.PRNGKey(0))
    n_params = count_params(params)
    params = jax.device_put(jax.tree_util.tree_map(lambda a: jnp.asarray(a, args.param_dtype), params))
    print(f"params: {n_params:,} ({args.param_dtype}), ready in {time.perf_counter() - t0:.1f}s", flush=True)

    # ---- ours -------------------------------------------------------------------------------
    model = SpatioTemporalUNet(cfg)
    step = jax.jit(lambda p, x, t, c, a: model.apply({"params": p}, x, t, c, a))
    xs = [jax.device_put(v) for v in (sample, timesteps, context, ids)]
    t0 = time.perf_counter()
    compiled = step.lower(params, *xs).compile()
    compile_s = time.perf_counter() - t0
    if args.hlo_out:
        import gzip
        with gzip.open(args.hlo_out, "wt") as f:
            f.write(compiled.as_text())
        print(f"optimised HLO written to {args.hlo_out}", flush=True)
    flops = None
    try:  # count attention in XLA form (cuDNN custom calls are not costed)
        ca = jax.jit(lambda p, x, t, c, a: SpatioTemporalUNet(dataclasses.replace(cfg, attention_impl="xla")).apply(
            {"params": p}, x, t, c, a)).lower(params, *xs).cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        flops = float(ca.get("flops")) if ca and ca.get("flops") else None
    except Exception as e:  # cost analysis is best-effort
        print(f"cost analysis unavailable: {e}", flush=True)
    ours_ms, ours_all = _median_ms(lambda: compiled(params, *xs), args.iters, args.warmup,
                                   lambda o: o.block_until_ready())
    out_ours = np.asarray(compiled(params, *xs))
    if args.profile:
        with jax.profiler.trace(args.profile, create_perfetto_trace=bool(args.profile_top)):
            for _ in range(3):
                compiled(params, *xs).block_until_ready()
        print(f"profile written to {args.profile}", flush=True)
        import glob
        import shutil
        for f in sorted(glob.glob(os.path.join(args.profile, "**", "perfetto_trace.json.gz"), recursive=True))[-1:]:
            shutil.copy(f, os.path.join(args.profile, "perfetto_trace.json.gz"))  # a shallow copy to fetch
        if args.profile_top:
            _print_top_kernels(args.profile, args.profile_top, steps=3)
    print(f"ours (jax jit, {args.dtype}, attention={args.attention}): {ours_ms:.2f} ms/step "
          f"(compile {compile_s:.1f}s)" + (f", {flops / 1e9:.1f} GFLOP/step -> {flops / ours_ms / 1e9:.2f} TFLOP/s"
                                           if flops else ""), flush=True)

    variants, built = {}, {}
    for v in args.variants:
        kw = {}
        for part in v.split("+"):
            if part == "fast_norm":
                kw["fast_norm"] = True
            elif part == "two_pass_norm":  # flax's two-pass GroupNorm (the default before session 47)
                kw["fast_norm"] = False
            elif part == "xla_tattn":  # the temporal self-attention through XLA (the default before session 47)
                kw["temporal_attention"] = "xla"
            elif part == "matmul":
                kw["temporal_conv"] = "matmul"
            elif part == "conv2d":
                kw["temporal_conv"] = "conv2d"
            elif part == "conv3d":  # the temporal convs as 3-D convolutions (the default before session 31)
                kw["temporal_conv"] = "conv"
            elif part == "xla_attention":
                kw["attention_impl"] = "xla"
            elif part == "mgpu_attn":  # jax's Mosaic GPU flash attention where it applies (unet.mgpu_attention_blocks)
                kw["attention_impl"] = "mgpu"
            elif part == "pallas_geglu":  # the fused Pallas GEGLU kernel (UNetConfig.geglu="pallas")
                kw["geglu"] = "pallas"
            elif part == "split_geglu":  # the GEGLU projection as two GEMMs (UNetConfig.geglu="split")
                kw["geglu"] = "split"
            elif part == "pallas_tattn":  # the temporal self-attention as one Pallas kernel
                kw["temporal_attention"] = "pallas"
            elif part == "tconv_gemm":  # the temporal 3x1x1 convs as one GEMM to the three taps' outputs
                kw["temporal_conv"] = "gemm"
            elif part.startswith("tb") and len(part[2:].split("x")) in (3, 4):  # the temporal kernel's blocks
                pass
            elif part.startswith("gb") and len(part[2:].split("x")) == 5:  # its blocks: gbBMxBNxBKxWARPSxSTAGES
                pass
            elif part in ("erfc_gelu", "xla_short_attn", "cudnn_short_attn", "fused_qkv", "mpadq") or (
                    part.startswith(("mq", "mkv", "mcs")) and part.lstrip("mqkvcs").isdigit()):
                pass  # module-level switches, set while this variant is traced (below)
            else:
                raise SystemExit(f"--variants: unknown part {part!r}")
        vstep = jax.jit(lambda p, x, t, c, a, m=SpatioTemporalUNet(dataclasses.replace(cfg, **kw)):
                        m.apply({"params": p}, x, t, c, a))
        parts = v.split("+")
        saved = (unet_mod.gelu_exact, unet_mod.CUDNN_MIN_KV_LEN, unet_mod.FUSED_QKV, kernels.GEGLU_BLOCKS,
                 kernels.TATTN_BLOCKS)
        msaved = (unet_mod.MGPU_BLOCK_Q, unet_mod.MGPU_BLOCK_KV, unet_mod.MGPU_MAX_CONCURRENT_STEPS, unet_mod.MGPU_PAD_Q)
        for part in parts:  # the Mosaic GPU kernel's tuning: mqN (query block), mkvN (key block),
            # mcsN (pipelined key steps), mpadq (pad the queries, which admits the 1,344-token level)
            if part.startswith("mq") and part[2:].isdigit():
                unet_mod.MGPU_BLOCK_Q = int(part[2:])
            elif part.startswith("mkv") and part[3:].isdigit():
                unet_mod.MGPU_BLOCK_KV = int(part[3:])
            elif part.startswith("mcs") and part[3:].isdigit():
                unet_mod.MGPU_MAX_CONCURRENT_STEPS = int(part[3:])
            elif part == "mpadq":
                unet_mod.MGPU_PAD_Q = True
        for part in parts:
            if part.startswith("gb"):
                kernels.GEGLU_BLOCKS = tuple(int(n) for n in part[2:].split("x"))
            if part.startswith("tb"):
                kernels.TATTN_BLOCKS = tuple(int(n) for n in part[2:].split("x"))
        if "erfc_gelu" in parts:  # the GEGLU's GELU as before session 31 (nn.gelu, through erfc)
            unet_mod.gelu_exact = lambda g: nn.gelu(g.astype(jnp.float32), approximate=False)
        if "xla_short_attn" in parts:  # XLA attention for the temporal (T-long) sequences
            unet_mod.CUDNN_MIN_KV_LEN = 64
        if "cudnn_short_attn" in parts:  # cuDNN for the temporal sequences too (even lengths only)
            unet_mod.CUDNN_MIN_KV_LEN = 0
        if "fused_qkv" in parts:  # self-attention's q, k, v as one matmul (unet.FUSED_QKV)
            unet_mod.FUSED_QKV = True
        t0 = time.perf_counter()
        try:
            vc = vstep.lower(params, *xs).compile()
        except Exception as e:  # one variant failing to build must not lose the others' figures
            print(f"ours variant {v}: failed to build: {type(e).__name__}: {str(e)[:2000]}", flush=True)
            variants[v] = dict(error=f"{type(e).__name__}: {str(e)[:400]}")
            continue
        finally:
            (unet_mod.gelu_exact, unet_mod.CUDNN_MIN_KV_LEN, unet_mod.FUSED_QKV, kernels.GEGLU_BLOCKS,
             kernels.TATTN_BLOCKS) = saved
            (unet_mod.MGPU_BLOCK_Q, unet_mod.MGPU_BLOCK_KV, unet_mod.MGPU_MAX_CONCURRENT_STEPS,
             unet_mod.MGPU_PAD_Q) = msaved
        vcs = time.perf_counter() - t0
        v_ms, v_all = _median_ms(lambda: vc(params, *xs), args.iters, args.warmup, lambda o: o.block_until_ready())
        v_rel = float(np.linalg.norm(np.asarray(vc(params, *xs)) - out_ours) / max(np.linalg.norm(out_ours), 1e-30))
        variants[v] = dict(ms=round(v_ms, 3), ms_all=[round(t, 3) for t in v_all], compile_s=round(vcs, 1),
                           rel_l2_vs_default=v_rel)
        built[v] = vc
        print(f"ours variant {v}: {v_ms:.2f} ms/step (compile {vcs:.1f}s; rel L2 vs default {v_rel:.1e})", flush=True)

    interleaved = {}
    if args.interleave and built:  # every build again, round-robin, so that slow drift hits all alike
        fns = [("default", compiled)] + list(built.items())
        times = {name: [] for name, _ in fns}
        for _ in range(args.interleave):
            for name, fn in fns:
                times[name] += _median_ms(lambda: fn(params, *xs), args.iters, 1, lambda o: o.block_until_ready())[1]
        base = statistics.median(times["default"])
        for name, ts in times.items():
            med = statistics.median(ts)
            interleaved[name] = dict(ms=round(med, 3), n=len(ts), ratio_vs_default=round(med / base, 4))
            print(f"interleaved ({args.interleave} rounds x {args.iters}): {name}: {med:.2f} ms/step "
                  f"({med / base:.4f} x default)", flush=True)

    rec = dict(
        bench="unet_step", date=_dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        small=args.small, batch=B, frames=T, latent_hw=[H, W], dtype=args.dtype, param_dtype=args.param_dtype,
        attention=args.attention, per_frame_context=args.per_frame_context, n_params=n_params,
        jax=jax.__version__, jax_device=f"{dev.platform}:{dev.device_kind}",
        ours_ms=round(ours_ms, 3), ours_ms_all=[round(t, 3) for t in ours_all], ours_compile_s=round(compile_s, 1),
        flops_per_step=flops, ours_tflops=round(flops / ours_ms / 1e9, 2) if flops else None,
        fast_norm=cfg.fast_norm, temporal_conv=cfg.temporal_conv, variants=variants, interleaved=interleaved,
        xla_flags=os.environ.get("XLA_FLAGS", ""),
    )

    # ---- diffusers --------------------------------------------------------------------------
    if tmodel is not None:
        torch, diffusers = torch_mod
        cuda = torch.cuda.is_available()
        tdev = torch.device("cuda" if cuda else "cpu")
        tdt = {"bfloat16": torch.bfloat16, "float16": torch.float16, "float32": torch.float32}[args.dtype]
        tmodel = tmodel.to(tdev, tdt)
        x_t = torch.from_numpy(sample.transpose(0, 1, 4, 2, 3).copy()).to(tdev, tdt)
        if args.channels_last:
            tmodel = tmodel.to(memory_format=torch.channels_last)
        t_t = torch.from_numpy(timesteps).to(tdev)
        if args.per_frame_context:
            print("note: diffusers takes a shared context; it gets frame 0's", flush=True)
            c_t = torch.from_numpy(context[:, 0].copy()).to(tdev, tdt)
        else:
            c_t = torch.from_numpy(context).to(tdev, tdt)
        a_t = torch.from_numpy(ids).to(tdev, tdt)
        sync = (lambda o: torch.cuda.synchronize()) if cuda else (lambda o: None)
        rec.update(torch=torch.__version__, diffusers=diffusers.__version__,
                   torch_device=torch.cuda.get_device_name() if cuda else "cpu")

        def run(m):
            with torch.inference_mode():
                return m(x_t, t_t, c_t, a_t, return_dict=False)[0]

        eager_ms, eager_all = _median_ms(lambda: run(tmodel), args.iters, args.warmup, sync)
        with torch.inference_mode():
            ref = run(tmodel).float().cpu().numpy().transpose(0, 1, 3, 4, 2)
        rel = float(np.linalg.norm(out_ours - ref) / max(np.linalg.norm(ref), 1e-30))
        print(f"diffusers eager ({args.dtype}, {tdev.type}): {eager_ms:.2f} ms/step; "
              f"rel L2 ours vs diffusers: {rel:.2e}", flush=True)
        rec.update(torch_eager_ms=round(eager_ms, 3), torch_eager_ms_all=[round(t, 3) for t in eager_all],
                   rel_l2_vs_diffusers=rel)
        if not args.skip_compile and cuda:
            cm = torch.compile(tmodel, mode=args.compile_mode, fullgraph=False)
            t0 = time.perf_counter()
            sync(run(cm))
            tc = time.perf_counter() - t0
            comp_ms, comp_all = _median_ms(lambda: run(cm), args.iters, args.warmup, sync)
            print(f"diffusers torch.compile(mode={args.compile_mode}): {comp_ms:.2f} ms/step "
                  f"(compile {tc:.1f}s)", flush=True)
            rec.update(torch_compile_ms=round(comp_ms, 3), torch_compile_ms_all=[round(t, 3) for t in comp_all],
                       torch_compile_s=round(tc, 1), torch_compile_mode=args.compile_mode)
        elif not cuda:
            print("torch.compile skipped (no CUDA)", flush=True)

    line = json.dumps(rec)
    print(line)
    if args.out:
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "a") as f:
            f.write(line + "\n")
    return rec


if __name__ == "__main__":
    main()
