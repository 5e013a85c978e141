#!/bin/bash
# Regenerates tests/data/fixtures/nocs_tiny: a tiny NOCS-layout set rendered by our generator
# (160x120, REAL275 intrinsics scaled by 1/4; 6 train + 4 test images on disjoint shapes).
set -euo pipefail
cd "$(dirname "$0")/../.."
OUT=tests/data/fixtures/nocs_tiny
rm -rf "$OUT"
INTR=147.753125,147.5419375,80.25625,60.65271,160,120
.venv/bin/lapose data generate --out "$OUT" --split train --images 6 --seed 11 --objects 2-3 --workers 1 --no-progress --intrinsics $INTR
.venv/bin/lapose data generate --out "$OUT" --split test --images 4 --seed 12 --objects 2-3 --workers 1 --no-progress --intrinsics $INTR
rm -rf "$OUT/.progress" "$OUT/.staging"
du -sh "$OUT"
