#!/bin/bash
# P5 with several dreams per test scene: small_model_generations.py once per seed (SEEDS, default
# "0 1 2 3"; seed 0 is the usual P5 run), each seed drawing other noise for the same 32 scenes,
# all under one time limit (P5_S). The persistent compilation cache makes the later seeds skip
# the compiles. Then, if UNET_S is set, the full SVD UNet step (#5; below). Results come
# back as $OUT/p5_samples.tgz (generations.json and the strip of each seed) and $OUT/*.log.
#   CK=assets/checkpoints/push_shape_small_wip WHL=.whl_eval bash experiments/gpu/p5_samples.sh
cd "$(dirname "$0")/../.." && source experiments/gpu/common.sh
CK=${CK:-assets/checkpoints/push_shape_small_wip}
DEADLINE=$(( $(date +%s) + ${P5_S:-400} ))
for s in ${SEEDS:-0 1 2 3}; do
  left=$(( DEADLINE - $(date +%s) ))
  [ $left -lt 30 ] && { echo "seed $s: skipped, ${left} s left"; continue; }
  timeout -k 20 -s INT $left python3 experiments/small_model_generations.py --checkpoint "$CK" \
    --data "${TEST_DATA:-data/push_test}" --n 32 --batch 32 --strips 4 --seed $s --out "$OUT/p5_samples/seed$s" \
    > "$OUT/p5_seed$s.log" 2>&1
  echo "seed $s rc=$? at $(elapsed) s: $(grep -E '"hit_fraction"|"median_dist_m"|"generate_s"|"track_s"' "$OUT/p5_seed$s.log" | tr -d '\n ')"
done
tar czf "$OUT/p5_samples.tgz" -C "$OUT" p5_samples && rm -rf "$OUT/p5_samples"
# then, with UNET_S set, the full SVD UNet step (#5) under that time limit: UNET_ARGS (default: a
# profile of the default step, its 45 longest kernels printed)
if [ -n "${UNET_S:-}" ]; then
  timeout -k 20 $UNET_S python3 benchmarks/unet_step.py ${UNET_ARGS:---skip-torch --iters 5 --warmup 2 --profile /tmp/prof --profile-top 45} \
    --out "$OUT/unet_step.jsonl" > "$OUT/unet_step.log" 2>&1
  echo "unet_step rc=$? at $(elapsed) s"; grep -v "^W0\|^I0\|^{" "$OUT/unet_step.log" | tail -60
fi
