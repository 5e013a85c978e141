"""Training/evaluation samples from NOCS-layout datasets (CAMERA25, REAL275, our generated data).

One **sample** is one object instance of one image, cut into the network's inputs and targets
(docs/training.md lists every key).  Reading goes through :mod:`lapose.formats.nocs_dataset`
(the owner of the file layout); cropping through :mod:`lapose.data.crop`.

Sources (:class:`SourceSpec`) are folders holding ``<split>_list.txt``:

* our generated data (``camera.json`` at the root gives the intrinsics);
* an official ``CAMERA`` folder (``_meta.txt`` with 4 columns, CAMERA25 intrinsics, 3-channel depth);
* an official ``Real`` folder (3 columns, REAL275 intrinsics, ``mug_handle.pkl`` for handle visibility).

``obj_models/`` (``mug_meta.pkl``, 1024-point model files) is looked up in the source folder and
in its parent (the official ``dataset_dir``).  Several sources are mixed at chosen weights by
:class:`MixedSampler` (the paper's CAMERA:Real = 3:1), which gives every source its exact share
of each epoch however small it is (the official sampler's ratio drifts for small Real sets).

Randomness: every random choice of a sample (DZI, colour, mask noise, model points) comes from
``numpy.random.default_rng([seed, epoch, index])``, so it does not depend on the DataLoader
worker that draws it, and differs between epochs (call :meth:`NocsInstanceDataset.set_epoch`).
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np

from lapose.categories import category, is_symmetric
from lapose.formats import nocs_dataset as nd
from lapose.formats.safe_pickle import load_pickle
from lapose.geometry.camera import CAMERA25, REAL275, Intrinsics

from .augment import ColorAugConfig, color_augment, mask_boundary_noise
from .crop import IMAGENET_MEAN, IMAGENET_STD, CropBox, crop_and_resize, crop_coord_2d, dzi_crop, inference_crop

logger = logging.getLogger("lapose.data")

#: Instances with fewer visible pixels than this (in the stored frame) are not used for training.
MIN_VISIBLE_PIXELS = 16


# ------------------------------------------------------------------------------------------
# Configuration
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SourceSpec:
    """One NOCS-layout folder and split.

    ``kind``: ``auto`` (camera.json → ``synth``, else 4-column meta → ``camera``, else ``real``),
    or one of ``synth``, ``camera``, ``real``.  ``frame_size`` (W, H): resample every frame to this
    size before cropping (intrinsics, boxes and masks follow); None keeps the stored size.
    ``weight``: relative share of this source in a mixed epoch.
    """

    root: str
    split: str = "train"
    weight: float = 1.0
    kind: str = "auto"
    frame_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("auto", "synth", "camera", "real"):
            raise ValueError(f"source kind must be auto, synth, camera or real, got {self.kind!r}")
        if not self.weight > 0:
            raise ValueError(f"source weight must be > 0, got {self.weight}")


@dataclass(frozen=True)
class SampleConfig:
    """What one sample holds and how it is cut.

    Sizes in pixels: ``conv_size`` / ``dino_size`` RGB crops (None: not produced), ``out_res`` the
    NOCS/mask/C2D maps, ``scale_size`` the scale net's crop and full-frame inputs (None: not
    produced).  ``train``: DZI, colour augmentation and mask noise on; otherwise the deterministic
    test crop and no augmentation.  ``n_points``: model points per sample (point-matching loss).
    """

    conv_size: int | None = 128
    dino_size: int | None = 224
    out_res: int = 32
    scale_size: int | None = None
    train: bool = True
    augment: bool = True
    color: ColorAugConfig = field(default_factory=ColorAugConfig)
    mask_noise_prob: float = 0.5
    n_points: int = 256
    scale_agnostic: bool = True

    @classmethod
    def for_model(cls, config, train: bool = True, scale_size: int | None = None, **changes) -> "SampleConfig":
        """The sample sizes a :class:`lapose.model.config.ModelConfig` needs."""
        return cls(conv_size=config.conv.img_size if config.uses_conv else None,
                   dino_size=config.dino.img_size if config.uses_dino else None, out_res=config.out_res,
                   scale_size=scale_size, train=train, scale_agnostic=config.scale_agnostic, **changes)


# ------------------------------------------------------------------------------------------
# Sources: list of images and instances
# ------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class InstanceRef:
    """Index entry: ``source`` and ``image`` numbers and the instance's row in the label."""

    source: int
    image: int
    row: int


def _find_obj_models(root: Path) -> Path | None:
    for folder in (root / "obj_models", root.parent / "obj_models"):
        if folder.is_dir():
            return folder
    return None


def _detect_kind(root: Path, first_prefix: str | None) -> str:
    if (root / nd.CAMERA_FILE).exists():
        return "synth"
    if first_prefix is not None and os.path.exists(first_prefix + "_meta.txt"):
        rows = nd.read_meta(first_prefix + "_meta.txt")
        if rows and rows[0].synset is not None:
            return "camera"
    return "real"


class NocsSource:
    """One NOCS-layout folder/split: image prefixes, labels, intrinsics, mug metadata, model points."""

    def __init__(self, spec: SourceSpec) -> None:
        self.spec = spec
        root = Path(spec.root)
        if not root.is_dir():
            raise FileNotFoundError(f"dataset folder {spec.root!r} does not exist")
        self.root = root
        self.prefixes = nd.dataset_prefixes(root, spec.split)
        if not self.prefixes:
            raise ValueError(f"{root}/{spec.split}_list.txt lists no images")
        self.kind = spec.kind if spec.kind != "auto" else _detect_kind(root, self.prefixes[0])
        if self.kind == "synth":
            self.intrinsics = nd.read_camera(root)
        else:
            self.intrinsics = CAMERA25 if self.kind == "camera" else REAL275
        obj_models = _find_obj_models(root)
        self.mug_meta = nd.read_mug_meta(obj_models / "mug_meta.pkl") if obj_models else {}
        self.model_points = self._read_model_points(obj_models)
        self.handle_table = self._read_handle_table()
        # Per-image intrinsics (``<prefix>_camera.json``, the generator's intrinsics variety) override the root's.
        self.image_intrinsics: list[Intrinsics] = []
        self.labels: list[dict | None] = []
        for prefix in self.prefixes:
            intrinsics = nd.read_image_camera(prefix, self.intrinsics)
            if (intrinsics.width, intrinsics.height) != (self.intrinsics.width, self.intrinsics.height):
                raise nd.NocsFormatError(f"{prefix}{nd.IMAGE_CAMERA_SUFFIX}: image size {intrinsics.width}x"
                                         f"{intrinsics.height} differs from the dataset's "
                                         f"{self.intrinsics.width}x{self.intrinsics.height}")
            self.image_intrinsics.append(intrinsics)
            path = prefix + "_label.pkl"
            try:
                self.labels.append(nd.read_label(path))
            except (FileNotFoundError, nd.NocsFormatError) as exc:
                logger.warning("skipping %s: %s", prefix, exc)
                self.labels.append(None)

    # -- helpers --------------------------------------------------------------------------
    def _read_model_points(self, folder: Path | None) -> dict[str, np.ndarray]:
        points: dict[str, np.ndarray] = {}
        if folder is None:
            return points
        names = {"synth": [f"synth_{self.spec.split}.pkl"], "camera": ["camera_train.pkl", "camera_val.pkl"],
                 "real": ["real_train.pkl", "real_test.pkl"]}[self.kind]
        for name in names:
            path = folder / name
            if path.exists():
                data = load_pickle(path, "model points pickle")
                points.update({str(k): np.asarray(v, np.float32).reshape(-1, 3) for k, v in data.items()})
        return points

    def _read_handle_table(self) -> dict:
        path = self.root / "mug_handle.pkl"
        if self.kind != "real" or not path.exists():
            return {}
        return load_pickle(path, "mug_handle.pkl")

    def handle_visible(self, image: int, row: int) -> bool:
        """Whether a mug's handle is visible (1 for every other category and for CAMERA mugs)."""
        label = self.labels[image]
        if "handle_visibility" in label:
            return bool(int(np.asarray(label["handle_visibility"]).reshape(-1)[row]))
        if self.handle_table:
            # official Real/train: mug_handle.pkl['scene_k_res'][int(image id)]
            parts = Path(self.prefixes[image]).parts
            scene, img_id = parts[-2], parts[-1]
            table = self.handle_table.get(f"{scene}_res")
            if table is not None:
                try:
                    return bool(int(table[int(img_id)]))
                except (KeyError, IndexError, ValueError):
                    pass
        return True

    def frame_scale(self) -> float:
        """Resampling factor of stored frames (1 when ``frame_size`` is None or equal)."""
        if self.spec.frame_size is None:
            return 1.0
        w, h = self.spec.frame_size
        sx, sy = w / self.intrinsics.width, h / self.intrinsics.height
        if abs(sx - sy) > 1e-6:
            raise ValueError(f"frame_size {w}x{h} changes the aspect ratio of the stored "
                             f"{self.intrinsics.width}x{self.intrinsics.height} frames")
        return float(sx)

    def instance_refs(self, source_index: int) -> list[InstanceRef]:
        """Every labelled instance of every readable image."""
        refs = []
        for image, label in enumerate(self.labels):
            if label is None:
                continue
            bboxes = np.asarray(label["bboxes"]).reshape(-1, 4)
            for row, cls in enumerate(label["class_ids"]):
                y1, x1, y2, x2 = bboxes[row]
                if 1 <= int(cls) <= 6 and y2 > y1 and x2 > x1:
                    refs.append(InstanceRef(source_index, image, row))
        return refs


# ------------------------------------------------------------------------------------------
# Frames
# ------------------------------------------------------------------------------------------
@dataclass
class Frame:
    """One image, resampled to the source's ``frame_size``: RGB (H, W, 3) uint8, NOCS (H, W, 3)
    float32 in [−½, ½]³, instance-id mask (H, W) uint8, intrinsics, and its label."""

    prefix: str
    rgb: np.ndarray
    nocs: np.ndarray
    mask: np.ndarray
    intrinsics: Intrinsics
    label: dict
    scale: float = 1.0


def scaled_intrinsics(intr: Intrinsics, s: float) -> Intrinsics:
    """Intrinsics of the frame resampled by ``s`` (pixel centres at integers: c' = (c + ½)·s − ½)."""
    if s == 1.0:
        return intr
    return Intrinsics(intr.fx * s, intr.fy * s, (intr.cx + 0.5) * s - 0.5, (intr.cy + 0.5) * s - 0.5,
                      int(round(intr.width * s)), int(round(intr.height * s)))


def load_frame(source: NocsSource, image: int) -> Frame:
    """Read colour, NOCS and mask of one image of ``source``.

    The arrays stay at the stored resolution; ``scale`` and ``intrinsics`` describe the
    (virtual) resampled frame of the source's ``frame_size``: crops are cut in that frame's
    pixel coordinates (:func:`frame_crop`), which equals resampling first, without its cost.
    """
    prefix = source.prefixes[image]
    files = nd.image_files(prefix)
    rgb = nd.read_color(nd.color_file(prefix))
    nocs = nd.read_coord(files["coord"]).astype(np.float32)
    mask = nd.read_mask(files["mask"])
    if (rgb.shape[1], rgb.shape[0]) != (source.intrinsics.width, source.intrinsics.height):
        raise nd.NocsFormatError(f"{prefix}: image is {rgb.shape[1]}x{rgb.shape[0]} but the source's intrinsics "
                                 f"are for {source.intrinsics.width}x{source.intrinsics.height}")
    s = source.frame_scale()
    return Frame(prefix, rgb, nocs, mask, scaled_intrinsics(source.image_intrinsics[image], s),
                 source.labels[image], s)


def frame_crop(image: np.ndarray, scale: float, center: tuple[float, float], size: float, out_size: int) -> np.ndarray:
    """:func:`crop_and_resize` of a square given in the frame resampled by ``scale`` (nearest)."""
    if scale == 1.0:
        return crop_and_resize(image, center, size, out_size)
    stored_center = ((center[0] + 0.5) / scale - 0.5, (center[1] + 0.5) / scale - 0.5)
    return crop_and_resize(image, stored_center, size / scale, out_size)


# ------------------------------------------------------------------------------------------
# One sample
# ------------------------------------------------------------------------------------------
def normalise_rgb(crop: np.ndarray) -> np.ndarray:
    """(S, S, 3) uint8 → (3, S, S) float32, ImageNet-normalised."""
    x = crop.astype(np.float32) / 255.0
    return np.ascontiguousarray(((x - IMAGENET_MEAN) / IMAGENET_STD).transpose(2, 0, 1))


def fs_net_size(points: np.ndarray) -> np.ndarray:
    """FS-Net-style extents of NOCS points (N, 3): (2·max|x|, range y, range z) — the official size target."""
    p = np.asarray(points, np.float64)
    return np.array([2 * np.abs(p[:, 0]).max(), p[:, 1].max() - p[:, 1].min(), p[:, 2].max() - p[:, 2].min()])


class SampleError(ValueError):
    """A sample cannot be built (empty mask, unreadable file); the dataset then takes the next one."""


def make_sample(frame: Frame, row: int, config: SampleConfig, rng: np.random.Generator | None,
                source: NocsSource | None = None, handle_visible: bool | None = None) -> dict:
    """Inputs and targets of instance ``row`` of ``frame`` (docs/training.md lists the keys).

    ``rng`` is required when ``config.train`` (DZI) or augmentation is on; the test crop and no
    augmentation are used otherwise.  Poses: OpenCV camera frame; ``t`` is t/d (metres when
    ``config.scale_agnostic`` is False); ``size`` the box extents over d (metres likewise).
    """
    label = frame.label
    cls = int(label["class_ids"][row])
    cat = category(cls)
    inst_id = int(label["instance_ids"][row])
    w, h = frame.intrinsics.width, frame.intrinsics.height   # the (virtual) resampled frame
    inst_mask = frame.mask == inst_id
    if inst_mask.sum() < MIN_VISIBLE_PIXELS:
        raise SampleError(f"{frame.prefix}: instance {inst_id} has {int(inst_mask.sum())} visible pixels")
    bbox = np.asarray(label["bboxes"], np.float64).reshape(-1, 4)[row] * frame.scale
    augment = config.augment and rng is not None
    if config.train and rng is None:
        raise ValueError("make_sample: a training sample (DZI) needs an rng")
    crop: CropBox = dzi_crop(bbox, w, h, rng) if config.train else inference_crop(bbox, w, h)

    rgb = color_augment(frame.rgb, rng, config.color) if augment else frame.rgb
    nocs = np.where(inst_mask[..., None], frame.nocs, 0.0).astype(np.float32)
    model_name = str(label["model_list"][row])
    if cat.name == "mug" and source is not None and model_name in source.mug_meta:
        T0, s0 = source.mug_meta[model_name]
        nocs = np.where(inst_mask[..., None], nd.recentre_mug_nocs(nocs, T0, s0), 0.0).astype(np.float32)

    r = config.out_res
    sample: dict = {}
    if config.conv_size:
        sample["rgb_conv"] = normalise_rgb(frame_crop(rgb, frame.scale, crop.center, crop.size, config.conv_size))
    if config.dino_size:
        sample["rgb_dino"] = normalise_rgb(frame_crop(rgb, frame.scale, crop.center, crop.size, config.dino_size))
    sample["coord2d"] = np.ascontiguousarray(crop_coord_2d(w, h, crop.center, crop.size, r).transpose(2, 0, 1))
    # Network mask input: boundary noise at the conv crop's resolution, then nearest to r (official order).
    mask_side = config.conv_size or r
    mask_in = frame_crop(inst_mask, frame.scale, crop.center, crop.size, mask_side).astype(np.float32)
    if augment:
        mask_in = mask_boundary_noise(mask_in, rng, config.mask_noise_prob)
    if mask_side != r:
        mask_in = cv2.resize(mask_in, (r, r), interpolation=cv2.INTER_NEAREST)
    sample["mask"] = mask_in[None].astype(np.float32)
    mask_gt = frame_crop(inst_mask, frame.scale, crop.center, crop.size, r).astype(np.float32)
    sample["mask_gt"] = mask_gt[None]
    sample["nocs"] = np.ascontiguousarray(frame_crop(nocs, frame.scale, crop.center, crop.size, r).transpose(2, 0, 1)
                                          * mask_gt[None])

    R = np.asarray(label["rotations"], np.float64).reshape(-1, 3, 3)[row]
    t = np.asarray(label["translations"], np.float64).reshape(-1, 3)[row]
    d = float(np.asarray(label["scales"], np.float64).reshape(-1)[row])
    # Size target (unit-diagonal extents): the label's, else FS-Net-style from the model points,
    # else from the visible NOCS pixels.
    size_norm = None
    if "size" in label:
        s = np.asarray(label["size"], np.float64).reshape(-1, 3)[row]
        if np.all(s > 0):
            size_norm = s
    points_all = source.model_points.get(model_name) if source is not None else None
    if size_norm is None and points_all is not None:
        size_norm = fs_net_size(points_all)
    visible = nocs[inst_mask]
    if size_norm is None:
        size_norm = 2 * np.abs(visible).max(axis=0)
    # Model points for the point-matching loss: the model file's, else visible NOCS pixels.
    pool = points_all if points_all is not None and len(points_all) else visible
    pick = (rng.integers(0, len(pool), config.n_points) if rng is not None
            else np.linspace(0, len(pool) - 1, config.n_points).astype(np.int64))
    sample["points"] = np.asarray(pool[pick], np.float32)

    if handle_visible is None:
        handle_visible = True
    sym = is_symmetric(cat.name, handle_visible)
    scale = 1.0 if not config.scale_agnostic else d
    sample.update(
        R=R.astype(np.float32), t=(t / scale).astype(np.float32), size=(size_norm * d / scale).astype(np.float32),
        size_norm=np.asarray(size_norm, np.float32),
        d=np.float32(d), symmetric=np.bool_(sym), handle_visible=np.bool_(handle_visible),
        cat_index=np.int64(cat.index), class_id=np.int64(cls),
        crop_center=np.asarray(crop.center, np.float32), crop_size=np.float32(crop.size),
        box_wh=np.asarray(crop.box_wh, np.float32), K=frame.intrinsics.K.astype(np.float32),
    )
    if config.scale_size:
        s = config.scale_size
        sample["scale_crop"] = normalise_rgb(frame_crop(rgb, frame.scale, crop.center, crop.size, s))
        sample["scale_full"] = normalise_rgb(cv2.resize(rgb, (s, s), interpolation=cv2.INTER_LINEAR))
    return sample


# ------------------------------------------------------------------------------------------
# Datasets and the mixing sampler
# ------------------------------------------------------------------------------------------
class NocsInstanceDataset:
    """Map-style dataset of per-instance samples from one or several sources (torch-compatible).

    ``len`` is the total number of instances; :attr:`source_lengths` the per-source counts
    (global index = source offset + local index).  A sample that cannot be built (missing file,
    instance not visible) is replaced by the next index of the same source.
    """

    def __init__(self, sources: Sequence[SourceSpec | NocsSource], config: SampleConfig, seed: int = 0) -> None:
        if not sources:
            raise ValueError("NocsInstanceDataset needs at least one source")
        self.sources = [s if isinstance(s, NocsSource) else NocsSource(s) for s in sources]
        self.config = config
        self.seed = int(seed)
        self.epoch = 0
        self.refs: list[InstanceRef] = []
        self.source_lengths: list[int] = []
        for i, source in enumerate(self.sources):
            refs = source.instance_refs(i)
            if not refs:
                raise ValueError(f"{source.root} ({source.spec.split}) has no labelled instances")
            self.refs.extend(refs)
            self.source_lengths.append(len(refs))
        self.offsets = np.concatenate([[0], np.cumsum(self.source_lengths)[:-1]]).astype(np.int64)

    def __len__(self) -> int:
        return len(self.refs)

    def class_ids(self) -> np.ndarray:
        """NOCS class id (1..6) of every instance, by global index."""
        return np.array([int(self.sources[r.source].labels[r.image]["class_ids"][r.row]) for r in self.refs],
                        np.int64)

    def set_epoch(self, epoch: int) -> None:
        """Change the augmentation stream (DataLoader workers copy the dataset at each new iterator)."""
        self.epoch = int(epoch)

    def rng(self, index: int, epoch: int | None = None) -> np.random.Generator:
        return np.random.default_rng([self.seed, self.epoch if epoch is None else int(epoch), int(index)])

    def sample(self, index: int, epoch: int | None = None) -> dict:
        """Sample ``index`` of ``epoch`` (default: the epoch of :meth:`set_epoch`)."""
        ref = self.refs[index]
        source = self.sources[ref.source]
        frame = load_frame(source, ref.image)
        rng = self.rng(index, epoch) if (self.config.train or self.config.augment) else None
        out = make_sample(frame, ref.row, self.config, rng, source, source.handle_visible(ref.image, ref.row))
        out["index"] = np.int64(index)
        return out

    def __getitem__(self, key: int | tuple[int, int]) -> dict:
        """Sample of a global index, or of an ``(epoch, index)`` pair (:class:`EpochTaggedSampler`:
        the epoch then travels with the index, so persistent DataLoader workers need no re-spawn)."""
        epoch, index = (int(key[0]), int(key[1])) if isinstance(key, tuple) else (None, int(key))
        ref = self.refs[index]
        start, count = int(self.offsets[ref.source]), self.source_lengths[ref.source]
        local = index - start
        last_error: Exception | None = None
        for attempt in range(min(count, 16)):
            candidate = start + (local + attempt) % count
            try:
                return self.sample(candidate, epoch)
            except (SampleError, FileNotFoundError, nd.NocsFormatError) as exc:
                last_error = exc
                logger.debug("sample %d skipped: %s", candidate, exc)
        raise SampleError(f"no usable sample near index {index}: {last_error}")


class EpochTaggedSampler:
    """Yields ``(epoch, index)`` pairs of ``base`` (a :class:`MixedSampler`) at its current epoch.

    The DataLoader calls ``iter`` in the main process at every epoch, so worker processes kept
    alive across epochs still build each epoch's own augmentation (the dataset's rng takes the
    epoch from the key, not from the worker's stale copy of :meth:`NocsInstanceDataset.set_epoch`)."""

    def __init__(self, base: "MixedSampler") -> None:
        self.base = base

    def __iter__(self) -> Iterator[tuple[int, int]]:
        epoch = self.base.epoch
        return iter([(epoch, int(i)) for i in self.base.indices()])

    def __len__(self) -> int:
        return len(self.base)


class MixedSampler:
    """Epochs of ``samples_per_epoch`` global indices with each source's exact share.

    Source i gets round(E·wᵢ/Σw) indices, drawn by walking through fresh random permutations of
    its instances (small sources repeat, large ones are subsampled), and the union is shuffled.
    With ``instance_weights`` (one positive weight per global index, e.g. from per-category
    weights) a source's indices are drawn with replacement in proportion to them instead; the
    sources' shares stay exact.  Deterministic in (seed, epoch): :meth:`set_epoch` before each epoch.
    """

    def __init__(self, source_lengths: Sequence[int], weights: Sequence[float], samples_per_epoch: int,
                 seed: int = 0, instance_weights: np.ndarray | None = None) -> None:
        if len(source_lengths) != len(weights) or not source_lengths:
            raise ValueError(f"{len(weights)} mixing weights for {len(source_lengths)} sources")
        if any(w <= 0 for w in weights) or any(n <= 0 for n in source_lengths):
            raise ValueError("mixing weights and source sizes must be positive")
        if samples_per_epoch < 1:
            raise ValueError(f"samples_per_epoch must be >= 1, got {samples_per_epoch}")
        self.lengths = [int(n) for n in source_lengths]
        self.weights = np.asarray(weights, np.float64) / float(np.sum(weights))
        self.samples_per_epoch = int(samples_per_epoch)
        self.seed = int(seed)
        self.epoch = 0
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)[:-1]]).astype(np.int64)
        self.instance_weights = None
        if instance_weights is not None:
            w = np.asarray(instance_weights, np.float64)
            if w.shape != (sum(self.lengths),) or not np.all(np.isfinite(w)) or np.any(w <= 0):
                raise ValueError(f"instance_weights must be {sum(self.lengths)} positive finite numbers "
                                 f"(one per instance), got shape {w.shape}")
            self.instance_weights = w

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def counts(self) -> list[int]:
        """Samples per source in one epoch (they sum to ``samples_per_epoch``)."""
        raw = self.weights * self.samples_per_epoch
        counts = np.floor(raw).astype(np.int64)
        for i in np.argsort(-(raw - counts))[: self.samples_per_epoch - int(counts.sum())]:
            counts[i] += 1
        return counts.tolist()

    def indices(self) -> np.ndarray:
        rng = np.random.default_rng([self.seed, self.epoch, 7])
        parts = []
        for i, (n, k) in enumerate(zip(self.lengths, self.counts())):
            if self.instance_weights is not None:
                w = self.instance_weights[self.offsets[i]: self.offsets[i] + n]
                parts.append(rng.choice(n, size=k, replace=True, p=w / w.sum()) + self.offsets[i])
                continue
            reps = -(-k // n)
            perm = np.concatenate([rng.permutation(n) for _ in range(reps)])[:k] if k else np.zeros(0, np.int64)
            parts.append(perm + self.offsets[i])
        out = np.concatenate(parts)
        return out[rng.permutation(len(out))]

    def __iter__(self) -> Iterator[int]:
        return iter(self.indices().tolist())

    def __len__(self) -> int:
        return self.samples_per_epoch


@dataclass
class TestImage:
    """One test image with its ground truth: ``frame`` and per instance class ids (1..6), sRT
    ``gt_RTs`` (N, 4, 4) with s = d, unit-diagonal ``gt_scales`` (N, 3), handle visibility,
    ``bboxes`` (N, 4) [y1, x1, y2, x2] and boolean ``masks`` (N, H, W) — in the resampled frame."""

    frame: Frame
    source: NocsSource
    image: int
    rows: list[int]
    class_ids: np.ndarray
    gt_RTs: np.ndarray
    gt_scales: np.ndarray
    handle_visibility: np.ndarray
    bboxes: np.ndarray
    masks: np.ndarray


def gt_scales_of(source: NocsSource, label: dict, row: int, frame_nocs: np.ndarray | None = None,
                 inst_mask: np.ndarray | None = None) -> np.ndarray:
    """Unit-diagonal GT extents: the label's ``size`` if set, else from the model points, else the visible NOCS."""
    if "size" in label:
        s = np.asarray(label["size"], np.float64).reshape(-1, 3)[row]
        if np.all(s > 0):
            return s
    pts = source.model_points.get(str(label["model_list"][row]))
    if pts is not None:
        return 2 * np.abs(pts).max(axis=0)
    if frame_nocs is not None and inst_mask is not None and inst_mask.any():
        return 2 * np.abs(frame_nocs[inst_mask]).max(axis=0)
    raise SampleError(f"no size available for instance row {row}")


def iter_test_images(spec: SourceSpec | NocsSource, limit: int | None = None) -> Iterator[TestImage]:
    """Test images of a source with ground-truth boxes and masks (instances with no visible pixel dropped)."""
    source = spec if isinstance(spec, NocsSource) else NocsSource(spec)
    count = 0
    for image, label in enumerate(source.labels):
        if label is None:
            continue
        if limit is not None and count >= limit:
            return
        frame = load_frame(source, image)
        rows, cls, rts, scales, hv, boxes, masks = [], [], [], [], [], [], []
        n = len(label["class_ids"])
        R = np.asarray(label["rotations"], np.float64).reshape(n, 3, 3)
        t = np.asarray(label["translations"], np.float64).reshape(n, 3)
        d = np.asarray(label["scales"], np.float64).reshape(n)
        for row in range(n):
            m = frame.mask == int(label["instance_ids"][row])
            if not m.any() or not 1 <= int(label["class_ids"][row]) <= 6:
                continue
            RT = np.eye(4)
            RT[:3, :3] = d[row] * R[row]
            RT[:3, 3] = t[row]
            rows.append(row)
            cls.append(int(label["class_ids"][row]))
            rts.append(RT)
            scales.append(gt_scales_of(source, label, row, frame.nocs, m))
            hv.append(int(source.handle_visible(image, row)))
            boxes.append(np.round(np.asarray(label["bboxes"], np.float64).reshape(n, 4)[row] * frame.scale))
            masks.append(m)
        w, h = frame.intrinsics.width, frame.intrinsics.height
        if frame.scale != 1.0:  # detections live in the resampled frame
            masks = [cv2.resize(m.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
                     for m in masks]
        count += 1
        yield TestImage(frame, source, image, rows, np.asarray(cls, np.int64), np.asarray(rts).reshape(-1, 4, 4),
                        np.asarray(scales).reshape(-1, 3), np.asarray(hv, np.int64),
                        np.asarray(boxes, np.int64).reshape(-1, 4),
                        np.asarray(masks, bool).reshape(-1, h, w))


def collate(samples: list[dict]) -> dict:
    """Stack a list of samples into torch tensors (the DataLoader ``collate_fn``)."""
    import torch

    out = {}
    for key in samples[0]:
        values = np.stack([s[key] for s in samples])
        out[key] = torch.from_numpy(values)
    return out


def detection_sample(rgb: np.ndarray, K: np.ndarray, bbox, mask: np.ndarray, class_id: int,
                     config: SampleConfig) -> dict:
    """Network inputs of one detection (test crop, no augmentation) in a full frame.

    ``rgb`` (H, W, 3) uint8, ``K`` (3, 3), ``bbox`` [y1, x1, y2, x2] px (x2, y2 exclusive), ``mask``
    (H, W) bool, ``class_id`` 1..6.  The same crops as :func:`make_sample` with ``train=False``
    (and as :class:`lapose.model.inference.PoseEstimator`).
    """
    h, w = mask.shape
    if rgb.shape[:2] != (h, w):
        raise ValueError(f"detection mask {mask.shape} and frame {rgb.shape[:2]} differ in size")
    crop = inference_crop(bbox, w, h)
    r = config.out_res
    sample: dict = {}
    if config.conv_size:
        sample["rgb_conv"] = normalise_rgb(crop_and_resize(rgb, crop.center, crop.size, config.conv_size))
    if config.dino_size:
        sample["rgb_dino"] = normalise_rgb(crop_and_resize(rgb, crop.center, crop.size, config.dino_size))
    sample["coord2d"] = np.ascontiguousarray(crop_coord_2d(w, h, crop.center, crop.size, r).transpose(2, 0, 1))
    sample["mask"] = crop_and_resize(np.asarray(mask, bool), crop.center, crop.size, r)[None].astype(np.float32)
    sample.update(cat_index=np.int64(category(int(class_id)).index), class_id=np.int64(class_id),
                  crop_center=np.asarray(crop.center, np.float32), crop_size=np.float32(crop.size),
                  box_wh=np.asarray(crop.box_wh, np.float32), K=np.asarray(K, np.float32))
    if config.scale_size:
        s = config.scale_size
        sample["scale_crop"] = normalise_rgb(crop_and_resize(rgb, crop.center, crop.size, s))
        sample["scale_full"] = normalise_rgb(cv2.resize(rgb, (s, s), interpolation=cv2.INTER_LINEAR))
    return sample
