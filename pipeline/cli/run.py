"""``lapose run`` (image sequence → per-frame 9DoF poses), ``lapose train-detector``, ``lapose eval-detector``
and ``lapose tune-detector``."""
from __future__ import annotations

import argparse
import logging
import os
import sys

from pathlib import Path

from lapose.device import DEFAULT_DEVICE
# Each command imports its implementation when it runs: `lapose --help` 0.14 s, not 0.6 s (docs/architecture.md).

SAMPLE_SEQUENCE = Path(__file__).resolve().parents[2] / "examples" / "sample_sequence"
SAMPLE_OUT = "out/sample_run"
#: `lapose run` without INPUT where the sample is not installed (a wheel ships the models, not examples/).
SAMPLE_MISSING = ("no INPUT given, and the bundled sample sequence is not installed here ({path} does not exist: "
                  "`pip install` ships the models but not examples/); give the frames (a folder, a video or a quoted "
                  "glob) and --out, e.g. `lapose run FRAMES --out OUT`, or run the sample from a LaPose Studio "
                  "checkout: `lapose run CHECKOUT/examples/sample_sequence --out out/sample_run`")
DEVICE_HELP = "torch device: auto (a visible CUDA GPU, else the CPU; default), cpu or cuda[:N]"
SAMPLE_HELP = (f"With no INPUT it runs on the bundled sample sequence and writes to {SAMPLE_OUT}/ "
               "(poses, overlay video, AR-preview .blend).")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "run", help="estimate the 9DoF pose of every object in every frame of a sequence",
        description="Headless batch pipeline: frames (folder, video or glob) in; poses.jsonl, BOP/NOCS exports, "
                    "overlays and a run manifest out, all under --out. " + SAMPLE_HELP)
    p.add_argument("input", nargs="?", default=None,
                   help="folder of frames (PNG/JPEG/EXR/TIFF), a video file, or a quoted glob "
                        "(default: the bundled sample sequence)")
    p.add_argument("--out", help=f"output folder, everything is written under it (default for the sample: {SAMPLE_OUT})")
    add_run_options(p)
    p.set_defaults(func=run_command)

    t = subparsers.add_parser(
        "train-detector", help="train the built-in instance-segmentation model on generated NOCS-layout data",
        description="Train a Mask R-CNN (MobileNetV3-Large FPN backbone, from scratch: no downloaded weights) "
                    "for the six categories on data from `lapose data generate`.")
    t.add_argument("--data", required=True, help="dataset root in the NOCS layout (*_color.png, *_mask.png, *_meta.txt)")
    t.add_argument("--out", required=True, help="output folder (detector.pt, training log, evaluation)")
    t.add_argument("--epochs", type=int, default=10)
    t.add_argument("--batch-size", type=int, default=4)
    t.add_argument("--lr", type=float, default=0.01)
    t.add_argument("--image-size", type=int, default=320, help="shorter image side used for training/inference")
    t.add_argument("--val-fraction", type=float, default=0.15, help="images held out to measure quality")
    t.add_argument("--max-minutes", type=float, default=None, help="stop training after this wall time")
    t.add_argument("--seed", type=int, default=0)
    add_device_options(t)
    t.add_argument("--workers", type=int, default=0, help="data loader worker processes")
    t.add_argument("--init", help="continue from this detector checkpoint")
    t.add_argument("--augment", choices=("domain", "none"), default="domain",
                   help="domain: scale/crop jitter, photo backgrounds, colour, hue, grayscale, blur, noise, JPEG "
                        "(default); none: horizontal flips only")
    t.add_argument("--resume", action="store_true",
                   help="continue the run in --out from its last.pt (written after every finished epoch); "
                        "pass the same options as the interrupted run")
    t.set_defaults(func=train_detector_command)

    e = subparsers.add_parser(
        "eval-detector", help="COCO box and mask AP of a detector checkpoint on NOCS-layout images",
        description="Run a detector checkpoint on every NOCS-layout image under --data (or the held-out split of "
                    "`lapose train-detector` with --val-fraction/--seed) and write OUT/detector_metrics.json: "
                    "COCO box and mask AP, AP50, AP75 overall and per class (pycocotools), and precision/recall "
                    "at --min-score (IoU 0.5).")
    e.add_argument("--ckpt", required=True, help="detector checkpoint (e.g. models/detector_default.pt)")
    e.add_argument("--data", required=True, help="folder of NOCS-layout images (*_color.png|jpg, *_mask.png, *_meta.txt)")
    e.add_argument("--out", required=True, help="output folder (receives detector_metrics.json)")
    e.add_argument("--min-score", type=float, default=None,
                   help="score threshold of the precision/recall figures (default: lapose run's detector default)")
    e.add_argument("--val-fraction", type=float, default=None,
                   help="score only the held-out split train-detector made with this fraction and --seed")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--limit", type=int, default=None, help="only the first N images")
    add_device_options(e)
    e.set_defaults(func=eval_detector_command)

    u = subparsers.add_parser(
        "tune-detector", help="choose a detector checkpoint's inference size (and proposals) on its held-out split",
        description="Score a detector checkpoint at each --sizes short side on the held-out split `lapose "
                    "train-detector` made (same --val-fraction and --seed), time each, and write --out: a copy "
                    "whose inference size is the one with the best mask AP50 (ties: the smaller) within --max-ms; with "
                    "--proposals, every size is also tried with each number of RPN proposals.")
    u.add_argument("--ckpt", required=True, help="detector checkpoint to tune (only read)")
    u.add_argument("--data", required=True, help="the run's training data folder (its held-out split is scored)")
    u.add_argument("--out", required=True, help="file name of the tuned checkpoint")
    u.add_argument("--sizes", default="256,320,384,448", help="candidate short sides in pixels (default %(default)s)")
    u.add_argument("--proposals", default=None,
                   help="candidate numbers of RPN proposals at inference, e.g. 300,100 (default: the checkpoint's)")
    u.add_argument("--val-fraction", type=float, default=0.05,
                   help="held-out fraction of the train-detector run (default %(default)s)")
    u.add_argument("--seed", type=int, default=0, help="seed of the train-detector run (default %(default)s)")
    u.add_argument("--limit", type=int, default=None, help="only the first N held-out images")
    u.add_argument("--max-ms", type=float, default=None,
                   help="choose only among sizes taking at most this many ms per image here (default: no limit)")
    u.add_argument("--timing-images", type=int, default=16, help="held-out images timed per size (default 16)")
    u.add_argument("--timing-rounds", type=int, default=3, help="interleaved timing rounds (default 3)")
    u.add_argument("--overwrite", action="store_true", help="replace an existing --out")
    add_device_options(u)
    u.set_defaults(func=tune_detector_command)

    a = subparsers.add_parser(
        "add-object", help="estimate and track an object the detector missed, from a box on one frame",
        description="Follow a hand-placed box (x1,y1,x2,y2 pixels on --frame) through the frames of an earlier "
                    "run, cut the object's mask from it in every frame it stays visible in, and pose it: OUT "
                    "receives a normal run (poses.jsonl with one track, overlays, exports) and added_object.json. "
                    "The Blender add-on's 'Add missed object' calls this.")
    a.add_argument("poses", help="poses.jsonl of the earlier run (gives the frames and the camera)")
    a.add_argument("--frame", type=int, required=True, help="frame index (the 'frame' field of poses.jsonl)")
    a.add_argument("--box", required=True, metavar="X1,Y1,X2,Y2", help="the object's box in pixels on that frame")
    a.add_argument("--category", required=True, help="the object's category (bottle, bowl, camera, can, laptop, mug)")
    a.add_argument("--out", required=True, help="output folder for the added object's run")
    a.add_argument("--input", help="the frames (default: the folder or video of the poses file's image paths)")
    a.add_argument("--ckpt", help="LaPose checkpoint (default: the bundled one)")
    a.add_argument("--scale-ckpt", help="separate scale-net checkpoint")
    a.add_argument("--no-overlays", action="store_true", help="skip overlay images")
    a.add_argument("--overwrite", action="store_true", help="replace an earlier add-object run in --out")
    add_device_options(a)
    a.set_defaults(func=add_object_command)


def add_device_options(p: argparse.ArgumentParser) -> None:
    """--device and --threads of the model commands."""
    p.add_argument("--device", default=DEFAULT_DEVICE, help=DEVICE_HELP)
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")


def add_run_options(p: argparse.ArgumentParser, batch: bool = False) -> None:
    """The options of ``lapose run`` after INPUT and --out (shared with ``lapose batch``, which
    leaves out the per-sequence --detections, --blend and --resume)."""
    p.add_argument("--ckpt", help="LaPose checkpoint (default: the bundled models/ default)")
    p.add_argument("--scale-ckpt", help="separate scale-net checkpoint, if the pose checkpoint has none")
    cam = p.add_argument_group("camera (one of; default: camera.json or scene_camera.json beside the frames)")
    cam.add_argument("--camera", help="camera.json (K, width, height), BOP camera.json or scene_camera.json")
    cam.add_argument("--fov", type=float, help="horizontal field of view in degrees, for unknown intrinsics")
    det = p.add_argument_group("detections (one of; default: the bundled detector)")
    if not batch:  # a detections file describes the frames of one sequence
        det.add_argument("--detections", help="COCO instance JSON with masks, or NOCS/DualPoseNet results pkl(s)")
    det.add_argument("--detector", help="instance-segmentation checkpoint from `lapose train-detector`")
    det.add_argument("--gt-masks", action="store_true",
                     help="use the ground-truth masks of a generated (NOCS-layout) sequence as detections")
    det.add_argument("--min-score", type=float, default=None,
                     help="drop detections below this score (default: 0 for files and GT masks, 0.3 for the detector)")
    sc = p.add_argument_group("metric scale, smoothing and fusion")
    sc.add_argument("--object-size", action="append", metavar="CATEGORY[.AXIS]=METRES",
                    help="known size for every object of a category: box diagonal (mug=0.17) or one extent "
                         "along an object axis (mug.y=0.095 = 9.5 cm tall); repeatable")
    sc.add_argument("--track-size", action="append", metavar="TRACK_ID[.AXIS]=METRES",
                    help="known size of one track (ids from poses.jsonl); repeatable")
    sc.add_argument("--smooth", type=float, default=0.0, metavar="SIGMA_FRAMES",
                    help="temporal smoothing width in frames (0 = off); symmetric objects keep free spin")
    sc.add_argument("--fuse", choices=("auto", "on", "off"), default="auto",
                    help="sequence fusion: solve the camera path (structure from motion), give each static object "
                         "one world pose (OUT/world.json) and write it in every frame (source 'fused'); "
                         "auto (default): on for >= 8 frames with a moving camera")
    out = p.add_argument_group("outputs")
    out.add_argument("--no-overlays", action="store_true", help="skip overlay images and video")
    out.add_argument("--no-video", action="store_true", help="skip the overlay video")
    out.add_argument("--heatmap", action="store_true", help="also write σ² heat-map overlays (heatmaps/)")
    out.add_argument("--fps", type=float, help="overlay video frame rate (default: the video's, or 10)")
    out.add_argument("--bop-scene-id", type=int, default=0, help="scene_id column of the BOP CSV")
    if not batch:
        out.add_argument("--blend", action="store_true",
                         help="also save OUT/scene.blend, the Blender add-on's AR-preview scene (needs bpy; "
                              "on by default for the bundled sample)")
    st = p.add_argument_group("run control")
    if not batch:  # a batch always resumes
        st.add_argument("--resume", action="store_true",
                        help="finish an interrupted run (redoes unfinished and failed frames)")
    st.add_argument("--overwrite", action="store_true", help="delete this run's previous outputs in --out and start afresh")
    st.add_argument("--device", default=DEFAULT_DEVICE, help=DEVICE_HELP)
    st.add_argument("--batch-size", type=int, default=16, help="objects per model forward pass")
    st.add_argument("--threads", type=int, default=None,
                    help="torch CPU threads (default: torch's choice; 1 is faster on a busy shared machine)")
    st.add_argument("--chunk-frames", type=int, default=8, help="frames batched together per model call")
    st.add_argument("--progress", choices=("auto", "bar", "log", "none"), default="auto",
                    help="progress display (auto: a bar on a terminal, log lines otherwise)")
    if batch:
        p.set_defaults(detections=None, blend=False, resume=True)


class _StderrHandler(logging.StreamHandler):
    """Writes to whatever ``sys.stderr`` is now (in-process callers and tests swap it between runs)."""

    def emit(self, record: logging.LogRecord) -> None:
        self.stream = sys.stderr
        super().emit(record)


def _setup_logging() -> None:
    logger = logging.getLogger("lapose")
    if not logger.handlers:
        handler = _StderrHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s", "%H:%M:%S"))
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)


def config_from_args(args: argparse.Namespace) -> RunConfig:
    """The RunConfig of parsed ``lapose run`` / ``lapose batch`` arguments (``run_pipeline`` validates it)."""
    from pipeline.run.config import RUN_OPTIONS, RunConfig

    return RunConfig.from_options(args.input, args.out, **{name: getattr(args, name) for name in RUN_OPTIONS})


def _set_threads(threads: int | None) -> None:
    if threads is not None:
        if threads < 1:
            raise ValueError(f"--threads must be at least 1, got {threads}")
        import torch

        torch.set_num_threads(threads)


def run_command(args: argparse.Namespace) -> int:
    from pipeline.extension import write_run_blend
    from pipeline.run import models
    from pipeline.run.runner import run_pipeline

    _setup_logging()
    _set_threads(args.threads)
    sample = args.input is None or Path(args.input).resolve() == SAMPLE_SEQUENCE
    if sample:
        # The README demo: `lapose run` (or `make demo`) on the bundled sample, repeatable.
        if not SAMPLE_SEQUENCE.is_dir():
            raise ValueError(SAMPLE_MISSING.format(path=SAMPLE_SEQUENCE))
        args.input = str(SAMPLE_SEQUENCE)
        args.out = args.out or SAMPLE_OUT
        args.blend = True

        if not (args.detections or args.detector or args.gt_masks) and \
                not any(p.is_file() for p in models.DEFAULT_DETECTOR_CHECKPOINTS):
            logging.getLogger("lapose.run").info("no bundled detector: using the sample's ground-truth masks")
            args.gt_masks = True
        if os.path.normpath(args.out) == os.path.normpath(SAMPLE_OUT) and \
                os.path.exists(os.path.join(args.out, "manifest.json")) and not (args.resume or args.overwrite):
            args.overwrite = True  # the demo command can be repeated; it only ever replaces its own outputs
    if not args.out:
        raise ValueError("--out is required (the folder that receives every output)")
    cfg = config_from_args(args)
    summary = run_pipeline(cfg)
    if args.blend and summary.done:
        blend = write_run_blend(cfg.out)
        if blend:
            summary_line = f"  AR-preview scene: {blend}"
            print(summary.text() + "\n" + summary_line)
            return 1 if summary.failed else 0
    print(summary.text())
    return 1 if summary.failed else 0


def train_detector_command(args: argparse.Namespace) -> int:
    from pipeline.detector.train import DetectorTrainConfig, train_detector

    _setup_logging()
    _set_threads(args.threads)
    cfg = DetectorTrainConfig(data=args.data, out=args.out, epochs=args.epochs, batch_size=args.batch_size,
                              lr=args.lr, image_size=args.image_size, val_fraction=args.val_fraction,
                              max_minutes=args.max_minutes, seed=args.seed, device=args.device, workers=args.workers,
                              init=args.init, augment=args.augment, resume=args.resume)
    report = train_detector(cfg)
    print(report.text())
    return 0


def eval_detector_command(args: argparse.Namespace) -> int:
    from pipeline.detector.evaluate import DEFAULT_MIN_SCORE, DetectorEvalConfig, format_report, run_detector_eval

    _set_threads(args.threads)
    cfg = DetectorEvalConfig(ckpt=args.ckpt, data=args.data, out=args.out,
                             min_score=DEFAULT_MIN_SCORE if args.min_score is None else args.min_score,
                             val_fraction=args.val_fraction, seed=args.seed, limit=args.limit, device=args.device)
    report = run_detector_eval(cfg)
    print(format_report(report))
    print(f"  wrote {os.path.join(args.out, 'detector_metrics.json')}")
    return 0


def tune_detector_command(args: argparse.Namespace) -> int:
    from pipeline.detector.tune import (InputSizeTuneConfig, format_tuning, parse_proposals, parse_sizes,
                                        tune_input_size)

    _set_threads(args.threads)
    proposals = None if args.proposals is None else parse_proposals(args.proposals)
    cfg = InputSizeTuneConfig(ckpt=args.ckpt, data=args.data, out=args.out, sizes=parse_sizes(args.sizes),
                              proposals=proposals,
                              val_fraction=args.val_fraction, seed=args.seed, limit=args.limit, max_ms=args.max_ms,
                              timing_images=args.timing_images, timing_rounds=args.timing_rounds,
                              device=args.device, overwrite=args.overwrite)
    print(format_tuning(tune_input_size(cfg)))
    return 0


def parse_box(text: str) -> tuple[float, float, float, float]:
    """``X1,Y1,X2,Y2`` (pixels) → floats; ``ValueError`` naming the expected form."""
    parts = text.replace(" ", "").split(",")
    try:
        values = tuple(float(v) for v in parts)
    except ValueError:
        values = ()
    if len(values) != 4:
        raise ValueError(f"--box must be X1,Y1,X2,Y2 in pixels (four numbers), got {text!r}")
    return values  # type: ignore[return-value]


def add_object_command(args: argparse.Namespace) -> int:
    from pipeline.run.add_object import AddObjectConfig, add_object

    _setup_logging()
    _set_threads(args.threads)
    cfg = AddObjectConfig(poses=args.poses, frame=args.frame, box=parse_box(args.box), category=args.category,
                          out=args.out, input=args.input, checkpoint=args.ckpt, scale_checkpoint=args.scale_ckpt,
                          device=args.device, overwrite=args.overwrite, overlays=not args.no_overlays)
    summary, record = add_object(cfg)
    frames = record["followed_frames"]
    print(f"lapose add-object: {cfg.category} followed from frame {cfg.frame} over {len(frames)} frame(s) "
          f"({frames[0]}..{frames[-1]}); {summary.objects} poses in {summary.tracks} track(s)")
    print(summary.text())
    return 1 if summary.failed else 0
