#!/usr/bin/env bash
# Fine-tune the pose network on the training samples exported from Blender (examples/blender_review first).
# Usage: examples/finetune_from_corrections/run.sh [INIT_CKPT] [SAMPLES] [OUT]
#   INIT_CKPT default: a randomly initialised tiny checkpoint written to OUT (PRESET must match INIT_CKPT's preset).
set -euo pipefail
OUT=${3:-out/examples/finetune_from_corrections}
SAMPLES=${2:-out/examples/blender_review/samples}
PRESET=${PRESET:-tiny}
LAPOSE=${LAPOSE:-.venv/bin/lapose}
PYTHON=${PYTHON:-.venv/bin/python}
mkdir -p "$OUT"
INIT=${1:-$OUT/init_$PRESET.pt}
if [ ! -f "$INIT" ]; then
  echo "no INIT_CKPT given: writing an untrained $PRESET checkpoint to $INIT"
  "$PYTHON" -c "import sys; from lapose.model.checkpoint import write_random_checkpoint as w; w(sys.argv[1], sys.argv[2])" "$INIT" "$PRESET"
fi
"$LAPOSE" train --preset "$PRESET" --init "$INIT" --data "$SAMPLES" --out "$OUT/run" \
  --epochs 1 --batch-size 4 --max-steps 3 --workers 0 --no-progress --device cpu
"$LAPOSE" info >/dev/null 2>&1 || true
echo "fine-tuned checkpoint: $OUT/run/model.pt"
