"""How good are the training labels the add-on exports from an annotator's corrections?

    python bench/closed_loop_labels.py --samples OUT/samples --sequences LOOP_DATA/correct \
        [--annotations OUT/annotations.jsonl]

(``examples/closed_loop/run.sh`` runs it after the scripted annotator and writes ``OUT/labels.json``.)

Every exported sample ``SAMPLES/<split>/<sequence>/<frame>`` (the add-on's *Export training
samples*) is compared with the generator's truth of that frame (``<sequences>/<sequence>/nocs/
<frame>_label.pkl`` and ``_mask.png``).  Each exported instance is paired with the same-category
true instance nearest in translation, and gets:

- ``mask_iou``: its exported mask (the proxy mesh rendered at the label pose, or with the export's
  *Object masks: the run's* the mask the run gave the network) against the true visible silhouette;
- ``rot_deg``: the label's rotation error (y-axis angle for bottle, bowl, can and a mug whose
  handle is hidden; geodesic otherwise);
- ``t_norm``: ‖t_label − t_true‖ / d_true, the scale-free translation error.

With ``--annotations`` (the scripted annotator's ``annotations.jsonl``) the instances are split
into those the annotator set on that frame ("corrected here") and those that got their label
from a correction elsewhere (a fused object's one world pose, carried to the other frames by the
solved cameras).  Prints one JSON object.  Independent of the model: it reads only files.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from lapose.categories import CATEGORIES, is_symmetric  # noqa: E402
from lapose.formats import nocs_dataset as nd  # noqa: E402
from lapose.geometry import geodesic_angle_deg, y_axis_angle_deg  # noqa: E402


def _read_mask(path: Path) -> np.ndarray:
    mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if mask is None:
        raise ValueError(f"{path}: not a readable mask PNG")
    return mask if mask.ndim == 2 else mask[..., 0]


def _corrected_here(annotations: Path | None) -> set[tuple[str, int, str]]:
    """(sequence, frame, category) of every pose the annotator set, from ``annotations.jsonl``."""
    if annotations is None:
        return set()
    out = set()
    for line in annotations.read_text().splitlines():
        if not line.strip():
            continue
        rec = json.loads(line)
        seq = Path(rec["poses"]).parent.name
        for c in rec.get("corrected", []):
            out.add((seq, int(c["frame"]), str(c["category"])))
    return out


def label_errors(samples: Path, sequences: Path, annotations: Path | None = None) -> list[dict]:
    """One dict per exported instance (see the module docstring)."""
    corrected = _corrected_here(annotations)
    rows = []
    for label_path in sorted(samples.glob("*/*/*_label.pkl")):
        seq, frame = label_path.parent.name, int(label_path.name.split("_")[0])
        truth_prefix = sequences / seq / "nocs" / f"{frame:06d}"
        if not Path(f"{truth_prefix}_label.pkl").is_file():
            raise ValueError(f"{label_path}: no generator truth at {truth_prefix}_label.pkl (is --sequences the "
                             "folder of the corrected sequences?)")
        exported, truth = nd.read_label(str(label_path)), nd.read_label(f"{truth_prefix}_label.pkl")
        exported_mask = _read_mask(Path(str(label_path).replace("_label.pkl", "_mask.png")))
        truth_mask = _read_mask(Path(f"{truth_prefix}_mask.png"))
        for j, class_id in enumerate(exported["class_ids"]):
            candidates = [k for k, c in enumerate(truth["class_ids"]) if c == class_id]
            if not candidates:
                continue
            t = np.asarray(exported["translations"][j], np.float64)
            k = min(candidates, key=lambda k: np.linalg.norm(t - truth["translations"][k]))
            d = float(truth["scales"][k])
            category = CATEGORIES[int(class_id) - 1]
            mine = exported_mask == int(exported["instance_ids"][j])
            real = truth_mask == int(truth["instance_ids"][k])
            union = int((mine | real).sum())
            R, R_true = np.asarray(exported["rotations"][j], np.float64), np.asarray(truth["rotations"][k], np.float64)
            sym = is_symmetric(category, bool(truth["handle_visibility"][k]))
            rows.append({
                "sequence": seq, "frame": frame, "category": category,
                "corrected_here": (seq, frame, category) in corrected,
                "mask_iou": float((mine & real).sum()) / union if union else 0.0,
                "rot_deg": float(y_axis_angle_deg(R, R_true) if sym else geodesic_angle_deg(R, R_true)),
                "t_norm": float(np.linalg.norm(t - np.asarray(truth["translations"][k])) / d),
            })
    return rows


def summarise(rows: list[dict]) -> dict:
    if not rows:
        return {"instances": 0}
    iou = np.array([r["mask_iou"] for r in rows])
    rot = np.array([r["rot_deg"] for r in rows])
    tn = np.array([r["t_norm"] for r in rows])
    return {"instances": len(rows),
            "within_10deg_0.2d": round(float(((rot <= 10) & (tn <= 0.2)).mean()), 3),
            "t_norm_over_0.2": round(float((tn > 0.2).mean()), 3),
            "median_mask_iou": round(float(np.median(iou)), 3), "mask_iou_under_0.5": round(float((iou < 0.5).mean()), 3),
            "median_rot_deg": round(float(np.median(rot)), 2), "median_t_norm": round(float(np.median(tn)), 3)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=Path, required=True, help="the exported samples root")
    ap.add_argument("--sequences", type=Path, required=True,
                    help="folder of the corrected sequences (LOOP_DATA/correct: <sequence>/nocs/<frame>_label.pkl)")
    ap.add_argument("--annotations", type=Path, help="the scripted annotator's annotations.jsonl")
    args = ap.parse_args(argv)
    for name in ("samples", "sequences"):
        if not getattr(args, name).is_dir():
            ap.error(f"--{name} {getattr(args, name)}: not a folder")
    if args.annotations is not None and not args.annotations.is_file():
        ap.error(f"--annotations {args.annotations}: no such file")
    rows = label_errors(args.samples, args.sequences, args.annotations)
    report = {"all": summarise(rows)}
    if any(r["corrected_here"] for r in rows):
        report["corrected_here"] = summarise([r for r in rows if r["corrected_here"]])
        report["carried_from_another_frame"] = summarise([r for r in rows if not r["corrected_here"]])
    report["per_category"] = {c: summarise([r for r in rows if r["category"] == c])
                              for c in sorted({r["category"] for r in rows})}
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
