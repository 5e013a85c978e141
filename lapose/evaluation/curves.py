"""Dense AP-vs-threshold curves (LaPose ``eval_precise=1``) and their plots (like the paper's Fig. 4).

Curves of one pass (``abs`` or ``norm``), APs in percent, one list per class plus the mean::

    {"iou":         {"thresholds": [0.00, 0.01, ..., 1.00], "unit": "IoU", "per_class": {...}, "mean": [...]},
     "rotation":    {"thresholds": [0, 1, ..., 70], "unit": "deg", ...},      # no translation limit
     "translation": {"thresholds": [0.0, 0.5, ..., 25.0], "unit": "cm", ...}}  # any rotation

The normalised pass uses rotations 0..60° and translations 0..0.5 d in steps of 0.01 d (unit
``"d"``).  Rotation and translation curves are gated by the IoU match at the config's gate, like
every pose metric.
"""
from __future__ import annotations

import io
import os
from pathlib import Path
from typing import Mapping

import numpy as np

from lapose.categories import CATEGORIES
from lapose.formats.atomic import atomic_write_bytes

from .matching import ANY_ROTATION_DEG

#: Dense thresholds of each pass (LaPose ``eval_precise=1``).  Translation in cm (abs) or d (norm).
DENSE_IOU = [i / 100 for i in range(101)]
DENSE_ROTATION_DEG = {"abs": [float(d) for d in range(71)], "norm": [float(d) for d in range(61)]}
DENSE_TRANSLATION = {"abs": [i / 2 for i in range(51)], "norm": [i / 100 for i in range(51)]}
TRANSLATION_UNIT = {"abs": "cm", "norm": "d"}
#: Factor from the translation unit to the shift the matching uses (cm, or hundredths of d).
_SHIFT_FACTOR = {"abs": 1.0, "norm": 100.0}

_PASS_TITLES = {"abs": "metric", "norm": "scale-agnostic"}


def dense_thresholds(pass_name: str, config) -> tuple[list[float], list[tuple[float, float]]]:
    """IoU thresholds and (degrees, shift) pairs of the dense curves of ``pass_name``."""
    pairs = [(deg, config.shift_sentinel) for deg in DENSE_ROTATION_DEG[pass_name]]
    pairs += [(ANY_ROTATION_DEG, _SHIFT_FACTOR[pass_name] * s) for s in DENSE_TRANSLATION[pass_name]]
    return list(DENSE_IOU), pairs


def _percent_lists(values: np.ndarray) -> dict:
    mean = np.mean(values, axis=0)
    as_list = lambda v: [None if not np.isfinite(x) else float(100.0 * x) for x in v]  # noqa: E731
    return {"per_class": {name: as_list(values[c]) for c, name in enumerate(CATEGORIES)}, "mean": as_list(mean)}


def curves_from_aps(aps, pass_name: str, n_named_iou: int, n_named_pose: int) -> dict:
    """The curves block of one pass from a :class:`~lapose.evaluation.metrics.PassAPs` whose
    thresholds are the named ones followed by :func:`dense_thresholds`."""
    n_rot = len(DENSE_ROTATION_DEG[pass_name])
    iou = aps.iou[:, n_named_iou:]
    pose = aps.pose[:, n_named_pose:]
    return {
        "iou": {"thresholds": list(DENSE_IOU), "unit": "IoU", **_percent_lists(iou)},
        "rotation": {"thresholds": list(DENSE_ROTATION_DEG[pass_name]), "unit": "deg",
                     **_percent_lists(pose[:, :n_rot])},
        "translation": {"thresholds": list(DENSE_TRANSLATION[pass_name]), "unit": TRANSLATION_UNIT[pass_name],
                        **_percent_lists(pose[:, n_rot:])},
    }


def plot_ap_curves(curves: Mapping, out_dir: str | os.PathLike, *, label: str = "ours",
                   baselines: Mapping[str, Mapping] | None = None, passes=("norm", "abs"),
                   dpi: int = 120) -> list[Path]:
    """Write ``ap_curves_<pass>.png`` per pass: AP vs IoU, rotation and translation thresholds.

    One colour per category, dashed black for the mean (like the paper's Fig. 4).  ``curves``
    is the dict from ``evaluate_results(..., return_curves=True)`` (or curves.json);
    ``baselines`` maps a label to another such dict, drawn dotted in the same colours for a
    side-by-side comparison.  Uses matplotlib's Agg backend; returns the written paths.
    """
    # The Agg canvas is attached explicitly: no pyplot, no global backend switch.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    colours = ["tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown"]
    others = dict(baselines or {})
    written = []
    for pass_name in passes:
        if pass_name not in curves:
            continue
        block = curves[pass_name]
        fig = Figure(figsize=(13.5, 4.2))
        FigureCanvasAgg(fig)
        axes = fig.subplots(1, 3)
        panels = (("iou", "NIoU" if pass_name == "norm" else "3D IoU"), ("rotation", "rotation error (°)"),
                  ("translation", f"translation error ({block['translation']['unit']})"))
        for ax, (kind, xlabel) in zip(axes, panels):
            data = block[kind]
            x = np.asarray(data["thresholds"], dtype=float)
            for (name, colour) in zip(CATEGORIES, colours):
                y = np.array([np.nan if v is None else v for v in data["per_class"][name]], dtype=float)
                ax.plot(x, y, color=colour, lw=1.6, label=f"{name}")
                for other in others.values():
                    if pass_name in other:
                        yo = np.array([np.nan if v is None else v for v in other[pass_name][kind]["per_class"][name]],
                                      dtype=float)
                        ax.plot(x, yo, color=colour, lw=1.2, ls=":")
            y = np.array([np.nan if v is None else v for v in data["mean"]], dtype=float)
            ax.plot(x, y, color="black", lw=2.0, ls="--", label="mean")
            ax.set_xlabel(xlabel)
            ax.set_ylim(0, 100)
            ax.set_xlim(x[0], x[-1])
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("AP (%)")
        axes[0].legend(fontsize=8, loc="upper right")
        title = f"AP vs threshold ({_PASS_TITLES.get(pass_name, pass_name)}): {label} solid"
        if others:
            title += ", " + ", ".join(others) + " dotted"
        fig.suptitle(title)
        fig.tight_layout()
        buffer = io.BytesIO()
        fig.savefig(buffer, dpi=dpi, format="png")
        written.append(atomic_write_bytes(out_dir / f"ap_curves_{pass_name}.png", buffer.getvalue()))
    return written
