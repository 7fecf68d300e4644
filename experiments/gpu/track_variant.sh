#!/bin/bash
# The tracking benchmark on a patched copy of the tree (an A/B of a tracker change on the same
# machine, in the same call): PATCH (default: the one-render-for-both-views joint refinement,
# slower on a 2-core CPU -- benchmarks/RESULTS.md, session 19) is applied to a copy under /tmp;
# arguments go to benchmarks/tracking.py.
cd "$(dirname "$0")/../.." || exit 1
PATCH=${PATCH:-experiments/gpu/joint_views_vmap.patch}
DST=/tmp/track_variant
OUT=$(mkdir -p "${OUT:-out/gpu}" && cd "${OUT:-out/gpu}" && pwd)  # absolute: the benchmark runs in the copy
rm -rf "$DST" && mkdir -p "$DST"
tar --exclude=./.whl --exclude=./.whl_eval --exclude=./.gl --exclude=./data --exclude=./runs --exclude=./out --exclude=./.git --exclude=./.venv --exclude=./.pytest_cache -cf - . | tar -xf - -C "$DST"
(cd "$DST" && patch -p1 -s < "$PATCH") || { echo "track_variant: $PATCH does not apply"; exit 1; }
cd "$DST" && exec python3 benchmarks/tracking.py --out "$OUT/tracking_variant.json" "$@"
