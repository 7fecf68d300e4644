#!/bin/bash
# GPU benchmarks one after the other, each under TMO seconds (default 240):
#   STAGES="track sim train unet" bash experiments/gpu/benchmarks.sh
cd "$(dirname "$0")/../.." && source experiments/gpu/common.sh
for stage in ${STAGES:-track sim train unet}; do
  case $stage in
    track) cmd="python3 benchmarks/tracking.py --out $OUT/tracking.json";;
    sim) cmd="python3 benchmarks/sim_throughput.py --tasks push_shape --batch 1024 4096 16384 --steps 200";;
    simall) cmd="python3 benchmarks/sim_throughput.py --tasks rotation scooping sweeping --batch 4096 --steps 200";;
    train) cmd="python3 benchmarks/train_step.py --trainable attention all --json $OUT/train_step.jsonl";;
    unet) cmd="python3 benchmarks/unet_step.py --out $OUT/unet_step.jsonl";;
    *) echo "unknown stage $stage"; continue;;
  esac
  echo "== $stage at $(elapsed) s: $cmd" | tee -a "$OUT/bench.log"
  timeout -s INT ${TMO:-240} $cmd 2>&1 | tee -a "$OUT/bench.log" | grep --line-buffered -E '^\{|rror|Traceback|ms|steps/s|slow' | tail -30
done
echo "total $(elapsed) s"
