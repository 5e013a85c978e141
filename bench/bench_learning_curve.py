"""Held-out accuracy against training samples seen: evaluate a run's snapshots (learning curves).

    python bench/bench_learning_curve.py --run geometry=/work/runs/geom1 --init-samples 56080 \
        --baseline models/lapose_default.pt --data /work/data/bench --frame-size 640x480 --limit 200 \
        --out /work/runs/curve --plot models/learning_curve.png

Each ``--run LABEL=DIR`` is a training run written with ``lapose train --snapshot-every N``: every
``DIR/snapshots/step_NNNNNNN.pt`` (and ``DIR/model.pt``, the annealed end of the run) is evaluated
with ground-truth masks on the first ``--limit`` test images, bf16 inference.  Samples seen =
step × the run's batch size + ``--init-samples`` (what its ``--init`` checkpoint had already seen);
``--continues LABEL=PARENT`` makes a run that was ``--init`` from the end of run PARENT go on from
PARENT's final point instead.  ``--baseline`` adds one point (e.g. the shipped model; its samples:
``--baseline-samples``).  Each run point also carries the wall-clock minutes of training it took
(summed from ``log.csv``), and ``--plot`` adds a second row against those minutes: the view for
comparing variants under one time budget (the baseline is drawn there as a level).  Evaluations are
cached in ``OUT/<run folder name>/`` (a rerun only evaluates new snapshots).  Prints and writes
``OUT/learning_curve.json``; ``--plot`` draws NIoU25, 10°, 0.5d and 10°0.5d.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lapose.evaluation.eval_model import EvalConfig, evaluate_model  # noqa: E402
from lapose.evaluation.size_agreement import size_agreement  # noqa: E402
from lapose.formats.nocs_results import read_results  # noqa: E402
from lapose.training import read_log  # noqa: E402

KEYS = ("NIoU25", "NIoU50", "10deg", "0.5d", "10deg0.5d", "10deg0.2d")


def evaluate_point(ckpt: Path, out: Path, args) -> dict:
    """norm mAP of one checkpoint and its mean size/d correlation (cached in ``out``)."""
    summary_path = out / "eval_summary.json"
    if not summary_path.exists():
        evaluate_model(EvalConfig(ckpt=str(ckpt), data=args.data, out=str(out), scale_ckpt=args.scale_ckpt,
                                  frame_size=args.frame_size, precision="bf16", limit=args.limit, baseline=False,
                                  visualise=0, progress=False))
    summary = json.loads(summary_path.read_text())
    agreement = size_agreement(read_results(out / "results.pkl"))
    corr = [c for v in agreement.values() for c in v["corr"] if c == c]
    return {**{k: summary["norm_mAP"][k] for k in KEYS}, "size_corr_mean": sum(corr) / max(len(corr), 1),
            "objects": summary["objects"], "checkpoint": str(ckpt)}


def run_points(label: str, run: Path, args, start: dict | None = None) -> list[dict]:
    """Points of one run; ``start`` (the final point of the run it continues) offsets samples and minutes."""
    batch = json.loads((run / "train_config.json").read_text())["batch_size"]
    minutes, total = {}, 0.0
    for row in read_log(run / "log.csv"):
        total += batch / max(row["samples_per_s"], 1e-9) / 60.0
        minutes[int(row["step"])] = total

    def at(step: int) -> dict:
        # a snapshot named step_N is written after N steps, i.e. after logged step N - 1
        if step - 1 not in minutes or (start is not None and "minutes" not in start):
            return {}
        return {"minutes": round(minutes[step - 1] + (start["minutes"] if start else 0.0), 2)}

    seen = start["samples"] if start else args.init_samples

    points = []
    for snap in sorted((run / "snapshots").glob("step_*.pt")):
        step = int(snap.stem.split("_")[1])
        points.append({"label": label, "step": step, "samples": seen + step * batch, **at(step),
                       **evaluate_point(snap, Path(args.out) / run.name / snap.stem, args)})
    final = run / "model.pt"
    summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
    if points and summary.get("steps") == points[-1]["step"]:
        points[-1]["final"] = True  # the last snapshot is the end of the run
    elif final.exists():
        step = int(summary.get("steps", points[-1]["step"] if points else 0))
        points.append({"label": label, "step": step, "samples": seen + step * batch, "final": True,
                       **at(step), **evaluate_point(final, Path(args.out) / run.name / "final", args)})
    return points


def plot(points: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # Second row (runs only): the same against wall-clock minutes of training, for fixed-budget comparisons.
    rows = [("samples", "training samples seen (thousands)", 1000.0)]
    if any("minutes" in p for p in points):
        rows.append(("minutes", "minutes of training (wall clock)", 1.0))
    fig, axes = plt.subplots(len(rows), 4, figsize=(16, 3.6 * len(rows)), squeeze=False)
    cycle = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    colours = {label: cycle[k % len(cycle)] for k, label in enumerate(dict.fromkeys(p["label"] for p in points))}
    for (x_key, x_label, x_unit), row_axes in zip(rows, axes):
        for ax, key in zip(row_axes, ("NIoU25", "10deg", "0.5d", "10deg0.5d")):
            for label in dict.fromkeys(p["label"] for p in points):
                pts = sorted((p for p in points if p["label"] == label and x_key in p), key=lambda p: p[x_key])
                if pts:
                    ax.plot([p[x_key] / x_unit for p in pts], [p[key] for p in pts], "o-", label=label, ms=4,
                            color=colours[label])
                else:   # a point without this x (the baseline has no minutes): its level, for reference
                    last = [p for p in points if p["label"] == label][-1]
                    ax.axhline(last[key], ls="--", color=colours[label], lw=1, label=label)
            ax.set_title(f"{key} (normalised mAP, %)")
            ax.set_xlabel(x_label)
            ax.grid(alpha=0.3)
        row_axes[0].legend(fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--run", action="append", required=True, metavar="LABEL=DIR")
    p.add_argument("--continues", action="append", default=[], metavar="LABEL=PARENT",
                   help="run LABEL was --init from the end of run PARENT: its samples and minutes go on from there")
    p.add_argument("--baseline", default=None, help="one extra checkpoint, plotted at --baseline-samples")
    p.add_argument("--baseline-label", default="shipped", help="its label in the JSON and the plot")
    p.add_argument("--init-samples", type=int, default=0, help="samples the runs' --init checkpoint had seen")
    p.add_argument("--baseline-samples", type=int, default=None,
                   help="samples the --baseline checkpoint had seen (default --init-samples)")
    p.add_argument("--data", required=True)
    p.add_argument("--scale-ckpt", default=None)
    p.add_argument("--frame-size", default="640x480")
    p.add_argument("--limit", type=int, default=200)
    p.add_argument("--out", required=True)
    p.add_argument("--plot", default=None)
    args = p.parse_args(argv)
    w, h = (int(v) for v in args.frame_size.split("x"))
    args.frame_size = (w, h)
    points = []
    if args.baseline:
        seen = args.init_samples if args.baseline_samples is None else args.baseline_samples
        points.append({"label": args.baseline_label, "step": 0, "samples": seen,
                       **evaluate_point(Path(args.baseline), Path(args.out) / "baseline", args)})
    parents = dict(spec.partition("=")[::2] for spec in args.continues)
    if any(not label or not parent for label, parent in parents.items()):
        p.error(f"--continues: expected LABEL=PARENT, got {args.continues}")
    for spec in args.run:
        label, _, folder = spec.partition("=")
        if not folder:
            p.error(f"--run {spec!r}: expected LABEL=DIR")
        start = None
        if label in parents:
            ends = [pt for pt in points if pt["label"] == parents[label] and pt.get("final")]
            if not ends:
                p.error(f"--continues {label}={parents[label]}: give --run {parents[label]}=DIR (with a final "
                        f"model) before --run {label}=DIR")
            start = ends[-1]
        points += run_points(label, Path(folder), args, start)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "learning_curve.json").write_text(json.dumps(points, indent=1))
    for pt in points:
        print(json.dumps({k: (round(v, 2) if isinstance(v, float) else v) for k, v in pt.items()
                          if k != "checkpoint"}))
    if args.plot:
        plot(points, Path(args.plot))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
