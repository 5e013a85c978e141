"""Score `lapose run` outputs on generated sequences against the generator's labels (pooled over sequences).

    python bench/closed_loop_score.py RUN_DIR:SEQUENCE_DIR [RUN_DIR:SEQUENCE_DIR ...] [--label NAME]
    python bench/closed_loop_score.py RUN_DIR:SEQUENCE_DIR ... --per-object   # + hits and misses per object
    python bench/closed_loop_score.py --report OUT      # a run of examples/closed_loop/run.sh

Each RUN_DIR holds the ``poses.jsonl`` of ``lapose run SEQUENCE_DIR``; SEQUENCE_DIR is a
``lapose data sequence`` folder (its ``nocs/*_label.pkl`` are the truth).  Matching and errors
are the project's (:mod:`pipeline.run.accuracy`: same category, best 2D box overlap ≥ 0.5;
y-axis angle for symmetric objects).  The scorer reads only the written poses and the
generator's labels, never the model.  Prints one JSON object: instances, share within 10° and
0.2·d (of the true instances: a missed object counts as a miss), and median rotation (deg) and
translation (cm) errors of the matched ones.  ``--per-object`` adds, per ground-truth object, the
hits and what the other instances miss on (rotation, translation, both, unmatched), with the
median signed depth error along the viewing ray (:func:`pipeline.run.accuracy.miss_breakdown`).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lapose.formats.poses import read_poses  # noqa: E402
from pipeline.run.accuracy import miss_breakdown, pose_errors, true_objects  # noqa: E402
from pipeline.run.inputs import list_frames  # noqa: E402


def score_runs(pairs: list[tuple[str, str]], frames: tuple[int, int] | None = None,
               per_object: bool = False) -> dict:
    """Pooled errors of every (run folder, sequence folder) pair (see the module docstring); only frames
    ``frames[0]..frames[1]`` (inclusive) when given; with ``per_object``, a 'per_object' breakdown too."""
    keep = (lambda index: True) if frames is None else (lambda index: frames[0] <= index <= frames[1])
    pooled = {"rot_deg": [], "t_cm": [], "t_norm": [], "t_along_norm": [], "object": [], "category": []}
    truth: dict[str, int] = {}
    predicted = 0
    for run, seq in pairs:
        poses = Path(run) / "poses.jsonl"
        if not poses.is_file():
            raise FileNotFoundError(f"{poses} not found: run `lapose run {seq} --out {run}` first")
        refs = [ref for ref in list_frames(str(seq)) if keep(ref.index)]
        errors = pose_errors(read_poses(poses), refs)
        for key in pooled:
            pooled[key] += list(errors[key])
        predicted += errors["predicted"]
        for name, count in true_objects(refs).items():
            truth[name] = truth.get(name, 0) + count
    errors = {key: (values if key in ("object", "category") else np.asarray(values, np.float64))
              for key, values in pooled.items()}
    rot, t_cm, t_norm = errors["rot_deg"], errors["t_cm"], errors["t_norm"]
    n_true = sum(truth.values())
    hits = int(np.sum((rot <= 10.0) & (t_norm <= 0.2)))
    result = {"sequences": len(pairs), "true_instances": n_true, "matched": len(rot), "predicted": predicted,
              "within_10deg_0.2d": hits / n_true if n_true else float("nan"),
              "median_rot_deg": float(np.median(rot)) if len(rot) else float("nan"),
              "median_t_cm": float(np.median(t_cm)) if len(t_cm) else float("nan"),
              "median_t_norm": float(np.median(t_norm)) if len(t_norm) else float("nan")}
    if per_object:
        result["per_object"] = miss_breakdown(errors, truth)
    return result


def report(out: str) -> dict:
    """Gather one run.sh run's files (scores, fine-tune summary, annotations) into OUT/result.json and
    print them; the last line is ``closed loop: before X% after Y%``."""
    folder = Path(out)
    notes = [json.loads(line) for line in (folder / "annotations.jsonl").read_text().splitlines() if line.strip()]
    result = {name: json.loads((folder / f"{file}.json").read_text())
              for name, file in (("before", "score_before"), ("after", "score_after"), ("train", "train"))}
    result["corrections"] = sum(n["corrections"] for n in notes)
    result["labelled_instances"] = sum(n["reviewed_instances"] for n in notes)
    result["samples"] = sum(n["new_prefixes"] for n in notes)
    if (folder / "pseudo.jsonl").is_file():   # SELF_TRAIN=on: the base's poses of the footage nobody corrected
        pseudo = [json.loads(line) for line in (folder / "pseudo.jsonl").read_text().splitlines() if line.strip()]
        result["self_training"] = {"sequences": len(pseudo), "frames": sum(n["new_prefixes"] for n in pseudo)}
    (folder / "result.json").write_text(json.dumps(result, indent=1) + "\n")
    train, share = result["train"], {k: 100 * result[k]["within_10deg_0.2d"] for k in ("before", "after")}
    lines = [f"corrections: {result['corrections']} (labelling {result['labelled_instances']} instances in "
             f"{result['samples']} frames); fine-tune: {train['steps']} steps, {train['seconds']} s"]
    if "self_training" in result:
        lines.append(f"self-training: the base's fused poses of {result['self_training']['frames']} frames of "
                     f"{result['self_training']['sequences']} sequences nobody corrected")
    lines += [f"{k}: {share[k]:.1f} % of {result[k]['true_instances']} held-out instances within 10 deg and 0.2 d; "
              f"medians {result[k]['median_rot_deg']:.1f} deg, {result[k]['median_t_cm']:.2f} cm" for k in share]
    lines.append(f"closed loop: before {share['before']:.1f}% after {share['after']:.1f}%")
    print("\n".join(lines))
    return result


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("pairs", nargs="*", metavar="RUN_DIR:SEQUENCE_DIR")
    p.add_argument("--label", default="", help="a name printed with the figures")
    p.add_argument("--frames", default="", metavar="A-B", help="score only frames A..B of each sequence")
    p.add_argument("--per-object", action="store_true",
                   help="add each ground-truth object's hits and misses (rotation, translation, both, unmatched)")
    p.add_argument("--report", metavar="OUT", default=None,
                   help="instead: summarise the run.sh run in OUT (writes OUT/result.json)")
    args = p.parse_args(argv)
    if args.report:
        report(args.report)
        return 0
    if not args.pairs:
        p.error("give RUN_DIR:SEQUENCE_DIR pairs or --report OUT")
    pairs = []
    for text in args.pairs:
        run, sep, seq = text.partition(":")
        if not sep:
            p.error(f"{text!r}: expected RUN_DIR:SEQUENCE_DIR")
        pairs.append((run, seq))
    frames = tuple(int(v) for v in args.frames.split("-", 1)) if args.frames else None
    result = score_runs(pairs, frames, per_object=args.per_object)
    if args.label:
        result = {"label": args.label, **result}
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
