"""The closed loop's curves: held-out accuracy vs corrected instances and vs fine-tune minutes (issue #15).

    python bench/bench_closed_loop.py --data /work/data/loop_own --replay /work/data/bench \\
        --second-set /work/data/loop_own/val --test-data /work/data/bench --out out/bench/closed_loop \\
        --json docs/closed_loop.json --plot docs/closed_loop.png
    # the add-on's recipe since the twenty-second session: the fine-tune also self-trains on the footage
    python bench/bench_closed_loop.py --recipe self-train ... --unseen-set /work/data/loop_own/third

Each point is one or more runs of ``examples/closed_loop/run.sh`` (the loop's only implementation) with one of
the measured recipes (:data:`RECIPES`, docs/closed_loop.md) and the variant's corrections and minutes
(:data:`VARIANTS`), one run per ``--seeds`` entry (the fine-tune's ``TRAIN_SEED``), in ``OUT/<variant>_s<seed>``.
A run folder that already holds ``result.json`` is read, not re-run, so a bench resumes, and two processes can
share the work (``--variants``/``--seeds`` subsets, each pinned with ``--core``; then one more call without
work left, or with ``--skip-missing``, draws the plot).  With ``--core C`` a run is pinned to that CPU with one
thread (the corrections recipe's measured protocol: one core per run, two runs side by side on the 2-core
machine); without it a run has every core (the self-training recipe's protocol: one run at a time).

``--recipe corrections`` fine-tunes on the exported corrections and replay (the add-on's recipe until the
twenty-second session).  ``--recipe self-train`` adds run.sh's ``SELF_TRAIN=on``: every held-out sequence, and
every ``--second-set`` sequence, is posed by the base (fused) and those poses are learnt too, without any true
label of them; only this recipe can run ``c0_t15`` (no correction at all, the control).

Scores are per frame (``lapose run --gt-masks --fuse off``: the fine-tuned network is what is measured), share
within 10°/0.2·d of the true instances, by :mod:`bench.closed_loop_score`:

* the held-out set: run.sh's own (``score_before.json``/``score_after.json``);
* ``--second-set DIR``: every ``seq*`` sequence in DIR (another held-out set of the same domain, rendered with
  new seeds), base model once (``OUT/base_second``) and every run's model (``OUT/<run>/second``);
* ``--unseen-set DIR``: likewise (``OUT/base_unseen``, ``OUT/<run>/unseen``), a set that no run corrects or
  learns from under either recipe;
* ``--test-data``: ``lapose eval`` (fp32, normalised 10° mAP) of the base and of the ``--forgetting`` variants'
  runs on the original test split.

Prints the report as JSON (``--json`` writes it) and draws ``--plot``: left, the share against corrected
instances at the issue's 15-minute budget; right, against fine-tune wall time at 20 corrections; one line per
held-out set, the mean over seeds with each seed's run as a dot.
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
sys.path.insert(0, str(ROOT / "bench"))

from closed_loop_score import score_runs  # noqa: E402  (the scorer beside this script)

#: run.sh's environment of the corrections-only recipe (docs/closed_loop.md, "The longer weight average confirmed,
#: and shipped"): 3 parts replay to 1, LR 2e-4, weight average 0.998, the base's depth factors dropped, the
#: proxy's silhouettes, fused correction sequences, the same objects recurring (two shapes per category).
CORRECTIONS_RECIPE = {"POOL_SIZE": "2", "REPLAY_MIX": "3", "LR": "2e-4", "CORRECT_FUSE": "on", "STEPS": "100000",
                      "DEPTH_FACTORS": "drop", "EMA": "0.998", "MASKS": "proxy"}

#: recipe name -> run.sh's environment.  "self-train" is the add-on's default since the twenty-second session
#: (docs/closed_loop.md, "Self-training on the footage still to be posed"): corrections : the base's fused poses
#: of the footage nobody corrected : replay = 1 : 2 : 9, so replay keeps its three quarters of the samples.
RECIPES = {
    "corrections": CORRECTIONS_RECIPE,
    "self-train": {**CORRECTIONS_RECIPE, "REPLAY_MIX": "9", "SELF_TRAIN": "on", "SELF_TRAIN_MIX": "2"},
}

#: variant -> (corrections per sequence, sequences to correct, fine-tune minutes)
VARIANTS = {
    "c0_t15": (0, 5, 15.0),     # no correction at all: the self-training recipe's control (run.sh refuses it otherwise)
    "c5_t15": (1, 5, 15.0),
    "c20_t5": (4, 5, 5.0),
    "c20_t10": (4, 5, 10.0),
    "c20_t15": (4, 5, 15.0),
    "c52_t15": (4, 13, 15.0),
    "c20_t30": (4, 5, 30.0),    # beyond the 15-minute budget: is fine-tune time the limit?
}

#: recipe name -> the variants a bench runs when ``--variants`` is not given
DEFAULT_VARIANTS = {
    "corrections": ("c5_t15", "c20_t5", "c20_t10", "c20_t15", "c52_t15", "c20_t30"),
    "self-train": ("c0_t15", "c5_t15", "c20_t5", "c20_t10", "c20_t15", "c52_t15"),
}

#: report key of each held-out set -> its run sub-folder and base folder (OUT/<run>/<sub>, OUT/base_<sub>)
SCORED_SETS = {"second_set": "second", "unseen_set": "unseen"}

#: fine-tune minutes of the corrections axis (the issue's budget)
CORRECTIONS_AXIS_MIN = 15.0


def run_loop(name: str, seed: int, args) -> Path:
    """OUT/<name>_s<seed>: one run.sh run of the variant (skipped when its result.json exists)."""
    k, sequences, minutes = VARIANTS[name]
    out = Path(args.out) / f"{name}_s{seed}"
    if not (out / "result.json").exists():
        env = {**os.environ, **RECIPES[args.recipe], "LOOP_DATA": args.data, "REPLAY": args.replay,
               "K_PER_SEQ": str(k), "CORRECT_SEQS": str(sequences), "TIME_MIN": str(minutes), "TRAIN_SEED": str(seed),
               "OMP_WAIT_POLICY": "PASSIVE"}   # idle threads yield the CPU (the measured runs' setting)
        if args.recipe == "self-train" and args.second_set:
            env["SELF_TRAIN_EXTRA"] = args.second_set   # the second set is learnt from as well (not the unseen one)
        start = time.perf_counter()
        stdout = run_job(["bash", str(ROOT / "examples/closed_loop/run.sh"), str(out)], env, args.core)
        print(f"{out.name}: {stdout.strip().splitlines()[-1]} ({time.perf_counter() - start:.0f} s)", flush=True)
    return out


def run_job(cmd: list[str], env: dict | None, core: int | None) -> str:
    """Run one job from the repository root, pinned to CPU ``core`` with one thread when given; its stdout.
    On failure, raise with the command and the end of its output."""
    env = dict(os.environ if env is None else env)
    if core is not None:
        env.update(OMP_NUM_THREADS="1", OMP_WAIT_POLICY="PASSIVE")
        cmd = ["taskset", "-c", str(core), *cmd]
    done = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True)
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({done.returncode}):\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}")
    return done.stdout


def lapose(*arguments: str) -> list[str]:
    """The repository's ``lapose`` command with ``arguments``, plus the shipped scale net where there is one."""
    scale = ROOT / "models/scale_default.pt"
    return [str(ROOT / ".venv/bin/lapose"), *arguments, *(["--scale-ckpt", str(scale)] if scale.exists() else [])]


def set_score(ckpt: str, scored_set: str, runs: Path, args) -> dict:
    """Per-frame score of ``ckpt`` on every sequence of the ``scored_set`` folder (``second_set``: ``--second-set``,
    ``unseen_set``: ``--unseen-set``; runs cached under ``runs``)."""
    folder = getattr(args, scored_set)
    sequences = sorted(p for p in Path(folder).glob("seq*") if p.is_dir())
    if not sequences:
        flag = "--" + scored_set.replace("_set", "-set").replace("_", "-")
        raise FileNotFoundError(f"{flag} {folder}: no seq* sequence folders in it")
    return per_frame_score(ckpt, sequences, runs, args.core)


def per_frame_score(ckpt: str, sequences: list[Path], runs: Path, core: int | None) -> dict:
    """Pooled per-frame score of ``ckpt`` on ``sequences`` (``lapose run --gt-masks --fuse off`` into
    ``runs/<sequence>``; a sequence whose poses are already there is not run again)."""
    for seq in sequences:
        if not (runs / seq.name / "poses.jsonl").is_file():
            run_job(lapose("run", str(seq), "--ckpt", ckpt, "--gt-masks", "--fuse", "off", "--no-overlays",
                           "--progress", "none", "--overwrite", "--out", str(runs / seq.name)), None, core)
    return score_runs([(str(runs / seq.name), str(seq)) for seq in sequences])


def test_split(ckpt: str, out: Path, args) -> dict:
    """Normalised mAP of ``ckpt`` on the original test split (fp32; cached in ``out/metrics.json``)."""
    metrics = out / "metrics.json"
    if not metrics.exists():
        run_job(lapose("eval", "--ckpt", ckpt, "--data", args.test_data, "--split", "test", "--out", str(out),
                       "--frame-size", "640x480", "--precision", "fp32", "--no-baseline", "--visualise", "0",
                       "--no-progress", "--quiet"), None, args.core)
    m = json.loads(metrics.read_text())["norm"]["mAP"]
    return {k: m[k] for k in ("10deg", "IoU25", "IoU50", "10deg5cm", "10cm") if k in m}


def run_record(out: Path, args) -> dict:
    """One run's figures: corrections, fine-tune steps and seconds, and its scores."""
    result = json.loads((out / "result.json").read_text())
    record = {"folder": str(out), "corrected_instances": result["corrections"],
              "labelled_instances": result["labelled_instances"], "steps": result["train"].get("steps"),
              "train_seconds": result["train"]["seconds"], "heldout": result["after"], "heldout_base": result["before"]}
    for scored_set, sub in SCORED_SETS.items():
        if getattr(args, scored_set):
            record[scored_set] = set_score(str(out / "train" / "model.pt"), scored_set, out / sub, args)
    return record


def share(score: dict) -> float:
    """Share within 10°/0.2·d in %."""
    return 100.0 * score["within_10deg_0.2d"]


def summarise(report: dict) -> dict:
    """Per variant and held-out set: mean share (%) over the seeds, each seed's share, mean corrections and
    mean fine-tune minutes; 'base' per set.  Pure: reads only ``report``."""
    sets = [s for s in ("heldout", *SCORED_SETS) if s in report["base"]]
    summary = {"base": {s: share(report["base"][s]) for s in sets}, "variants": {}}
    for name, runs in report["variants"].items():
        if not runs:
            continue
        row = {"seeds": [r["seed"] for r in runs],
               "corrected_instances": sum(r["corrected_instances"] for r in runs) / len(runs),
               "train_minutes": sum(r["train_seconds"] for r in runs) / len(runs) / 60.0}
        for s in sets:
            shares = [share(r[s]) for r in runs]
            row[s] = {"mean": sum(shares) / len(shares), "runs": shares,
                      "gain_points": sum(shares) / len(shares) - summary["base"][s]}
        summary["variants"][name] = row
    return summary


def plot(summary: dict, path: str, recipe: str = "corrections") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    learnt = " (self-trained on)" if recipe == "self-train" else ""
    labels = {"heldout": f"held-out set (seeds 201-206){learnt}", "second_set": f"second held-out set{learnt}",
              "unseen_set": "unseen set (no run learns from it)"}
    rows = summary["variants"]
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4.6), sharey=True)
    for s, colour in (("heldout", "tab:blue"), ("second_set", "tab:orange"), ("unseen_set", "tab:green")):
        if s not in summary["base"]:
            continue
        base = summary["base"][s]
        by_corrections = sorted((r["corrected_instances"], r[s]) for n, r in rows.items()
                                if VARIANTS[n][2] == CORRECTIONS_AXIS_MIN)
        by_minutes = sorted((r["train_minutes"], r[s]) for n, r in rows.items()
                            if VARIANTS[n][:2] == (4, 5))
        for ax, points in ((left, by_corrections), (right, by_minutes)):
            # the base model is the curve's start at 0 minutes, and at 0 corrections unless a run without any
            # correction (the self-training control) is that point
            starts = [] if points and points[0][0] == 0 and ax is left else [(0.0, base)]
            xs = [x for x, _ in starts] + [x for x, _ in points]
            ax.plot(xs, [y for _, y in starts] + [p["mean"] for _, p in points], "o-", color=colour, label=labels[s])
            for x, p in points:
                ax.plot([x] * len(p["runs"]), p["runs"], ".", color=colour, alpha=0.5)
            if not starts:
                ax.plot([0.0], [base], "x", color=colour, ms=8)
            ax.axhline(base, color=colour, lw=0.6, alpha=0.6)
            ax.axhline(base + 10.0, color=colour, lw=0.8, ls=":")
    left.set_xlabel("corrected instances (annotator actions; fused: one counts for all its frames)")
    left.set_ylabel("per-frame share within 10° / 0.2·d (%)")
    left.set_title(f"vs corrections ({CORRECTIONS_AXIS_MIN:g}-min fine-tune, recipe {recipe})", fontsize=10)
    right.axvline(CORRECTIONS_AXIS_MIN, color="grey", lw=0.8, ls="--")   # the budget
    right.set_xlabel("fine-tune wall time (min)")
    right.set_title("vs minutes (20 fused corrections)", fontsize=10)
    handles, names = left.get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=3, fontsize=8, frameon=False,
               title="mean over seeds; dots: runs; thin line (x): base; dotted: base + 10", title_fontsize=8)
    for ax in (left, right):
        ax.grid(alpha=0.3)
    fig.tight_layout(rect=(0, 0.12, 1, 1))    # room for the legend below the panels
    fig.savefig(path, dpi=110)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="LOOP_DATA of run.sh (sequences, cached base poses)")
    p.add_argument("--replay", required=True, help="the original training data root, mixed in as replay")
    p.add_argument("--recipe", choices=sorted(RECIPES), default="corrections",
                   help="run.sh's recipe: corrections (corrections + replay) or self-train (the add-on's default: "
                        "also the base's fused poses of the held-out sets, none of their labels) [corrections]")
    p.add_argument("--second-set", default="", help="folder of seq* sequences: a second held-out set (scored per "
                   "frame; with --recipe self-train it is learnt from too, like the held-out set)")
    p.add_argument("--unseen-set", default="",
                   help="folder of seq* sequences that no run learns from (scored per frame)")
    p.add_argument("--test-data", default="", help="original test split root (lapose eval); empty: skipped")
    p.add_argument("--forgetting", default="c20_t15,c52_t15",
                   help="variants whose runs are evaluated on the test split (empty: none)")
    p.add_argument("--variants", default="", help="comma-separated, of " + ", ".join(VARIANTS) +
                   " [the recipe's: " + "; ".join(f"{r}: {','.join(v)}" for r, v in DEFAULT_VARIANTS.items()) + "]")
    p.add_argument("--seeds", default="0,1", help="the fine-tune's TRAIN_SEED of each variant's runs")
    p.add_argument("--skip-missing", action="store_true",
                   help="leave out the runs that have no result.json yet (named on stderr) instead of running them")
    p.add_argument("--core", type=int, default=None, help="pin every job to this CPU, one thread (default: not pinned)")
    p.add_argument("--out", default="out/bench/closed_loop")
    p.add_argument("--json", default=None)
    p.add_argument("--plot", default=None)
    args = p.parse_args(argv)
    names = [n for n in args.variants.split(",") if n] or list(DEFAULT_VARIANTS[args.recipe])
    for flag, given in (("--variants", names), ("--forgetting", [n for n in args.forgetting.split(",") if n])):
        unknown = [n for n in given if n not in VARIANTS]
        if unknown:
            p.error(f"{flag}: unknown {', '.join(unknown)} (one of {', '.join(VARIANTS)})")
    uncorrected = [n for n in names if VARIANTS[n][0] == 0]
    if uncorrected and args.recipe != "self-train":
        p.error(f"--variants: {', '.join(uncorrected)} corrects nothing, so the fine-tune would have nothing of the "
                "footage to learn; it needs --recipe self-train")
    if args.core is not None and not 0 <= args.core < (os.cpu_count() or 1):
        p.error(f"--core {args.core}: this machine's CPUs are 0 to {(os.cpu_count() or 1) - 1}")
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s]
    except ValueError:
        p.error(f"--seeds {args.seeds!r}: expected whole numbers separated by commas, e.g. 0,1")
    for flag, folder in (("--data", args.data), ("--replay", args.replay), ("--second-set", args.second_set),
                         ("--unseen-set", args.unseen_set), ("--test-data", args.test_data)):
        if folder and not Path(folder).is_dir():
            p.error(f"{flag} {folder}: not a folder")
    if args.unseen_set and args.second_set and Path(args.unseen_set).resolve() == Path(args.second_set).resolve():
        p.error(f"--unseen-set {args.unseen_set}: the same folder as --second-set, which "
                + ("the self-training learns from" if args.recipe == "self-train" else "is scored already"))
    base_ckpt = str(ROOT / "models/lapose_default.pt")
    report = {"recipe": RECIPES[args.recipe], "recipe_name": args.recipe, "data": args.data,
              "second_set": args.second_set, "unseen_set": args.unseen_set, "base": {}, "variants": {},
              "test_split": {}}
    for scored_set, sub in SCORED_SETS.items():
        if getattr(args, scored_set):
            report["base"][scored_set] = set_score(base_ckpt, scored_set, Path(args.out) / f"base_{sub}", args)
    for name in names:
        report["variants"][name] = []
        for seed in seeds:
            if args.skip_missing and not (Path(args.out) / f"{name}_s{seed}" / "result.json").is_file():
                print(f"{name}_s{seed}: no result.json in {args.out}, left out (--skip-missing)", file=sys.stderr)
                continue
            record = {"seed": seed, **run_record(run_loop(name, seed, args), args)}
            report["variants"][name].append(record)
            report["base"].setdefault("heldout", record.pop("heldout_base"))   # the same cached base run each time
            if args.test_data and name in args.forgetting.split(","):
                if "base" not in report["test_split"]:
                    report["test_split"]["base"] = test_split(base_ckpt, Path(args.out) / "eval_base", args)
                record["test_split"] = test_split(str(Path(record["folder"]) / "train" / "model.pt"),
                                                  Path(record["folder"]) / "eval_test", args)
    report["summary"] = summarise(report) if report["base"] else {}
    text = json.dumps(report, indent=1)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    if args.plot and report["summary"]:
        plot(report["summary"], args.plot, args.recipe)
    return 0


if __name__ == "__main__":
    sys.exit(main())
