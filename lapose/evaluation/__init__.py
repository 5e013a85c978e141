"""Evaluation: LaPose's corrected NOCS metrics (numpy only; docs/metrics.md).

* :mod:`.iou` — 3D IoU (camera-axis hull; the legacy axis-0 variant by name) and the symmetry search.
* :mod:`.errors` — rotation/translation errors, scale normalisation.
* :mod:`.matching` — greedy score-ordered matching, batched over groups and thresholds.
* :mod:`.ap` — VOC all-point AP.
* :mod:`.metrics` — the named metrics, :func:`evaluate_results`, ``metrics.json``.
* :mod:`.curves` — dense AP-vs-threshold curves and :func:`plot_ap_curves` (matplotlib, lazily).

Model diagnostics (torch, imported by name, not here): :mod:`.eval_model` (``lapose eval``),
:mod:`.nocs_agreement` (did the NOCS head learn coordinates?).
"""
from .ap import voc_ap
from .curves import plot_ap_curves
from .errors import normalise_rt, rotation_error_deg, translation_error
from .iou import hull_iou_3d, legacy_axis0_iou_3d, pose_iou_3d
from .matching import greedy_iou_match, greedy_pose_match
from .metrics import (LAPOSE, LEGACY_NOCS, METRIC_KEYS, MetricsConfig, evaluate_and_write, evaluate_results,
                      format_table, write_metrics)

__all__ = [name for name in dir() if not name.startswith("_")]
