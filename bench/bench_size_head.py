"""Size head before/after: per-class agreement of predicted with true size/d, side by side.

    python bench/bench_size_head.py --results shipped=/work/runs/eval_shipped_bf16/results.pkl \
        --results fixed=/work/runs/eval_sizehead1_bf16/results.pkl

Each ``--results LABEL=PKL`` is a ground-truth-mask ``lapose eval`` results file.  Prints one JSON
line per (label, category): the per-axis Pearson correlation of predicted with true size/d, the
spreads, and the mean |error| (:func:`lapose.evaluation.size_agreement.size_agreement`).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from lapose.evaluation.size_agreement import size_agreement  # noqa: E402
from lapose.formats.nocs_results import read_results  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--results", action="append", required=True, metavar="LABEL=PKL")
    args = p.parse_args(argv)
    for spec in args.results:
        label, _, path = spec.partition("=")
        if not path:
            p.error(f"--results {spec!r}: expected LABEL=PKL")
        for category, row in size_agreement(read_results(path)).items():
            print(json.dumps({"label": label, "category": category, "n": row["n"],
                              **{k: [round(v, 3) for v in row[k]] for k in ("corr", "pred_std", "true_std",
                                                                             "mean_abs_error")}}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
