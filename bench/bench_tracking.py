"""Tracks and per-frame detection of the default ``lapose run`` on the bundled sample (issue #11 target).

    .venv/bin/python bench/bench_tracking.py [--sequence examples/sample_sequence] [--detector CKPT] [--threads 1] [--json FILE]

Runs the whole pipeline (bundled or --detector detector, bundled pose model, default options) on the
sample, then scores ``poses.jsonl`` against the sample's ground truth (``nocs/*_mask.png``):
an object counts as detected in a frame when a written instance of the right category overlaps
it by IoU >= 0.5 — scored twice, on boxes (the written ``bbox`` against the box of the
ground-truth mask) and on masks (the detection mask the run posed, from its frame cache,
against the ground-truth mask).  Prints the number of tracks (target: one per object) and the
share of frames in which >= 90 % of the objects are detected (target >= 90 %).
A second run with the tracker's repairs switched off (no duplicate merging, no hysteresis below
--min-score, no short-track removal) is printed beside it.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _box_iou(a, b) -> float:
    """IoU of two [y1, x1, y2, x2] boxes (exclusive ends): the tracker's own."""
    from pipeline.run.tracking import box_iou

    return box_iou(np.asarray(a, float), np.asarray(b, float))


def _instance_masks(out: Path, fp) -> list[np.ndarray | None]:
    """Detection mask of each written instance of frame ``fp``: the cached detection with the same box."""
    from pipeline.run.cache import _cache_path, _load_frame_cache

    cached = _load_frame_cache(_cache_path(out, fp.frame), fp.frame)
    masks = cached.masks()
    found = []
    for inst in fp.instances:
        same = [k for k, b in enumerate(cached.bboxes) if np.array_equal(b, np.asarray(inst.bbox, np.int64))]
        found.append(masks[same[0]] if same else None)
    return found


def _match(truth, fp, overlap) -> int:
    """Ground-truth objects of one frame matched (greedy, best overlap first) by a same-category instance."""
    from lapose.categories import CATEGORIES

    used, hits = set(), 0
    for n, (class_id, _) in enumerate(truth):
        cands = [(overlap(n, k), k) for k, inst in enumerate(fp.instances)
                 if inst.category == CATEGORIES[class_id - 1] and k not in used]
        best = max(cands, default=(0.0, None))
        if best[0] >= 0.5:
            used.add(best[1])
            hits += 1
    return hits


def score_run(out: Path, sequence: Path) -> dict:
    """Tracks and objects detected per frame (box and mask IoU >= 0.5) of the run in ``out``."""
    from lapose.formats.poses import read_poses
    from lapose.geometry import mask_to_bbox
    from pipeline.detector.data import load_targets
    from pipeline.run.tracking import mask_iou

    frames = read_poses(out / "poses.jsonl")
    tracks = {i.track_id: i.category for fp in frames for i in fp.instances}
    shares = {"box": [], "mask": []}
    instances = 0
    for fp in frames:
        _, truth = load_targets(str(sequence / "nocs" / f"{fp.frame:06d}"))
        boxes = [mask_to_bbox(m) for _, m in truth]
        masks = _instance_masks(out, fp)
        instances += len(fp.instances)
        n = max(len(truth), 1)
        shares["box"].append(_match(truth, fp, lambda g, k: _box_iou(boxes[g], fp.instances[k].bbox)) / n)
        shares["mask"].append(_match(truth, fp, lambda g, k: 0.0 if masks[k] is None
                                     else mask_iou(truth[g][1], masks[k])) / n)
    result = {"tracks": len(tracks), "track_categories": dict(sorted(tracks.items())), "frames": len(frames),
              "instances_written": instances}
    for kind, values in shares.items():
        values = np.array(values)
        result[kind] = {"mean_share_detected": float(values.mean()),
                        "frames_with_90pct_detected": float(np.mean(values >= 0.9)),
                        "per_frame_share": [round(float(v), 3) for v in values]}
    return result


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sequence", default=str(REPO / "examples" / "sample_sequence"))
    parser.add_argument("--detector", default=None, help="detector checkpoint (default: the bundled one)")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    if args.detector is not None and not Path(args.detector).is_file():
        parser.error(f"--detector {args.detector!r} does not exist")

    import torch

    from pipeline.detector.evaluate import DEFAULT_MIN_SCORE
    from pipeline.run.runner import RunConfig, run_pipeline
    from pipeline.run.tracking import TrackerConfig

    torch.set_num_threads(args.threads)
    sequence = Path(args.sequence)
    repaired = TrackerConfig()
    no_repair = replace(repaired, merge_iou=1.0, merge_containment=1.0, low_score=DEFAULT_MIN_SCORE,
                        min_track_frames=1)
    results = {"sequence": str(sequence), "threads": args.threads, "detector": args.detector or "bundled"}
    with tempfile.TemporaryDirectory() as tmp:
        for name, tracker in (("repaired (default)", repaired), ("repairs off", no_repair)):
            out = Path(tmp) / name.split()[0]
            cfg = RunConfig(input=str(sequence), out=str(out), detector=args.detector, min_score=DEFAULT_MIN_SCORE,
                            tracker=tracker, overlays=False, progress="none")
            t0 = time.perf_counter()
            summary = run_pipeline(cfg)
            scored = score_run(out, sequence)
            scored["seconds"] = round(time.perf_counter() - t0, 1)
            scored["objects_posed"] = summary.processed_objects
            results[name] = scored
            cats = ", ".join(f"{k}:{v}" for k, v in scored["track_categories"].items())
            print(f"{name}: {scored['tracks']} tracks ({cats}), {scored['instances_written']} instances in "
                  f"{scored['frames']} frames; {scored['objects_posed']} detections posed in {scored['seconds']} s")
            for kind in ("mask", "box"):
                m = scored[kind]
                print(f"  {kind} IoU >= 0.5: objects detected per frame {100 * m['mean_share_detected']:.1f} % "
                      f"(mean); frames with >= 90 % of objects detected: {100 * m['frames_with_90pct_detected']:.1f} %")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
