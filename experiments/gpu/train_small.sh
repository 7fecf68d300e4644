#!/bin/bash
# Train the small push-shape model on data/push_ov in one bounded GPU job (P5) and leave the
# exported pack in $RUN/pack (plus a copy split into 15 MB parts: pack.tar.aa, ...).
#   TOTAL=530 VAE_S=110 bash experiments/gpu/train_small.sh
cd "$(dirname "$0")/../.." && source experiments/gpu/common.sh
DATA=${DATA:-data/push_ov}
echo "episodes: $(ls "$DATA" | wc -l)"
RUN=${RUN:-/tmp/push_small}
timeout -s INT $(( ${TOTAL:-530} + 35 )) python3 experiments/train_small_push.py --data "$DATA" --out "$RUN" \
  --total-seconds "${TOTAL:-530}" --export-margin 40 --vae-seconds "${VAE_S:-110}" --export "$RUN/pack" \
  --no-progress --log-every 200 --workers 12 $EXTRA 2>&1 | tee "$OUT/train.log" | grep --line-buffered -vE "^step [0-9]*[1-9]00 "
echo "train rc=$? after $(elapsed) s"
if [ -f "$RUN/pack/pipeline.json" ]; then
  tar cf - -C "$RUN" pack | split -b 15M - "$OUT/pack.tar."
fi
# the VAE pack (4 MB) and its latest checkpoint (13 MB): carry RUN/vae_ckpt into the next call
# (RUN under the repository, e.g. RUN=runs/push_small) and the VAE stage goes on from there
[ -f "$RUN/vae/pipeline.json" ] && cp -r "$RUN/vae" "$OUT/vae"
if [ -d "$RUN/vae_ckpt" ]; then
  last=$(ls "$RUN/vae_ckpt" | grep -E '^[0-9]+$' | sort -n | tail -1)
  [ -n "$last" ] && mkdir -p "$OUT/vae_ckpt" && cp -r "$RUN/vae_ckpt/$last" "$OUT/vae_ckpt/"
fi
echo "total $(elapsed) s"
