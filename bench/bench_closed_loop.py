"""The closed loop measured: held-out accuracy vs corrections and vs fine-tune minutes; forgetting on the test split.

    python bench/bench_closed_loop.py --data /work/data/loop --replay /work/data/bench \\
        --test-data /work/data/bench --test-images 200 --out out/bench/closed_loop \\
        --json docs/closed_loop.json --plot docs/closed_loop.png

Each variant is one run of ``examples/closed_loop/run.sh`` (the loop's only implementation) with
its environment (corrections per sequence, fusion of the correction sequences, fine-tune minutes);
the base model's poses are rendered/run once and shared (run.sh caches them under DATA/poses/).
Variants run one after the other (one CPU-heavy process at a time).  Then ``lapose eval`` on the
first ``--test-images`` images of the original test split, base model and each fine-tuned model of
``--forgetting`` (interleaved: base, model, base, ...  would double the cost; the two are run
back to back, right after that variant).  Writes everything to ``--json`` and draws ``--plot``:
left, held-out share within 10°/0.2·d against corrected instances; right, against fine-tune minutes.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: name -> (corrections per sequence, fusion of the correction sequences, fine-tune minutes)
VARIANTS = {
    "fused_k4_10min": (4, "on", 10.0),
    "perframe_k4_10min": (4, "off", 10.0),
    "fused_k1_10min": (1, "on", 10.0),
    "fused_k4_3min": (4, "on", 3.0),
    "fused_k4_15min": (4, "on", 15.0),
}


def run_variant(name: str, k: int, fuse: str, minutes: float, args) -> dict:
    out = Path(args.out) / name
    result = out / "result.json"
    if not result.exists():
        env = {**os.environ, "LOOP_DATA": args.data, "K_PER_SEQ": str(k), "CORRECT_FUSE": fuse,
               "TIME_MIN": str(minutes), "STEPS": "100000", "REPLAY": args.replay or "",
               "REPLAY_MIX": str(args.replay_mix)}
        start = time.perf_counter()
        done = subprocess.run(["bash", str(ROOT / "examples/closed_loop/run.sh"), str(out)], env=env, cwd=ROOT,
                              capture_output=True, text=True)
        if done.returncode != 0:
            raise RuntimeError(f"variant {name} failed ({done.returncode}):\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
        print(f"{name}: {done.stdout.strip().splitlines()[-1]} ({time.perf_counter() - start:.0f} s)", flush=True)
    data = json.loads(result.read_text())
    notes = [json.loads(line) for line in open(out / "annotations.jsonl")]
    return {"corrections_per_sequence": k, "correct_fuse": fuse, "time_budget_min": minutes,
            "corrected_instances": data["corrections"],
            "labelled_instances": sum(n["reviewed_instances"] for n in notes),
            "exported_frames": data["samples"], "train": data["train"], "before": data["before"],
            "after": data["after"], "model": str(out / "train" / "model.pt")}


def test_split(ckpt: str, out: Path, args) -> dict:
    metrics = out / "metrics.json"
    if not metrics.exists():
        cmd = [str(ROOT / ".venv/bin/lapose"), "eval", "--ckpt", ckpt, "--data", args.test_data, "--split", "test",
               "--out", str(out), "--frame-size", "640x480", "--limit", str(args.test_images), "--no-baseline",
               "--visualise", "0", "--no-progress", "--quiet"]
        if Path(ROOT / "models/scale_default.pt").exists():
            cmd += ["--scale-ckpt", str(ROOT / "models/scale_default.pt")]
        subprocess.run(["nice", "-n", "5", *cmd], check=True, cwd=ROOT, capture_output=True)
    m = json.loads(metrics.read_text())["norm"]["mAP"]
    return {k: m[k] for k in ("10deg", "IoU25", "IoU50", "10deg5cm", "10cm") if k in m}


def _share_and_error(score: dict) -> tuple[float, float]:
    """Share within 10°/0.2·d in % and its binomial standard error (points)."""
    p, n = score["within_10deg_0.2d"], max(1, score["true_instances"])
    return 100 * p, 100 * (p * (1 - p) / n) ** 0.5


def plot(report: dict, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    variants = report["variants"].values()
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    base, base_err = _share_and_error(next(iter(variants))["before"])
    for fuse, marker, label in (("on", "o-", "fused sequences (1 correction = every frame)"),
                                ("off", "s", "per-frame corrections")):
        rows = sorted((v["corrected_instances"], *_share_and_error(v["after"]))
                      for v in variants if v["correct_fuse"] == fuse and v["time_budget_min"] == 10.0)
        if fuse == "on":
            rows = [(0, base, base_err)] + rows
        if rows:
            left.errorbar([r[0] for r in rows], [r[1] for r in rows], yerr=[r[2] for r in rows], fmt=marker,
                          capsize=3, label=label)
    left.set_xlabel("corrected instances (annotator actions)")
    left.set_ylabel("held-out within 10° / 0.2·d (%, ±1 s.e.)")
    left.set_title("vs corrections (10-min fine-tune)")
    left.legend(fontsize=8)
    rows = [(0.0, base, base_err)] + sorted((v["train"]["seconds"] / 60.0, *_share_and_error(v["after"]))
                                            for v in variants
                                            if v["correct_fuse"] == "on" and v["corrections_per_sequence"] == 4)
    right.errorbar([r[0] for r in rows], [r[1] for r in rows], yerr=[r[2] for r in rows], fmt="o-", capsize=3)
    right.set_xlabel("fine-tune wall time (min, 2 loaded cores)")
    right.set_title("vs minutes (20 fused corrections)")
    for ax in (left, right):
        ax.grid(alpha=0.3)
        ax.set_ylim(0, 40)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="LOOP_DATA of run.sh (sequences, cached base poses)")
    p.add_argument("--replay", default="", help="original training data root (default: run.sh renders a small set)")
    p.add_argument("--replay-mix", type=float, default=1.0)
    p.add_argument("--test-data", default="", help="original test split root (lapose eval); empty: skipped")
    p.add_argument("--test-images", type=int, default=200)
    p.add_argument("--forgetting", default="fused_k4_10min", help="comma-separated variants evaluated on the test split")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--out", default="out/bench/closed_loop")
    p.add_argument("--json", default=None)
    p.add_argument("--plot", default=None)
    args = p.parse_args(argv)
    report = {"data": args.data, "replay": args.replay, "variants": {}, "test_split": {}}
    for name in args.variants.split(","):
        report["variants"][name] = run_variant(name, *VARIANTS[name], args)
        if args.test_data and name in args.forgetting.split(","):   # right after its variant: first figures first
            if "base" not in report["test_split"]:
                report["test_split"]["base"] = test_split(str(ROOT / "models/lapose_default.pt"),
                                                          Path(args.out) / "eval_base", args)
            report["test_split"][name] = test_split(report["variants"][name]["model"], Path(args.out) / f"eval_{name}",
                                                    args)
            report["test_split"]["images"] = args.test_images
            print(json.dumps({"test_split": report["test_split"]}), flush=True)
    text = json.dumps(report, indent=1)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    if args.plot:
        plot(report, args.plot)
    return 0


if __name__ == "__main__":
    sys.exit(main())
