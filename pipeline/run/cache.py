"""Per-frame caches of ``lapose run`` (``OUT/cache/frames/NNNNNN.npz``): the detections and raw poses of one
frame, written atomically after inference so that post-processing and ``--resume`` never infer twice."""
from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from lapose.formats.atomic import atomic_write_bytes

from .detections import InstanceDetection


# ---------------------------------------------------------------------------- caches
def _cache_path(out: Path, index: int) -> Path:
    return out / "cache" / "frames" / f"{index:06d}.npz"


def _save_frame_cache(path: Path, intr, dets: list[InstanceDetection], poses: list[Any],
                      timings: dict[str, float]) -> None:
    """Per-frame raw result (detections + model outputs), one atomic npz."""
    n = len(dets)
    h, w = int(intr.height), int(intr.width)
    streams = sorted({k for p in poses for k in (p.uncertainty or {})})
    arrays = {
        "K": intr.K, "size_hw": np.array([h, w]),
        "class_ids": np.array([d.class_id for d in dets], np.int64),
        "bboxes": np.array([d.bbox for d in dets], np.int64).reshape(n, 4),
        "scores": np.array([d.score for d in dets], np.float64),
        "masks": np.packbits(np.array([d.mask for d in dets], bool).reshape(n, -1), axis=1) if n
        else np.zeros((0, 0), np.uint8),
        "R": np.array([np.asarray(p.R, np.float64) for p in poses]).reshape(n, 3, 3),
        "t_norm": np.array([np.asarray(p.t_norm, np.float64) for p in poses]).reshape(n, 3),
        "s_norm": np.array([np.asarray(p.s_norm, np.float64) for p in poses]).reshape(n, 3),
        "d": np.array([float(p.d) for p in poses], np.float64),
        "streams": np.array(streams, dtype="U16"),
        "uncertainty": np.array([[float((p.uncertainty or {}).get(s, np.nan)) for s in streams] for p in poses],
                                np.float64).reshape(n, len(streams)),
        "timings": np.array([timings.get(k, 0.0) for k in ("decode", "detect", "pose")]),
    }
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


@dataclass
class _Cached:
    index: int
    K: np.ndarray
    hw: tuple[int, int]
    class_ids: np.ndarray
    bboxes: np.ndarray
    scores: np.ndarray
    packed_masks: np.ndarray
    R: np.ndarray
    t_norm: np.ndarray
    s_norm: np.ndarray
    d: np.ndarray
    streams: list[str]
    uncertainty: np.ndarray
    timings: np.ndarray

    def masks(self, step: int = 1) -> list[np.ndarray]:
        h, w = self.hw
        return [np.unpackbits(p, count=h * w).reshape(h, w).astype(bool)[::step, ::step] for p in self.packed_masks]


def _load_frame_cache(path: Path, index: int) -> _Cached:
    with np.load(path) as z:
        h, w = (int(v) for v in z["size_hw"])
        return _Cached(index, z["K"], (h, w), z["class_ids"], z["bboxes"], z["scores"], z["masks"], z["R"],
                       z["t_norm"], z["s_norm"], z["d"], [str(s) for s in z["streams"]], z["uncertainty"],
                       z["timings"])


def _cached_uncertainty(c: _Cached, i: int) -> dict[str, float]:
    return {s: float(c.uncertainty[i, j]) for j, s in enumerate(c.streams) if np.isfinite(c.uncertainty[i, j])}
