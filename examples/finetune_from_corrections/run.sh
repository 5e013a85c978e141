#!/usr/bin/env bash
# Fine-tune the pose network on the training samples exported from Blender (examples/blender_review first).
# Usage: examples/finetune_from_corrections/run.sh [INIT_CKPT] [SAMPLES] [OUT]
#   INIT_CKPT default: the bundled models/lapose_default.pt (preset small) if present, else an untrained tiny
#   checkpoint written to OUT.  PRESET must be INIT_CKPT's preset.
set -euo pipefail
OUT=${3:-out/examples/finetune_from_corrections}
SAMPLES=${2:-out/examples/blender_review/samples}
LAPOSE=${LAPOSE:-.venv/bin/lapose}
PYTHON=${PYTHON:-.venv/bin/python}
mkdir -p "$OUT"
if [ $# -ge 1 ]; then
  INIT=$1; PRESET=${PRESET:-small}
elif [ -f models/lapose_default.pt ]; then
  INIT=models/lapose_default.pt; PRESET=small
else
  PRESET=${PRESET:-tiny}; INIT=$OUT/init_$PRESET.pt
  echo "no bundled model: writing an untrained $PRESET checkpoint to $INIT"
  "$PYTHON" -c "import sys; from lapose.model.checkpoint import write_random_checkpoint as w; w(sys.argv[1], sys.argv[2])" "$INIT" "$PRESET"
fi
echo "fine-tuning $INIT (preset $PRESET) on $SAMPLES"
"$LAPOSE" train --preset "$PRESET" --init "$INIT" --data "$SAMPLES" --out "$OUT/run" \
  --epochs 1 --batch-size 4 --max-steps 3 --workers 0 --no-progress --device cpu
echo "fine-tuned checkpoint: $OUT/run/model.pt"
