#!/bin/bash
# #5's leads after session 46, in one call: benchmarks/unet_parts.py (the temporal self-attention
# as XLA runs it against the Pallas frames-major kernel over a grid of blocks; the temporal convs
# as cuDNN's (3, 1) convolution against one GEMM; GroupNorm two-pass against ShiftedGroupNorm, at
# the step's shapes), then the full UNet step with those forms (the kernel with the best blocks
# the parts run found at the top level), interleaved rounds against the default, beside diffusers
# eager in the same process when diffusers is importable (WHL=.whl_diff). Logs under $OUT.
cd "$(dirname "$0")/../.." || exit 1
source experiments/gpu/common.sh
timeout ${PARTS_S:-200} python3 benchmarks/unet_parts.py --out "$OUT/unet_parts.jsonl" 2>&1 \
  | grep -v "^W0\|^I0" | tee "$OUT/unet_parts.log"
# the best kernel blocks at the top level as a variant part (tbBSxWxS); none: the kernel's defaults
TB=$(python3 - "$OUT/unet_parts.jsonl" <<'PY'
import json, sys
try:
    rec = json.loads(open(sys.argv[1]).read().splitlines()[-1])
    print("tb" + rec["best_per_level"]["tattn:l1"].split()[1])
except Exception:
    print("")
PY
)
echo "best temporal-attention blocks: ${TB:-default}"
K="pallas_tattn${TB:++$TB}"
# VARIANTS overrides the list; @K in it stands for the kernel variant with those blocks
V=${VARIANTS:-"two_pass_norm+xla_tattn xla_tattn two_pass_norm @K tconv_gemm"}
V=${V//@K/$K}
TORCH=--skip-torch
python3 -c "import diffusers" 2>/dev/null && TORCH=--skip-compile
timeout ${UNET_S:-380} python3 benchmarks/unet_step.py $TORCH --iters ${ITERS:-10} --warmup 3 \
  --interleave ${ROUNDS:-2} --out "$OUT/unet_step.jsonl" \
  --variants $V 2>&1 \
  | grep -v "^W0\|^I0" | tee "$OUT/unet_step.log" | grep -E "ms|rror|ailed" | tail -24
echo "parts.sh done after $(elapsed) s"
