#!/usr/bin/env bash
# The closed loop, end to end: new-domain footage -> model poses -> a scripted annotator corrects the most
# uncertain ones in Blender (the add-on, from its zip) -> fine-tune on the exported samples (+ replay) ->
# re-run on held-out footage of the same domain, scored against the generator's labels.
#
# Usage: examples/closed_loop/run.sh [--quick] [OUT]        (default OUT: out/examples/closed_loop[_quick])
#   full: 5 sequences to correct (CORRECT_SEQS), 6 other sequences held out (seeds below);
#   --quick: one 16-frame sequence, the first half corrected, the second half held out ("the rest of the
#   footage"), per-frame corrections (fusion would carry a correction into the held-out frames)
# Environment (defaults in brackets; full / --quick):
#   LOOP_DATA   where the sequences are rendered [OUT/data]; rendering resumes, so a second run reuses them
#   K_PER_SEQ   instances corrected per correction sequence, most uncertain first [4 / 12]
#   CORRECT_SEQS  how many sequences to correct (seeds 101, 102, ...; full run only) [5]; e.g. 13 with K_PER_SEQ=4:
#               52 corrections, the curve's last point (docs/closed_loop.md)
#   STEPS       fine-tune steps [600 / 60];  TIME_MIN: wall-clock cap of the fine-tune in minutes [15 / 3]
#   BATCH       fine-tune batch size [16 / 8]
#   LR          fine-tune peak learning rate [lapose train's default]
#   COORD_WEIGHT  weight of the NOCS loss in the fine-tune (`lapose train --coord-weight`; the exported NOCS
#               maps are the category proxy's, docs/closed_loop.md) [lapose train's default: the base's own]
#   ANCHOR      L2-SP weight of the fine-tune (`lapose train --anchor-weight`: pulls the weights toward BASE's;
#               measured in docs/closed_loop.md, it did not reduce forgetting there) [0: off]
#   EMA         decay of the fine-tune's weight average (`lapose train --ema-decay`, 0 < EMA < 1; model.pt is then
#               the average) [empty: off]
#   TRAIN_SEED  the fine-tune's `lapose train --seed` [0]
#   TRAIN_ONLY  network modules the fine-tune trains, space-separated (`lapose train --train-only`); empty: all []
#   PRECISION   the fine-tune's `lapose train --precision` (auto, fp32, bf16) [auto]
#   DEPTH_FACTORS  BASE's depth calibration in the fine-tuned model: keep (`--keep-depth-calibration`) or drop
#               (written uncalibrated; measured better after a 15-minute whole-network fine-tune) [keep]
#   REPLAY      NOCS-layout training root mixed in (the original training data, e.g. /work/data/bench);
#               empty: a small replay set is rendered by command + seed (REPLAY_IMAGES [64 / 8] images of the
#               original training data's generator settings: seed 2024, plain look, 320x240; 0: no replay)
#   REPLAY_MIX  weight of the replay data against the corrections [1]
#   BASE        the model to fine-tune [models/lapose_default.pt]; it is only read; PRESET: its preset [small]  SCALE: the scale net used
#               by every run, before and after [models/scale_default.pt when present]
#   CORRECT_FUSE  `lapose run --fuse` of the sequences to correct [on]: with the solved world (world.json) the
#               add-on shows one proxy per object and one correction counts for all its frames; off: per frame
#   MASKS       object masks of the exported samples: run (the masks lapose run gave the network, OUT/masks of
#               the base run; the proxy silhouette where it has none) or proxy (the proxy mesh's silhouette) [proxy]
#   OBJECT_LOOKS  `lapose data sequence --object-looks` of every sequence: scene (each object's look drawn anew in
#               every sequence) or object (each object keeps one look, as a user's own objects do) [scene]
#   POOL_SIZE   shapes per category the sequences draw from (`lapose data sequence --pool-size`) [0: the whole
#               test pool, 25 per category]; e.g. 2: the same objects recur across the sequences, as a user's own do
#   SELF_TRAIN  off or on [off]; on: the fine-tune also learns the base's fused poses of the footage nobody corrected
#               (self-training): every held-out sequence is posed with `lapose run --fuse on` and exported by the add-on
#               with "Only reviewed frames" off (annotate.py --corrections 0 --unreviewed model) into OUT/pseudo. The
#               held-out footage then gives the fine-tune its images but no label of its own; it is still scored by the
#               network per frame (full run only: --quick's held-out frames are half of the corrected sequence)
#   SELF_TRAIN_MIX   weight of OUT/pseudo against the corrections' 1 (replay stays REPLAY_MIX) [2]
#   SELF_TRAIN_EXTRA  further folders of seq* sequences of the same footage to learn from the same way, space-separated
#               (e.g. a second held-out set, scored apart) []
#   FRAMES, OBJECTS, INTRINSICS  of each rendered sequence [12, 4 / 8, 3; real275] (the tests render tiny ones)
# Best measured full-run recipe (docs/closed_loop.md, twenty-second session): SELF_TRAIN=on SELF_TRAIN_MIX=2 REPLAY_MIX=9
# LR=2e-4 TIME_MIN=15 STEPS=100000 DEPTH_FACTORS=drop EMA=0.998 (the corrections alone: the same with SELF_TRAIN=off
# REPLAY_MIX=3). The defaults above are older ones, kept so that the documented earlier runs reproduce.
# The last line is `closed loop: before X% after Y%` (share of held-out instances within 10 deg and 0.2 d).
# OUT/result.json holds every figure; OUT/train/model.pt is the fine-tuned model.
set -euo pipefail
QUICK=0
if [ "${1:-}" = "--quick" ]; then QUICK=1; shift; fi
if [ $QUICK = 1 ]; then OUT=${1:-out/examples/closed_loop_quick}; else OUT=${1:-out/examples/closed_loop}; fi
LAPOSE=${LAPOSE:-.venv/bin/lapose}
PYTHON=${PYTHON:-.venv/bin/python}
BASE=${BASE:-models/lapose_default.pt}
PRESET=${PRESET:-small}
INTRINSICS=${INTRINSICS:-real275}
SCALE=${SCALE:-models/scale_default.pt}
CORRECT_FUSE=${CORRECT_FUSE:-on}
DATA=${LOOP_DATA:-$OUT/data}
REPLAY=${REPLAY:-}
REPLAY_MIX=${REPLAY_MIX:-1}
TRAIN_ONLY=${TRAIN_ONLY:-}
LR=${LR:-}
COORD_WEIGHT=${COORD_WEIGHT:-}
ANCHOR=${ANCHOR:-}
EMA=${EMA:-}
TRAIN_SEED=${TRAIN_SEED:-0}
PRECISION=${PRECISION:-auto}
DEPTH_FACTORS=${DEPTH_FACTORS:-keep}
POOL_SIZE=${POOL_SIZE:-0}
MASKS=${MASKS:-proxy}
OBJECT_LOOKS=${OBJECT_LOOKS:-scene}
CORRECT_SEQS=${CORRECT_SEQS:-5}
SELF_TRAIN=${SELF_TRAIN:-off}
SELF_TRAIN_MIX=${SELF_TRAIN_MIX:-2}
SELF_TRAIN_EXTRA=${SELF_TRAIN_EXTRA:-}
if ! [[ "$CORRECT_SEQS" =~ ^[0-9]+$ ]] || [ "$CORRECT_SEQS" -lt 1 ] || [ "$CORRECT_SEQS" -gt 99 ]; then
  # seeds 101.. must stay below the held-out seeds 201-206
  echo "closed loop: error: CORRECT_SEQS=$CORRECT_SEQS is not a whole number from 1 to 99 (e.g. CORRECT_SEQS=13)" >&2; exit 2
fi
if [ $QUICK = 1 ]; then
  CORRECT_SEEDS=(101); HELDOUT_SEEDS=(101); CORRECT_SET=split; HELDOUT_SET=split; CORRECT_FUSE=off
  FRAMES=${FRAMES:-16}; OBJECTS=${OBJECTS:-3}; HALF=$((FRAMES / 2))
  CORRECT_FRAMES="0-$((HALF - 1))"; HELDOUT_FRAMES="$HALF-$((FRAMES - 1))"
  K_PER_SEQ=${K_PER_SEQ:-12}; STEPS=${STEPS:-60}; TIME_MIN=${TIME_MIN:-2}; BATCH=${BATCH:-8}
  REPLAY_IMAGES=${REPLAY_IMAGES:-0}
else
  CORRECT_SEEDS=($(seq 101 $((100 + CORRECT_SEQS)))); HELDOUT_SEEDS=(201 202 203 204 205 206); CORRECT_SET=correct; HELDOUT_SET=heldout
  FRAMES=${FRAMES:-12}; OBJECTS=${OBJECTS:-4}; CORRECT_FRAMES=""; HELDOUT_FRAMES=""
  K_PER_SEQ=${K_PER_SEQ:-4}; STEPS=${STEPS:-600}; TIME_MIN=${TIME_MIN:-15}; BATCH=${BATCH:-16}
  REPLAY_IMAGES=${REPLAY_IMAGES:-64}
fi
if [ ! -f "$BASE" ]; then echo "closed loop: error: base model $BASE not found" >&2; exit 2; fi
case "$PRECISION" in auto|fp32|bf16) ;; *) echo "closed loop: error: PRECISION=$PRECISION is not one of auto, fp32, bf16" >&2; exit 2;; esac
case "$DEPTH_FACTORS" in keep|drop) ;; *) echo "closed loop: error: DEPTH_FACTORS=$DEPTH_FACTORS is not keep or drop" >&2; exit 2;; esac
case "$MASKS" in run|proxy) ;; *) echo "closed loop: error: MASKS=$MASKS is not run or proxy" >&2; exit 2;; esac
case "$OBJECT_LOOKS" in scene|object) ;; *) echo "closed loop: error: OBJECT_LOOKS=$OBJECT_LOOKS is not scene or object" >&2; exit 2;; esac
case "$SELF_TRAIN" in off|on) ;; *) echo "closed loop: error: SELF_TRAIN=$SELF_TRAIN is not off or on" >&2; exit 2;; esac
if [ "$SELF_TRAIN" = on ] && [ $QUICK = 1 ]; then
  echo "closed loop: error: SELF_TRAIN=on needs the full run (--quick holds out half of the corrected sequence)" >&2; exit 2
fi
if [ -n "$SELF_TRAIN_EXTRA" ] && [ "$SELF_TRAIN" != on ]; then
  echo "closed loop: error: SELF_TRAIN_EXTRA is set but SELF_TRAIN=$SELF_TRAIN (set SELF_TRAIN=on)" >&2; exit 2
fi
EXTRA_NAMES=" "
for dir in $SELF_TRAIN_EXTRA; do
  if ! compgen -G "$dir/seq*/frames" > /dev/null; then
    echo "closed loop: error: SELF_TRAIN_EXTRA: $dir has no seq*/frames (a folder of lapose data sequence outputs)" >&2; exit 2
  fi
  name=$(basename "$(realpath "$dir")")   # names the samples and the cached runs: one per folder
  if [ "$name" = "$HELDOUT_SET" ] || [ "$name" = "$CORRECT_SET" ]; then
    echo "closed loop: error: SELF_TRAIN_EXTRA: $dir is named like the loop's own $name set (its samples would collide)" >&2; exit 2
  fi
  if [[ "$EXTRA_NAMES" == *" $name "* ]]; then
    echo "closed loop: error: SELF_TRAIN_EXTRA: two folders are named $name (their samples would collide)" >&2; exit 2
  fi
  EXTRA_NAMES="$EXTRA_NAMES$name "
done
if [ -e "$OUT/train" ]; then echo "closed loop: error: $OUT already holds a run (train/); use another OUT" >&2; exit 2; fi
NUMBER='^([0-9]+\.?[0-9]*|\.[0-9]+)([eE][-+]?[0-9]+)?$'
if ! [[ "$POOL_SIZE" =~ ^[0-9]+$ ]]; then
  echo "closed loop: error: POOL_SIZE=$POOL_SIZE is not a whole number >= 0 (0: the whole pool; e.g. POOL_SIZE=2)" >&2; exit 2
fi
if ! [[ "$K_PER_SEQ" =~ ^[0-9]+$ ]]; then
  echo "closed loop: error: K_PER_SEQ=$K_PER_SEQ is not a whole number >= 0 (e.g. K_PER_SEQ=4)" >&2; exit 2
fi
if [ "$K_PER_SEQ" = 0 ] && [ "$SELF_TRAIN" != on ]; then
  echo "closed loop: error: K_PER_SEQ=0 leaves the fine-tune nothing to learn from (set K_PER_SEQ >= 1, or SELF_TRAIN=on)" >&2; exit 2
fi
if ! [[ "$TRAIN_SEED" =~ ^[0-9]+$ ]]; then
  echo "closed loop: error: TRAIN_SEED=$TRAIN_SEED is not a whole number >= 0 (e.g. TRAIN_SEED=1)" >&2; exit 2
fi
if ! { [[ "$SELF_TRAIN_MIX" =~ $NUMBER ]] && awk -v w="$SELF_TRAIN_MIX" 'BEGIN { exit !(w > 0) }'; }; then
  echo "closed loop: error: SELF_TRAIN_MIX=$SELF_TRAIN_MIX is not a number > 0 (e.g. SELF_TRAIN_MIX=2)" >&2; exit 2
fi
for var in LR COORD_WEIGHT ANCHOR; do
  if [ -n "${!var}" ] && ! [[ "${!var}" =~ $NUMBER ]]; then
    echo "closed loop: error: $var=${!var} is not a number >= 0 (e.g. $var=0.05)" >&2; exit 2
  fi
done
if [ -n "$EMA" ] && ! { [[ "$EMA" =~ $NUMBER ]] && awk -v b="$EMA" 'BEGIN { exit !(b > 0 && b < 1) }'; }; then
  echo "closed loop: error: EMA=$EMA is not a number between 0 and 1 (e.g. EMA=0.995)" >&2; exit 2
fi
mkdir -p "$OUT" "$DATA"
log() { echo "[$(date +%H:%M:%S)] $*"; }

# 1. The new domain: the varied look (photo tables, textured/patterned materials, HDRI light, camera blur,
#    noise, white balance, JPEG) along hand-held paths, REAL275 640x480 intrinsics, 1 sample + fast denoiser.
#    Every sequence is one command with its seed; the default model saw only the plain look.
render() {  # render SET SEED
  local dir="$DATA/$1/seq$2"
  nice -n 5 "$LAPOSE" data sequence --out "$dir" --frames $FRAMES --objects $OBJECTS --seed "$2" --appearance varied --pool-size "$POOL_SIZE" \
    --object-looks "$OBJECT_LOOKS" \
    --intrinsics "$INTRINSICS" \
    --path handheld --sweep 90 --quality fast --workers 1 --no-progress > "$dir.render.json"
}
log "rendering ${#CORRECT_SEEDS[@]} sequence(s) to correct and ${#HELDOUT_SEEDS[@]} held out ($FRAMES frames, $OBJECTS objects)"
mkdir -p "$DATA/$CORRECT_SET" "$DATA/$HELDOUT_SET"
for s in "${CORRECT_SEEDS[@]}"; do render "$CORRECT_SET" "$s"; done
for s in "${HELDOUT_SEEDS[@]}"; do render "$HELDOUT_SET" "$s"; done

# 2. The model's poses on all of it (ground-truth masks: the pose network is what is fine-tuned).  The base
#    model's runs are kept under DATA/poses/<its sha256> and reused by later runs of this script.
SCALE_ARGS=(); if [ -f "$SCALE" ]; then SCALE_ARGS=(--scale-ckpt "$SCALE"); fi
posed() {  # posed CKPT RUN_FOLDER SET SEED FUSE   (runs cached before lapose run wrote masks/ are redone)
  if [ ! -f "$2/poses.jsonl" ] || [ ! -d "$2/masks" ]; then
    nice -n 5 "$LAPOSE" run "$DATA/$3/seq$4" --ckpt "$1" "${SCALE_ARGS[@]}" --gt-masks --fuse "$5" --no-overlays \
      --progress none --overwrite --out "$2" > /dev/null
  fi
}
BEFORE="$DATA/poses/$(sha256sum "$BASE" | cut -c1-16)"
log "lapose run with $BASE (cached in $BEFORE)"
for s in "${CORRECT_SEEDS[@]}"; do
  posed "$BASE" "$BEFORE/$CORRECT_SET-fuse-$CORRECT_FUSE/seq$s" "$CORRECT_SET" "$s" "$CORRECT_FUSE"
done
for s in "${HELDOUT_SEEDS[@]}"; do posed "$BASE" "$BEFORE/$HELDOUT_SET-fuse-off/seq$s" "$HELDOUT_SET" "$s" off; done

# 3. The scripted annotator: the add-on from its zip, most uncertain first, K corrections per sequence.
"$LAPOSE" addon build --out "$OUT/addon" > /dev/null
ZIP=$(ls "$OUT"/addon/lapose_studio-*.zip)
log "annotating: $K_PER_SEQ correction(s) per sequence"
: > "$OUT/annotations.jsonl"
for s in "${CORRECT_SEEDS[@]}"; do
  nice -n 5 "$PYTHON" examples/closed_loop/annotate.py --zip "$ZIP" \
    --poses "$BEFORE/$CORRECT_SET-fuse-$CORRECT_FUSE/seq$s/poses.jsonl" --truth "$DATA/$CORRECT_SET/seq$s/poses_gt.jsonl" \
    --corrections "$K_PER_SEQ" --frames "$CORRECT_FRAMES" --samples "$OUT/samples" --sequence "seq$s" --masks "$MASKS" \
    | tail -n 1 >> "$OUT/annotations.jsonl"
done

# Self-training: the base's fused poses of the footage nobody corrected, exported by the add-on as they are.
if [ "$SELF_TRAIN" = on ]; then
  log "self-training: exporting the base's fused poses of the held-out footage${SELF_TRAIN_EXTRA:+ and $SELF_TRAIN_EXTRA}"
  pseudo() {  # pseudo SEQUENCE_DIR RUN_FOLDER NAME
    if [ ! -f "$2/poses.jsonl" ] || [ ! -d "$2/masks" ]; then
      nice -n 5 "$LAPOSE" run "$1" --ckpt "$BASE" "${SCALE_ARGS[@]}" --gt-masks --fuse on --no-overlays \
        --progress none --overwrite --out "$2" > /dev/null
    fi
    nice -n 5 "$PYTHON" examples/closed_loop/annotate.py --zip "$ZIP" --poses "$2/poses.jsonl" \
      --corrections 0 --unreviewed model --samples "$OUT/pseudo" --sequence "$3" --masks "$MASKS" \
      | tail -n 1 >> "$OUT/pseudo.jsonl"
  }
  : > "$OUT/pseudo.jsonl"
  for s in "${HELDOUT_SEEDS[@]}"; do pseudo "$DATA/$HELDOUT_SET/seq$s" "$BEFORE/$HELDOUT_SET-fuse-on/seq$s" "$HELDOUT_SET-seq$s"; done
  for dir in $SELF_TRAIN_EXTRA; do
    name=$(basename "$(realpath "$dir")")
    for seq in "$dir"/seq*/; do
      seq=${seq%/}; pseudo "$seq" "$BEFORE/extra-$name-fuse-on/$(basename "$seq")" "$name-$(basename "$seq")"
    done
  done
fi

# How good the exported labels are against the generator's truth (mask overlap, rotation, t/d; model-free).
# K_PER_SEQ=0 exports no correction: the fine-tune then learns from the self-training labels alone (a control).
CORRECTION_ARGS=(--data "$OUT/samples")
if [ ! -f "$OUT/samples/train_list.txt" ]; then
  if [ "$SELF_TRAIN" != on ]; then echo "closed loop: error: the annotator exported no correction (K_PER_SEQ=$K_PER_SEQ)" >&2; exit 1; fi
  CORRECTION_ARGS=()
else
  "$PYTHON" bench/closed_loop_labels.py --samples "$OUT/samples" --sequences "$DATA/$CORRECT_SET" \
    --annotations "$OUT/annotations.jsonl" > "$OUT/labels.json"
fi

# 4. Fine-tune from the base model on the exported samples plus replay of the original training data.
#    DEPTH_FACTORS=keep carries the base's depth calibration (lapose calibrate-depth) over; drop writes the
#    fine-tuned model uncalibrated, as the add-on does (the factors are per confidence bin, and the fine-tune
#    moves the confidences: docs/closed_loop.md).
REPLAY_ARGS=()
if [ -z "$REPLAY" ] && [ "$REPLAY_IMAGES" -gt 0 ]; then
  REPLAY="$DATA/replay"
  log "rendering $REPLAY_IMAGES replay images (the original training data's settings, seed 2024)"
  nice -n 5 "$LAPOSE" data generate --out "$REPLAY" --images "$REPLAY_IMAGES" --seed 2024 --split train \
    --intrinsics 295.50625,295.083875,161.0125,121.80542,320,240 --quality balanced --workers 1 --no-progress > /dev/null
fi
# --mix: the weights of the --data roots in order (corrections 1, self-training SELF_TRAIN_MIX, replay REPLAY_MIX).
MIX=(); if [ ${#CORRECTION_ARGS[@]} -gt 0 ]; then MIX+=(1); fi
PSEUDO_ARGS=(); if [ "$SELF_TRAIN" = on ]; then PSEUDO_ARGS=(--data "$OUT/pseudo"); MIX+=("$SELF_TRAIN_MIX"); fi
if [ -n "$REPLAY" ]; then REPLAY_ARGS=(--data "$REPLAY"); MIX+=("$REPLAY_MIX"); fi
if [ ${#MIX[@]} -gt 1 ]; then REPLAY_ARGS+=(--mix "$(IFS=:; echo "${MIX[*]}")"); fi
TRAIN_ONLY_ARGS=(); for m in $TRAIN_ONLY; do TRAIN_ONLY_ARGS+=(--train-only "$m"); done
if [ -n "$LR" ]; then TRAIN_ONLY_ARGS+=(--lr "$LR"); fi
if [ -n "$COORD_WEIGHT" ]; then TRAIN_ONLY_ARGS+=(--coord-weight "$COORD_WEIGHT"); fi
if [ -n "$ANCHOR" ]; then TRAIN_ONLY_ARGS+=(--anchor-weight "$ANCHOR"); fi
if [ -n "$EMA" ]; then TRAIN_ONLY_ARGS+=(--ema-decay "$EMA"); fi
if [ "$DEPTH_FACTORS" = keep ]; then TRAIN_ONLY_ARGS+=(--keep-depth-calibration); fi
ROOTS=(); [ ${#CORRECTION_ARGS[@]} -gt 0 ] && ROOTS+=(corrections); [ "$SELF_TRAIN" = on ] && ROOTS+=(self-training)
[ -n "$REPLAY" ] && ROOTS+=("replay $REPLAY")
log "fine-tuning: at most $STEPS steps of $BATCH, at most $TIME_MIN min, on $(IFS=,; echo "${ROOTS[*]}" | sed 's/,/ + /g') (mix $(IFS=:; echo "${MIX[*]}"))"
nice -n 5 "$LAPOSE" train --preset "$PRESET" --init "$BASE" "${CORRECTION_ARGS[@]}" "${PSEUDO_ARGS[@]}" "${REPLAY_ARGS[@]}" \
  "${TRAIN_ONLY_ARGS[@]}" --frame-size 640x480 --out "$OUT/train" --max-steps "$STEPS" --time-budget-min "$TIME_MIN" --epochs 100000 \
  --samples-per-epoch $((BATCH * 10)) --batch-size "$BATCH" --warmup-steps 20 --workers 1 --seed "$TRAIN_SEED" --precision "$PRECISION" \
  --no-progress | tail -n 1 > "$OUT/train.json"

# 5. Held-out footage again, with the fine-tuned model; score both.
log "lapose run with the fine-tuned model"
for s in "${HELDOUT_SEEDS[@]}"; do posed "$OUT/train/model.pt" "$OUT/after/seq$s" "$HELDOUT_SET" "$s" off; done
pairs() { for s in "${HELDOUT_SEEDS[@]}"; do echo "$1/seq$s:$DATA/$HELDOUT_SET/seq$s"; done; }
"$PYTHON" bench/closed_loop_score.py $(pairs "$BEFORE/$HELDOUT_SET-fuse-off") --frames "$HELDOUT_FRAMES" --label before \
  > "$OUT/score_before.json"
"$PYTHON" bench/closed_loop_score.py $(pairs "$OUT/after") --frames "$HELDOUT_FRAMES" --label after > "$OUT/score_after.json"
"$PYTHON" bench/closed_loop_score.py --report "$OUT"   # writes OUT/result.json; last line: closed loop: ...
