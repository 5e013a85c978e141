"""``lapose data prepare``: build ``_label.pkl`` files from raw NOCS-layout images.

As the official CAMERA preparation does, each instance's pose comes from a similarity
(Umeyama) alignment of its NOCS coordinates (``_coord.png``) to the camera points of the same
pixels (``_depth.png`` back-projected with K): ``X ≈ s·R·x + t``.  A few rounds of trimming
drop pixels whose residual is far above the median (depth noise, mixed edge pixels of real
data).  Instances with fewer than 64 valid pixels are left out, as in the official scripts.

Mugs: when ``obj_models/mug_meta.pkl`` has an entry ``[T0, s0]`` for the model (the SPD
re-centring of CAMERA/REAL mugs), the pose is relabelled to the re-centred frame,
``t' = t − s·R·T0``, ``s' = s/s0``.  Generated mugs are body-centred already (identity entry).

Label fields not recoverable from one image: ``size`` is ``2·max|x|`` of the model's points
when ``obj_models/*.pkl`` holds them, otherwise of the visible NOCS coordinates (a lower
bound); ``handle_visibility`` is 1 (as the official code treats CAMERA mugs) unless an
existing label gives it.
"""
from __future__ import annotations

import glob
import os
import sys

import numpy as np
from tqdm import tqdm

from lapose.formats import nocs_dataset as nd
from lapose.formats.safe_pickle import UnsafePickleError, load_pickle
from lapose.geometry.boxes import mask_to_bbox
from lapose.geometry.camera import Intrinsics, depth_to_points

MIN_PIXELS = 64


def umeyama(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares similarity ``dst ≈ s·R·src + t`` (Umeyama 1991) of (N, 3) point sets."""
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if len(src) < 3 or src.shape != dst.shape:
        raise ValueError("umeyama needs two (N >= 3, 3) arrays of the same shape")
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_s = (xs ** 2).sum() / len(src)
    scale = float(np.trace(np.diag(D) @ S) / var_s)
    t = mu_d - scale * R @ mu_s
    return scale, R, t


def robust_umeyama(src: np.ndarray, dst: np.ndarray, rounds: int = 3, factor: float = 3.0
                   ) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Umeyama with trimming: refit on pixels whose residual ≤ max(factor·median, 1 mm).

    Returns ``(s, R, t, inliers)``.
    """
    inliers = np.ones(len(src), dtype=bool)
    scale, R, t = umeyama(src, dst)
    for _ in range(rounds):
        residual = np.linalg.norm(scale * src @ R.T + t - dst, axis=1)
        keep = residual <= max(factor * float(np.median(residual[inliers])), 1e-3)
        if keep.sum() < 3 or np.array_equal(keep, inliers):
            break
        inliers = keep
        scale, R, t = umeyama(src[inliers], dst[inliers])
    return scale, R, t, inliers


def _model_points(root: str) -> dict[str, np.ndarray]:
    points: dict[str, np.ndarray] = {}
    for path in sorted(glob.glob(os.path.join(root, "obj_models", "*.pkl"))):
        if os.path.basename(path) == "mug_meta.pkl":
            continue
        try:
            data = load_pickle(path, "model points pickle")  # restricted: a crafted file cannot run code
        except (OSError, UnsafePickleError):
            continue
        if isinstance(data, dict):
            points.update({k: np.asarray(v) for k, v in data.items() if np.ndim(v) == 2})
    return points


def label_from_files(prefix: str, intrinsics: Intrinsics, mug_meta: dict | None = None,
                     model_points: dict | None = None, previous: dict | None = None) -> dict:
    """The label of one image prefix from its coord, depth, mask and meta files."""
    files = nd.image_files(prefix)
    nocs = nd.read_coord(files["coord"])
    mask = nd.read_mask(files["mask"])
    depth = nd.read_depth(files["depth"])
    if mask.shape != depth.shape or mask.shape != nocs.shape[:2]:
        raise nd.NocsFormatError(f"{prefix}: coord, mask and depth sizes differ")
    if (intrinsics.height, intrinsics.width) != mask.shape:
        raise ValueError(f"{prefix}: image is {mask.shape[1]}x{mask.shape[0]} but the camera is "
                         f"{intrinsics.width}x{intrinsics.height}")
    points = depth_to_points(depth, intrinsics.K)
    mug_meta = mug_meta or {}
    model_points = model_points or {}
    old_handles = {}
    if previous:
        old_handles = dict(zip(previous.get("instance_ids", []), previous.get("handle_visibility", [])))
    rows = []
    for row in nd.read_meta(files["meta"]):
        if row.cls_id <= 0:
            continue
        pixels = (mask == row.inst_id) & (depth > 0)
        if pixels.sum() < MIN_PIXELS:
            continue
        src, dst = nocs[pixels], points[pixels]
        scale, R, t, _ = robust_umeyama(src, dst)
        if row.cls_id == 6 and row.model_name in mug_meta:
            T0, s0 = mug_meta[row.model_name]
            t, scale = nd.recentre_mug_pose(R, t, scale, T0, s0)
        model = model_points.get(row.model_name)
        size = 2.0 * np.abs(model if model is not None else src).max(axis=0)
        rows.append((row, mask_to_bbox(mask == row.inst_id), scale, R, t, size,
                     int(old_handles.get(row.inst_id, 1))))
    n = len(rows)
    return nd.make_label([r[0].cls_id for r in rows], [r[0].inst_id for r in rows], [r[0].model_name for r in rows],
                         np.asarray([r[1] for r in rows]).reshape(n, 4), np.asarray([r[2] for r in rows]),
                         np.asarray([r[3] for r in rows]).reshape(n, 3, 3),
                         np.asarray([r[4] for r in rows]).reshape(n, 3),
                         [r[6] for r in rows], np.asarray([r[5] for r in rows]).reshape(n, 3))


def find_prefixes(data: str, split: str | None = None) -> list[str]:
    """Image prefixes of a dataset root (from its ``*_list.txt``) or of a folder tree of ``*_meta.txt``."""
    lists = [nd.list_file(data, split)] if split else sorted(glob.glob(os.path.join(data, "*_list.txt")))
    lists = [p for p in lists if os.path.exists(p)]
    if split and not lists:
        raise FileNotFoundError(f"{data} has no {split}_list.txt")
    if lists:
        prefixes = []
        for path in lists:
            prefixes += [os.path.join(data, line) for line in nd.read_list(path)]
        return prefixes
    metas = sorted(glob.glob(os.path.join(data, "**", "*_meta.txt"), recursive=True))
    return [m[: -len("_meta.txt")] for m in metas]


def find_camera(data: str) -> Intrinsics:
    folder = os.path.abspath(data)
    while True:
        path = os.path.join(folder, nd.CAMERA_FILE)
        if os.path.exists(path):
            return nd.read_camera(path)
        parent = os.path.dirname(folder)
        if parent == folder:
            raise FileNotFoundError(f"no camera.json in {data} or above it: write one "
                                    '({"K": [[fx,0,cx],[0,fy,cy],[0,0,1]], "width": W, "height": H})')
        folder = parent


def prepare_dataset(data: str, split: str | None = None, overwrite: bool = False, progress: bool = True,
                    intrinsics: Intrinsics | None = None) -> dict:
    """Write ``_label.pkl`` for every image of ``data`` that lacks one (all of them with ``overwrite``)."""
    if not os.path.isdir(data):
        raise FileNotFoundError(f"--data folder {data!r} does not exist")
    explicit = intrinsics is not None  # --intrinsics applies to every image; else per-image files win
    intrinsics = intrinsics or find_camera(data)
    prefixes = find_prefixes(data, split)
    if not prefixes:
        raise ValueError(f"{data} holds no NOCS images (no *_list.txt and no *_meta.txt files)")
    mug_meta = nd.read_mug_meta(nd.mug_meta_path(data))
    model_points = _model_points(data)
    written = skipped = failed = 0
    errors = []
    iterator = prefixes
    if progress and sys.stderr.isatty():
        iterator = tqdm(prefixes, desc="labels", unit="img")
    for prefix in iterator:
        path = nd.image_files(prefix)["label"]
        if os.path.exists(path) and not overwrite:
            skipped += 1
            continue
        previous = nd.read_label(path) if os.path.exists(path) else None
        try:
            camera = intrinsics if explicit else nd.read_image_camera(prefix, intrinsics)
            label = label_from_files(prefix, camera, mug_meta, model_points, previous)
        except (FileNotFoundError, nd.NocsFormatError, ValueError) as exc:
            failed += 1
            errors.append(f"{prefix}: {exc}")
            continue
        nd.write_label(path, label)
        written += 1
    return {"data": data, "images": len(prefixes), "written": written, "skipped_existing": skipped,
            "failed": failed, "errors": errors[:10]}
