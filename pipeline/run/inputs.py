"""Frame sources: a folder of images, a video file or a glob pattern.

Images are read with OpenImageIO (PNG, JPEG, EXR, TIFF, ...), videos with OpenCV.
Every frame comes out as an (H, W, 3) uint8 RGB array; frames may be of any size up to
:data:`MAX_FRAME_PIXELS`.  Folder and glob listings are sorted *naturally* (``frame2``
before ``frame10``).

Pixel formats: grey is repeated to RGB; 16-bit integer images are scaled to 8 bit (÷257);
float images (EXR) are taken as linear and sRGB-encoded; an alpha channel is *composited over
mid-grey* (:data:`lapose.formats.image.ALPHA_BACKGROUND`) — a cut-out keeps its colours, transparent areas become
neutral grey — and never multiplied into the colours.
"""
from __future__ import annotations

import glob
import os
import re
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from lapose.formats.image import FrameReadError, image_size, read_image

#: Still-image extensions read through OpenImageIO (lower case, with the dot).
IMAGE_EXTENSIONS: frozenset[str] = frozenset({".png", ".jpg", ".jpeg", ".exr", ".tif", ".tiff", ".bmp"})
#: Video containers read through OpenCV.
VIDEO_EXTENSIONS: frozenset[str] = frozenset({".mp4", ".avi", ".mov", ".mkv", ".m4v", ".webm", ".mpg", ".mpeg"})

#: Largest frame processed (width x height); larger ones are refused before any work (memory).
MAX_FRAME_PIXELS = 64_000_000

#: File-name suffixes of NOCS auxiliary images that must not be taken as frames.
_NOCS_AUX = re.compile(r"_(coord|depth|mask|nocs|label)\.[^.]+$", re.IGNORECASE)


def natural_key(text: str) -> list:
    """Sort key that orders embedded integers numerically: ``a2 < a10``."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", text)]


@dataclass(frozen=True)
class FrameRef:
    """One input frame: its 0-based ``index`` in the sequence, and where it comes from.

    ``path`` is the image file, or the video file for video frames (``video_frame`` is then
    the 0-based frame number in the video, else None).  ``name`` is a short stable label
    used for per-frame output files (the file stem, or ``frame_000012`` for videos).
    """

    index: int
    path: str
    name: str
    video_frame: int | None = None

    @property
    def label(self) -> str:
        """Human-readable reference used in logs and in ``poses.jsonl`` (``video.mp4#12``)."""
        return self.path if self.video_frame is None else f"{self.path}#{self.video_frame}"


def _unique_names(paths: list[str]) -> list[str]:
    """File stems, disambiguated with the index when two frames share a stem."""
    stems = [Path(p).stem for p in paths]
    if len(set(stems)) == len(stems):
        return stems
    return [f"{i:06d}_{s}" for i, s in enumerate(stems)]


def _frames_from_paths(paths: list[str]) -> list[FrameRef]:
    paths = sorted(paths, key=lambda p: natural_key(os.path.basename(p)) + natural_key(p))
    return [FrameRef(i, p, n) for i, (p, n) in enumerate(zip(paths, _unique_names(paths)))]


def _is_frame_file(path: str) -> bool:
    return os.path.splitext(path)[1].lower() in IMAGE_EXTENSIONS and not _NOCS_AUX.search(os.path.basename(path))


def list_frames(source: str | os.PathLike) -> list[FrameRef]:
    """List the frames of ``source`` (folder, video file or glob), naturally sorted.

    In a folder, NOCS auxiliary images (``*_coord.png``, ``*_depth.png``, ``*_mask.png``)
    are skipped so that a generated sequence folder can be given as it is.  A folder without
    images but with a ``frames/`` or ``rgb/`` sub-folder (generator and BOP layouts) uses it.
    Raises ``FileNotFoundError`` for a missing path and ``ValueError`` for no frames.
    """
    source = str(source)
    if any(ch in source for ch in "*?["):
        paths = [p for p in glob.glob(source, recursive=True) if os.path.isfile(p) and _is_frame_file(p)]
        if not paths:
            raise ValueError(f"glob {source!r} matches no image files ({', '.join(sorted(IMAGE_EXTENSIONS))})")
        return _frames_from_paths(paths)
    if not os.path.exists(source):
        raise FileNotFoundError(f"input {source!r} does not exist")
    if os.path.isdir(source):
        paths = [os.path.join(source, f) for f in os.listdir(source)]
        paths = [p for p in paths if os.path.isfile(p) and _is_frame_file(p)]
        if not paths:
            for sub in ("frames", "rgb", "images"):
                if os.path.isdir(os.path.join(source, sub)):
                    return list_frames(os.path.join(source, sub))
            raise ValueError(f"input folder {source!r} holds no image files "
                             f"({', '.join(sorted(IMAGE_EXTENSIONS))})")
        return _frames_from_paths(paths)
    ext = os.path.splitext(source)[1].lower()
    if ext in VIDEO_EXTENSIONS:
        count = count_video_frames(source)
        if count == 0:
            raise ValueError(f"video {source!r} has no readable frames")
        return [FrameRef(i, source, f"frame_{i:06d}", i) for i in range(count)]
    if ext in IMAGE_EXTENSIONS:
        return _frames_from_paths([source])
    raise ValueError(f"input {source!r} is neither a folder, a glob, an image nor a video "
                     f"({', '.join(sorted(VIDEO_EXTENSIONS))})")


def frame_key(ref: FrameRef) -> str:
    """Identity of a frame's file for ``--resume``: file name, size in bytes and modification time (ns).

    Video frames use the video file's identity plus the frame number.  A frame whose key
    changed since it was processed is redone.
    """
    try:
        st = os.stat(ref.path)
        stamp = f"{st.st_size}:{st.st_mtime_ns}"
    except OSError:
        stamp = "missing"
    name = os.path.basename(ref.path) + ("" if ref.video_frame is None else f"#{ref.video_frame}")
    return f"{name}:{stamp}"


def video_truncation_warning(frames: list[FrameRef]) -> str | None:
    """A warning when a video decodes to fewer frames than its container declares (a truncated file)."""
    if not frames or frames[0].video_frame is None:
        return None

    cap = cv2.VideoCapture(frames[0].path)
    try:
        declared = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    finally:
        cap.release()
    if declared > len(frames):
        return (f"video {frames[0].path!r}: its container declares {declared} frames but only {len(frames)} "
                f"decode; the last {declared - len(frames)} are missing (truncated or damaged file?)")
    return None


def count_video_frames(path: str) -> int:
    """Number of decodable frames, counted by grabbing them (container counts can be wrong)."""
    cap = cv2.VideoCapture(path)
    if not cap.isOpened():
        raise ValueError(f"OpenCV cannot open video {path!r}")
    count = 0
    try:
        while cap.grab():
            count += 1
    finally:
        cap.release()
    return count


class FrameReader:
    """Reads :class:`FrameRef` frames; keeps one OpenCV capture open for sequential video access."""

    def __init__(self) -> None:
        self._cap = None
        self._cap_path: str | None = None
        self._next_frame = 0

    def read(self, ref: FrameRef) -> np.ndarray:
        """(H, W, 3) uint8 RGB pixels of ``ref``; raises :class:`FrameReadError`."""
        if ref.video_frame is None:
            return read_image(ref.path)
        return self._read_video(ref.path, ref.video_frame)

    def _read_video(self, path: str, frame: int) -> np.ndarray:
        if self._cap is None or self._cap_path != path or frame < self._next_frame:
            self.close()
            self._cap = cv2.VideoCapture(path)
            self._cap_path, self._next_frame = path, 0
            if not self._cap.isOpened():
                raise FrameReadError(f"OpenCV cannot open video {path!r}")
        # Grab forward to the wanted frame: exact (unlike CAP_PROP_POS_FRAMES seeking on some codecs).
        while self._next_frame < frame:
            if not self._cap.grab():
                raise FrameReadError(f"video {path!r} ends before frame {frame}")
            self._next_frame += 1
        ok, bgr = self._cap.read()
        self._next_frame += 1
        if not ok or bgr is None:
            raise FrameReadError(f"cannot decode frame {frame} of video {path!r}")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()
        self._cap, self._cap_path, self._next_frame = None, None, 0

    def __enter__(self) -> "FrameReader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def frame_size(ref: FrameRef, reader: FrameReader | None = None) -> tuple[int, int]:
    """(width, height) of a frame (header only for images)."""
    if ref.video_frame is None:
        return image_size(ref.path)
    rgb = (reader or FrameReader()).read(ref)
    return rgb.shape[1], rgb.shape[0]
