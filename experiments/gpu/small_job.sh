#!/bin/bash
# The small push-shape model from scratch on the shipped frozen VAE, then its P5 generations and
# the P7 evaluation, as one job of JOB_SECONDS (default 1600) that outlives one device call:
#   bash experiments/gpu/detach.sh start small bash experiments/gpu/small_job.sh
#   bash experiments/gpu/detach.sh wait small 570 'pack.tar.*'      (each later call)
# Carry data/push_ov_192 (experiments/resize_episodes.py), data/push_test, .whl (MJX for P7) and .gl.
# (The full-config train-step benchmark is stage `train` of benchmarks.sh, a call of its own: on
# 2026-12-22 its first of four measurements did not finish in 240 s.)
# TRAIN_S: the training's own budget (start-up, compile and export included; default 850).
cd "$(dirname "$0")/../.." || exit 1
T_JOB=$(date +%s)
DEADLINE=$(( T_JOB + ${JOB_SECONDS:-1600} ))
# the wheels, EGL and XLA flags once, exported to every step: on 2026-12-22 the P5 and P7 steps,
# each setting itself up again, ran without trimesh on the path (the training step had it;
# common.sh now also reuses an earlier install in /tmp/site)
export WHL=${WHL:-.whl}
source experiments/gpu/common.sh
python3 -c "import mujoco, trimesh" || { echo "mujoco / trimesh not importable"; exit 1; }
RUN=${RUN:-runs/small_job}
DATA=${DATA:-data/push_ov_192}
# COLLECT_EPS=N: first collect N more training episodes here (scene seed COLLECT_SEED, default 1,
# so new scenes; all cores; at most COLLECT_S s, default 600), resized to 192x112 and linked into
# DATA as s<seed>_ep_*: on 2026-12-22 the model fitted its 968 training clips and did not
# generalise to the test shapes
if [ "${COLLECT_EPS:-0}" -gt 0 ]; then
  seed=${COLLECT_SEED:-1}
  timeout -k 30 -s INT "${COLLECT_S:-600}" python3 -m dreamitate_jax.cli collect --task push_shape --split train \
    --episodes "$COLLECT_EPS" --seed "$seed" --out "/tmp/more_$seed" --size 384x224 --fps 6 --steps 3 --no-progress \
    2>&1 | tee "$OUT/collect.log" | tail -3
  python3 experiments/resize_episodes.py "/tmp/more_$seed" "/tmp/more_${seed}_192" --size 192x112 | tail -1
  for d in "/tmp/more_${seed}_192"/ep_*; do [ -f "$d/meta.json" ] && ln -sfn "$d" "$DATA/s${seed}_$(basename "$d")"; done
  echo "training episodes: $(ls "$DATA" | wc -l)"
fi
# MORE_DATA="DIR ...": further folders of 192x112 training episodes (e.g. data/push_ov_s1_192,
# carried in a call of their own), linked into DATA as <folder>_ep_*
for m in ${MORE_DATA:-}; do
  for d in "$m"/ep_*; do [ -f "$d/meta.json" ] && ln -sfn "$(cd "$d" && pwd)" "$DATA/$(basename "$m")_$(basename "$d")"; done
  echo "training episodes with $m: $(ls "$DATA" | wc -l)"
done
RUN=$RUN DATA=$DATA TOTAL=${TRAIN_S:-850} NO_VAE_CKPT=1 \
  EXTRA="--vae-pack assets/checkpoints/push_shape_small_vae --compute-dtype ${DTYPE:-bfloat16} $EXTRA" \
  bash experiments/gpu/train_small.sh
[ -f "$RUN/pack/pipeline.json" ] || { echo "no pack exported"; exit 1; }
left=$(( DEADLINE - $(date +%s) ))
echo "training done; $left s of the job left"
# P5 first (the model's own figure), then P7 in what is left
CK=$RUN/pack P7=0 GEN_TIMEOUT=${GEN_TIMEOUT:-240} bash experiments/gpu/evaluate_small.sh
left=$(( DEADLINE - $(date +%s) - 15 ))
if [ "$left" -gt "${P7_MIN_S:-240}" ]; then
  # evaluate_small.sh runs P5 again unless told otherwise: call the P7 half directly
  CK=$RUN/pack EVAL_TIMEOUT=$left P5=0 bash experiments/gpu/evaluate_small.sh
else
  echo "P7 not run: $left s left"
fi
tar czf "$OUT/logs.tgz" -C "$OUT" $(cd "$OUT" && ls *.log *.txt *.jsonl 2>/dev/null)
# the persistent compilation cache (the train step took 146-202 s to compile on an H100): a next
# session on the same card, JAX and code unpacks it into /tmp first (tar xzf jax_cache.tgz -C /tmp)
if [ -d "${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}" ]; then
  tar czf "$OUT/jax_cache.tgz" -C "$(dirname "${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}")" \
    "$(basename "${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}")"
  echo "compilation cache: $(du -h "$OUT/jax_cache.tgz" | cut -f1)"
fi
echo "job done after $(( $(date +%s) - T_JOB )) s"
