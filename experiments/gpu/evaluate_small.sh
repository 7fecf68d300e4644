#!/bin/bash
# The small model's P5 generations (32 test episodes in data/push_test) and the P7 closed-loop
# evaluation (32 test scenes, best of 4), one after the other, each under a time limit.
#   CK=assets/checkpoints/push_shape_small bash experiments/gpu/evaluate_small.sh   (P7=0: P5 only; P5=0: P7 only)
cd "$(dirname "$0")/../.." && source experiments/gpu/common.sh
CK=${CK:-assets/checkpoints/push_shape_small}
if [ "${P5:-1}" != 0 ]; then
timeout -k 30 -s INT ${GEN_TIMEOUT:-150} python3 experiments/small_model_generations.py --checkpoint "$CK" \
  --data "${TEST_DATA:-data/push_test}" --n 32 --out "$OUT/p5" --batch 16 --strips 4 2>&1 | tee "$OUT/p5.log" | tail -25
echo "p5 rc=$? at $(elapsed) s"
# the device returns at most 8 files: each result folder comes back as one archive
tar czf "$OUT/p5.tgz" -C "$OUT" p5 && rm -rf "$OUT/p5"
fi
[ "${P7:-1}" = 0 ] && exit 0
# C MuJoCo executes the plans: MJX would compile one program per test shape
timeout -k 30 -s INT ${EVAL_TIMEOUT:-380} python3 -m dreamitate_jax.cli evaluate --task push_shape --policy dreamitate \
  --split test --trials 32 --samples 4 --checkpoint "$CK" --out "$OUT/eval_push" --backend c --no-progress 2>&1 \
  | tee "$OUT/eval.log" | tail -40
echo "eval rc=$? at $(elapsed) s"
# one archive of the evaluation (without the recorded states)
tar czf "$OUT/eval_push.tgz" --exclude="*.npz" -C "$OUT" eval_push && rm -rf "$OUT/eval_push"
