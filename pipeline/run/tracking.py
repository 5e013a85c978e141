"""Link per-frame detections into tracks with stable ids.

Greedy-optimal (Hungarian) assignment between the live tracks and the detections of each
frame, per category, on mask IoU (box IoU where a mask is missing).  A track survives
``max_gap`` frames without a match (occlusion, missed detection) before it ends; a
detection that matches no live track starts a new one.  Ids count up from 1 in order of
first appearance, so the same input always yields the same ids.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class TrackerConfig:
    """``min_iou``: least overlap (mask IoU, or box IoU without masks) to continue a track;
    ``max_gap``: frames a track may go unmatched before it ends; ``max_centre_shift``: for
    pairs left unmatched by overlap (fast camera motion), the largest box-centre shift, in
    units of the track's box diagonal, that still continues a track of the same category."""

    min_iou: float = 0.3
    max_gap: int = 10
    max_centre_shift: float = 1.0


@dataclass
class TrackInput:
    """What the tracker needs of one detection: NOCS ``class_id``, ``bbox`` [y1, x1, y2, x2]
    (x2/y2 exclusive) and an optional bool ``mask`` (any fixed resolution, the same for all)."""

    class_id: int
    bbox: np.ndarray
    mask: np.ndarray | None = None
    score: float = 1.0


@dataclass
class _Track:
    track_id: int
    class_id: int
    bbox: np.ndarray
    mask: np.ndarray | None
    last_frame: int


def box_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two [y1, x1, y2, x2] boxes (exclusive ends)."""
    y1, x1 = max(a[0], b[0]), max(a[1], b[1])
    y2, x2 = min(a[2], b[2]), min(a[3], b[3])
    inter = max(0.0, float(y2 - y1)) * max(0.0, float(x2 - x1))
    area = lambda r: max(0.0, float(r[2] - r[0])) * max(0.0, float(r[3] - r[1]))  # noqa: E731
    union = area(a) + area(b) - inter
    return inter / union if union > 0 else 0.0


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """IoU of two bool masks of the same shape."""
    inter = np.count_nonzero(a & b)
    union = np.count_nonzero(a | b)
    return inter / union if union else 0.0


def _centre_shift(track: _Track, det: TrackInput) -> float:
    """Box-centre distance in units of the track's box diagonal."""
    a, b = np.asarray(track.bbox, float), np.asarray(det.bbox, float)
    ca, cb = (a[:2] + a[2:]) / 2, (b[:2] + b[2:]) / 2
    return float(np.linalg.norm(ca - cb) / max(np.linalg.norm(a[2:] - a[:2]), 1.0))


def _overlap(track: _Track, det: TrackInput) -> float:
    if track.mask is not None and det.mask is not None and track.mask.shape == det.mask.shape:
        return mask_iou(track.mask, det.mask)
    return box_iou(track.bbox, det.bbox)


@dataclass
class Tracker:
    """Online tracker; call :meth:`update` once per frame, in frame order."""

    config: TrackerConfig = field(default_factory=TrackerConfig)
    _tracks: list[_Track] = field(default_factory=list)
    _next_id: int = 1

    def update(self, frame_index: int, detections: list[TrackInput]) -> list[int]:
        """Track ids of ``detections`` (same order) in frame ``frame_index``."""
        from scipy.optimize import linear_sum_assignment

        live = [t for t in self._tracks if frame_index - t.last_frame <= self.config.max_gap + 1]
        self._tracks = live
        ids = [-1] * len(detections)
        for class_id in sorted({d.class_id for d in detections}):
            det_idx = [i for i, d in enumerate(detections) if d.class_id == class_id]
            trk_idx = [j for j, t in enumerate(live) if t.class_id == class_id]
            if trk_idx:
                iou = np.array([[_overlap(live[j], detections[i]) for j in trk_idx] for i in det_idx])
                rows, cols = linear_sum_assignment(-iou)
                taken = set()
                for r, c in zip(rows, cols):
                    if iou[r, c] >= self.config.min_iou:
                        ids[det_idx[r]] = live[trk_idx[c]].track_id
                        taken.add(c)
                # Second pass on what overlap left: nearest box centres (fast motion, sparse frames).
                free_d = [r for r in range(len(det_idx)) if ids[det_idx[r]] == -1]
                free_t = [c for c in range(len(trk_idx)) if c not in taken]
                if free_d and free_t:
                    dist = np.array([[_centre_shift(live[trk_idx[c]], detections[det_idx[r]]) for c in free_t]
                                     for r in free_d])
                    for r, c in zip(*linear_sum_assignment(dist)):
                        if dist[r, c] <= self.config.max_centre_shift:
                            ids[det_idx[free_d[r]]] = live[trk_idx[free_t[c]]].track_id
        # Unmatched detections start tracks, highest score first, so ids do not depend on file order ties.
        order = sorted(range(len(detections)), key=lambda i: (-detections[i].score, i))
        for i in order:
            if ids[i] == -1:
                ids[i] = self._next_id
                self._next_id += 1
        by_id = {t.track_id: t for t in live}
        for det, tid in zip(detections, ids):
            if tid in by_id:
                trk = by_id[tid]
                trk.bbox, trk.mask, trk.last_frame = np.asarray(det.bbox), det.mask, frame_index
            else:
                self._tracks.append(_Track(tid, det.class_id, np.asarray(det.bbox), det.mask, frame_index))
        return ids


def track_sequence(frames: list[list[TrackInput]], frame_indices: list[int] | None = None,
                   config: TrackerConfig | None = None) -> list[list[int]]:
    """Track ids for a whole sequence: ``frames[k]`` are the detections of frame ``frame_indices[k]``.

    Missing indices (failed frames) count as gaps.
    """
    tracker = Tracker(config or TrackerConfig())
    indices = list(range(len(frames))) if frame_indices is None else list(frame_indices)
    return [tracker.update(idx, dets) for idx, dets in zip(indices, frames)]
