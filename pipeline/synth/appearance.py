"""Appearance presets of the generator: how objects, table, lights and the camera look (no Blender).

Two presets (``SceneConfig.appearance``, ``lapose data generate --appearance``):

* ``plain``: the original look (flat Principled colours, procedural floors, one sun and
  maybe a point light, a clean image).  Scenes drawn with it are exactly those of earlier
  versions: same seed, same images.
* ``varied``: domain randomisation for transfer to real footage, drawn from a *separate*
  random stream (``rng.spawn``), so the objects, their poses and the camera of an image are
  the same as in ``plain``; only the looks differ:

  - object materials per category: printed labels on cans and bottles (procedural prints or
    real photographs wrapped around the body), printed and glossy-ceramic mugs and bowls
    (clear coat), brushed/polished metal (cans, laptops, steel bowls), dark glossy or lit
    laptop screens, textured camera bodies (bump);
  - real photographs as table textures (CC0 / public-domain images shipped in scikit-image's
    wheel, see :func:`photo_library`) besides the procedural floors and ``--backgrounds``;
  - image-based lighting from Blender's own CC0 HDRIs (Poly Haven, shipped with ``bpy``),
    colour temperatures 2500-7500 K, 0-2 point lights of varied size, no sun in some images;
  - camera effects applied after the render to the colour image only (labels, coord, mask
    and depth are untouched): defocus or motion blur, exposure and vignetting, white-balance
    error, signal-dependent sensor noise, JPEG artefacts (:func:`apply_camera_effects`).

Looks are JSON-able dicts read by :mod:`pipeline.synth.render`.  A material look always has
``color`` (linear RGB), ``roughness`` and ``metallic``; the varied preset may add ``coat``
(clear-coat weight, glossy ceramics), ``bump`` (strength of a noise relief, 1/m scale in
``bump_scale``), ``print`` (a pattern or photo printed on the part, optionally in a band of
NOCS heights) and ``emission`` (a lit screen).

:func:`apply_camera_effects` is plain numpy/OpenCV on a BGR uint8 image, so the detector's
training can reuse it as an augmentation.
"""
from __future__ import annotations

import colorsys
import glob
import importlib.util
import os
from typing import Sequence

import cv2
import numpy as np

#: Appearance presets (``--appearance``).
APPEARANCES: tuple[str, ...] = ("plain", "varied")
#: Image width (pixels) the blur sizes of :func:`sample_camera_effects` refer to (scaled to other widths).
REFERENCE_WIDTH_PX = 640
#: Procedural prints of the varied preset (``photo`` wraps a photograph instead).
PRINT_KINDS: tuple[str, ...] = ("stripes", "noise", "voronoi", "checker", "bricks", "magic", "wave")

#: scikit-image sample photographs used as table textures and printed labels, with their licences
#: (from the skimage.data docstrings).  Left out on purpose: ``coffee`` (a cup: an unlabelled mug
#: in the background, and issue #11's real-photo check set), portraits of people other than the
#: astronaut, medical and microscopy images.
SKIMAGE_PHOTOS: dict[str, str] = {
    "brick.png": "CC0 (CC0Textures Bricks25), grey",
    "grass.png": "CC0 (DeviantArt linolafett Grass-01), grey",
    "gravel.png": "CC0 (CC0Textures Gravel04), grey",
    "chelsea.png": "CC0 (photographer Stefan van der Walt)",
    "astronaut.png": "public domain (NASA)",
    "rocket.jpg": "public domain (SpaceX)",
    "hubble_deep_field.jpg": "public domain (NASA/HubbleSite)",
    "page.png": "scanned printed page, grey (scikit-image sample data)",
    "text.png": "public domain (Wikipedia File:Corner.png), grey",
}
#: Of those, the grey textures that are tinted with a random colour (wood, stone, cloth looks).
TINTED_PHOTOS: tuple[str, ...] = ("brick.png", "grass.png", "gravel.png", "page.png", "text.png")
#: Photographs suitable as a printed label or screen content.
PRINT_PHOTOS: tuple[str, ...] = ("chelsea.png", "astronaut.png", "rocket.jpg", "hubble_deep_field.jpg",
                                 "page.png", "text.png")


# --------------------------------------------------------------------------------------
# Photo sources (files shipped inside installed packages; nothing is downloaded)
# --------------------------------------------------------------------------------------
def _package_dir(name: str) -> str | None:
    spec = importlib.util.find_spec(name)
    if spec is None or not spec.submodule_search_locations:
        return None
    return list(spec.submodule_search_locations)[0]


def photo_library() -> dict[str, str]:
    """{file name: path} of the scikit-image photographs of :data:`SKIMAGE_PHOTOS` found installed."""
    folder = _package_dir("skimage")
    if folder is None:
        return {}
    return {name: os.path.join(folder, "data", name) for name in SKIMAGE_PHOTOS
            if os.path.isfile(os.path.join(folder, "data", name))}


def hdri_library() -> dict[str, str]:
    """{file name: path} of Blender's bundled world HDRIs (CC0, Poly Haven), without importing bpy."""
    folder = _package_dir("bpy")
    if folder is None:
        return {}
    paths = sorted(glob.glob(os.path.join(folder, "*", "datafiles", "studiolights", "world", "*.exr")))
    return {os.path.basename(p): p for p in paths}


def appearance_sources() -> dict[str, list[str]]:
    """Names of the photos and HDRIs the varied preset draws from (recorded in the run settings)."""
    return {"photos": sorted(photo_library()), "hdris": sorted(hdri_library())}


def check_appearance(name: str) -> None:
    """Raise ``ValueError`` for an unknown preset, or for ``varied`` without its photo sources."""
    if name not in APPEARANCES:
        raise ValueError(f"--appearance must be one of {', '.join(APPEARANCES)}, got {name!r}")
    if name == "varied" and (not photo_library() or not hdri_library()):
        raise ValueError("--appearance varied needs the photographs shipped with scikit-image and bpy "
                         "(pip install -c constraints.txt scikit-image bpy)")


# --------------------------------------------------------------------------------------
# Colours
# --------------------------------------------------------------------------------------
def hsv(h, s, v) -> tuple[float, float, float]:
    """RGB in [0, 1] of hue (turns, wrapped), saturation and value."""
    return tuple(float(c) for c in colorsys.hsv_to_rgb(h % 1.0, s, v))


def kelvin_rgb(kelvin: float) -> tuple[float, float, float]:
    """Approximate linear RGB of a black body at ``kelvin`` (1000-40000 K), normalised to max 1.

    Tanner Helland's fit of the CIE 1964 data (sRGB-encoded), decoded to linear RGB.
    """
    t = float(np.clip(kelvin, 1000.0, 40000.0)) / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = 99.4708025861 * np.log(t) - 161.1195681661 if t <= 66 else 288.1221695283 * (t - 60) ** -0.0755148492
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * np.log(t - 10) - 305.0447927307)
    linear = srgb_to_linear(np.clip(np.array([r, g, b]) / 255.0, 0.0, 1.0))
    return tuple(float(c) for c in linear / linear.max())


def _random_colour(rng: np.random.Generator) -> tuple[float, float, float]:
    """Saturated, pastel, dark or near-white colours, as printed goods are."""
    kind = rng.uniform()
    if kind < 0.45:
        return hsv(rng.uniform(), rng.uniform(0.55, 1.0), rng.uniform(0.35, 1.0))
    if kind < 0.65:
        return hsv(rng.uniform(), rng.uniform(0.1, 0.45), rng.uniform(0.6, 1.0))
    if kind < 0.85:
        return hsv(rng.uniform(), rng.uniform(0.0, 0.6), rng.uniform(0.02, 0.2))
    return hsv(rng.uniform(), rng.uniform(0.0, 0.08), rng.uniform(0.8, 0.98))


def _metal_colour(rng: np.random.Generator) -> tuple[float, float, float]:
    if rng.uniform() < 0.7:  # steel, aluminium
        return hsv(rng.uniform(0.55, 0.65), rng.uniform(0.0, 0.06), rng.uniform(0.55, 0.92))
    return hsv(rng.uniform(), rng.uniform(0.3, 0.8), rng.uniform(0.4, 0.9))  # anodised or painted metal


# --------------------------------------------------------------------------------------
# Object materials
# --------------------------------------------------------------------------------------
def _look(color, roughness: float, metallic: float = 0.0, **extra) -> dict:
    look = {"color": tuple(float(c) for c in color), "roughness": float(roughness), "metallic": float(metallic)}
    look.update(extra)
    return look


def random_print(rng: np.random.Generator, photos: dict[str, str], band: Sequence[float] | None = None,
                 mapping: str = "cylinder", photo_share: float = 0.35) -> dict:
    """A print (label, decoration): a procedural pattern in 2-3 colours or a wrapped photograph.

    ``band``: (y0, y1) NOCS heights the print covers (None: the whole part); ``mapping`` of
    photos: ``cylinder`` (around the y axis) or ``planar`` (the part's own x/y box).
    """
    printable = [p for p in PRINT_PHOTOS if p in photos]
    spec: dict = {"band": None if band is None else [float(band[0]), float(band[1])], "mapping": mapping,
                  "roughness": float(rng.uniform(0.2, 0.6))}
    if printable and rng.uniform() < photo_share:
        name = printable[int(rng.integers(len(printable)))]
        spec.update(kind="photo", image=photos[name], repeat=float(rng.choice([1.0, 1.0, 2.0, 3.0])))
        return spec
    spec.update(kind=PRINT_KINDS[int(rng.integers(len(PRINT_KINDS)))],
                colors=[_random_colour(rng) for _ in range(3)],
                scale=float(rng.uniform(2.0, 25.0)), rotation_deg=float(rng.choice([0.0, 90.0, rng.uniform(0, 180)])))
    return spec


def _part_heights(shape, role: str | None = None) -> tuple[float, float]:
    parts = [p for p in shape.parts if role is None or p.role == role] or shape.parts
    y = np.concatenate([p.mesh.vertices[:, 1] for p in parts])
    return float(y.min()), float(y.max())


def _band(rng: np.random.Generator, lo: float, hi: float, cover: tuple[float, float]) -> list[float]:
    """A band covering ``cover`` (fractions) of the height range [lo, hi], at a random place."""
    height = (hi - lo) * rng.uniform(*cover)
    start = lo + rng.uniform(0.04, 0.96) * max(hi - lo - height, 0.0)
    return [start, start + height]


def varied_object_materials(rng: np.random.Generator, shape, photos: dict[str, str]) -> dict[str, dict]:
    """Material looks per part role for ``shape`` (a :class:`~pipeline.synth.shapes.Shape`), varied preset."""
    name = shape.category
    dark = lambda: hsv(rng.uniform(), rng.uniform(0, 0.3), rng.uniform(0.01, 0.08))  # noqa: E731

    def plastic(colour):  # half of them with a fine relief
        roughness = rng.uniform(0.25, 0.7)
        bump = float(rng.choice([0.0, rng.uniform(0.05, 0.3)]))
        return _look(colour, roughness, bump=bump, bump_scale=float(rng.uniform(150, 600)))

    mats = {"body": plastic(_random_colour(rng)),
            "detail": _look(dark(), rng.uniform(0.3, 0.7), metallic=float(rng.uniform() < 0.3))}
    lo, hi = _part_heights(shape)
    if name == "can":
        mats["body"] = _look(_metal_colour(rng), rng.uniform(0.12, 0.4), 1.0)
        if rng.uniform() < 0.85:  # printed label around the wall, leaving the metal lid and base
            mats["body"]["print"] = random_print(rng, photos, _band(rng, lo, hi, (0.6, 0.85)))
    elif name == "bottle":
        glassy = rng.uniform() < 0.4  # coloured glass or PET look (opaque: the fast preset has 1 bounce)
        colour = hsv(rng.choice([0.08, 0.3, 0.55, rng.uniform()]), rng.uniform(0.3, 0.9), rng.uniform(0.05, 0.5)) \
            if glassy else _random_colour(rng)
        mats["body"] = _look(colour, rng.uniform(0.02, 0.15) if glassy else rng.uniform(0.1, 0.5),
                             coat=float(rng.uniform(0.5, 1.0) if glassy else 0.0))
        mats["label"] = _look(_random_colour(rng), 0.4)
        if rng.uniform() < 0.8:
            mats["label"]["print"] = random_print(rng, photos)
        if not any(p.role == "label" for p in shape.parts) and rng.uniform() < 0.6:
            mats["body"]["print"] = random_print(rng, photos, _band(rng, lo, lo + 0.7 * (hi - lo), (0.3, 0.6)))
    elif name in ("mug", "bowl"):
        if name == "bowl" and rng.uniform() < 0.15:  # steel bowl
            mats["body"] = _look(_metal_colour(rng), rng.uniform(0.1, 0.35), 1.0)
        else:  # glazed ceramic
            mats["body"] = _look(_random_colour(rng), rng.uniform(0.05, 0.35), coat=float(rng.uniform(0.3, 1.0)))
            if rng.uniform() < 0.6:
                band = None if rng.uniform() < 0.4 else _band(rng, lo, hi, (0.15, 0.6))
                mats["body"]["print"] = random_print(rng, photos, band)
        if name == "mug":
            mats["handle"] = {k: v for k, v in mats["body"].items() if k != "print"}
    elif name == "camera":
        body = dark() if rng.uniform() < 0.7 else _metal_colour(rng)
        mats["body"] = _look(body, rng.uniform(0.3, 0.8), metallic=float(rng.uniform() < 0.2),
                             bump=float(rng.uniform(0.1, 0.5)), bump_scale=float(rng.uniform(300, 1200)))
        mats["lens"] = _look(dark(), rng.uniform(0.2, 0.5), metallic=float(rng.uniform() < 0.4))
        mats["glass"] = _look(hsv(rng.uniform(0.5, 0.8), 0.4, 0.03), 0.02, coat=1.0)
    elif name == "laptop":
        aluminium = rng.uniform() < 0.55
        body = _metal_colour(rng) if aluminium else hsv(rng.uniform(), rng.uniform(0, 0.2), rng.uniform(0.02, 0.5))
        mats["body"] = _look(body, rng.uniform(0.2, 0.5) if aluminium else rng.uniform(0.3, 0.7), float(aluminium))
        mats["keys"] = _look(dark(), rng.uniform(0.4, 0.8))
        mats["screen"] = _look(hsv(0.6, 0.2, rng.uniform(0.003, 0.03)), rng.uniform(0.02, 0.12), coat=1.0)
        if rng.uniform() < 0.3:  # switched on: something on the screen
            mats["screen"]["emission"] = {"strength": float(rng.uniform(0.3, 2.5)),
                                          "print": random_print(rng, photos, mapping="planar", photo_share=0.6)}
    elif name == "distractor":
        if rng.uniform() < 0.5:
            mats["body"]["print"] = random_print(rng, photos, mapping="cylinder")
        elif rng.uniform() < 0.3:
            mats["body"] = _look(_metal_colour(rng), rng.uniform(0.1, 0.5), 1.0)
    return mats


# --------------------------------------------------------------------------------------
# Table, lights, world
# --------------------------------------------------------------------------------------
def varied_table(rng: np.random.Generator, photos: dict[str, str], backgrounds: Sequence[str],
                 plain_table: dict) -> dict:
    """Table look: a real photograph (often), a user background, or the plain procedural floor re-coloured."""
    choice = rng.uniform()
    if choice < 0.55 and photos:
        names = sorted(photos)
        name = names[int(rng.integers(len(names)))]
        tint = hsv(rng.uniform(), rng.uniform(0.1, 0.7), rng.uniform(0.35, 1.0)) if name in TINTED_PHOTOS \
            else (1.0, 1.0, 1.0)
        return {**plain_table, "kind": "image", "image": photos[name], "image_tile_m": float(rng.uniform(0.25, 1.5)),
                "tint": tint, "roughness": float(rng.uniform(0.2, 0.95)), "rotation_deg": float(rng.uniform(0, 360))}
    if choice < 0.7 and backgrounds:
        return {**plain_table, "kind": "image", "image": str(backgrounds[int(rng.integers(len(backgrounds)))]),
                "image_tile_m": float(rng.uniform(0.5, 2.0))}
    table = dict(plain_table)
    table["roughness"] = float(rng.uniform(0.15, 0.95))  # glossy tables too (reflections of the objects)
    return table


def varied_lights(rng: np.random.Generator, hdris: dict[str, str]) -> tuple[list[dict], dict]:
    """Light dicts (``LightSpec`` fields) and the world of the varied preset.

    World: an HDRI (image-based light and reflections; 85 %) turned at random, or a flat
    colour; sun in 70 % of images (colour temperature 3000-7500 K, softness 0.5-20°);
    0-2 point lights (2500-6500 K, radius 2-30 cm).
    """
    names = sorted(hdris)
    if names and rng.uniform() < 0.85:
        world = {"color": (1.0, 1.0, 1.0), "strength": float(rng.uniform(0.3, 1.6)),
                 "hdri": hdris[names[int(rng.integers(len(names)))]], "hdri_rotation_deg": float(rng.uniform(0, 360))}
    else:
        world = {"color": kelvin_rgb(rng.uniform(3000, 12000)), "strength": float(rng.uniform(0.15, 1.2))}
    lights = []
    if rng.uniform() < 0.7:
        elev, azim = np.radians(rng.uniform(15, 88)), rng.uniform(0, 2 * np.pi)
        direction = np.array([np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim), np.sin(elev)])
        lights.append({"kind": "SUN", "direction": direction, "strength": float(rng.uniform(0.5, 5.0)),
                       "color": kelvin_rgb(rng.uniform(3000, 7500)), "angle_deg": float(rng.uniform(0.5, 20.0))})
    for _ in range(int(rng.choice([0, 0, 1, 1, 2]))):
        pos = np.array([rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5), rng.uniform(0.4, 2.2)])
        lights.append({"kind": "POINT", "direction": pos, "strength": float(rng.uniform(20, 300)),
                       "color": kelvin_rgb(rng.uniform(2500, 6500)), "radius_m": float(rng.uniform(0.02, 0.3))})
    return lights, world


# --------------------------------------------------------------------------------------
# Camera effects (post-render, colour image only)
# --------------------------------------------------------------------------------------
def sample_camera_effects(rng: np.random.Generator) -> dict:
    """Parameters of :func:`apply_camera_effects` for one image (or one sequence), varied preset.

    Blur: none (45 %), defocus (Gaussian σ 0.4-1.5 px, 35 %) or linear motion (3-9 px, 20 %), in
    pixels of a 640-pixel-wide image (scaled to the actual width).
    Exposure ×2^N(0, 0.35), vignetting (40 %), white-balance gains exp(N(0, 0.08)) on red and
    blue, noise σ² = shot·x + read (linear intensity in [0, 1]), JPEG quality 35-95 (75 %).
    """
    blur = rng.uniform()
    effects = {"seed": int(rng.integers(2 ** 31)),
               "exposure": float(2.0 ** np.clip(rng.normal(0, 0.35), -0.8, 0.8)),
               "vignette": float(rng.uniform(0.1, 0.45)) if rng.uniform() < 0.4 else 0.0,
               "wb_gains": [float(np.exp(rng.normal(0, 0.08))), 1.0, float(np.exp(rng.normal(0, 0.08)))],
               "shot_noise": float(10 ** rng.uniform(-4.5, -2.6)),
               "read_noise": float(10 ** rng.uniform(-6.0, -3.6)),
               "jpeg_quality": int(rng.integers(35, 96)) if rng.uniform() < 0.75 else 0}
    if blur < 0.35:
        effects["blur"] = {"kind": "defocus", "sigma_px": float(rng.uniform(0.4, 1.5))}
    elif blur < 0.55:
        effects["blur"] = {"kind": "motion", "length_px": float(rng.uniform(3.0, 9.0)),
                           "angle_deg": float(rng.uniform(0, 180))}
    else:
        effects["blur"] = {"kind": "none"}
    return effects


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] → linear intensities."""
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def _linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def motion_kernel(length_px: float, angle_deg: float) -> np.ndarray:
    """Normalised line kernel of ``length_px`` pixels at ``angle_deg`` (image x towards y)."""
    size = int(np.ceil(length_px)) | 1
    kernel = np.zeros((size, size), np.float32)
    c = size // 2
    a = np.radians(angle_deg)
    for s in np.linspace(-length_px / 2, length_px / 2, 4 * size):
        x, y = c + s * np.cos(a), c + s * np.sin(a)
        kernel[int(round(y)) % size, int(round(x)) % size] = 1.0
    return kernel / kernel.sum()


def apply_camera_effects(bgr: np.ndarray, effects: dict, seed_offset: int = 0) -> np.ndarray:
    """Degrade a clean render as a camera would: blur, exposure, vignetting, noise, white balance, JPEG.

    ``bgr``: (H, W, 3) uint8 (OpenCV order); returns a new uint8 image of the same size.  The
    optics and sensor steps work on linear intensities (sRGB decoded), white balance and
    JPEG on the encoded image, in the order a camera applies them.  Noise is drawn from
    ``effects["seed"] + seed_offset`` (a sequence passes the frame index).  Geometry is
    unchanged: pixel (u, v) still shows the same surface point, so labels stay exact.
    """
    if bgr.dtype != np.uint8 or bgr.ndim != 3 or bgr.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) uint8 image, got {bgr.dtype} {bgr.shape}")
    rng = np.random.default_rng([int(effects.get("seed", 0)), int(seed_offset)])
    linear = srgb_to_linear(bgr.astype(np.float32) / 255.0).astype(np.float32)
    blur = effects.get("blur", {"kind": "none"})
    px = bgr.shape[1] / REFERENCE_WIDTH_PX  # blur sizes are given for a 640-pixel-wide image
    if blur["kind"] == "defocus" and blur["sigma_px"] * px >= 0.2:
        linear = cv2.GaussianBlur(linear, (0, 0), blur["sigma_px"] * px)
    elif blur["kind"] == "motion" and blur["length_px"] * px >= 1.5:
        linear = cv2.filter2D(linear, -1, motion_kernel(blur["length_px"] * px, blur["angle_deg"]),
                              borderType=cv2.BORDER_REFLECT)
    linear = linear * float(effects.get("exposure", 1.0))
    vignette = float(effects.get("vignette", 0.0))
    if vignette:
        h, w = linear.shape[:2]
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2 + ((h - 1) / 2) ** 2)
        linear = linear * (1.0 - vignette * r2)[..., None]
    shot, read = float(effects.get("shot_noise", 0.0)), float(effects.get("read_noise", 0.0))
    if shot or read:
        sigma = np.sqrt(np.clip(linear, 0.0, None) * shot + read)
        linear = linear + sigma * rng.standard_normal(linear.shape).astype(np.float32)
    srgb = _linear_to_srgb(linear)
    gains = effects.get("wb_gains", [1.0, 1.0, 1.0])  # R, G, B
    srgb = srgb * np.asarray([gains[2], gains[1], gains[0]], np.float32)  # BGR order
    out = np.clip(np.rint(srgb * 255.0), 0, 255).astype(np.uint8)
    quality = int(effects.get("jpeg_quality", 0))
    if quality:
        ok, data = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise RuntimeError("OpenCV could not encode the JPEG of the camera effects")
        out = cv2.imdecode(data, cv2.IMREAD_COLOR)
    return out


__all__ = ["APPEARANCES", "PRINT_KINDS", "SKIMAGE_PHOTOS", "appearance_sources", "apply_camera_effects",
           "check_appearance", "hdri_library", "kelvin_rgb", "photo_library", "random_print",
           "sample_camera_effects", "varied_lights", "varied_object_materials", "varied_table"]
