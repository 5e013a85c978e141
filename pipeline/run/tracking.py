"""Link per-frame detections into tracks with stable ids, repairing detector noise.

Association (:func:`track_sequence`): optimal (Hungarian) assignment between the live tracks
and the detections of each frame on mask IoU (box IoU where a mask is missing), across
categories, so a detector that calls one object a can in one frame and a camera in the next
still yields one track.  A track survives ``max_gap`` frames without a match (occlusion,
missed detection) before it ends; a detection that matches no live track starts a new one.
Ids count up from 1 in order of first appearance, so the same input always yields the same ids.

Repair (:func:`track_objects`, what ``lapose run`` uses) wraps it:

1. duplicates — detections of one frame whose masks overlap by IoU >= ``merge_iou`` are one
   object: only the best-scoring one is kept (the detector's own NMS is per category and box-based);
2. hysteresis — a detection scoring below the run's ``--min-score`` (down to ``low_score``)
   only continues a track that reaches ``--min-score`` in some frame; it never makes a track
   of its own, so a weakly seen object is kept through the frames where its score dips;
3. category vote — a track takes the category with the largest summed score over its frames;
4. short-lived tracks — a track seen in fewer than ``min_track_frames`` frames (or fewer
   than all frames of a shorter sequence) is dropped.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from lapose.geometry import box_iou  # noqa: F401  (re-exported: the tracker's box overlap)


@dataclass(frozen=True)
class TrackerConfig:
    """``min_iou``: least overlap (mask IoU, or box IoU without masks) to continue a track;
    ``max_gap``: frames a track may go unmatched before it ends; ``max_centre_shift``: for
    pairs left unmatched by overlap (fast camera motion), the largest box-centre shift, in
    units of the track's box diagonal, that still continues a track of the same category; the
    repair settings of :func:`track_objects` are described beside each field."""

    min_iou: float = 0.3
    max_gap: int = 10
    max_centre_shift: float = 1.0
    #: Detections of one frame are one object when their masks overlap by at least ``merge_iou`` (IoU) or
    #: one lies inside the other by at least ``merge_containment`` (intersection over the smaller mask).
    merge_iou: float = 0.5
    merge_containment: float = 0.7
    #: Least score of a detection that may continue a confirmed track (hysteresis below --min-score).
    low_score: float = 0.05
    #: Tracks seen in fewer frames than this are dropped (1 keeps every track).
    min_track_frames: int = 3

    def __post_init__(self) -> None:
        if not (0.0 < self.merge_iou <= 1.0 and 0.0 < self.merge_containment <= 1.0):
            raise ValueError(f"tracker merge_iou and merge_containment must be in (0, 1], got {self.merge_iou}, "
                             f"{self.merge_containment}")
        if not 0.0 <= self.low_score <= 1.0:
            raise ValueError(f"tracker low_score must be in [0, 1], got {self.low_score}")
        if self.min_track_frames < 1 or self.max_gap < 0:
            raise ValueError("tracker min_track_frames must be >= 1 and max_gap >= 0")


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
        if live and detections:
            iou = np.array([[_overlap(t, d) for t in live] for d in detections])
            rows, cols = linear_sum_assignment(-iou)
            taken = set()
            for r, c in zip(rows, cols):
                if iou[r, c] >= self.config.min_iou:
                    ids[r] = live[c].track_id
                    taken.add(c)
            # Second pass on what overlap left: nearest box centres (fast motion, sparse frames), same category.
            free_d = [r for r in range(len(detections)) if ids[r] == -1]
            free_t = [c for c in range(len(live)) if c not in taken]
            if free_d and free_t:
                dist = np.array([[_centre_shift(live[c], detections[r])
                                  if live[c].class_id == detections[r].class_id else np.inf for c in free_t]
                                 for r in free_d])
                finite = np.where(np.isfinite(dist), dist, 1e9)
                for r, c in zip(*linear_sum_assignment(finite)):
                    if dist[r, c] <= self.config.max_centre_shift:
                        ids[free_d[r]] = live[free_t[c]].track_id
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
                trk.class_id, trk.bbox, trk.mask, trk.last_frame = det.class_id, np.asarray(det.bbox), det.mask, frame_index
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


def merge_duplicates(detections: list[TrackInput], merge_iou: float, merge_containment: float = 1.0) -> list[int]:
    """Indices of ``detections`` to keep: best score first, dropping any that overlaps an already kept one
    by IoU >= ``merge_iou`` or lies inside it (or it inside the other) by >= ``merge_containment``,
    whatever the categories.  Masks where both have one, boxes otherwise."""
    order = sorted(range(len(detections)), key=lambda i: (-detections[i].score, i))
    kept: list[int] = []
    for i in order:
        if all(not _same_object(detections[i], detections[k], merge_iou, merge_containment) for k in kept):
            kept.append(i)
    return sorted(kept)


def _same_object(a: TrackInput, b: TrackInput, merge_iou: float, merge_containment: float) -> bool:
    if a.mask is not None and b.mask is not None and a.mask.shape == b.mask.shape:
        inter = np.count_nonzero(a.mask & b.mask)
        union = np.count_nonzero(a.mask | b.mask)
        smaller = min(np.count_nonzero(a.mask), np.count_nonzero(b.mask))
    else:
        (ay1, ax1, ay2, ax2), (by1, bx1, by2, bx2) = (np.asarray(a.bbox, float), np.asarray(b.bbox, float))
        inter = max(0.0, min(ay2, by2) - max(ay1, by1)) * max(0.0, min(ax2, bx2) - max(ax1, bx1))
        area_a, area_b = max(0.0, ay2 - ay1) * max(0.0, ax2 - ax1), max(0.0, by2 - by1) * max(0.0, bx2 - bx1)
        union, smaller = area_a + area_b - inter, min(area_a, area_b)
    if inter == 0:
        return False
    return inter / union >= merge_iou or inter / max(smaller, 1e-9) >= merge_containment


@dataclass
class TrackResult:
    """Output of :func:`track_objects`.

    ``ids[k][i]``: track id of detection ``i`` of frame ``k``, or None when it was dropped;
    ``categories``: NOCS class id of each track (by vote); ``dropped``: how many detections were
    dropped, by reason ('duplicate', 'unconfirmed' (track never reached --min-score),
    'short' (track shorter than min_track_frames)).
    """

    ids: list[list[int | None]]
    categories: dict[int, int]
    dropped: dict[str, int]

    @property
    def tracks(self) -> int:
        return len(self.categories)


def track_objects(frames: list[list[TrackInput]], frame_indices: list[int] | None = None,
                  config: TrackerConfig | None = None, min_score: float = 0.0) -> TrackResult:
    """Tracks with detector noise repaired (see the module docstring): duplicates merged, hysteresis
    between ``config.low_score`` and ``min_score``, one category per track by score vote, short tracks
    dropped.  Kept tracks are numbered 1, 2, ... in order of first appearance."""
    cfg = config or TrackerConfig()
    floor = min(cfg.low_score, min_score)
    dropped = {"duplicate": 0, "unconfirmed": 0, "short": 0}
    kept_idx: list[list[int]] = []
    for dets in frames:
        candidates = [i for i, d in enumerate(dets) if d.score >= floor]
        survivors = merge_duplicates([dets[i] for i in candidates], cfg.merge_iou, cfg.merge_containment)
        kept_idx.append([candidates[j] for j in survivors])
        dropped["duplicate"] += len(candidates) - len(survivors)
    raw = track_sequence([[dets[i] for i in idx] for dets, idx in zip(frames, kept_idx)], frame_indices, cfg)
    members: dict[int, list[TrackInput]] = {}
    for dets, idx, frame_ids in zip(frames, kept_idx, raw):
        for i, tid in zip(idx, frame_ids):
            members.setdefault(tid, []).append(dets[i])
    shortest = min(cfg.min_track_frames, len(frames))
    renumber: dict[int, int] = {}
    categories: dict[int, int] = {}
    for tid in sorted(members):  # raw ids are in order of first appearance
        obs = members[tid]
        if max(d.score for d in obs) < min_score:
            dropped["unconfirmed"] += len(obs)
            continue
        if len(obs) < shortest:
            dropped["short"] += len(obs)
            continue
        votes: dict[int, float] = {}
        for d in obs:
            votes[d.class_id] = votes.get(d.class_id, 0.0) + max(float(d.score), 1e-6)
        renumber[tid] = len(renumber) + 1
        categories[renumber[tid]] = max(sorted(votes), key=lambda c: votes[c])
    ids: list[list[int | None]] = []
    for dets, idx, frame_ids in zip(frames, kept_idx, raw):
        row: list[int | None] = [None] * len(dets)
        for i, tid in zip(idx, frame_ids):
            row[i] = renumber.get(tid)
        ids.append(row)
    below = sum(1 for dets in frames for d in dets if d.score < floor)
    dropped["below_low_score"] = below
    return TrackResult(ids, categories, dropped)
