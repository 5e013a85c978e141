"""Minimal lossless PNG encoder in pure Python + numpy (zlib), for code without OpenCV.

The Blender add-on writes NOCS-layout training samples (``_color``, ``_coord``, ``_mask``,
``_depth`` PNGs) from inside Blender, whose Python has numpy but not OpenCV.  Everything else in
the project reads and writes PNG with OpenCV; the files this module writes are ordinary PNGs
(8-bit gray/RGB/RGBA, 16-bit gray/RGB) that OpenCV reads bit-exactly.

Channel order is the file's (RGB), i.e. pass RGB arrays, not OpenCV's BGR.
"""
from __future__ import annotations

import struct
import zlib

import numpy as np

_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_COLOUR_TYPES = {1: 0, 3: 2, 4: 6}   # channels → PNG colour type (gray, RGB, RGBA)


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def encode_png(image: np.ndarray, level: int = 6) -> bytes:
    """PNG bytes of an (H, W) or (H, W, C∈{1,3,4}) uint8 or uint16 array (RGB order for colour)."""
    image = np.asarray(image)
    if image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"PNG needs uint8 or uint16 pixels, got {image.dtype}")
    if image.ndim == 2:
        image = image[..., None]
    if image.ndim != 3 or image.shape[2] not in _COLOUR_TYPES or image.shape[0] < 1 or image.shape[1] < 1:
        raise ValueError(f"PNG needs an (H, W) or (H, W, 1|3|4) array, got shape {image.shape}")
    h, w, c = image.shape
    depth = 8 if image.dtype == np.uint8 else 16
    raw = image.astype(">u2" if depth == 16 else np.uint8, copy=False).reshape(h, -1).view(np.uint8)
    rows = np.concatenate([np.zeros((h, 1), dtype=np.uint8), raw.reshape(h, -1)], axis=1)  # filter 0 per row
    header = struct.pack(">IIBBBBB", w, h, depth, _COLOUR_TYPES[c], 0, 0, 0)
    return (_SIGNATURE + _chunk(b"IHDR", header) + _chunk(b"IDAT", zlib.compress(rows.tobytes(), level))
            + _chunk(b"IEND", b""))
