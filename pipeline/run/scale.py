"""One metric scale per track, so an object does not "breathe" from frame to frame.

LaPose predicts a scale-free pose (R, t_norm, s_norm) and, from the scale net, a metric
scale d per frame (the box diagonal in metres): t = d·t_norm, size = d·s_norm.  A rigid
object has one true d; per-frame estimates scatter.  Each track therefore gets

* ``s_norm``: the per-axis median of its frames' s_norm (the box shape), and
* ``d``: the median of its frames' d (robust to a few wild frames), unless the user
  gives a known size: ``--object-size CATEGORY=METRES`` (all tracks of a category) or
  ``--track-size ID=METRES`` (one track; ids from a previous run's poses.jsonl).

A size is the box diagonal in metres (``mug=0.17``), or one box extent along an object
axis with ``.x``/``.y``/``.z`` (``mug.y=0.095``: the mug is 9.5 cm tall — NOCS y is up).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from lapose.categories import CATEGORIES, category, mean_diagonal, mean_size_normalised

AXES = ("x", "y", "z")


@dataclass(frozen=True)
class KnownSize:
    """A user-given size: the box ``diagonal`` or the extent along object ``axis`` 'x'/'y'/'z', in metres."""

    metres: float
    axis: str = "diagonal"

    def scale_for(self, s_norm: np.ndarray) -> float:
        """Metric scale d (metres) that gives this size to a box of scale-free extents ``s_norm``."""
        s_norm = np.asarray(s_norm, dtype=np.float64)
        if self.axis == "diagonal":
            return self.metres / float(np.linalg.norm(s_norm))
        return self.metres / float(s_norm[AXES.index(self.axis)])

    def to_text(self) -> str:
        return f"{self.metres:g}" if self.axis == "diagonal" else f".{self.axis}={self.metres:g}"


def _parse_value(text: str, option: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise ValueError(f"{option}: {text!r} is not a number of metres") from None
    if not np.isfinite(value) or value <= 0:
        raise ValueError(f"{option}: size must be a positive number of metres, got {text!r}")
    if value > 20:
        raise ValueError(f"{option}: {value} m is not a plausible object size; sizes are in metres (e.g. 0.12)")
    return value


def _split(text: str, option: str) -> tuple[str, str, str]:
    if "=" not in text:
        raise ValueError(f"{option}: expected KEY=METRES or KEY.AXIS=METRES (AXIS one of x, y, z), got {text!r}")
    key, value = text.split("=", 1)
    key = key.strip()
    axis = "diagonal"
    if "." in key:
        key, axis = key.rsplit(".", 1)
        axis = axis.lower()
        if axis not in AXES:
            raise ValueError(f"{option}: axis {axis!r} in {text!r} is not one of x, y, z")
    return key, axis, value


def parse_object_sizes(items: list[str] | None) -> dict[str, KnownSize]:
    """``["mug=0.17", "bottle.y=0.25"]`` → {category: KnownSize}; unknown categories are an error."""
    out: dict[str, KnownSize] = {}
    for text in items or []:
        key, axis, value = _split(text, "--object-size")
        if key.lower() not in CATEGORIES:
            raise ValueError(f"--object-size: unknown category {key!r} in {text!r}; expected one of {', '.join(CATEGORIES)}")
        name = category(key.lower()).name
        if name in out:
            raise ValueError(f"--object-size: category {name!r} given twice")
        out[name] = KnownSize(_parse_value(value, "--object-size"), axis)
    return out


def parse_track_sizes(items: list[str] | None) -> dict[int, KnownSize]:
    """``["3=0.3", "5.y=0.1"]`` → {track id: KnownSize}."""
    out: dict[int, KnownSize] = {}
    for text in items or []:
        key, axis, value = _split(text, "--track-size")
        if not key.isdigit():
            raise ValueError(f"--track-size: track id {key!r} in {text!r} is not a non-negative integer")
        if int(key) in out:
            raise ValueError(f"--track-size: track {key} given twice")
        out[int(key)] = KnownSize(_parse_value(value, "--track-size"), axis)
    return out


@dataclass(frozen=True)
class TrackScale:
    """The metric scale of one track: ``d`` (metres), box shape ``s_norm``, where d came from
    (``source``: 'scale_net', 'object_size', 'track_size', or 'category_mean' when the scale
    net gave no usable d) and the relative spread of the per-frame d (median absolute
    deviation / median; 0 for one frame)."""

    track_id: int
    d: float
    s_norm: np.ndarray
    source: str
    spread: float
    frames: int


def track_scale(track_id: int, category_name: str, d_frames: np.ndarray, s_norm_frames: np.ndarray,
                object_sizes: dict[str, KnownSize] | None = None,
                track_sizes: dict[int, KnownSize] | None = None) -> TrackScale:
    """Robust metric scale of a track from its frames' d (N,) and s_norm (N, 3).

    A ``track_sizes`` entry wins over an ``object_sizes`` entry, which wins over the scale net.
    """
    d_frames = np.asarray(d_frames, dtype=np.float64).reshape(-1)
    s_norm_frames = np.asarray(s_norm_frames, dtype=np.float64).reshape(-1, 3)
    if len(d_frames) == 0:
        raise ValueError(f"track {track_id} has no frames")
    # An untrained or confused scale net can output d <= 0 or NaN: such frames do not vote.
    good_s = np.all(np.isfinite(s_norm_frames) & (s_norm_frames > 0), axis=1)
    s_norm = np.median(s_norm_frames[good_s], axis=0) if good_s.any() else mean_size_normalised(category_name)
    good_d = d_frames[np.isfinite(d_frames) & (d_frames > 0)]
    if len(good_d) == 0:
        fallback = KnownSize(mean_diagonal(category_name))
        return TrackScale(track_id, fallback.scale_for(s_norm), s_norm, "category_mean", float("nan"), len(d_frames))
    median_d = float(np.median(good_d))
    spread = float(np.median(np.abs(good_d - median_d)) / median_d)
    if track_sizes and track_id in track_sizes:
        return TrackScale(track_id, track_sizes[track_id].scale_for(s_norm), s_norm, "track_size", spread, len(d_frames))
    if object_sizes and category_name in object_sizes:
        return TrackScale(track_id, object_sizes[category_name].scale_for(s_norm), s_norm, "object_size", spread,
                          len(d_frames))
    return TrackScale(track_id, median_d, s_norm, "scale_net", spread, len(d_frames))
