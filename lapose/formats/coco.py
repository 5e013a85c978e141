"""COCO instance annotations and results (JSON): masks, categories and images, read and checked.

Two layouts: a dataset dict ``{"images": [...], "annotations": [...], "categories": [...]}`` or a
results list ``[{"image_id", "category_id", "segmentation", "score"}, ...]``.  Masks are RLE
(compressed string or uncompressed counts, column-major as in pycocotools) or polygons (pixel
coordinates; they need the image's ``width`` and ``height``).  Categories are mapped by name onto
the six NOCS categories (other names map to None: their annotations are skipped and counted);
without a ``categories`` table the ``category_id`` must be the NOCS class id 1..6.

:func:`read_coco` checks the layout, the categories and the images and returns a :class:`CocoFile`;
:func:`annotations` then walks the annotations, checking each one's ids; masks and scores are read
with :func:`decode_segmentation` and :func:`annotation_score` when the caller needs them.  Every
error is a :class:`lapose.formats.detections.DetectionsFormatError` naming the file, the entry and
the field.  Which frame an image is is the caller's business (``lapose run`` matches file names,
:mod:`pipeline.run.detections`).  :func:`rle_encode` writes the compressed RLE that
:func:`rle_decode` reads.
"""
from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass

import cv2
import numpy as np

from lapose.categories import CATEGORIES

from .detections import DetectionsFormatError


# ---------------------------------------------------------------------------- masks
def rle_decode(rle: dict) -> np.ndarray:
    """Decode a COCO RLE ``{"size": [h, w], "counts": str | list}`` into an (h, w) bool mask."""
    h, w = (int(v) for v in rle["size"])
    counts = rle["counts"]
    if isinstance(counts, (bytes, str)):
        counts = _rle_counts_from_string(counts.decode("ascii") if isinstance(counts, bytes) else counts)
    counts = np.asarray(counts, dtype=np.int64)
    if (counts < 0).any() or counts.sum() != h * w:
        raise ValueError(f"RLE counts sum to {int(counts.sum())}, expected h*w = {h * w}")
    values = np.arange(len(counts)) % 2 == 1  # runs alternate, starting with background
    flat = np.repeat(values, counts)
    return flat.reshape((w, h)).T.copy()  # column-major, as pycocotools


def rle_encode(mask: np.ndarray) -> dict:
    """Encode an (h, w) bool mask as a compressed COCO RLE (inverse of :func:`rle_decode`)."""
    mask = np.asarray(mask, dtype=bool)
    h, w = mask.shape
    flat = mask.T.reshape(-1).astype(np.int8)
    change = np.flatnonzero(np.diff(flat)) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(bounds).tolist()
    if flat.size and flat[0] == 1:
        counts = [0] + counts
    return {"size": [h, w], "counts": _rle_counts_to_string(counts)}


def _rle_counts_from_string(text: str) -> list[int]:
    """pycocotools' LEB128-like string decoding (5 bits a char, delta against counts[i-2])."""
    counts: list[int] = []
    pos = 0
    while pos < len(text):
        value, shift, more = 0, 0, True
        while more:
            if pos >= len(text):
                raise ValueError("truncated RLE string")
            c = ord(text[pos]) - 48
            value |= (c & 0x1F) << (5 * shift)
            more = bool(c & 0x20)
            pos += 1
            shift += 1
            if not more and (c & 0x10):
                value |= -1 << (5 * shift)
        if len(counts) > 2:
            value += counts[-2]
        counts.append(value)
    return counts


def _rle_counts_to_string(counts: list[int]) -> str:
    chars = []
    for i, count in enumerate(counts):
        value = count - counts[i - 2] if i > 2 else count
        more = True
        while more:
            c = value & 0x1F
            value >>= 5
            more = (value != -1) if (c & 0x10) else (value != 0)
            if more:
                c |= 0x20
            chars.append(chr(c + 48))
    return "".join(chars)


def polygons_to_mask(polygons: list, height: int, width: int) -> np.ndarray:
    """Rasterise COCO polygons ``[[x1, y1, x2, y2, ...], ...]`` (pixel coordinates) to a bool mask."""
    canvas = np.zeros((height, width), dtype=np.uint8)
    for poly in polygons:
        if not isinstance(poly, (list, tuple)) or any(isinstance(v, (bool, str)) or v is None for v in poly):
            raise ValueError("each polygon must be a flat list of numbers [x1, y1, x2, y2, ...]")
        pts = np.asarray(poly, dtype=np.float64)
        if pts.ndim != 1 or pts.size % 2:
            raise ValueError(f"polygon has {pts.size} coordinates; expected an even count [x1, y1, x2, y2, ...]")
        pts = pts.reshape(-1, 2)
        if len(pts) < 3:
            raise ValueError(f"polygon with {len(pts)} points (need at least 3)")
        if not np.all(np.isfinite(pts)):
            raise ValueError("polygon has a NaN or infinite coordinate")
        cv2.fillPoly(canvas, [np.round(pts).astype(np.int32)], 1)
    return canvas.astype(bool)


def decode_segmentation(seg, height: int | None, width: int | None, where: str) -> np.ndarray:
    """The (H, W) bool mask of an annotation's ``segmentation`` (RLE dict or polygons; polygons need
    the image size).  ``where`` names the annotation in the error."""
    if isinstance(seg, dict):
        if "size" not in seg or "counts" not in seg:
            raise DetectionsFormatError(f"{where}: RLE segmentation needs 'size' and 'counts'")
        try:
            return rle_decode(seg)
        except (ValueError, TypeError) as exc:
            raise DetectionsFormatError(f"{where}: bad RLE mask: {exc}") from exc
    if isinstance(seg, list):
        if height is None or width is None:
            raise DetectionsFormatError(f"{where}: polygon masks need the image 'width' and 'height' in 'images'")
        try:
            return polygons_to_mask(seg, height, width)
        except (ValueError, TypeError) as exc:
            raise DetectionsFormatError(f"{where}: bad polygon: {exc}") from exc
    raise DetectionsFormatError(f"{where}: instance has no mask ('segmentation' must be RLE or polygons)")


# ---------------------------------------------------------------------------- fields
def integer(value: object, where: str, field_name: str) -> int:
    """An integer field (``3`` or ``3.0``), else an error naming the field."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or \
            (isinstance(value, float) and not (np.isfinite(value) and value == int(value))):
        raise DetectionsFormatError(f"{where}: '{field_name}' must be an integer, got {json.dumps(value)[:40]}")
    return int(value)


def score(value: object, where: str) -> float:
    """A detection score: a finite number in [0, 1]."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise DetectionsFormatError(f"{where}: 'score' must be a finite number in [0, 1], got {json.dumps(value)[:40]}")
    if not 0.0 <= float(value) <= 1.0:
        raise DetectionsFormatError(f"{where}: 'score' {value} is outside [0, 1]")
    return float(value)


def annotation_score(ann: dict, where: str) -> float:
    """The ``score`` of an annotation (1.0 when absent, as ground truth has none)."""
    return score(ann.get("score", 1.0), where)


# ---------------------------------------------------------------------------- the file
@dataclass(frozen=True)
class CocoImage:
    """One entry of ``images``: its ``id``, ``file_name`` and the raw entry (``width``/``height``
    are read by :func:`image_size`, for the images the caller uses)."""

    id: int
    file_name: str
    entry: dict


@dataclass(frozen=True)
class CocoAnnotation:
    """One annotation of a NOCS category: ``class_id`` 1..6, its image, the raw entry."""

    index: int
    image_id: int
    class_id: int
    entry: dict
    where: str


@dataclass(frozen=True)
class CocoFile:
    """A checked COCO file: ``images`` None for a results list; ``class_of`` None without ``categories``."""

    path: str
    images: list[CocoImage] | None
    class_of: dict[int, int | None] | None
    raw_annotations: list


def _category_map(path: str, categories) -> dict[int, int | None] | None:
    """COCO category id → NOCS class id (None for other categories); None without a table."""
    if categories is None:
        return None
    class_of: dict[int, int | None] = {}
    for cat in categories:
        if not isinstance(cat, dict) or "id" not in cat or "name" not in cat:
            raise DetectionsFormatError(f"{path}: every category needs 'id' and 'name'")
        name = str(cat["name"]).lower()
        class_of[integer(cat["id"], f"{path}: category {cat['name']!r}", "id")] = \
            CATEGORIES.index(name) + 1 if name in CATEGORIES else None
    return class_of


def _images(path: str, images) -> list[CocoImage] | None:
    if images is None:
        return None
    out = []
    for img in images:
        if not isinstance(img, dict) or "id" not in img or "file_name" not in img:
            raise DetectionsFormatError(f"{path}: every image needs 'id' and 'file_name'")
        if not isinstance(img["file_name"], str) or not img["file_name"]:
            raise DetectionsFormatError(f"{path}: image {img['id']!r}: 'file_name' must be a non-empty string")
        out.append(CocoImage(integer(img["id"], f"{path}: image {img['file_name']!r}", "id"), img["file_name"], img))
    return out


def read_coco(path: str, data: object) -> CocoFile:
    """Check the layout, categories and images of the parsed JSON ``data`` of the COCO file ``path``."""
    if isinstance(data, list):
        annotations, images, categories = data, None, None
    elif isinstance(data, dict) and "annotations" in data:
        annotations, images, categories = data["annotations"], data.get("images"), data.get("categories")
    else:
        raise DetectionsFormatError(f"{path}: COCO file needs an 'annotations' list (or be a list of results)")
    if not isinstance(annotations, list):
        raise DetectionsFormatError(f"{path}: 'annotations' must be a list")
    class_of = _category_map(path, categories)
    return CocoFile(path, _images(path, images), class_of, annotations)


def image_size(image: CocoImage, path: str) -> tuple[int, int] | None:
    """(width, height) of an image entry when it gives both (positive integers), else None."""
    img = image.entry
    if "width" not in img or "height" not in img:
        return None
    where = f"{path}: image {img['file_name']!r}"
    w, h = (integer(img[k], where, k) for k in ("width", "height"))
    if w <= 0 or h <= 0:
        raise DetectionsFormatError(f"{where}: 'width' and 'height' must be positive, got {w}x{h}")
    return w, h


def annotations(coco: CocoFile, skipped: list[int] | None = None) -> Iterator[CocoAnnotation]:
    """The annotations of NOCS categories, in file order, each with checked ids; the others are
    counted in ``skipped[0]`` when given.  Masks and scores are left to the caller."""
    for i, ann in enumerate(coco.raw_annotations):
        where = f"{coco.path}: annotation {i}"
        if not isinstance(ann, dict) or "image_id" not in ann or "category_id" not in ann:
            raise DetectionsFormatError(f"{where} needs 'image_id' and 'category_id'")
        cat_id = integer(ann["category_id"], where, "category_id")
        if coco.class_of is not None:
            if cat_id not in coco.class_of:
                raise DetectionsFormatError(f"{where}: category_id {cat_id} is not in 'categories'")
            class_id = coco.class_of[cat_id]
            if class_id is None:
                if skipped is not None:
                    skipped[0] += 1
                continue
        else:
            class_id = cat_id
        yield CocoAnnotation(i, integer(ann["image_id"], where, "image_id"), class_id, ann, where)
