#!/usr/bin/env bash
# A headless screenshot of a Rerun recording (the README's docs/rerun.png), with the viewer of the venv's rerun-sdk.
#   scripts/rerun_screenshot.sh [REC.rrd] [OUT.png]
# Without REC.rrd it first records 2 episodes of the naive policy (with the render camera). Needs a Vulkan
# device (lavapipe on CPUs, see scripts/setup.sh); takes a few seconds.
set -euo pipefail
cd "$(dirname "$0")/.."
REC=${1:-}
OUT=${2:-docs/rerun.png}
if [ -z "$REC" ]; then
  TMP=$(mktemp -d)
  trap 'rm -rf "$TMP"' EXIT
  REC="$TMP/naive.rrd"
  .venv/bin/python eval/evaluate.py --policy naive --episodes 2 --seeds 0 --num-envs 1 --num-workers 0 \
    --rerun "$REC" --rerun-episodes 2 --rerun-rgb
fi
mkdir -p "$(dirname "$OUT")"
.venv/bin/rerun --headless --bind 127.0.0.1 --port 19876 --window-size 1200x800 --screenshot-to "$OUT" "$REC"
echo "wrote $OUT"
