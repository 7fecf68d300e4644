#!/bin/bash
# The Diffusion Policy baseline on the GPU: train it on the push-shape demonstrations, then run it
# through the same closed-loop evaluation as the video model (32 test scenes, best of 4).
#   DATA=data/push_ov_192 CONFIG=small EPOCHS=200 bash experiments/gpu/train_dp.sh
# (the paper's baseline is CONFIG=paper on 384x224 episodes; 192x112 episodes fit the device's
# 64 MiB carry beside the wheels.) A second call with the same RUN resumes from its checkpoint.
cd "$(dirname "$0")/../.." && source experiments/gpu/common.sh
RUN=${RUN:-runs/dp_push}
timeout -k 30 -s INT ${TRAIN_TIMEOUT:-300} python3 -m dreamitate_jax.cli train-policy --data "${DATA:-data/push_ov_192}" \
  --out "$RUN" --config "${CONFIG:-small}" --epochs "${EPOCHS:-200}" --batch "${BATCH:-64}" --every "${EVERY:-500}" \
  --no-progress 2>&1 | tee "$OUT/train_dp.log" | grep -E "step [0-9]*0{2}:|wrote|resumed|clips|rror" | tail -30
echo "train rc=$? at $(elapsed) s"
# the run's latest checkpoint and the exported policy come back (carry them into a next call to resume)
tar czf "$OUT/dp_run.tgz" -C "$(dirname "$RUN")" "$(basename "$RUN")"
[ -d "$RUN/policy" ] || exit 0
[ "${EVAL:-1}" = 0 ] && exit 0
timeout -k 30 -s INT ${EVAL_TIMEOUT:-240} python3 -m dreamitate_jax.cli evaluate --task push_shape --policy diffusion_policy \
  --split test --trials 32 --samples 4 --checkpoint "$RUN/policy" --out "$OUT/eval_dp" --backend c --no-progress 2>&1 \
  | tee "$OUT/eval_dp.log" | tail -20
echo "eval rc=$? at $(elapsed) s"
tar czf "$OUT/eval_dp.tgz" --exclude="*.npz" -C "$OUT" eval_dp && rm -rf "$OUT/eval_dp"
