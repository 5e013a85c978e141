"""The NOCS (CAMERA25 / REAL275) per-image dataset layout: the one module that reads and writes it.

Documented in ``docs/data_generator.md``.  A dataset root holds::

    camera.json                     {"K": [[fx,0,cx],[0,fy,cy],[0,0,1]], "width": W, "height": H}
    <prefix>_camera.json            (optional, our generator's intrinsics variety) this image's own K, same
                                    form and size as camera.json; readers prefer it (:func:`read_image_camera`)
    train_list.txt / test_list.txt  one image prefix per line, relative to the root (``train/00000/0003``)
    obj_models/mug_meta.pkl         (optional) model → [T0 (3,), s0], the SPD mug re-centring
    <prefix>_color.png              RGB, 8 bit (stored BGR on disk, as cv2 writes it); readers also accept
                                    ``<prefix>_color.jpg`` when there is no PNG (our JPEG sequences:
                                    :func:`color_file`); the NOCS datasets themselves always use PNG
    <prefix>_coord.png              NOCS + 0.5 in RGB, z flipped (blue = 0.5 − z), 8 bit
    <prefix>_mask.png               instance id per pixel, 255 = background (1 or 3 channels; channel 2 is read)
    <prefix>_depth.png              z-depth: uint16 millimetres (REAL style; 0 = no depth), or the CAMERA
                                    3-channel encoding G·256 + B (read only)
    <prefix>_meta.txt               one line per instance: ``inst_id cls_id model_name`` (REAL) or
                                    ``inst_id cls_id synset model_id`` (CAMERA); cls_id 0 = distractor
    <prefix>_label.pkl              the pose labels (:func:`make_label` lists the fields)

Conventions: camera frame is OpenCV's (metres); a label pose maps NOCS coordinates x (in
[-0.5, 0.5]³) to camera points ``X = scale·R·x + t``.

The label / meta / list / camera / mug-meta parts are numpy-only and import nothing heavy:
the Blender add-on writes this layout from inside Blender.  Image files are read and written
with OpenCV, imported lazily inside the image functions.
"""
from __future__ import annotations

import json
import os
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from ..geometry.camera import CAMERA25, REAL275, Intrinsics
from ..geometry.nocs import decode_coord_png, encode_coord_png
from .atomic import atomic_write_bytes, atomic_write_text
from .safe_pickle import UnsafePickleError, load_pickle

#: Per-image file suffixes, in the order they are usually written.
SUFFIXES: tuple[str, ...] = ("_color.png", "_coord.png", "_mask.png", "_depth.png", "_meta.txt", "_label.pkl")
#: Colour file suffixes readers accept, in order of preference (JPEG: compact sequences, e.g. the bundled sample).
COLOR_SUFFIXES: tuple[str, ...] = ("_color.png", "_color.jpg")
#: Mask value of pixels that belong to no instance.
BACKGROUND_ID = 255
#: Pickle protocol of label files (fixed so that labels are byte-identical across runs).
PICKLE_PROTOCOL = 4
#: Fields every label has; ``TEST_LABEL_FIELDS`` are added by the test split of NOCS (we always write them).
TRAIN_LABEL_FIELDS: tuple[str, ...] = ("class_ids", "bboxes", "scales", "rotations", "translations",
                                       "instance_ids", "model_list")
TEST_LABEL_FIELDS: tuple[str, ...] = ("size", "poses", "handle_visibility")
CAMERA_FILE = "camera.json"
#: Optional per-image intrinsics (``<prefix>_camera.json``), which override the root's ``camera.json``.
IMAGE_CAMERA_SUFFIX = "_camera.json"


class NocsFormatError(ValueError):
    """A NOCS-layout file is malformed; the message names the file and the problem."""


# --------------------------------------------------------------------------------------
# Paths and atomic writes
# --------------------------------------------------------------------------------------
def image_files(prefix: str | os.PathLike) -> dict[str, str]:
    """Paths of the six per-image files of ``prefix``, keyed by kind (``color``, ``coord``, ...)."""
    prefix = os.fspath(prefix)
    return {suffix[1:].split(".")[0]: prefix + suffix for suffix in SUFFIXES}


def color_file(prefix: str | os.PathLike) -> str:
    """The colour image of ``prefix`` to read: ``_color.png``, else an existing ``_color.jpg``.

    Writers use :func:`image_files` (always PNG); when neither file exists the PNG path is
    returned, so a reader's error names the file the NOCS layout expects.
    """
    prefix = os.fspath(prefix)
    for suffix in COLOR_SUFFIXES:
        if os.path.exists(prefix + suffix):
            return prefix + suffix
    return prefix + COLOR_SUFFIXES[0]


# --------------------------------------------------------------------------------------
# camera.json and list files
# --------------------------------------------------------------------------------------
def write_camera(path: str | os.PathLike, intrinsics: Intrinsics) -> None:
    """Write ``camera.json`` (``{"K": 3x3, "width": W, "height": H}``); ``path`` may be the root folder."""
    path = os.fspath(path)
    if os.path.isdir(path):
        path = os.path.join(path, CAMERA_FILE)
    atomic_write_text(path, json.dumps(intrinsics.to_dict(), indent=2) + "\n")


def write_image_camera(prefix: str | os.PathLike, intrinsics: Intrinsics) -> None:
    """Write ``<prefix>_camera.json``: the intrinsics of this image alone (same form as ``camera.json``)."""
    write_camera(os.fspath(prefix) + IMAGE_CAMERA_SUFFIX, intrinsics)


def read_image_camera(prefix: str | os.PathLike, default: Intrinsics | None = None) -> Intrinsics | None:
    """The intrinsics of the image ``prefix``: its ``<prefix>_camera.json`` if there is one, else ``default``
    (the root's ``camera.json``, read by the caller once per dataset)."""
    path = os.fspath(prefix) + IMAGE_CAMERA_SUFFIX
    return read_camera(path) if os.path.exists(path) else default


def parse_intrinsics(text: str) -> Intrinsics:
    """``real275`` | ``camera25`` | ``fx,fy,cx,cy,width,height`` | path to a camera.json → Intrinsics."""
    key = text.strip().lower()
    if key == "real275":
        return REAL275
    if key == "camera25":
        return CAMERA25
    if os.path.isfile(text):
        return read_camera(text)
    parts = text.split(",")
    if len(parts) == 6:
        try:
            fx, fy, cx, cy = (float(p) for p in parts[:4])
            width, height = int(parts[4]), int(parts[5])
        except ValueError:
            pass
        else:
            return Intrinsics(fx, fy, cx, cy, width, height)
    raise ValueError(f"intrinsics {text!r}: expected real275, camera25, 'fx,fy,cx,cy,width,height' "
                     f"or a camera.json file")


def read_camera(path: str | os.PathLike) -> Intrinsics:
    """Read ``camera.json`` (a file, or a folder containing one)."""
    path = os.fspath(path)
    if os.path.isdir(path):
        path = os.path.join(path, CAMERA_FILE)
    try:
        with open(path, encoding="utf-8") as handle:
            data = json.load(handle)
    except json.JSONDecodeError as exc:
        raise NocsFormatError(f"{path}: not valid JSON ({exc})") from exc
    if not isinstance(data, dict):
        raise NocsFormatError(f"{path}: expected an object with K, width, height")
    try:
        return Intrinsics.from_dict(data)
    except ValueError as exc:
        raise NocsFormatError(f"{path}: {exc}") from exc


def list_file(root: str | os.PathLike, split: str) -> str:
    """Path of the list file of ``split`` (``<root>/<split>_list.txt``)."""
    return os.path.join(os.fspath(root), f"{split}_list.txt")


def write_list(path: str | os.PathLike, prefixes: Iterable[str]) -> None:
    """Write a list file: one root-relative image prefix per line (``train/00000/0000``)."""
    lines = [str(p).replace(os.sep, "/") for p in prefixes]
    atomic_write_text(path, "".join(line + "\n" for line in lines))


def read_list(path: str | os.PathLike) -> list[str]:
    """Image prefixes of a list file (blank lines ignored)."""
    with open(path, encoding="utf-8") as handle:
        return [line.strip() for line in handle if line.strip()]


# --------------------------------------------------------------------------------------
# meta.txt
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class MetaRow:
    """One ``_meta.txt`` line: mask ``inst_id``, 1-based ``cls_id`` (0 = distractor) and model name."""

    inst_id: int
    cls_id: int
    model_name: str
    synset: str | None = None  # CAMERA lines carry the ShapeNet synset before the model id


def write_meta(path: str | os.PathLike, rows: Sequence[MetaRow]) -> None:
    """Write ``_meta.txt`` in the REAL form ``inst_id cls_id model_name`` (CAMERA form if a synset is set)."""
    lines = []
    for row in rows:
        if " " in row.model_name or not row.model_name:
            raise ValueError(f"model name {row.model_name!r} must be non-empty and contain no spaces")
        if not 0 <= int(row.inst_id) < BACKGROUND_ID:
            raise ValueError(f"instance id {row.inst_id} must be in 0..{BACKGROUND_ID - 1} (255 is background)")
        middle = f" {row.synset}" if row.synset else ""
        lines.append(f"{int(row.inst_id)} {int(row.cls_id)}{middle} {row.model_name}\n")
    atomic_write_text(path, "".join(lines))


def read_meta(path: str | os.PathLike) -> list[MetaRow]:
    """Parse ``_meta.txt`` (REAL 3-column or CAMERA 4-column lines)."""
    rows = []
    with open(path, encoding="utf-8") as handle:
        for number, line in enumerate(handle, 1):
            parts = line.split()
            if not parts:
                continue
            if len(parts) not in (3, 4):
                raise NocsFormatError(f"{path}:{number}: expected 'inst_id cls_id model' or "
                                      f"'inst_id cls_id synset model', got {line.strip()!r}")
            try:
                inst_id, cls_id = int(parts[0]), int(parts[1])
            except ValueError as exc:
                raise NocsFormatError(f"{path}:{number}: instance and class ids must be integers") from exc
            if len(parts) == 3:
                rows.append(MetaRow(inst_id, cls_id, parts[2]))
            else:
                rows.append(MetaRow(inst_id, cls_id, parts[3], synset=parts[2]))
    return rows


# --------------------------------------------------------------------------------------
# label.pkl
# --------------------------------------------------------------------------------------
def make_label(class_ids: Sequence[int], instance_ids: Sequence[int], model_list: Sequence[str],
               bboxes: np.ndarray, scales: np.ndarray, rotations: np.ndarray, translations: np.ndarray,
               handle_visibility: Sequence[int] | None = None, sizes: np.ndarray | None = None) -> dict:
    """Build a label dict with the NOCS field names and dtypes.

    * ``class_ids`` 1..6, ``instance_ids`` the mask values, ``model_list`` model names.
    * ``bboxes`` (N, 4) int32 ``[y1, x1, y2, x2]`` (x2, y2 exclusive).
    * ``scales`` (N,) float32: NOCS → camera scale d (metres, box diagonal).
    * ``rotations`` (N, 3, 3) and ``translations`` (N, 3) float32 (metres, OpenCV camera frame).
    * ``size`` (N, 3) float32: normalised box extents (unit diagonal); ``poses`` (N, 4, 4) float32 sRT;
      ``handle_visibility`` (N,) int32 (1 for non-mugs).
    """
    n = len(class_ids)
    if not (len(instance_ids) == len(model_list) == n):
        raise ValueError("class_ids, instance_ids and model_list must have one entry per instance")
    rotations = np.asarray(rotations, dtype=np.float32).reshape(n, 3, 3)
    translations = np.asarray(translations, dtype=np.float32).reshape(n, 3)
    scales = np.asarray(scales, dtype=np.float32).reshape(n)
    poses = np.zeros((n, 4, 4), dtype=np.float32)
    poses[:, :3, :3] = scales[:, None, None] * rotations
    poses[:, :3, 3] = translations
    poses[:, 3, 3] = 1.0
    label = {
        "class_ids": [int(c) for c in class_ids],
        "bboxes": np.asarray(bboxes, dtype=np.int32).reshape(n, 4),
        "scales": scales,
        "rotations": rotations,
        "translations": translations,
        "instance_ids": [int(i) for i in instance_ids],
        "model_list": [str(m) for m in model_list],
        "size": (np.zeros((n, 3), dtype=np.float32) if sizes is None
                 else np.asarray(sizes, dtype=np.float32).reshape(n, 3)),
        "poses": poses,
        "handle_visibility": np.asarray([1] * n if handle_visibility is None else handle_visibility,
                                        dtype=np.int32).reshape(n),
    }
    return label


def check_label(label: dict, source: str = "label") -> None:
    """Raise :class:`NocsFormatError` when ``label`` lacks a field or has inconsistent lengths."""
    missing = [f for f in TRAIN_LABEL_FIELDS if f not in label]
    if missing:
        raise NocsFormatError(f"{source}: missing field(s) {', '.join(missing)}")
    n = len(label["class_ids"])
    for name in TRAIN_LABEL_FIELDS + TEST_LABEL_FIELDS:
        if name in label and len(label[name]) != n:
            raise NocsFormatError(f"{source}: field {name!r} has {len(label[name])} entries, class_ids has {n}")


def label_bytes(label: dict) -> bytes:
    """The exact bytes written for ``label`` (deterministic pickle)."""
    check_label(label)
    return pickle.dumps(label, protocol=PICKLE_PROTOCOL)


def write_label(path: str | os.PathLike, label: dict) -> None:
    """Write ``_label.pkl`` atomically."""
    atomic_write_bytes(path, label_bytes(label))


def read_label(path: str | os.PathLike) -> dict:
    """Read a ``_label.pkl`` (ours or the official NOCS/SPD ones).

    Read with the restricted unpickler of :mod:`.safe_pickle` (plain containers and numpy
    arrays only), so a crafted label file cannot run code; :class:`NocsFormatError` names the file.
    """
    try:
        label = load_pickle(path, "NOCS _label.pkl")
    except UnsafePickleError as exc:
        raise NocsFormatError(str(exc)) from exc
    if not isinstance(label, dict):
        raise NocsFormatError(f"{path}: expected a dict, got {type(label).__name__}")
    check_label(label, os.fspath(path))
    return label


# --------------------------------------------------------------------------------------
# obj_models/mug_meta.pkl (SPD mug re-centring)
# --------------------------------------------------------------------------------------
def mug_meta_path(root: str | os.PathLike) -> str:
    return os.path.join(os.fspath(root), "obj_models", "mug_meta.pkl")


def write_mug_meta(path: str | os.PathLike, meta: dict[str, tuple[np.ndarray, float]]) -> None:
    """Write ``mug_meta.pkl``: model name → ``[T0 (3,), s0]``."""
    data = {str(k): [np.asarray(v[0], dtype=np.float64).reshape(3), float(v[1])] for k, v in sorted(meta.items())}
    atomic_write_bytes(path, pickle.dumps(data, protocol=PICKLE_PROTOCOL))


def read_mug_meta(path: str | os.PathLike) -> dict[str, tuple[np.ndarray, float]]:
    """Read ``mug_meta.pkl``; a missing file gives an empty dict (no re-centring)."""
    if not os.path.exists(path):
        return {}
    try:
        data = load_pickle(path, "mug_meta.pkl")
    except UnsafePickleError as exc:
        raise NocsFormatError(str(exc)) from exc
    return {k: (np.asarray(v[0], dtype=np.float64).reshape(3), float(v[1])) for k, v in data.items()}


def recentre_mug_nocs(nocs: np.ndarray, T0: np.ndarray, s0: float) -> np.ndarray:
    """SPD mug re-centring of NOCS coordinates: ``x ← s0·(x + T0)``."""
    return float(s0) * (np.asarray(nocs, dtype=np.float64) + np.asarray(T0, dtype=np.float64))


def recentre_mug_pose(R: np.ndarray, t: np.ndarray, scale: float, T0: np.ndarray, s0: float
                      ) -> tuple[np.ndarray, float]:
    """Pose of the re-centred frame: ``t' = t − scale·R·T0`` and ``scale' = scale/s0`` (R unchanged)."""
    t_new = np.asarray(t, dtype=np.float64) - float(scale) * np.asarray(R, dtype=np.float64) @ np.asarray(T0)
    return t_new, float(scale) / float(s0)


# --------------------------------------------------------------------------------------
# Images (cv2 imported lazily)
# --------------------------------------------------------------------------------------
def _cv2():
    import cv2  # noqa: PLC0415 - lazy on purpose (Blender's Python has no cv2)

    return cv2


def encode_png(image: np.ndarray, compression: int = 3) -> bytes:
    """PNG bytes of an (H, W) or (H, W, C) uint8/uint16 array **as stored** (BGR order for colour)."""
    cv2 = _cv2()
    ok, buffer = cv2.imencode(".png", np.ascontiguousarray(image), [cv2.IMWRITE_PNG_COMPRESSION, int(compression)])
    if not ok:
        raise RuntimeError("OpenCV could not encode the PNG")
    return buffer.tobytes()


def _read(path: str | os.PathLike, flags: int) -> np.ndarray:
    cv2 = _cv2()
    image = cv2.imread(os.fspath(path), flags)
    if image is None:
        raise FileNotFoundError(f"cannot read image {os.fspath(path)!r} (missing or not an image)")
    return image


def write_color(path: str | os.PathLike, rgb: np.ndarray, compression: int = 3) -> None:
    """Write an (H, W, 3) uint8 RGB image as ``_color.png``."""
    atomic_write_bytes(path, encode_png(np.asarray(rgb, dtype=np.uint8)[..., ::-1], compression))


def read_color(path: str | os.PathLike) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    cv2 = _cv2()
    return _read(path, cv2.IMREAD_COLOR)[..., ::-1].copy()


def write_coord(path: str | os.PathLike, nocs: np.ndarray, mask: np.ndarray | None = None,
                compression: int = 3) -> None:
    """Write (H, W, 3) NOCS in [-0.5, 0.5] (zero outside ``mask``) as ``_coord.png`` (z flipped, 8 bit)."""
    rgb = encode_coord_png(nocs, mask)
    atomic_write_bytes(path, encode_png(rgb[..., ::-1], compression))


def read_coord_rgb(path: str | os.PathLike) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a ``_coord.png`` as stored (0 = background)."""
    cv2 = _cv2()
    return _read(path, cv2.IMREAD_COLOR)[..., ::-1].copy()


def read_coord(path: str | os.PathLike) -> np.ndarray:
    """(H, W, 3) float NOCS in [-0.5, 0.5], decoded as the NOCS loaders do (background pixels are meaningless)."""
    return decode_coord_png(read_coord_rgb(path))


def write_mask(path: str | os.PathLike, mask: np.ndarray, compression: int = 3) -> None:
    """Write an (H, W) uint8 instance-id mask (255 = background) as a one-channel PNG."""
    mask = np.asarray(mask)
    if mask.ndim != 2:
        raise ValueError(f"mask must be (H, W), got shape {mask.shape}")
    atomic_write_bytes(path, encode_png(mask.astype(np.uint8), compression))


def read_mask(path: str | os.PathLike) -> np.ndarray:
    """(H, W) uint8 instance ids; for 3-channel files channel 2 (as the NOCS loaders read it)."""
    cv2 = _cv2()
    image = _read(path, cv2.IMREAD_UNCHANGED)
    if image.ndim == 3:
        image = image[..., 2]
    return image.astype(np.uint8)


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """z-depth in metres (0 / inf / nan = none) → uint16 millimetres, rounded, 0 = no depth."""
    depth = np.asarray(depth_m, dtype=np.float64)
    valid = np.isfinite(depth) & (depth > 0)
    mm = np.where(valid, np.rint(depth * 1000.0), 0.0)
    if mm.max(initial=0) > 65535:
        raise ValueError(f"depth {mm.max() / 1000:.1f} m exceeds the uint16 millimetre range (65.5 m)")
    return mm.astype(np.uint16)


def write_depth(path: str | os.PathLike, depth_m: np.ndarray, compression: int = 3) -> None:
    """Write (H, W) z-depth in metres as REAL-style uint16 millimetres."""
    atomic_write_bytes(path, encode_png(depth_to_mm(depth_m), compression))


def read_depth(path: str | os.PathLike) -> np.ndarray:
    """(H, W) float64 z-depth in metres (0 = none). Reads REAL uint16 mm and the CAMERA 3-channel encoding."""
    cv2 = _cv2()
    image = _read(path, cv2.IMREAD_UNCHANGED)
    if image.ndim == 3:  # CAMERA: depth = G·256 + B (cv2 channels 1 and 2), 32001 = none
        raw = image[..., 1].astype(np.int64) * 256 + image[..., 2].astype(np.int64)
        raw[raw == 32001] = 0
    elif image.dtype == np.uint16:
        raw = image.astype(np.int64)
    else:
        raise NocsFormatError(f"{os.fspath(path)}: depth must be uint16 (REAL) or 3-channel (CAMERA), "
                              f"got {image.dtype} with {image.ndim} dims")
    return raw.astype(np.float64) / 1000.0


# --------------------------------------------------------------------------------------
# One image
# --------------------------------------------------------------------------------------
@dataclass
class NocsImage:
    """All files of one image prefix (arrays as described in the module docstring)."""

    prefix: str
    color: np.ndarray
    coord: np.ndarray          # float NOCS in [-0.5, 0.5]³ (decoded, z flip undone)
    mask: np.ndarray           # (H, W) uint8, 255 = background
    depth: np.ndarray | None   # (H, W) metres, None if the file is absent
    meta: list[MetaRow]
    label: dict | None = field(default=None)

    def instance_mask(self, inst_id: int) -> np.ndarray:
        """Boolean (H, W) mask of one instance."""
        return self.mask == int(inst_id)


def load_image(prefix: str | os.PathLike, with_depth: bool = True, with_label: bool = True) -> NocsImage:
    """Read the files of one image prefix (depth and label optional if absent)."""
    files = image_files(prefix)
    depth = read_depth(files["depth"]) if with_depth and os.path.exists(files["depth"]) else None
    label = read_label(files["label"]) if with_label and os.path.exists(files["label"]) else None
    return NocsImage(os.fspath(prefix), read_color(color_file(prefix)), read_coord(files["coord"]),
                     read_mask(files["mask"]), depth, read_meta(files["meta"]), label)


def dataset_prefixes(root: str | os.PathLike, split: str) -> list[str]:
    """Absolute image prefixes of ``split`` from its list file."""
    root = Path(root)
    path = list_file(root, split)
    if not os.path.exists(path):
        raise FileNotFoundError(f"{root} has no {split}_list.txt (is it a NOCS-layout dataset root?)")
    return [str(root / line) for line in read_list(path)]
