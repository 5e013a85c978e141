"""Depth calibration of the scale-agnostic translation t/d, per category and confidence bin.

Why: the conv-PnP regresses δz without knowing the object's category, and on our generated data
its depth carries a per-category bias even on the images it was trained on (stage 6, 200
training images, median signed error along the viewing ray: bottle +0.27·d, mug +0.29·d,
bowl/camera/can/laptop within ±0.07·d; models/README.md, "Stage 7").  The bias also
depends on how sure the model is (bottles: largest for the least confident third, mugs: for the
most confident), so a factor is fitted per category and per confidence bin: the median of
``z_gt / z_pred`` of the training crops in that bin.  Multiplying the whole t/d vector moves the
object along its own viewing ray: the ray (and so the allocentric → egocentric rotation) is
unchanged.  The confidence is :func:`lapose.model.inference.pose_confidence` (LaPose's σ).

The calibration lives in the pose checkpoint (``depth_calibration_json``, :mod:`.checkpoint`) and
is applied by :func:`lapose.model.inference.forward_poses`, the one inference core, so ``lapose
run``, ``lapose eval`` and the benchmarks all see the same poses.  Training never applies it; a
model trained from a calibrated checkpoint starts uncalibrated (fit it again afterwards).
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from lapose.categories import NUM_CATEGORIES, category

#: Fewest crops per confidence bin for a category's factors to be fitted; others keep 1.0.
MIN_INSTANCES = 30
#: Confidence bins per category (equal-count bins of the training crops' confidences).
CONFIDENCE_BINS = 3


@dataclass(frozen=True)
class DepthCalibration:
    """``factors[k][j]`` multiplies t/d of category index ``k`` (0-based, ``lapose.categories``
    order) whose confidence falls in bin ``j``; bin ``j`` is ``edges[k][j-1] <= confidence <
    edges[k][j]`` (``edges[k]``: the B − 1 inner edges, ascending).

    ``instances[k]``: crops category ``k`` was fitted on (0: not fitted, factors 1.0); ``source``:
    what it was fitted on (free text, e.g. the results file and its image count)."""

    factors: tuple[tuple[float, ...], ...]
    edges: tuple[tuple[float, ...], ...]
    instances: tuple[int, ...]
    source: str = ""

    def __post_init__(self) -> None:
        if not len(self.factors) == len(self.edges) == len(self.instances) == NUM_CATEGORIES:
            raise ValueError(f"depth calibration: expected factors, edges and instance counts for {NUM_CATEGORIES} "
                             f"categories, got {len(self.factors)}, {len(self.edges)} and {len(self.instances)}")
        bins = {len(f) for f in self.factors}
        if len(bins) != 1 or min(bins) < 1 or any(len(e) != len(self.factors[0]) - 1 for e in self.edges):
            raise ValueError("depth calibration: every category needs the same number B >= 1 of factors and "
                             f"B - 1 edges, got {[len(f) for f in self.factors]} factors and "
                             f"{[len(e) for e in self.edges]} edges")
        for k in range(NUM_CATEGORIES):
            name = category(k + 1).name
            if not all(np.isfinite(f) and f > 0 for f in self.factors[k]):
                raise ValueError(f"depth calibration: factors of {name} are {list(self.factors[k])}, expected "
                                 "positive numbers")
            if not all(np.isfinite(e) for e in self.edges[k]) or list(self.edges[k]) != sorted(self.edges[k]):
                raise ValueError(f"depth calibration: confidence edges of {name} are {list(self.edges[k])}, "
                                 "expected ascending numbers")
        if any(int(n) < 0 for n in self.instances):
            raise ValueError(f"depth calibration: instance counts must be >= 0, got {list(self.instances)}")

    @property
    def bins(self) -> int:
        return len(self.factors[0])

    def to_dict(self) -> dict:
        return {"factors": [[float(f) for f in row] for row in self.factors],
                "edges": [[float(e) for e in row] for row in self.edges],
                "instances": [int(n) for n in self.instances], "source": self.source}

    @classmethod
    def from_dict(cls, data: dict, where: str = "depth calibration") -> "DepthCalibration":
        try:
            return cls(tuple(tuple(float(f) for f in row) for row in data["factors"]),
                       tuple(tuple(float(e) for e in row) for row in data["edges"]),
                       tuple(int(n) for n in data["instances"]), str(data.get("source", "")))
        except (KeyError, TypeError) as exc:
            raise ValueError(f"{where}: expected {{'factors': 6 lists of B numbers, 'edges': 6 lists of B-1 "
                             f"numbers, 'instances': 6 integers, 'source': text}}, got {data!r}") from exc

    def tensors(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``(factors (C, B), edges (C, B − 1))`` float32, the model's ``depth_scale`` / ``depth_edges``."""
        return (torch.as_tensor(self.factors, dtype=torch.float32).reshape(NUM_CATEGORIES, self.bins),
                torch.as_tensor(self.edges, dtype=torch.float32).reshape(NUM_CATEGORIES, self.bins - 1))

    def by_name(self) -> dict[str, list[float]]:
        """Factors per category name, lowest-confidence bin first (for logs and model cards)."""
        return {category(k + 1).name: [float(f) for f in self.factors[k]] for k in range(NUM_CATEGORIES)}


def confidence_bins(edges: torch.Tensor | np.ndarray, cat_index, confidence):
    """Bin index of each crop: how many of its category's inner edges are <= its confidence."""
    if isinstance(edges, torch.Tensor):
        return (confidence[:, None] >= edges[cat_index]).sum(dim=1)
    edges = np.asarray(edges, np.float64)
    return (np.asarray(confidence, np.float64)[:, None] >= edges[np.asarray(cat_index, np.int64)]).sum(axis=1)


def depth_factors(scale: torch.Tensor, edges: torch.Tensor, cat_index: torch.Tensor,
                  confidence: torch.Tensor) -> torch.Tensor:
    """Factor on t/d of each crop (N,) from the model's ``depth_scale`` (C, B) and ``depth_edges`` (C, B − 1)."""
    return scale[cat_index, confidence_bins(edges, cat_index, confidence)]


def fit_depth_calibration(cat_index: Sequence[int], confidence: Sequence[float], t_norm_pred: np.ndarray,
                          t_norm_gt: np.ndarray, source: str = "", bins: int = CONFIDENCE_BINS,
                          min_instances: int = MIN_INSTANCES) -> DepthCalibration:
    """Fit the factors: per category, equal-count confidence bins, the median of ``z_gt / z_pred`` in each.

    ``cat_index`` (N,) 0-based categories; ``confidence`` (N,) the poses' confidences;
    ``t_norm_pred``, ``t_norm_gt`` (N, 3) t/d in the OpenCV camera frame (z > 0 in front of the
    camera).  Pairs with a non-positive depth are skipped.  A category with fewer than ``bins ·
    min_instances`` usable crops keeps factor 1 (``instances`` 0).  The median, not the mean: a few
    gross misses (a flipped mug, a wrong crop) must not move it.
    """
    if min_instances < 1:
        raise ValueError(f"min_instances must be >= 1, got {min_instances}")
    if bins < 1:
        raise ValueError(f"bins must be >= 1, got {bins}")
    cats = np.asarray(cat_index, np.int64).reshape(-1)
    conf = np.asarray(confidence, np.float64).reshape(-1)
    pred = np.asarray(t_norm_pred, np.float64).reshape(-1, 3)
    gt = np.asarray(t_norm_gt, np.float64).reshape(-1, 3)
    if not len(cats) == len(conf) == len(pred) == len(gt):
        raise ValueError(f"fit_depth_calibration: {len(cats)} categories, {len(conf)} confidences, {len(pred)} "
                         f"predictions and {len(gt)} ground truths; expected one of each per crop")
    if len(cats) and (cats.min() < 0 or cats.max() >= NUM_CATEGORIES):
        raise ValueError(f"fit_depth_calibration: category indices must be in 0..{NUM_CATEGORIES - 1}")
    usable = ((pred[:, 2] > 0) & (gt[:, 2] > 0) & np.isfinite(pred).all(1) & np.isfinite(gt).all(1)
              & np.isfinite(conf))
    factors, edges, counts = [], [], []
    for k in range(NUM_CATEGORIES):
        pick = usable & (cats == k)
        if pick.sum() < bins * min_instances:
            factors.append((1.0,) * bins)
            edges.append((0.0,) * (bins - 1))
            counts.append(0)
            continue
        inner = np.quantile(conf[pick], np.arange(1, bins) / bins) if bins > 1 else np.zeros(0)
        which = confidence_bins(inner[None], np.zeros(int(pick.sum()), np.int64), conf[pick])
        ratio = gt[pick, 2] / pred[pick, 2]
        # Equal-count bins; ties at an edge can leave a bin empty, which then keeps factor 1.
        factors.append(tuple(float(np.median(ratio[which == j])) if np.any(which == j) else 1.0
                             for j in range(bins)))
        edges.append(tuple(float(e) for e in inner))
        counts.append(int(pick.sum()))
    return DepthCalibration(tuple(factors), tuple(edges), tuple(counts), source)
