#!/usr/bin/env bash
# Blender review loop, headless: build the add-on, save an AR-preview .blend, then correct and export with bpy.
# Usage: examples/blender_review/run.sh [POSES.jsonl] [OUT]   (default: the sample's poses_gt.jsonl, out/examples/blender_review)
set -euo pipefail
POSES=${1:-examples/sample_sequence/poses_gt.jsonl}
OUT=${2:-out/examples/blender_review}
LAPOSE=${LAPOSE:-.venv/bin/lapose}
PYTHON=${PYTHON:-.venv/bin/python}
mkdir -p "$OUT"
"$LAPOSE" addon build --out "$OUT/addon"                                   # -> $OUT/addon/lapose_studio-0.1.0.zip
"$LAPOSE" addon scene "$POSES" --blend "$OUT/preview.blend" --proxy MESH     # open it in Blender to look around
"$PYTHON" examples/blender_review/review.py "$OUT/addon" "$POSES" "$OUT"    # scale fix + corrected poses + samples
