#!/bin/bash
# GPU benchmarks one after the other, each under TMO seconds (default 240):
#   STAGES="track sim train unet" bash experiments/gpu/benchmarks.sh
cd "$(dirname "$0")/../.." && source experiments/gpu/common.sh
for stage in ${STAGES:-track sim train unet}; do
  case $stage in
    track) cmd="python3 benchmarks/tracking.py --out $OUT/tracking.json";;
    trackc) cmd="python3 benchmarks/tracking.py --compile-only";;  # compile time alone (try NO_XLA_DEFAULTS=1)
    trackv) cmd="bash experiments/gpu/track_variant.sh";;  # the same on a patched copy (PATCH=...; run after track)
    sim) cmd="python3 benchmarks/sim_throughput.py --tasks push_shape --batch 1024 4096 16384 --steps 200";;
    sim4k) cmd="python3 benchmarks/sim_throughput.py --tasks push_shape --batch 4096 --steps 200";;
    # the shipped push-shape options beside the earlier 20 line-search iterations, same machine
    simls) cmd="python3 benchmarks/sim_throughput.py --tasks push_shape --batch 4096 --steps 200 --c-steps 500 --opt ls_iterations=20";;
    simall) cmd="python3 benchmarks/sim_throughput.py --tasks rotation scooping sweeping --batch 4096 --steps 200";;
    # scooping alone (its contact cap, scooping.MAX_CONTACTS), shorter rollouts: the slowest scene
    simscoop) cmd="python3 benchmarks/sim_throughput.py --tasks scooping --batch 1024 4096 16384 --steps 100 --reps 2";;
    # every task scene at the issue's three sizes (scooping, the slowest, last: lines stream)
    simsweep) cmd="python3 benchmarks/sim_throughput.py --tasks push_shape sweeping rotation scooping --batch 1024 4096 16384 --steps 200";;
    ik) cmd="python3 benchmarks/ik_trajectory.py --batch 4096";;  # trajectory IK: compile, one, vmapped over trials
    train) cmd="python3 benchmarks/train_step.py --trainable attention all --json $OUT/train_step.jsonl";;
    # the small model's train step compiled part by part as the training job runs it (about 4 x 100-200 s); TMO_trcompile=560
    trcompile) cmd="python3 benchmarks/train_compile.py --batch 32 --compute-dtype bfloat16 --json $OUT/train_compile.jsonl";;
    # the whole UNet trained, both frameworks (JAX's compile alone is over 200 s); give it TMO_trainall=560
    trainall) cmd="python3 benchmarks/train_step.py --trainable all --frameworks jax torch+diffusers --worker-timeout 420 --json $OUT/train_step.jsonl";;
    gen) cmd="python3 benchmarks/generate.py --torch --out $OUT/generate.jsonl";;  # whole generation, ours vs diffusers' pipeline
    unet) cmd="python3 benchmarks/unet_step.py --out $OUT/unet_step.jsonl";;
    unetq) cmd="python3 benchmarks/unet_step.py --skip-torch --variants fast_norm+matmul --out $OUT/unet_step.jsonl";;  # ours: default vs both variants
    unetd) cmd="env XLA_FLAGS= python3 benchmarks/unet_step.py --skip-compile --variants fast_norm+matmul --out $OUT/unet_step.jsonl";;  # ours (default, both variants) vs diffusers eager
    unetv) cmd="env XLA_FLAGS= python3 benchmarks/unet_step.py --skip-compile --variants conv3d erfc_gelu+conv3d fast_norm fast_norm+xla_short_attn --profile $OUT/unet_prof --profile-top 40 --hlo-out $OUT/unet_hlo.txt.gz --out $OUT/unet_step.jsonl";;
    precision) cmd="python3 experiments/matmul_precision.py --n 4096 --out $OUT/matmul_precision.json";;  # IK under TF32 vs full f32
    # the issue's full comparison (diffusers eager and torch.compile) with the untimed variants
    unetn) cmd="env XLA_FLAGS= python3 benchmarks/unet_step.py --variants fused_qkv fast_norm+fused_qkv --out $OUT/unet_step.jsonl";;
    geglu) cmd="python3 benchmarks/geglu_kernel.py --out $OUT/geglu_kernel.jsonl";;  # the fused Pallas GEGLU vs XLA at SVD's shapes
    # ours with the Pallas GEGLU (GB: its blocks, e.g. 128x128x64x8x3) and the other variants vs diffusers eager
    unetp) cmd="env XLA_FLAGS= python3 benchmarks/unet_step.py --skip-compile --variants pallas_geglu ${GB:+pallas_geglu+gb$GB} fused_qkv fast_norm+xla_short_attn pallas_geglu${GB:++gb$GB}+fused_qkv+fast_norm+xla_short_attn --profile $OUT/unet_prof --profile-top 40 --out $OUT/unet_step.jsonl";;
    unetflags) cmd="bash experiments/gpu/unet_flags.sh";;  # ours under XLA flag sets (Triton GEMM fusion, cuBLASLt)
    # the GEGLU projection as two GEMMs (UNetConfig.geglu="split"), under the default flags (with
    # diffusers eager: needs WHL=.whl_diff) and under Triton GEMM fusion, which may take
    # h * gelu(gate) into the gate GEMM's epilogue (~9 ms of GELU passes a step on the H100)
    unetsplit) cmd="env REF_TORCH=1 FLAGSETS=--xla_gpu_triton_gemm_any=true bash experiments/gpu/unet_flags.sh --variants split_geglu";;
    *) echo "unknown stage $stage"; continue;;
  esac
  echo "== $stage at $(elapsed) s: $cmd" | tee -a "$OUT/bench.log"
  tmo_var="TMO_$stage"; timeout -k 30 -s INT ${!tmo_var:-${TMO:-240}} $cmd 2>&1 | tee -a "$OUT/bench.log" | grep --line-buffered -E '^\{|rror|Traceback|ms|steps/s|slow|compiled|lowered|took' | tail -30
done
echo "total $(elapsed) s"
