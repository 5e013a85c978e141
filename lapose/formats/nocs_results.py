"""NOCS-format results records (``results_*.pkl`` / ``pred_result.pkl``): reading, checking, writing.

One record per image, a ``dict`` of numpy arrays, as written by NOCS, DMSR, DualPoseNet and
LaPose (docs/metrics.md, ``metrics_spec.md`` §1).  Poses follow the NOCS convention:

* ``*_RTs`` (N, 4, 4): ``[[s·R, t], [0, 0, 0, 1]]`` with R object→OpenCV camera, t the box centre
  in metres and s the metric box diagonal d;
* ``*_scales`` (N, 3): box extents in NOCS units (unit diagonal), so the metric extents are s·scales.

Fields (N ground truths, M predictions):

=========================  ==============  ======================================================
``gt_class_ids``           (N,) int        1..6 (``lapose.categories.CATEGORIES[id - 1]``)
``gt_RTs``                 (N, 4, 4)       see above
``gt_scales``              (N, 3)          see above
``gt_handle_visibility``   (N,) int {0,1}  optional (ones when missing); only read for mugs
``pred_class_ids``         (M,) int        1..6
``pred_scores``            (M,) float      detection confidence, the ranking key
``pred_RTs``               (M, 4, 4)       see above
``pred_scales``            (M, 3)          see above
``pred_bboxes``            (M, 4) int      optional, 2D box [y1, x1, y2, x2]; unused by the metrics
``gt_bboxes``              (N, 4) int      optional, as ``pred_bboxes``
``image_path``             str             optional
=========================  ==============  ======================================================

Other keys (``pred_masks`` ...) are kept as they are.  A results source is either a folder of
``results_*.pkl`` files (each one dict, or a list of dicts) or one ``.pkl`` file holding a list
of dicts (or a single dict).

Pickles are read with a restricted unpickler that only builds plain containers and numpy
arrays/scalars, so a results file cannot run code.  Python-2 pickles (``cPickle``) are read with
``encoding="latin1"``.  Numpy only: no torch, no cv2.
"""
from __future__ import annotations

import os
import pickle
from pathlib import Path
from typing import Any, Iterable, Mapping

import numpy as np

from .atomic import atomic_write_bytes
from .safe_pickle import UnsafePickleError, load_pickle

#: Fields every record must have.
REQUIRED_FIELDS: tuple[str, ...] = (
    "gt_class_ids", "gt_RTs", "gt_scales", "pred_class_ids", "pred_scores", "pred_RTs", "pred_scales")

#: Highest valid NOCS class id (1-based; 0 is background and not allowed in a results record).
_MAX_CLASS_ID = 6

class ResultsFormatError(ValueError):
    """A results file or record does not follow the NOCS results format (the message names file and field)."""


def load_results_pickle(path: Path) -> Any:
    """Unpickle a NOCS results/detections file safely (dicts, lists, strings, numpy arrays only).

    Python-2 pickles (the official files) are read with latin-1.  Raises
    :class:`ResultsFormatError` naming the file when it is not such a pickle.
    """
    try:
        return load_pickle(path, "NOCS results pickle")
    except UnsafePickleError as exc:
        raise ResultsFormatError(str(exc)) from exc


def _where(source: str, index: int | None) -> str:
    return source if index is None else f"{source} record {index}"


def _array(record: Mapping, key: str, where: str, *, ndim_tail: tuple[int, ...], kind: str,
           length: int | None = None, default: np.ndarray | None = None) -> np.ndarray:
    """Field ``key`` as an array of shape (n, *ndim_tail); ``kind`` 'int' or 'float'."""
    if key not in record:
        if default is not None:
            return default
        raise ResultsFormatError(f"{where}: missing field '{key}'")
    value = record[key]
    try:
        arr = np.asarray(value)
    except Exception as exc:  # ragged lists and the like
        raise ResultsFormatError(f"{where}: field '{key}' is not an array ({exc})") from exc
    if arr.size == 0:
        # Empty fields come in odd shapes (LaPose writes pred_scales as (0, 4, 4)); normalise them.
        arr = np.zeros((0,) + ndim_tail, dtype=np.int64 if kind == "int" else np.float64)
    expected = ("n",) + ndim_tail
    if arr.ndim != 1 + len(ndim_tail) or tuple(arr.shape[1:]) != ndim_tail:
        shape = "(" + ", ".join(str(s) for s in expected) + ("," if len(expected) == 1 else "") + ")"
        raise ResultsFormatError(f"{where}: field '{key}' has shape {arr.shape}, expected {shape}")
    if length is not None and arr.shape[0] != length:
        raise ResultsFormatError(
            f"{where}: field '{key}' has {arr.shape[0]} entries but the record has {length} "
            f"{'ground truths' if key.startswith('gt_') else 'predictions'}")
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.number) or arr.dtype == bool):
        raise ResultsFormatError(f"{where}: field '{key}' must be numeric, got dtype {arr.dtype}")
    if kind == "int":
        if not np.issubdtype(arr.dtype, np.integer) and arr.dtype != bool:
            if not np.all(np.isfinite(arr)) or np.any(arr != np.round(arr)):
                raise ResultsFormatError(f"{where}: field '{key}' must hold integers")
        return arr.astype(np.int64)
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr.reshape(arr.shape[0], -1)))[0][0]
        raise ResultsFormatError(f"{where}: field '{key}' entry {bad} is not finite")
    return arr


def _check_class_ids(ids: np.ndarray, key: str, where: str) -> None:
    bad = (ids < 1) | (ids > _MAX_CLASS_ID)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ResultsFormatError(f"{where}: field '{key}' entry {i} is {ids[i]}, expected a class id in 1..6")


def _check_rts(rts: np.ndarray, key: str, where: str) -> None:
    if len(rts) == 0:
        return
    last_row_ok = np.all(np.abs(rts[:, 3, :] - np.array([0.0, 0.0, 0.0, 1.0])) <= 1e-6, axis=1)
    if not np.all(last_row_ok):
        i = int(np.argmin(last_row_ok))
        raise ResultsFormatError(
            f"{where}: field '{key}' entry {i} has last row {rts[i, 3].tolist()}, expected [0, 0, 0, 1]")
    det = np.linalg.det(rts[:, :3, :3].astype(np.float64))
    if np.any(det <= 0):
        i = int(np.argmax(det <= 0))
        raise ResultsFormatError(
            f"{where}: field '{key}' entry {i} has det(RT[:3,:3]) = {det[i]:.3g}; expected s·R with s > 0 "
            "and R a rotation")


def validate_record(record: Any, source: str = "<record>", index: int | None = None) -> dict:
    """Check one results record and return a normalised shallow copy.

    The copy has numpy arrays of the documented shapes for every metric field (int64 ids,
    float arrays kept in their stored precision), ``gt_handle_visibility`` filled with ones
    when missing, and every other key untouched.  Raises :class:`ResultsFormatError` (a
    ``ValueError``) naming ``source``, the record ``index`` and the field for anything wrong.
    """
    where = _where(source, index)
    if not isinstance(record, Mapping):
        raise ResultsFormatError(f"{where}: expected a dict of NOCS result fields, got {type(record).__name__}")
    out = dict(record)
    gt_ids = _array(record, "gt_class_ids", where, ndim_tail=(), kind="int")
    n_gt = len(gt_ids)
    pred_ids = _array(record, "pred_class_ids", where, ndim_tail=(), kind="int")
    n_pred = len(pred_ids)
    _check_class_ids(gt_ids, "gt_class_ids", where)
    _check_class_ids(pred_ids, "pred_class_ids", where)
    out["gt_class_ids"] = gt_ids
    out["pred_class_ids"] = pred_ids
    out["gt_RTs"] = _array(record, "gt_RTs", where, ndim_tail=(4, 4), kind="float", length=n_gt)
    out["gt_scales"] = _array(record, "gt_scales", where, ndim_tail=(3,), kind="float", length=n_gt)
    out["pred_RTs"] = _array(record, "pred_RTs", where, ndim_tail=(4, 4), kind="float", length=n_pred)
    out["pred_scales"] = _array(record, "pred_scales", where, ndim_tail=(3,), kind="float", length=n_pred)
    out["pred_scores"] = _array(record, "pred_scores", where, ndim_tail=(), kind="float", length=n_pred)
    visibility = _array(record, "gt_handle_visibility", where, ndim_tail=(), kind="int", length=n_gt,
                        default=np.ones(n_gt, dtype=np.int64))
    if np.any((visibility != 0) & (visibility != 1)):
        raise ResultsFormatError(f"{where}: field 'gt_handle_visibility' must hold 0 or 1")
    out["gt_handle_visibility"] = visibility
    for key in ("gt_RTs", "pred_RTs"):
        _check_rts(out[key], key, where)
    for key in ("gt_scales", "pred_scales"):
        if np.any(out[key] <= 0):
            i = int(np.argmax(np.any(out[key] <= 0, axis=1)))
            raise ResultsFormatError(f"{where}: field '{key}' entry {i} has a non-positive extent")
    for key, n in (("pred_bboxes", n_pred), ("gt_bboxes", n_gt)):
        if key in record and record[key] is not None:
            out[key] = _array(record, key, where, ndim_tail=(4,), kind="float", length=n)
    if "image_path" in record and not isinstance(record["image_path"], (str, bytes, os.PathLike)):
        raise ResultsFormatError(f"{where}: field 'image_path' must be a string")
    return out


def make_record(*, gt_class_ids, gt_RTs, gt_scales, pred_class_ids, pred_scores, pred_RTs, pred_scales,
                gt_handle_visibility=None, pred_bboxes=None, gt_bboxes=None, image_path: str = "",
                **extra) -> dict:
    """Build a checked results record from array-likes (ids 1..6, RTs (n,4,4), scales (n,3))."""
    record = dict(extra)
    record.update(
        image_path=str(image_path),
        gt_class_ids=np.asarray(gt_class_ids, dtype=np.int64).reshape(-1),
        gt_RTs=np.asarray(gt_RTs, dtype=np.float64).reshape(-1, 4, 4),
        gt_scales=np.asarray(gt_scales, dtype=np.float64).reshape(-1, 3),
        pred_class_ids=np.asarray(pred_class_ids, dtype=np.int64).reshape(-1),
        pred_scores=np.asarray(pred_scores, dtype=np.float64).reshape(-1),
        pred_RTs=np.asarray(pred_RTs, dtype=np.float64).reshape(-1, 4, 4),
        pred_scales=np.asarray(pred_scales, dtype=np.float64).reshape(-1, 3),
    )
    n_gt = len(record["gt_class_ids"])
    record["gt_handle_visibility"] = (np.ones(n_gt, dtype=np.int64) if gt_handle_visibility is None
                                      else np.asarray(gt_handle_visibility, dtype=np.int64).reshape(-1))
    if pred_bboxes is not None:
        record["pred_bboxes"] = np.asarray(pred_bboxes, dtype=np.int64).reshape(-1, 4)
    if gt_bboxes is not None:
        record["gt_bboxes"] = np.asarray(gt_bboxes, dtype=np.int64).reshape(-1, 4)
    return validate_record(record, source="make_record")


def _records_in(obj: Any, path: Path) -> list[Any]:
    if isinstance(obj, Mapping):
        return [obj]
    if isinstance(obj, (list, tuple)):
        return list(obj)
    raise ResultsFormatError(f"{path}: expected a dict or a list of dicts, got {type(obj).__name__}")


def read_results(path: str | os.PathLike) -> list[dict]:
    """Read and check all records of a results source (a ``.pkl`` file or a folder of ``results_*.pkl``).

    Folder files are read in sorted name order.  Returns the validated records
    (:func:`validate_record`).  Raises ``FileNotFoundError`` if ``path`` does not exist and
    :class:`ResultsFormatError` for an empty folder or any malformed file or record.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"results not found: {path}")
    if path.is_dir():
        files = sorted(path.glob("results_*.pkl"))
        if not files:
            raise ResultsFormatError(f"{path}: no results_*.pkl files in this folder")
    else:
        files = [path]
    records: list[dict] = []
    for file in files:
        items = _records_in(load_results_pickle(file), file)
        for i, item in enumerate(items):
            records.append(validate_record(item, str(file), i if len(items) > 1 or path.is_file() else None))
    if not records:
        raise ResultsFormatError(f"{path}: holds no results records (an empty list); expected one dict per image "
                                 f"with {', '.join(REQUIRED_FIELDS)}")
    return records


def _checked(records: Iterable[Mapping], source: str) -> list[dict]:
    return [validate_record(r, source, i) for i, r in enumerate(records)]


def write_results(path: str | os.PathLike, records: Iterable[Mapping]) -> Path:
    """Write ``records`` as one pickle holding a list of dicts (LaPose's ``pred_result.pkl`` layout).

    Every record is checked first, so nothing is written if one is invalid; the file is
    replaced atomically (temp file in the same folder, then ``os.replace``).
    """
    path = Path(path)
    checked = _checked(records, f"write_results({path})")
    atomic_write_bytes(path, pickle.dumps(checked, protocol=pickle.HIGHEST_PROTOCOL))
    return path


def write_results_folder(folder: str | os.PathLike, records: Iterable[Mapping],
                         names: Iterable[str] | None = None) -> list[Path]:
    """Write one ``results_<name>.pkl`` dict per record into ``folder`` (the NOCS/DualPoseNet layout).

    ``names`` default to ``0000``, ``0001``, ...; each file is written atomically after all
    records have been checked.
    """
    folder = Path(folder)
    checked = _checked(records, f"write_results_folder({folder})")
    names = [f"{i:04d}" for i in range(len(checked))] if names is None else [str(n) for n in names]
    if len(names) != len(checked):
        raise ValueError(f"write_results_folder: {len(names)} names for {len(checked)} records")
    if len(set(names)) != len(names):
        raise ValueError("write_results_folder: names must be unique")
    paths = []
    for name, record in zip(names, checked):
        target = folder / f"results_{name}.pkl"
        atomic_write_bytes(target, pickle.dumps(record, protocol=pickle.HIGHEST_PROTOCOL))
        paths.append(target)
    return paths


def convention_warnings(records: Iterable[Mapping]) -> list[str]:
    """Hints that records do not follow the NOCS scale convention (unit-norm scales, s folded into RT).

    The absolute metrics only see s·scales, but the normalised ones divide by s, so metric
    sizes with s = 1 silently give wrong NIoU and ·d metrics.  Returns human-readable messages.
    """
    messages = []
    for key in ("gt_scales", "pred_scales"):
        norms = np.concatenate([np.linalg.norm(np.asarray(r[key], dtype=np.float64).reshape(-1, 3), axis=1)
                                for r in records] or [np.zeros(0)])
        if len(norms) and abs(float(np.median(norms)) - 1.0) > 0.05:
            messages.append(
                f"median ‖{key}‖ is {np.median(norms):.3g}, not 1: the NOCS convention stores unit-diagonal "
                "extents and folds the metric diagonal into *_RTs; the normalised metrics will be wrong")
    return messages
