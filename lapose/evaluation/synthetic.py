"""Synthetic NOCS-format results sets, for tests and for timing the evaluator.

``bench/bench_metrics.py --images 2750`` times :func:`lapose.evaluation.metrics.evaluate_results`
on a REAL275-sized noisy set made here (about 5 objects and 6 predictions per image).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lapose.categories import CATEGORIES, mean_size
from lapose.geometry.rotation import axis_angle_to_matrix, rot_x, rot_y


@dataclass(frozen=True)
class SyntheticConfig:
    """Noise model of the synthetic predictions (all defaults give a mid-quality detector).

    rotation_noise_deg: per-axis Gaussian σ of the rotation error (degrees);
    translation_noise_d: per-axis σ of the error of the scale-agnostic translation t/d (in d);
    scale_noise: σ of the log of the predicted diagonal d̂/d.  Like an RGB-only method (LaPose)
    the metric translation is d̂·(t/d)^, so a wrong scale also moves the box in depth;
    detect_rate: probability a GT is detected;
    false_positives: mean number of spurious predictions per image (Poisson).
    """

    objects_per_image: tuple[int, int] = (3, 7)
    rotation_noise_deg: float = 5.0
    translation_noise_d: float = 0.08
    scale_noise: float = 0.12
    detect_rate: float = 0.9
    false_positives: float = 1.0


def _rt(R: np.ndarray, t: np.ndarray, s: np.ndarray) -> np.ndarray:
    out = np.tile(np.eye(4), (len(s), 1, 1))
    out[:, :3, :3] = s[:, None, None] * R
    out[:, :3, 3] = t
    return out


def random_scene_gt(rng: np.random.Generator, n: int) -> dict:
    """Ground truth of one image with ``n`` objects: class ids, RTs (NOCS convention), unit scales, handles."""
    cls = rng.integers(1, len(CATEGORIES) + 1, size=n)
    table = np.stack([mean_size(c) for c in CATEGORIES])
    sizes = table[cls - 1] * rng.uniform(0.8, 1.25, size=(n, 3))
    d = np.linalg.norm(sizes, axis=1)
    # Mostly upright objects seen from above at a 20-60° elevation, any yaw.
    R = rot_x(rng.uniform(-150, -110, size=n)) @ rot_y(rng.uniform(0, 360, size=n))
    t = np.stack([rng.uniform(-0.25, 0.25, n), rng.uniform(-0.15, 0.15, n), rng.uniform(0.6, 1.4, n)], axis=1)
    return {"gt_class_ids": cls, "gt_RTs": _rt(R, t, d), "gt_scales": sizes / d[:, None],
            "gt_handle_visibility": (rng.random(n) < 0.7).astype(np.int64)}


def synthetic_results(n_images: int, seed: int = 0, config: SyntheticConfig = SyntheticConfig()) -> list[dict]:
    """``n_images`` NOCS-format records with noisy predictions of known statistics (see :class:`SyntheticConfig`)."""
    rng = np.random.default_rng(seed)
    records = []
    lo, hi = config.objects_per_image
    for i in range(n_images):
        gt = random_scene_gt(rng, int(rng.integers(lo, hi + 1)))
        n = len(gt["gt_class_ids"])
        detected = rng.random(n) < config.detect_rate
        k = int(detected.sum())
        R_gt = gt["gt_RTs"][detected, :3, :3] / np.cbrt(np.linalg.det(gt["gt_RTs"][detected, :3, :3]))[:, None, None]
        d_gt = np.cbrt(np.linalg.det(gt["gt_RTs"][detected, :3, :3]))
        noise = axis_angle_to_matrix(np.radians(rng.normal(0, config.rotation_noise_deg, size=(k, 3))))
        R = R_gt @ noise
        t_norm = gt["gt_RTs"][detected, :3, 3] / d_gt[:, None] + rng.normal(0, config.translation_noise_d, (k, 3))
        d_pred = d_gt * np.exp(rng.normal(0, config.scale_noise, size=k))
        t = d_pred[:, None] * t_norm
        shape_noise = np.exp(rng.normal(0, 0.05, size=(k, 3)))
        sizes = gt["gt_scales"][detected] * shape_noise
        sizes = sizes / np.linalg.norm(sizes, axis=1, keepdims=True) * d_pred[:, None]
        n_fp = int(rng.poisson(config.false_positives))
        fp = random_scene_gt(rng, n_fp)
        fp_R = fp["gt_RTs"][:, :3, :3] / np.cbrt(np.linalg.det(fp["gt_RTs"][:, :3, :3]))[:, None, None]
        fp_d = np.cbrt(np.linalg.det(fp["gt_RTs"][:, :3, :3]))
        R_all = np.concatenate([R, fp_R])
        t_all = np.concatenate([t, fp["gt_RTs"][:, :3, 3]])
        sizes_all = np.concatenate([sizes, fp["gt_scales"] * fp_d[:, None]])
        d_all = np.linalg.norm(sizes_all, axis=1)
        scores = np.concatenate([rng.uniform(0.5, 1.0, k), rng.uniform(0.05, 0.7, n_fp)])
        records.append({
            "image_path": f"synthetic/{i:05d}",
            **gt,
            "pred_class_ids": np.concatenate([gt["gt_class_ids"][detected], fp["gt_class_ids"]]),
            "pred_scores": scores,
            "pred_RTs": _rt(R_all, t_all, d_all),
            "pred_scales": sizes_all / d_all[:, None],
        })
    return records
