"""Benchmark of ``lapose run``: frames/s, objects/s, time per stage, and batching vs a per-object loop.

    .venv/bin/python bench/bench_pipeline.py [--sequence DIR] [--ckpt CKPT] [--threads N] [--repeat R]

Defaults: the bundled sample ``examples/sample_sequence`` (ground-truth masks as detections,
so the detector is not in the loop unless --detector is given) and the bundled default
checkpoint, falling back to a random ``tiny`` checkpoint written to a temp folder (said so in
the output).  Everything the run writes goes to a temp folder that is deleted afterwards.

Printed: the end-to-end run (decode, detect, crop, model, write, export, overlay seconds;
frames/s and objects/s), then the same frames' pose stage (crop + model) batched across
frames as the pipeline does it versus one ``predict`` call per object, measured in this
same process on the same frames, with their ratio.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _timed(fn, bucket: dict, key: str):
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            bucket[key] = bucket.get(key, 0.0) + time.perf_counter() - t0
    return wrapper


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sequence", default=str(REPO / "examples" / "sample_sequence"))
    parser.add_argument("--ckpt", default=None, help="pose checkpoint (default: bundled, else random tiny)")
    parser.add_argument("--detector", default=None, help="use this detector instead of the GT masks")
    parser.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    parser.add_argument("--chunk-frames", type=int, default=8)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--json", default=None, help="also write the figures to this JSON file")
    args = parser.parse_args(argv)

    import numpy as np
    import torch

    from lapose.model.inference import PoseEstimator, write_random_checkpoint
    from pipeline.run.detections import load_gt_detections
    from pipeline.run.inputs import FrameReader, list_frames
    from pipeline.run.config import RunConfig
    from pipeline.run.models import DEFAULT_POSE_CHECKPOINTS
    from pipeline.run.prepare import prepare_run
    from pipeline.run.runner import run_pipeline

    torch.set_num_threads(args.threads)
    tmp = tempfile.TemporaryDirectory(prefix="lapose-bench-")
    ckpt, ckpt_note = args.ckpt, "given"
    if ckpt is None:
        found = [p for p in DEFAULT_POSE_CHECKPOINTS if p.is_file()]
        if found:
            ckpt, ckpt_note = str(found[0]), "bundled default"
        else:
            ckpt = write_random_checkpoint(os.path.join(tmp.name, "tiny.pt"), "tiny")
            ckpt_note = "random tiny (no bundled default found)"
    seq = args.sequence
    if not os.path.isdir(seq):
        print(f"sequence {seq} not found; generate one with `lapose data sequence`", file=sys.stderr)
        return 2

    estimator = PoseEstimator.from_checkpoint(ckpt, batch_size=args.batch_size)
    timings: dict[str, float] = {}
    estimator._prepare = _timed(estimator._prepare, timings, "crop")  # crop + resize + normalise per object
    estimator._run = _timed(estimator._run, timings, "model")          # network forward + decoding per batch

    # Warm-up (lazy allocations, oneDNN kernel choice) so the timed run measures steady state.
    from lapose.model.inference import Detection
    from pipeline.run.prepare import _to_model_detection

    warm_mask = np.zeros((480, 640), bool)
    warm_mask[200:280, 280:360] = True
    from lapose.geometry import REAL275
    estimator.predict([(np.zeros((480, 640, 3), np.uint8), REAL275,
                        [Detection(1, np.array([200, 280, 280, 360]), warm_mask, 1.0)] * 4)])
    timings.clear()

    cfg = RunConfig(input=seq, out=os.path.join(tmp.name, "run"), checkpoint=ckpt, gt_masks=args.detector is None,
                    detector=args.detector, min_score=0.0 if args.detector is None else 0.3,
                    chunk_frames=args.chunk_frames, batch_size=args.batch_size, progress="none")
    t0 = time.perf_counter()
    summary = run_pipeline(cfg, estimator=estimator)
    wall = time.perf_counter() - t0
    stages = dict(summary.stage_seconds)
    pose = stages.pop("pose", 0.0)
    stages = {"decode": stages.get("decode", 0.0), "detect": stages.get("detect", 0.0),
              "crop": timings.get("crop", 0.0), "model": timings.get("model", 0.0),
              "pose_other": max(0.0, pose - timings.get("crop", 0.0) - timings.get("model", 0.0)),
              "write": stages.get("write", 0.0), "export": stages.get("export", 0.0),
              "overlay": stages.get("overlay", 0.0)}
    e2e = {"frames": summary.done, "objects": summary.objects, "wall_s": wall,
           "frames_per_s": summary.done / wall, "objects_per_s": summary.objects / wall,
           "stages_s": {k: round(v, 3) for k, v in stages.items()}}

    # Batched (as the pipeline: all objects of a chunk of frames per predict call) vs per-object calls.
    prep = prepare_run(cfg)
    dets = load_gt_detections(prep.frames) if args.detector is None else None
    detector = None
    if args.detector is not None:
        from pipeline.detector import Detector
        detector = Detector.from_checkpoint(args.detector)
    frames = []
    with FrameReader() as reader:
        for ref in prep.frames:
            rgb = reader.read(ref)
            intr = prep.camera.for_frame(ref.name, ref.index)
            found = dets.for_frame(ref) if dets is not None else \
                [d for d in detector.detect([rgb])[0] if d.score >= cfg.min_score]
            frames.append((rgb, intr, [_to_model_detection(d) for d in found]))
    n_obj = sum(len(f[2]) for f in frames)
    estimator.predict(frames[:1])  # warm-up
    t0 = time.perf_counter()
    for i in range(0, len(frames), args.chunk_frames):
        batched = estimator.predict(frames[i:i + args.chunk_frames])
    t_batched = time.perf_counter() - t0
    t0 = time.perf_counter()
    for rgb, intr, ds in frames:
        for d in ds:
            estimator.predict([(rgb, intr, [d])])
    t_loop = time.perf_counter() - t0
    compare = {"objects": n_obj, "batched_s": t_batched, "per_object_s": t_loop,
               "batched_objects_per_s": n_obj / t_batched, "per_object_objects_per_s": n_obj / t_loop,
               "speedup": t_loop / t_batched}
    result = {"sequence": seq, "checkpoint": ckpt_note,
              "threads": args.threads, "cpu_count": os.cpu_count(), "chunk_frames": args.chunk_frames,
              "batch_size": args.batch_size, "end_to_end": e2e, "batching": compare}
    print(f"lapose run benchmark on {seq} ({summary.done} frames, {summary.objects} objects), checkpoint: {ckpt_note}, "
          f"torch threads {args.threads}")
    print(f"  end to end: {wall:.2f} s -> {e2e['frames_per_s']:.2f} frames/s, {e2e['objects_per_s']:.2f} objects/s")
    print("  stages (s): " + ", ".join(f"{k} {v:.3f}" for k, v in stages.items()))
    print(f"  pose stage, batched across frames: {t_batched:.3f} s ({compare['batched_objects_per_s']:.2f} objects/s)")
    print(f"  pose stage, one call per object:   {t_loop:.3f} s ({compare['per_object_objects_per_s']:.2f} objects/s)")
    print(f"  batching speed-up: {compare['speedup']:.2f}x")
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
