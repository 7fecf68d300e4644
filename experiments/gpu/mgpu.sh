#!/bin/bash
# #5's attention lead in one call: the kernel grid of benchmarks/attention_kernel.py (cuDNN, XLA
# and the Mosaic GPU kernel's tuning configurations at the SVD step's two long spatial-attention
# shapes), then the full UNet step with the best configuration it found (and the padded-query
# and fast_norm combinations), beside diffusers eager in the same process when diffusers is
# importable (WHL=.whl_diff before common.sh). Logs and JSON lines under $OUT.
cd "$(dirname "$0")/../.." || exit 1
source experiments/gpu/common.sh
timeout ${ATTN_S:-150} python3 benchmarks/attention_kernel.py --out "$OUT/attention_kernel.jsonl" 2>&1 \
  | grep -v "^W0\|^I0" | tee "$OUT/attention_kernel.log"
# the best configuration at 5,376 tokens as variant parts (mqN+mkvN+mcsN); none: the kernel's defaults
BEST=$(python3 - "$OUT/attention_kernel.jsonl" <<'PY'
import json, sys
try:
    rec = json.loads(open(sys.argv[1]).read().splitlines()[-1])
    rows = [r for r in rec["rows"] if r["tokens"] == 5376 and r["impl"].startswith("mgpu") and "ms" in r]
    b = min(rows, key=lambda r: r["ms"])["impl"].split()
    print(f"mq{b[1][1:]}+mkv{b[2][2:]}+mcs{b[3][5:]}")
except Exception:
    print("")
PY
)
echo "best mgpu configuration: ${BEST:-none}"
V="mgpu_attn${BEST:++$BEST}"
TORCH=--skip-torch
python3 -c "import diffusers" 2>/dev/null && TORCH=--skip-compile
timeout ${UNET_S:-360} python3 benchmarks/unet_step.py $TORCH --iters ${ITERS:-10} --warmup 3 \
  --out "$OUT/unet_step.jsonl" --variants "$V" "$V+mpadq" "$V+fast_norm" fast_norm 2>&1 \
  | grep -v "^W0\|^I0" | tee "$OUT/unet_step.log" | grep -E "ms|rror|ailed" | tail -20
echo "mgpu.sh done after $(elapsed) s"
