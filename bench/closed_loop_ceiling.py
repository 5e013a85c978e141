"""The ceiling of the closed loop's fine-tune: the shipped recipe trained on a held-out set's own true labels.

    python bench/closed_loop_ceiling.py --train-set /work/data/loop_own/heldout \\
        --score-set /work/data/loop_own/heldout --score-set /work/data/loop_own/val \\
        --replay /work/data/bench --seed 0 --core 0 --out out/bench/ceiling_heldout_s0

The closed loop (issue #15, docs/closed_loop.md) fine-tunes on a few corrected instances of some sequences and
is scored per frame on other sequences.  This bench asks how far any set of labels could take that fine-tune:
it trains the loop's corrections-only recipe (:data:`bench_closed_loop.CORRECTIONS_RECIPE`: replay 3:1, LR 2e-4,
weight average 0.998, the base's depth factors dropped, batch 16, the 15-minute budget) not on exported
corrections but on the generator's own frames (true masks, NOCS maps and poses of every instance) of every
``seq*`` sequence in ``--train-set``, then scores the base and the fine-tuned model per frame (``lapose run --gt-masks --fuse off``,
:mod:`bench.closed_loop_score`) on every ``--score-set``:

* scored on ``--train-set`` itself, it is the most a fine-tune of this length can lift that footage (train on
  test: no correction can label more, or better, than the truth of every frame);
* scored on another set of the same objects and look, it is the best case of transfer from a large set of
  perfect corrections to footage that has none.

Writes OUT/request.json (the set, replay, minutes and seed asked for: a later call with another request is
refused), OUT/labels (a NOCS-layout list of the training sequences' frames, by absolute path: the sequences are
read, never written), OUT/train (``lapose train``), OUT/runs/<set>/<base|ceiling>/seq* and OUT/result.json,
and prints the result.  A step already done (model written, sequence run) is not redone, so a call resumes.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "bench"))
sys.path.insert(0, str(ROOT))

from bench_closed_loop import CORRECTIONS_RECIPE, per_frame_score, run_job, share  # noqa: E402
from lapose.formats import nocs_dataset as nd  # noqa: E402

#: the shipped model every fine-tune starts from, and the base it is scored against
BASE_CKPT = ROOT / "models/lapose_default.pt"

#: run.sh's full-mode batch and epoch length (``BATCH=16``, ``--samples-per-epoch $((BATCH * 10))``)
BATCH = 16
SAMPLES_PER_EPOCH = 10 * BATCH


def sequences_of(folder: Path, flag: str) -> list[Path]:
    """The ``seq*`` sequence folders of a set; ValueError naming ``flag`` when there are none or one lacks
    its ``test_list.txt`` or ``camera.json``."""
    sequences = sorted(p for p in folder.glob("seq*") if p.is_dir()) if folder.is_dir() else []
    if not sequences:
        raise ValueError(f"{flag} {folder}: no seq* sequence folders in it (a folder of `lapose data sequence` outputs)")
    for seq in sequences:
        for name in ("test_list.txt", nd.CAMERA_FILE):
            if not (seq / name).is_file():
                raise ValueError(f"{flag} {folder}: {seq.name} has no {name} (not a `lapose data sequence` output?)")
    return sequences


def common_camera(sequences: list[Path], flag: str) -> dict:
    """The one ``camera.json`` of ``sequences``; ValueError naming ``flag`` when their intrinsics differ (a
    NOCS-layout root has one camera)."""
    cameras = {}
    for seq in sequences:
        try:
            cameras[seq] = json.loads((seq / nd.CAMERA_FILE).read_text())
        except ValueError as exc:
            raise ValueError(f"{flag}: {seq / nd.CAMERA_FILE}: not JSON ({exc})") from None
    first = cameras[sequences[0]]
    for seq, camera in cameras.items():
        if camera != first:
            raise ValueError(f"{flag}: {seq / nd.CAMERA_FILE} differs from {sequences[0] / nd.CAMERA_FILE} "
                             "(the sequences trained on must share one camera)")
    return first


def write_labels(sequences: list[Path], camera: dict, out: Path) -> int:
    """OUT as a NOCS-layout root over every frame of ``sequences``: ``train_list.txt`` of absolute prefixes
    (the reader joins each line to the root, and an absolute line stays itself) and their common
    ``camera.json``.  Returns the number of frames."""
    prefixes = [str((seq / line).resolve()) for seq in sequences for line in nd.read_list(seq / "test_list.txt")]
    out.mkdir(parents=True, exist_ok=True)
    (out / nd.CAMERA_FILE).write_text(json.dumps(camera, indent=1) + "\n")
    (out / "train_list.txt").write_text("".join(p + "\n" for p in prefixes))
    return len(prefixes)


def train_command(labels: Path, replay: str, out: Path, minutes: float, seed: int) -> list[str]:
    """``lapose train`` of the loop's recipe (run.sh's fine-tune step) on ``labels`` plus the replay."""
    keep = ["--keep-depth-calibration"] if CORRECTIONS_RECIPE["DEPTH_FACTORS"] == "keep" else []
    return [str(ROOT / ".venv/bin/lapose"), "train", "--preset", "small", "--init", str(BASE_CKPT),
            "--data", str(labels), "--data", replay, "--mix", f"1:{CORRECTIONS_RECIPE['REPLAY_MIX']}",
            "--lr", CORRECTIONS_RECIPE["LR"],
            "--ema-decay", CORRECTIONS_RECIPE["EMA"], *keep, "--frame-size", "640x480", "--out", str(out),
            "--max-steps", CORRECTIONS_RECIPE["STEPS"], "--time-budget-min", f"{minutes:g}", "--epochs", "100000",
            "--samples-per-epoch", str(SAMPLES_PER_EPOCH), "--batch-size", str(BATCH), "--warmup-steps", "20",
            "--workers", "1", "--seed", str(seed), "--precision", "auto", "--no-progress"]


def gains(result: dict) -> dict:
    """Per score set: base and ceiling shares (%) and the gain in points.  Pure."""
    return {name: {"base": share(s["base"]), "ceiling": share(s["ceiling"]),
                   "gain_points": share(s["ceiling"]) - share(s["base"])}
            for name, s in result["score_sets"].items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--train-set", required=True, help="folder of seq* sequences whose true labels are trained on")
    p.add_argument("--score-set", action="append", required=True,
                   help="folder of seq* sequences scored per frame (repeatable; the --train-set itself for the ceiling)")
    p.add_argument("--replay", required=True, help="the original training data root (NOCS layout, train_list.txt)")
    p.add_argument("--minutes", type=float, default=15.0, help="fine-tune wall-time budget (default: the issue's 15)")
    p.add_argument("--seed", type=int, default=0, help="the fine-tune's seed")
    p.add_argument("--core", type=int, default=None, help="pin every job to this CPU, one thread (default: not pinned)")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    if not args.minutes > 0:
        p.error(f"--minutes {args.minutes:g}: expected a positive number of minutes")
    if args.core is not None and not 0 <= args.core < (os.cpu_count() or 1):
        p.error(f"--core {args.core}: this machine's CPUs are 0 to {(os.cpu_count() or 1) - 1}")
    if not (Path(args.replay) / "train_list.txt").is_file():
        p.error(f"--replay {args.replay}: no train_list.txt in it (the original training data root)")
    names = [Path(s).resolve().name for s in args.score_set]
    if len(set(names)) != len(names):
        p.error(f"--score-set: two sets share a folder name ({', '.join(names)}); their runs would collide")
    try:
        train_sequences = sequences_of(Path(args.train_set), "--train-set")
        camera = common_camera(train_sequences, "--train-set")
        score_sets = {name: sequences_of(Path(s), "--score-set") for name, s in zip(names, args.score_set)}
    except ValueError as exc:
        p.error(str(exc))

    out = Path(args.out)
    # What OUT's fine-tune was asked for: a call that resumes must ask for the same one.
    request = {"train_set": str(Path(args.train_set).resolve()), "replay": str(Path(args.replay).resolve()),
               "minutes": args.minutes, "seed": args.seed}
    if (out / "request.json").is_file() and json.loads((out / "request.json").read_text()) != request:
        p.error(f"--out {out}: it holds a run of {(out / 'request.json').read_text().strip()}, not of {json.dumps(request)}; "
                "use another --out")
    out.mkdir(parents=True, exist_ok=True)
    (out / "request.json").write_text(json.dumps(request) + "\n")
    frames = write_labels(train_sequences, camera, out / "labels")
    model = out / "train" / "model.pt"
    if not model.is_file():
        stdout = run_job(train_command(out / "labels", args.replay, out / "train", args.minutes, args.seed),
                         None, args.core)
        (out / "train.json").write_text(stdout.strip().splitlines()[-1] + "\n")
    train = json.loads((out / "train.json").read_text())
    result = {"recipe": CORRECTIONS_RECIPE, "train_set": args.train_set, "frames": frames, "seed": args.seed,
              "minutes": args.minutes, "steps": train.get("steps"), "train_seconds": train.get("seconds"),
              "score_sets": {}}
    for name, sequences in score_sets.items():
        result["score_sets"][name] = {
            which: per_frame_score(ckpt, sequences, out / "runs" / name / which, args.core)
            for which, ckpt in (("base", str(BASE_CKPT)), ("ceiling", str(model)))}
    result["gains"] = gains(result)
    text = json.dumps(result, indent=1)
    (out / "result.json").write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
