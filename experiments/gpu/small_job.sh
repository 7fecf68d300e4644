#!/bin/bash
# The small push-shape model from scratch on the shipped frozen VAE, then its P5 generations and
# the P7 evaluation, as one job of JOB_SECONDS (default 1600) that outlives one device call:
#   bash experiments/gpu/detach.sh start small bash experiments/gpu/small_job.sh
#   bash experiments/gpu/detach.sh wait small 570 'pack.tar.*'      (each later call)
# Carry data/push_ov_192 (experiments/resize_episodes.py), data/push_test (or TEST_EPS=48 collects it
# here), .whl (MJX for P7; without P7, MuJoCo and trimesh suffice) and .gl.
# On a bare machine (no training data carried), COLLECT_EPS=N collects the whole training set here
# (with WARM=1 its first 40 episodes come before the warm-up, the rest while it compiles), e.g.
#   COLLECT_EPS=5400 COLLECT_S=560 WARM=1 TEST_EPS=48 bash experiments/gpu/detach.sh start small ...
# DATA_ONLY=1: stop once the data are in DATA (checked on a 2-core CPU with MUJOCO_GL=osmesa,
# COLLECT_EPS=44 WARM=1: 40 then 4 more episodes, all 44 linked into DATA, 107 s; 2026-12-25).
# (The full-config train-step benchmark is stage `train` of benchmarks.sh, a call of its own: on
# 2026-12-22 its first of four measurements did not finish in 240 s.)
# TRAIN_S: the training's own budget (start-up, compile and export included; default: what is
# left of JOB_SECONDS but P5_RESERVE).
cd "$(dirname "$0")/../.." || exit 1
T_JOB=$(date +%s)
DEADLINE=$(( T_JOB + ${JOB_SECONDS:-1600} ))
# the wheels, EGL and XLA flags once, exported to every step: on 2026-12-22 the P5 and P7 steps,
# each setting itself up again, ran without trimesh on the path (the training step had it;
# common.sh now also reuses an earlier install in /tmp/site)
export WHL=${WHL:-.whl}
source experiments/gpu/common.sh
# MuJoCo and trimesh are needed to collect episodes and for P5 / P7, not to train: a job that only
# trains (P5=0, no collection, P7 out of reach) runs without their wheels, leaving the call's room for data
if [ "${P5:-1}" != 0 ] || [ "${COLLECT_EPS:-0}" -gt 0 ] || [ "${TEST_EPS:-0}" -gt 0 ] || [ "${P7_MIN_S:-240}" -lt 100000 ]; then
  python3 -c "import mujoco, trimesh" || { echo "mujoco / trimesh not importable"; exit 1; }
fi
RUN=${RUN:-runs/small_job}
DATA=${DATA:-data/push_ov_192}
# TEST_EPS=N: collect the P5 test split here first (N episodes, seed 0, 384x224: the same scenes
# as a CPU collection) into TEST_DATA (default data/push_test) when that is not carried
export TEST_DATA=${TEST_DATA:-data/push_test}
if [ "${TEST_EPS:-0}" -gt 0 ] && [ ! -d "$TEST_DATA" ]; then
  timeout -k 30 -s INT 300 python3 -m dreamitate_jax.cli collect --task push_shape --split test --episodes "$TEST_EPS" \
    --out "$TEST_DATA" --size 384x224 --fps 6 --workers "${COLLECT_WORKERS:-13}" --no-progress 2>&1 | tail -1
  echo "test split collected after $(( $(date +%s) - T_JOB )) s"
fi
# WARM=1: compile the UNet's train step while the episodes below are collected. The same
# training call on 40 of the carried episodes runs in the background, writes its compiled
# programs to the persistent compilation cache and is stopped at its first step; the real run
# then reads them (the step's program does not depend on the number of clips). Its compile had
# taken 146-202 s of each job (2026-12-22).
# JAX_CACHE_TGZ=FILE: a jax_cache.tgz from an earlier job (same card kind, JAX and code), carried
# in: unpacked before the warm-up, so that the train step's 146-210 s compile becomes a cache read
CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jax_cache}
if [ -n "${JAX_CACHE_TGZ:-}" ] && [ -f "$JAX_CACHE_TGZ" ]; then
  mkdir -p "$CACHE_DIR" && tar xzf "$JAX_CACHE_TGZ" -C "$CACHE_DIR" --strip-components=1 \
    && echo "compilation cache: $(ls "$CACHE_DIR" | wc -l) entries from $JAX_CACHE_TGZ"
fi
# the cache as it is now, to $OUT/jax_cache.tgz (written whole, then renamed: a wait call may copy it)
save_cache() {
  [ -d "$CACHE_DIR" ] || return 0
  tar czf "$OUT/jax_cache.tgz.tmp" -C "$(dirname "$CACHE_DIR")" "$(basename "$CACHE_DIR")" \
    && mv "$OUT/jax_cache.tgz.tmp" "$OUT/jax_cache.tgz" && echo "compilation cache: $(du -h "$OUT/jax_cache.tgz" | cut -f1)"
}
# COLLECT_EPS=N: collect N more training episodes here (scene seed COLLECT_SEED, default 1,
# so new scenes; COLLECT_WORKERS processes, default 13; at most COLLECT_S s, default 600), resized
# to 192x112 and linked into DATA as s<seed>_ep_*: on 2026-12-22 the model fitted its 968
# training clips and did not generalise to the test shapes. On a bare machine (nothing carried:
# data do not persist between sessions) this is the whole training set.
mkdir -p "$DATA"
collect_more() {  # N: episodes 0..N-1 of seed COLLECT_SEED (a collection resumes: those present are kept)
  local seed=${COLLECT_SEED:-1}
  timeout -k 30 -s INT "${COLLECT_S:-600}" python3 -m dreamitate_jax.cli collect --task push_shape --split train \
    --episodes "$1" --seed "$seed" --out "/tmp/more_$seed" --size 384x224 --fps 6 --steps 3 \
    --workers "${COLLECT_WORKERS:-13}" --no-progress 2>&1 | tee -a "$OUT/collect.log" | tail -3
  echo "collected $(ls -d /tmp/more_$seed/ep_* 2>/dev/null | wc -l) episodes after $(( $(date +%s) - T_JOB )) s"
  python3 experiments/resize_episodes.py "/tmp/more_$seed" "/tmp/more_${seed}_192" --size 192x112 --workers 16 | tail -1
  for d in "/tmp/more_${seed}_192"/ep_*; do [ -f "$d/meta.json" ] && ln -sfn "$d" "$DATA/s${seed}_$(basename "$d")"; done
  echo "training episodes: $(ls "$DATA" | wc -l) after $(( $(date +%s) - T_JOB )) s"
}
# the warm-up below trains on 40 of DATA's episodes: with fewer carried, the collection's first 40
# come first (the rest are collected while it compiles)
if [ -n "${WARM:-}" ] && [ "${COLLECT_EPS:-0}" -gt 0 ] && [ "$(ls "$DATA" | wc -l)" -lt 40 ]; then
  collect_more $(( COLLECT_EPS < 40 ? COLLECT_EPS : 40 ))
fi
WARM_PID=
# matches the warm-up's timeout and python (timeout runs in a process group of its own)
WARM_PAT="train_small_push.py --data /tmp/warm_data"
if [ -n "${WARM:-}" ] && [ -z "${DATA_ONLY:-}" ]; then
  rm -rf /tmp/warm_data /tmp/warm_run && mkdir -p /tmp/warm_data /tmp/warm_out
  for d in $(ls "$DATA" | head -40); do ln -sfn "$(cd "$DATA/$d" && pwd)" "/tmp/warm_data/$d"; done
  OUT=/tmp/warm_out XLA_PYTHON_CLIENT_MEM_FRACTION=0.4 RUN=/tmp/warm_run DATA=/tmp/warm_data TOTAL=3000 NO_VAE_CKPT=1 \
    EXTRA="--vae-pack assets/checkpoints/push_shape_small_vae --compute-dtype ${DTYPE:-bfloat16} $EXTRA" \
    setsid bash experiments/gpu/train_small.sh > /tmp/warm_out/job.log 2>&1 &
  WARM_PID=$!
  ( t=0; until grep -q "first step" /tmp/warm_out/train.log 2>/dev/null || [ $t -ge 900 ]; do sleep 2; t=$((t + 2)); done
    grep -h "first step" /tmp/warm_out/train.log
    # KILL, not INT: nothing of the warm-up is kept but the cache (written before the step ran)
    pkill -KILL -f "$WARM_PAT" ) &
fi
if [ "${COLLECT_EPS:-0}" -gt 0 ]; then
  collect_more "$COLLECT_EPS"
fi
[ -n "${DATA_ONLY:-}" ] && { echo "DATA_ONLY: $(ls "$DATA" | wc -l) training episodes in $DATA; stopping"; exit 0; }
if [ -n "$WARM_PID" ]; then
  # the warm-up must be gone (its GPU memory freed) before the real run starts: it gets at most
  # WARM_WAIT s (default 150) more to reach its first step
  t=0; while kill -0 "$WARM_PID" 2>/dev/null && [ $t -lt "${WARM_WAIT:-150}" ]; do sleep 2; t=$((t + 2)); done
  pkill -KILL -f "$WARM_PAT"; wait "$WARM_PID"; echo "warm-up: $(grep -h "first step" /tmp/warm_out/train.log || echo 'no first step'; tail -2 /tmp/warm_out/job.log)"
  cp /tmp/warm_out/train.log "$OUT/warm_train.log" 2>/dev/null
  # at once, not only at the job's end: a take-back mid-job then still leaves a fetched cache
  save_cache
fi
# MORE_DATA="DIR ...": further folders of 192x112 training episodes (e.g. data/push_ov_s1_192,
# carried in a call of their own), linked into DATA as <folder>_ep_*; each folder is waited for
# up to MORE_DATA_WAIT s (default 120) in all, so that a warm compile cache (which makes the
# warm-up end in seconds) does not start training before the data calls have landed
t=0
for m in ${MORE_DATA:-}; do
  while [ ! -d "$m" ] && [ $t -lt "${MORE_DATA_WAIT:-120}" ]; do sleep 2; t=$((t + 2)); done
  if [ -d "$m" ]; then python3 experiments/chunk_episodes.py --join "$m" --out "$DATA"
  else echo "MORE_DATA folder $m did not arrive; training without it"; fi
done
# TRAIN_S: unset, what is left of JOB_SECONDS but P5_RESERVE s (default 180) for the P5 measure
TRAIN_S=${TRAIN_S:-$(( DEADLINE - $(date +%s) - ${P5_RESERVE:-180} ))}
echo "training for $TRAIN_S s from $(( $(date +%s) - T_JOB )) s"
# the cache once the first step has run (its compiled programs are in it), not only at the job's
# end: a take-back mid-training still leaves a cache a wait call can fetch for the next job
rm -f "$OUT/train.log"
( t=0; until grep -q "first step" "$OUT/train.log" 2>/dev/null || [ $t -ge "$TRAIN_S" ]; do sleep 5; t=$((t + 5)); done
  grep -q "first step" "$OUT/train.log" 2>/dev/null && save_cache ) &
CACHE_WATCH=$!
RUN=$RUN DATA=$DATA TOTAL=$TRAIN_S NO_VAE_CKPT=1 \
  EXTRA="--vae-pack assets/checkpoints/push_shape_small_vae --compute-dtype ${DTYPE:-bfloat16} $EXTRA" \
  bash experiments/gpu/train_small.sh
# done with the watcher before the job's last save_cache (they share its temporary file): after a
# first step it is saving (or about to), so it is waited for; before one it is only sleeping
grep -q "first step" "$OUT/train.log" 2>/dev/null || kill "$CACHE_WATCH" 2>/dev/null
wait "$CACHE_WATCH" 2>/dev/null
[ -f "$RUN/pack/pipeline.json" ] || { echo "no pack exported"; exit 1; }
left=$(( DEADLINE - $(date +%s) ))
echo "training done; $left s of the job left"
# P5 first (the model's own figure), then P7 in what is left
# (P5=0: not here; e.g. measured on a CPU from the returned pack, when device time is short)
[ "${P5:-1}" != 0 ] && CK=$RUN/pack P7=0 GEN_TIMEOUT=${GEN_TIMEOUT:-240} bash experiments/gpu/evaluate_small.sh
left=$(( DEADLINE - $(date +%s) - 15 ))
if [ "$left" -gt "${P7_MIN_S:-240}" ]; then
  # evaluate_small.sh runs P5 again unless told otherwise: call the P7 half directly
  CK=$RUN/pack EVAL_TIMEOUT=$left P5=0 bash experiments/gpu/evaluate_small.sh
else
  echo "P7 not run: $left s left"
fi
tar czf "$OUT/logs.tgz" -C "$OUT" $(cd "$OUT" && ls *.log *.txt *.jsonl 2>/dev/null)
# the persistent compilation cache again, with what P5 / P7 compiled: a next session on the same
# card kind, JAX and code carries it in as JAX_CACHE_TGZ
save_cache
echo "job done after $(( $(date +%s) - T_JOB )) s"
