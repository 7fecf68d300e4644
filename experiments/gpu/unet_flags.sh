#!/bin/bash
# The UNet step (ours only) under several XLA_FLAGS sets, one process each (XLA reads its flags
# once per process), default flags first as the same-machine reference. FLAGSETS overrides the
# list (one set per line); arguments go to benchmarks/unet_step.py.
cd "$(dirname "$0")/../.." || exit 1
OUT=${OUT:-out/gpu}
mkdir -p "$OUT"
# Leads (2026-12-23 profile, H100): Triton GEMM fusion could pull the GEGLU's GELU into the
# next GEMM's prologue (~9 ms of GELU passes a step); command buffers for the library calls
# could close some of the ~6.5 ms between device time (102.6 ms) and wall time (109.1 ms): the
# library calls are in XLA's default command-buffer types already, so the sets are graphs for
# short runs of commands too, and no command buffers at all (what the default ones are worth).
FLAGSETS=${FLAGSETS:-"
--xla_gpu_triton_gemm_any=true
--xla_gpu_graph_min_graph_size=1
--xla_gpu_enable_command_buffer=
--xla_gpu_enable_cublaslt=true"}
# REF_TORCH=1: the default-flags run also times diffusers eager (needs diffusers, e.g. WHL=.whl_diff
# installed by common.sh), so that the ratio to the reference comes from the same machine and call
run() {
  local torch=--skip-torch
  [ -n "${REF_TORCH:-}" ] && [ -z "$1" ] && torch=--skip-compile
  echo "== XLA_FLAGS='$1'"
  env XLA_FLAGS="$1" python3 benchmarks/unet_step.py $torch --out "$OUT/unet_flags.jsonl" "${@:2}" 2>&1 \
    | grep -E '^\{|ms|rror' | tail -5
}
run "" "$@"
while IFS= read -r f; do [ -n "$f" ] && run "$f" "$@"; done <<< "$FLAGSETS"
