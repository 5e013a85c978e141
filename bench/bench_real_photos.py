"""Per-photo hits of a detector on the real-photograph check set (``examples/real_photos``, issue #11).

    .venv/bin/python bench/bench_real_photos.py [--ckpt models/detector_default.pt] \
        [--check-set examples/real_photos/boxes.json] [--min-score 0.3] [--threads 1] [--json FILE]

Each photo is decoded as ``lapose run`` decodes frames and given to the detector.  A boxed
object is *found* when a detection of the right category scoring >= --min-score (the
run's default) has box IoU >= 0.5 with the hand-drawn box.  Printed for every object: found or
not, the best same-category detection (IoU, score, at any score the detector returns), and
the best detection of any category over the box (what the detector took it for).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def box_iou_xyxy(a, b) -> float:
    """IoU of two (x1, y1, x2, y2) boxes, x2/y2 exclusive (the pipeline's box IoU)."""
    from pipeline.run.tracking import box_iou

    return box_iou(np.asarray(a, float), np.asarray(b, float))


def score_photo(photo, detections, min_score: float) -> list[dict]:
    """One row per boxed object of ``photo`` (a ``CheckPhoto``) against ``detections`` (``InstanceDetection``)."""
    from lapose.categories import CATEGORIES

    rows = []
    boxes = [(d, (float(d.bbox[1]), float(d.bbox[0]), float(d.bbox[3]), float(d.bbox[2]))) for d in detections]
    used: set[int] = set()
    for obj in photo.objects:
        same = [(box_iou_xyxy(obj.box, b), d.score, k) for k, (d, b) in enumerate(boxes)
                if CATEGORIES[d.class_id - 1] == obj.category]
        hits = [s for s in same if s[0] >= 0.5 and s[1] >= min_score and s[2] not in used]
        found = max(hits, key=lambda s: s[1], default=None)
        if found is not None:
            used.add(found[2])
        best_same = max(same, default=(0.0, 0.0, -1))
        over = max(((box_iou_xyxy(obj.box, b), d.score, CATEGORIES[d.class_id - 1]) for d, b in boxes),
                   default=(0.0, 0.0, None))
        rows.append({"photo": Path(photo.path).name, "category": obj.category, "found": found is not None,
                     "best_same_category": {"iou": round(best_same[0], 3), "score": round(best_same[1], 3)},
                     "best_any_category": {"iou": round(over[0], 3), "score": round(over[1], 3),
                                           "category": over[2]}})
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ckpt", default=str(REPO / "models" / "detector_default.pt"))
    parser.add_argument("--check-set", default=str(REPO / "examples" / "real_photos" / "boxes.json"))
    parser.add_argument("--min-score", type=float, default=None, help="default: lapose run's detector default")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)

    import torch

    from lapose.formats.check_set import read_check_set
    from pipeline.detector import Detector
    from pipeline.detector.evaluate import DEFAULT_MIN_SCORE
    from lapose.formats.image import read_image

    torch.set_num_threads(args.threads)
    min_score = DEFAULT_MIN_SCORE if args.min_score is None else args.min_score
    detector = Detector.from_checkpoint(args.ckpt)
    detector.detect([np.zeros((480, 640, 3), np.uint8)])  # warm-up, outside the timing
    rows, seconds = [], []
    for photo in read_check_set(args.check_set):
        rgb = read_image(photo.path)
        t0 = time.perf_counter()
        detections = detector.detect([rgb])[0]
        seconds.append(time.perf_counter() - t0)
        rows.extend(score_photo(photo, detections, min_score))
    for r in rows:
        same, over = r["best_same_category"], r["best_any_category"]
        print(f"{r['photo']:20s} {r['category']:7s} {'FOUND' if r['found'] else 'missed':6s}  best {r['category']}: "
              f"IoU {same['iou']:.2f} score {same['score']:.2f};  best over the box: "
              f"{over['category'] or '-'} IoU {over['iou']:.2f} score {over['score']:.2f}")
    found = sum(r["found"] for r in rows)
    photos_hit = len({r["photo"] for r in rows if r["found"]})
    n_photos = len({r["photo"] for r in rows})
    print(f"found {found} of {len(rows)} objects ({photos_hit} of {n_photos} photos with a hit) at score >= "
          f"{min_score:g}, IoU >= 0.5, right category; detection {1000 * float(np.mean(seconds)):.0f} ms/photo")
    if args.json:
        Path(args.json).write_text(json.dumps({"checkpoint": args.ckpt, "min_score": min_score, "objects": rows},
                                              indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
