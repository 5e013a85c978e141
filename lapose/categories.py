"""The six NOCS categories: names, ids, symmetry and mean sizes.

This is the single definition used by the model, the data generator, the evaluator,
the pipeline and the Blender add-on.  Pure Python + numpy (no torch), so the add-on
can import it inside Blender.

Ids: NOCS label files and detection pkls use 1-based class ids (1 = bottle ... 6 = mug);
0 is background/distractor.  Network code uses 0-based indices (``cat_index``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CATEGORIES: tuple[str, ...] = ("bottle", "bowl", "camera", "can", "laptop", "mug")
"""Category names in NOCS order; ``CATEGORIES[class_id - 1]``."""

NUM_CATEGORIES = len(CATEGORIES)

#: ShapeNet synset ids used by CAMERA25 ``_meta.txt`` files.
SYNSETS: dict[str, str] = {
    "bottle": "02876657",
    "bowl": "02880940",
    "camera": "02942699",
    "can": "02946921",
    "laptop": "03642806",
    "mug": "03797390",
}

#: Categories with a continuous rotational symmetry about the object's own y axis.
#: Mugs are symmetric only when their handle is not visible (see :func:`is_symmetric`).
Y_SYMMETRIC: frozenset[str] = frozenset({"bottle", "bowl", "can"})

#: Category mean box extents in millimetres (x, y, z) of the REAL275 table that LaPose
#: uses for CAMERA+Real training (``get_fs_net_scale``).
MEAN_SIZE_MM: dict[str, tuple[float, float, float]] = {
    "bottle": (87.0, 220.0, 89.0),
    "bowl": (165.0, 80.0, 165.0),
    "camera": (88.0, 128.0, 156.0),
    "can": (68.0, 146.0, 72.0),
    "laptop": (346.0, 200.0, 335.0),
    "mug": (146.0, 83.0, 114.0),
}


@dataclass(frozen=True)
class Category:
    """One category: ``name``, 1-based NOCS ``class_id`` and 0-based ``index``."""

    name: str
    class_id: int
    index: int


def category(key: str | int) -> Category:
    """Look up a category by name or by 1-based NOCS class id.

    Raises ``ValueError`` naming the valid choices for anything else.
    """
    if isinstance(key, (int, np.integer)) and not isinstance(key, bool):
        if 1 <= int(key) <= NUM_CATEGORIES:
            return Category(CATEGORIES[int(key) - 1], int(key), int(key) - 1)
        raise ValueError(f"unknown NOCS class id {key!r}: expected 1..{NUM_CATEGORIES} ({', '.join(CATEGORIES)})")
    if isinstance(key, str) and key.lower() in CATEGORIES:
        index = CATEGORIES.index(key.lower())
        return Category(CATEGORIES[index], index + 1, index)
    raise ValueError(f"unknown category {key!r}: expected one of {', '.join(CATEGORIES)}")


def is_symmetric(name: str | int, handle_visible: bool = True) -> bool:
    """True when the pose of this object is only defined up to a rotation about its y axis.

    bottle, bowl and can always; mug only when its handle is not visible.
    """
    cat = category(name).name
    if cat in Y_SYMMETRIC:
        return True
    return cat == "mug" and not handle_visible


def mean_size(name: str | int) -> np.ndarray:
    """Category mean box extents (x, y, z) in metres, shape (3,)."""
    return np.asarray(MEAN_SIZE_MM[category(name).name], dtype=np.float64) / 1000.0


def mean_diagonal(name: str | int) -> float:
    """Category mean box diagonal ``‖m̄‖`` in metres (the scale net's prior)."""
    return float(np.linalg.norm(mean_size(name)))


def mean_size_normalised(name: str | int) -> np.ndarray:
    """Category mean extents divided by their diagonal, ``m̄/‖m̄‖`` (unit norm), shape (3,)."""
    size = mean_size(name)
    return size / np.linalg.norm(size)


def mean_size_table(normalised: bool = False) -> np.ndarray:
    """(6, 3) table of mean sizes in category order (metres, or unit-diagonal if ``normalised``)."""
    fn = mean_size_normalised if normalised else mean_size
    return np.stack([fn(c) for c in CATEGORIES])
