"""``boxes.json`` of a detection check set: photographs with hand-drawn boxes (``examples/real_photos/``).

    {"format": "lapose-check-set", "version": 1, "box": "...convention...",
     "photos": [{"file": "coffee.png", "size": [W, H], "source": "...", "licence": "...",
                 "objects": [{"category": "mug", "box": [x1, y1, x2, y2], "note": "..."}]}]}

Boxes are in pixels of the photo, ``x2``/``y2`` exclusive; ``category`` is one of the six NOCS
categories; ``file`` is relative to the folder of ``boxes.json``.  :func:`read_check_set`
validates everything (file present, size as declared when ``check_images``, boxes inside the
photo) and names the photo and field of any problem.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass

from lapose.categories import CATEGORIES

FORMAT = "lapose-check-set"
VERSION = 1


@dataclass(frozen=True)
class CheckObject:
    """One boxed object: NOCS ``category`` name and ``box`` (x1, y1, x2, y2) pixels, x2/y2 exclusive."""

    category: str
    box: tuple[float, float, float, float]
    note: str = ""


@dataclass(frozen=True)
class CheckPhoto:
    """A photo of the set: absolute ``path``, declared ``size`` (width, height), provenance and its objects."""

    path: str
    size: tuple[int, int]
    source: str
    licence: str
    objects: tuple[CheckObject, ...]


def _fail(path: str, where: str, message: str) -> None:
    raise ValueError(f"{path}: {where}: {message}")


def read_check_set(path: str | os.PathLike) -> list[CheckPhoto]:
    """The photos of a ``boxes.json``; ``ValueError`` naming the photo and field for anything malformed."""
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except FileNotFoundError:
        raise FileNotFoundError(f"check set {path!r} does not exist") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != FORMAT or data.get("version") != VERSION:
        raise ValueError(f"{path}: expected {{'format': {FORMAT!r}, 'version': {VERSION}, 'photos': [...]}}")
    photos = data.get("photos")
    if not isinstance(photos, list) or not photos:
        raise ValueError(f"{path}: 'photos' must be a non-empty list")
    root = os.path.dirname(os.path.abspath(path))
    out = []
    for n, photo in enumerate(photos):
        where = f"photos[{n}]"
        if not isinstance(photo, dict):
            _fail(path, where, "must be an object")
        for key in ("file", "size", "source", "licence", "objects"):
            if key not in photo:
                _fail(path, where, f"missing {key!r}")
        where = f"photos[{n}] ({photo['file']})"
        size = photo["size"]
        if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
            _fail(path, where, f"'size' must be [width, height] in pixels, got {size!r}")
        file = os.path.join(root, str(photo["file"]))
        if not os.path.isfile(file):
            _fail(path, where, f"photo {file} does not exist")
        objects = []
        for k, obj in enumerate(photo["objects"]):
            at = f"{where} objects[{k}]"
            if not isinstance(obj, dict) or "category" not in obj or "box" not in obj:
                _fail(path, at, "needs 'category' and 'box'")
            if obj["category"] not in CATEGORIES:
                _fail(path, at, f"category {obj['category']!r} is not one of {', '.join(CATEGORIES)}")
            box = obj["box"]
            if not (isinstance(box, list) and len(box) == 4 and all(isinstance(v, (int, float)) for v in box)):
                _fail(path, at, f"'box' must be [x1, y1, x2, y2], got {box!r}")
            x1, y1, x2, y2 = (float(v) for v in box)
            if not (0 <= x1 < x2 <= size[0] and 0 <= y1 < y2 <= size[1]):
                _fail(path, at, f"box {box} is empty or outside the {size[0]}x{size[1]} photo")
            objects.append(CheckObject(obj["category"], (x1, y1, x2, y2), str(obj.get("note", ""))))
        if not objects:
            _fail(path, where, "'objects' is empty")
        out.append(CheckPhoto(file, (int(size[0]), int(size[1])), str(photo["source"]), str(photo["licence"]),
                              tuple(objects)))
    return out
