#!/bin/bash
# Train the small push-shape model on data/push_ov in one bounded GPU job (P5) and leave the
# exported pack in $RUN/pack (plus a copy split into 15 MB parts: pack.tar.aa, ...).
#   TOTAL=530 VAE_S=110 bash experiments/gpu/train_small.sh
# LC_BENCH=1: benchmarks/latent_cache.py first (its time comes out of TOTAL)
# VAE_FIRST=1 RUN=runs/vae_run: continue RUN/vae_ckpt for VAE_S s, then the UNet in what is left
# COMMON: arguments of both calls (e.g. --config tiny); EXTRA: of the UNet call only
# Training (the UNet on the shipped VAE) and the P5 generations in one call (carry data/push_ov_192,
# data/push_test, .whl_eval, .gl; the pack never leaves the machine):
#   export WHL=.whl_eval; RUN=runs/gpu1 DATA=data/push_ov_192 TOTAL=390 NO_VAE_CKPT=1 \
#     EXTRA="--vae-pack assets/checkpoints/push_shape_small_vae" bash experiments/gpu/train_small.sh; \
#   CK=runs/gpu1/pack P7=0 bash experiments/gpu/evaluate_small.sh
cd "$(dirname "$0")/../.." && source experiments/gpu/common.sh
if [ -n "$LC_BENCH" ]; then
  # first the latent cache's gain on this GPU (benchmarks/latent_cache.py, <= 110 s), then the
  # training in what is left of TOTAL
  timeout -k 30 -s INT 110 python3 benchmarks/latent_cache.py --json "$OUT/latent_cache.jsonl" 2>&1 | tee "$OUT/latent_cache.log" | tail -4
  TOTAL=$(( ${TOTAL:-530} - $(elapsed) )); T0=$(date +%s)
fi
DATA=${DATA:-data/push_ov}
echo "episodes: $(ls "$DATA" | wc -l)"
RUN=${RUN:-/tmp/push_small}
# VAE_INIT=PACK: the VAE stage starts from that pack's VAE (fresh optimiser), e.g. one trained on a CPU
COMMON="$COMMON ${VAE_INIT:+--vae-init $VAE_INIT}"
if [ -n "$VAE_FIRST" ]; then
  # continue the VAE checkpoint carried in RUN/vae_ckpt for VAE_S seconds (rewrites RUN/vae), then
  # train the UNet on it with what is left of TOTAL
  timeout -k 30 -s INT $(( ${VAE_S:-110} + 60 )) python3 experiments/train_small_push.py --data "$DATA" --out "$RUN" \
    --stage vae --vae-seconds "${VAE_S:-110}" --vae-steps 100000 --no-progress --log-every 200 --workers 12 $COMMON \
    2>&1 | tee "$OUT/train_vae.log" | tail -8
  echo "vae rc=$? after $(elapsed) s"
  TOTAL=$(( ${TOTAL:-530} - $(elapsed) )); EXTRA="--stage unet $EXTRA"
fi
timeout -k 30 -s INT $(( ${TOTAL:-530} + 35 )) python3 experiments/train_small_push.py --data "$DATA" --out "$RUN" \
  --total-seconds "${TOTAL:-530}" --export-margin 40 --vae-seconds "${VAE_S:-110}" --export "$RUN/pack" \
  --no-progress --log-every 200 --workers 12 $COMMON $EXTRA 2>&1 | tee "$OUT/train.log" | grep --line-buffered -vE "^step [0-9]*[1-9]00 "
echo "train rc=$? after $(elapsed) s"
if [ -f "$RUN/pack/pipeline.json" ]; then
  tar cf - -C "$RUN" pack | split -b 15M - "$OUT/pack.tar."
fi
# the VAE pack (4 MB) and its latest checkpoint (13 MB), one archive each (the device returns at
# most 8 files): unpack vae_ckpt.tar into RUN/vae_ckpt and carry it into the next call (RUN under
# the repository, e.g. RUN=runs/push_small), and the VAE stage goes on from there
[ -f "$RUN/vae/pipeline.json" ] && tar cf "$OUT/vae.tar" -C "$RUN" vae
if [ -d "$RUN/vae_ckpt" ] && [ -z "$NO_VAE_CKPT" ]; then  # NO_VAE_CKPT=1: not returned
  last=$(ls "$RUN/vae_ckpt" | grep -E '^[0-9]+$' | sort -n | tail -1)
  [ -n "$last" ] && tar cf "$OUT/vae_ckpt.tar" -C "$RUN/vae_ckpt" "$last"
fi
echo "total $(elapsed) s"
