"""Minimal lossless PNG encoder and decoder in pure Python + numpy (zlib), for code without OpenCV.

The Blender add-on writes NOCS-layout training samples (``_color``, ``_coord``, ``_mask``,
``_depth`` PNGs) and reads a run's instance masks (``masks/NNNNNN.png``, 16-bit) from inside
Blender, whose Python has numpy but not OpenCV.  Everything else in the project reads and writes
PNG with OpenCV; the files this module writes are ordinary PNGs (8-bit gray/RGB/RGBA, 16-bit
gray/RGB) that OpenCV reads bit-exactly, and it decodes any non-interlaced 8/16-bit gray, gray +
alpha, RGB or RGBA PNG (all five row filters, as OpenCV and image editors write them).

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


_CHANNELS = {0: 1, 2: 3, 4: 2, 6: 4}   # PNG colour type → channels (gray, RGB, gray + alpha, RGBA)


class PngDecodeError(ValueError):
    """Bytes that are not a PNG this decoder reads (the message says what is wrong)."""


def decode_png(data: bytes) -> np.ndarray:
    """The pixels of PNG bytes: (H, W) for gray, else (H, W, C) in the file's channel order (RGB);
    uint8 or uint16.  Palette, 1/2/4-bit and interlaced PNGs raise :class:`PngDecodeError`."""
    if data[:8] != _SIGNATURE:
        raise PngDecodeError("not a PNG file (bad signature)")
    pos, header, idat = 8, None, []
    while pos + 8 <= len(data):
        (length,), kind = struct.unpack(">I", data[pos:pos + 4]), data[pos + 4:pos + 8]
        body = data[pos + 8:pos + 8 + length]
        if len(body) != length:
            raise PngDecodeError(f"truncated {kind.decode('latin-1')} chunk")
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", body)
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        pos += 12 + length
    if header is None or not idat:
        raise PngDecodeError("no IHDR or IDAT chunk")
    w, h, depth, colour, _, _, interlace = header
    if colour not in _CHANNELS or depth not in (8, 16):
        raise PngDecodeError(f"colour type {colour} at {depth} bits is not supported "
                             "(8/16-bit gray, gray + alpha, RGB or RGBA)")
    if interlace:
        raise PngDecodeError("interlaced PNGs are not supported")
    channels = _CHANNELS[colour]
    bpp = channels * depth // 8
    stride = w * bpp
    try:
        raw = np.frombuffer(zlib.decompress(b"".join(idat)), dtype=np.uint8)
    except zlib.error as exc:
        raise PngDecodeError(f"corrupt image data ({exc})") from None
    if raw.size != h * (stride + 1):
        raise PngDecodeError(f"image data holds {raw.size} bytes, {h} rows of {stride + 1} expected")
    rows = raw.reshape(h, stride + 1)
    out = np.zeros((h, stride), dtype=np.uint8)
    prior = np.zeros(stride, dtype=np.int32)
    for y in range(h):
        kind, line = int(rows[y, 0]), rows[y, 1:].astype(np.int32)
        out[y] = _unfilter(kind, line, prior, bpp, y)
        prior = out[y].astype(np.int32)
    pixels = out.view(">u2").astype(np.uint16) if depth == 16 else out
    pixels = pixels.reshape(h, w, channels)
    return pixels[..., 0] if channels == 1 else pixels


def _unfilter(kind: int, line: np.ndarray, prior: np.ndarray, bpp: int, y: int) -> np.ndarray:
    """One reconstructed scanline (PNG spec, filter method 0); ``line`` and ``prior`` as int32."""
    if kind == 0:
        return line.astype(np.uint8)
    if kind == 1:   # Sub: a running sum per byte position within a pixel
        return (np.cumsum(line.reshape(-1, bpp), axis=0) % 256).astype(np.uint8).ravel()
    if kind == 2:   # Up
        return ((line + prior) % 256).astype(np.uint8)
    if kind not in (3, 4):
        raise PngDecodeError(f"row {y}: unknown filter type {kind}")
    recon = np.zeros(line.size, dtype=np.int32)
    left = np.zeros(bpp, dtype=np.int32)
    upper_left = np.zeros(bpp, dtype=np.int32)
    for x in range(0, line.size, bpp):   # Average and Paeth depend on the pixel just reconstructed
        up = prior[x:x + bpp]
        if kind == 3:
            value = line[x:x + bpp] + (left + up) // 2
        else:
            p = left + up - upper_left
            pa, pb, pc = np.abs(p - left), np.abs(p - up), np.abs(p - upper_left)
            value = line[x:x + bpp] + np.where((pa <= pb) & (pa <= pc), left, np.where(pb <= pc, up, upper_left))
        left = value % 256
        recon[x:x + bpp] = left
        upper_left = up
    return recon.astype(np.uint8)
