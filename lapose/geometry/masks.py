"""Per-pixel image operations on instance masks (numpy only; the add-on ships this module)."""
from __future__ import annotations

import numpy as np

_NEIGHBOURS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if dy or dx]


def extend_values(values: np.ndarray, known: np.ndarray, region: np.ndarray) -> np.ndarray:
    """Copy of (H, W, C) ``values`` in which every pixel of ``region`` outside ``known`` takes the value
    of the nearest ``known`` pixels.

    The known area grows one 8-neighbour ring at a time; a newly reached pixel takes the mean of
    its known neighbours.  It grows across the whole box around ``known`` and ``region``, so a
    part of ``region`` that does not touch ``known`` is reached too.  Pixels outside ``region``
    are returned unchanged; with no known pixel the result equals ``values``.  Used to carry a proxy
    mesh's NOCS map to the pixels of the footage's own mask that the proxy does not cover.
    """
    values = np.asarray(values)
    known = np.asarray(known, dtype=bool)
    region = np.asarray(region, dtype=bool)
    if values.ndim != 3 or known.shape != values.shape[:2] or region.shape != known.shape:
        raise ValueError(f"extend_values: values (H, W, C) and masks (H, W) of one size, got {values.shape}, "
                         f"{known.shape}, {region.shape}")
    todo = region & ~known
    if not todo.any() or not known.any():
        return values.copy()
    ys, xs = np.nonzero(known | region)
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    win = values[y0:y1, x0:x1].astype(np.float64)   # grown in place; only its region pixels are kept
    have = known[y0:y1, x0:x1].copy()
    left = todo[y0:y1, x0:x1].copy()
    h, w = have.shape
    while left.any():
        total = np.zeros_like(win)
        count = np.zeros((h, w), dtype=np.int64)
        for dy, dx in _NEIGHBOURS:   # sum of the known neighbours' values, per pixel
            src = (slice(max(dy, 0), h + min(dy, 0)), slice(max(dx, 0), w + min(dx, 0)))
            dst = (slice(max(-dy, 0), h + min(-dy, 0)), slice(max(-dx, 0), w + min(-dx, 0)))
            total[dst] += np.where(have[src][..., None], win[src], 0.0)
            count[dst] += have[src]
        new = (count > 0) & ~have
        if not new.any():
            break
        win[new] = total[new] / count[new][:, None]
        have |= new
        left &= ~new
    result = values.copy()
    keep = region[y0:y1, x0:x1]
    result[y0:y1, x0:x1][keep] = win[keep].astype(values.dtype)
    return result
