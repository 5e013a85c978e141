"""Still images (PNG, JPEG, EXR, TIFF, BMP) read as (H, W, 3) uint8 RGB with OpenImageIO.

Pixel formats: grey is repeated to RGB; 16-bit integer images are scaled to 8 bit (÷257);
float images (EXR) are taken as linear and sRGB-encoded; an alpha channel is *composited over
mid-grey* (:data:`ALPHA_BACKGROUND`) — a cut-out keeps its colours, transparent areas become
neutral grey — and never multiplied into the colours.  Used for the frames of ``lapose run``
and the detector's photo backgrounds.
"""
from __future__ import annotations

import numpy as np
import OpenImageIO as oiio

#: sRGB value (0..1) that transparent pixels of an RGBA frame are composited over.
ALPHA_BACKGROUND = 0.5


class FrameReadError(RuntimeError):
    """A single frame could not be decoded (the run records it as failed and goes on)."""


def _srgb_encode(linear: np.ndarray) -> np.ndarray:
    return np.where(linear <= 0.0031308, 12.92 * linear, 1.055 * np.power(linear, 1 / 2.4) - 0.055)


def _to_uint8_rgb(pixels: np.ndarray, fmt: str, alpha_channel: int = -1, associated: bool = False) -> np.ndarray:
    """Convert OIIO pixels (H, W, C) to uint8 RGB; float data (EXR) is taken as linear and sRGB-encoded.

    ``alpha_channel``: index of the alpha channel (-1: none); ``associated``: the colours are
    premultiplied by alpha (EXR) rather than straight (PNG).  Alpha is composited over
    :data:`ALPHA_BACKGROUND` grey.
    """
    if pixels.ndim == 2:
        pixels = pixels[..., None]
    channels = pixels.shape[2]
    if alpha_channel < 0 and channels in (2, 4):
        alpha_channel = channels - 1
    colour = [c for c in range(channels) if c != alpha_channel][:3]
    rgb = pixels[..., colour]
    if rgb.shape[2] < 3:
        rgb = np.repeat(rgb[..., :1], 3, axis=2)
    is_float = fmt in ("half", "float", "double")
    if alpha_channel < 0 or alpha_channel >= channels:
        if pixels.dtype == np.uint8:
            return np.ascontiguousarray(rgb)
        if pixels.dtype == np.uint16:
            return np.ascontiguousarray((rgb.astype(np.float32) / 257.0 + 0.5).astype(np.uint8))
        linear = np.clip(np.nan_to_num(rgb.astype(np.float32)), 0.0, 1.0)
        return np.ascontiguousarray(((_srgb_encode(linear) if is_float else linear) * 255.0 + 0.5).astype(np.uint8))
    scale = {np.dtype(np.uint8): 255.0, np.dtype(np.uint16): 65535.0}.get(pixels.dtype, 1.0)
    colour_f = np.nan_to_num(rgb.astype(np.float32) / scale)
    alpha = np.clip(np.nan_to_num(pixels[..., alpha_channel:alpha_channel + 1].astype(np.float32) / scale), 0.0, 1.0)
    if is_float:  # linear light: composite in linear, then encode
        background = ((ALPHA_BACKGROUND + 0.055) / 1.055) ** 2.4
        straight = colour_f if associated else colour_f * alpha
        srgb = _srgb_encode(np.clip(straight + background * (1.0 - alpha), 0.0, 1.0))
    else:
        straight = colour_f if associated else colour_f * alpha
        srgb = np.clip(straight + ALPHA_BACKGROUND * (1.0 - alpha), 0.0, 1.0)
    return np.ascontiguousarray((srgb * 255.0 + 0.5).astype(np.uint8))


def read_image(path: str) -> np.ndarray:
    """Read a still image as (H, W, 3) uint8 RGB with OpenImageIO; ``FrameReadError`` if it fails."""
    config = oiio.ImageSpec()
    config.attribute("oiio:UnassociatedAlpha", 1)  # PNG & co: straight colours, we composite ourselves
    inp = oiio.ImageInput.open(path, config)
    if inp is None:
        raise FrameReadError(f"cannot open image {path!r}: {oiio.geterror()}")
    try:
        spec = inp.spec()
        fmt = str(spec.format)
        native = fmt in ("uint8", "uint16")
        associated = spec.alpha_channel >= 0 and not spec.get_int_attribute("oiio:UnassociatedAlpha", 0)
        pixels = inp.read_image(0, 0, 0, spec.nchannels, fmt if native else "float")
        if pixels is None or inp.has_error:
            raise FrameReadError(f"cannot decode image {path!r}: {inp.geterror() or 'truncated or corrupt data'}")
    finally:
        inp.close()
    pixels = np.asarray(pixels)
    if pixels.size == 0:
        raise FrameReadError(f"image {path!r} has no pixels")
    return _to_uint8_rgb(pixels, fmt, spec.alpha_channel, associated)


def image_size(path: str) -> tuple[int, int]:
    """(width, height) of a still image from its header, without decoding pixels."""
    inp = oiio.ImageInput.open(path)
    if inp is None:
        raise FrameReadError(f"cannot open image {path!r}: {oiio.geterror()}")
    try:
        spec = inp.spec()
        return int(spec.width), int(spec.height)
    finally:
        inp.close()
