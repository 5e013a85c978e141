"""Training samples for the detector from a NOCS-layout dataset (``lapose data generate`` output).

Each image prefix gives ``<prefix>_color.png`` (RGB; or ``_color.jpg``, see ``nd.color_file``),
``<prefix>_mask.png`` (instance id per pixel, 255 = background) and ``<prefix>_meta.txt`` (``inst_id cls_id ...``; cls_id 0 =
distractor, not a target).  Targets are in torchvision's detection format.
"""
from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from lapose.formats import nocs_dataset as nd
from pipeline.synth.appearance import photo_library

from .augment import augment_sample


def find_prefixes(root: str | os.PathLike) -> list[str]:
    """Every ``*_color.png`` (or ``*_color.jpg``) prefix under ``root`` with a mask and a meta file, sorted."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"detector training data {root} does not exist")
    found = set()
    for suffix in nd.COLOR_SUFFIXES:
        for color in root.rglob("*" + suffix):
            prefix = str(color)[: -len(suffix)]
            if os.path.exists(prefix + "_mask.png") and os.path.exists(prefix + "_meta.txt"):
                found.add(prefix)
    out = sorted(found)
    if not out:
        raise ValueError(f"{root} holds no NOCS-layout images (<id>_color.png with _mask.png and _meta.txt)")
    return out


def split_prefixes(prefixes: list[str], val_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """Deterministic train/val split by seed."""
    order = np.random.default_rng(seed).permutation(len(prefixes))
    n_val = int(round(len(prefixes) * val_fraction)) if len(prefixes) > 1 else 0
    val = sorted(prefixes[i] for i in order[:n_val])
    train = sorted(prefixes[i] for i in order[n_val:])
    return train, val


def load_targets(prefix: str) -> tuple[np.ndarray, list[tuple[int, np.ndarray]]]:
    """(RGB uint8 image, [(NOCS class id, bool mask), ...]) of one prefix; distractors and empty masks skipped."""
    rgb = nd.read_color(nd.color_file(prefix))
    mask = nd.read_mask(prefix + "_mask.png")
    instances = []
    for row in nd.read_meta(prefix + "_meta.txt"):
        if not 1 <= row.cls_id <= 6:
            continue
        m = mask == row.inst_id
        if m.sum() >= 16:
            instances.append((int(row.cls_id), m))
    return rgb, instances


class DetectionDataset:
    """torch-style dataset: ``(image (3, H, W) float in [0, 1], target dict)``.

    Training samples get random horizontal flips and, with ``augment`` (a
    :class:`.augment.DetectorAugConfig`), the domain-randomised augmentation of :mod:`.augment`.
    """

    def __init__(self, prefixes: list[str], train: bool = True, seed: int = 0, augment=None) -> None:
        self.prefixes = list(prefixes)
        self.train = train
        self.rng = np.random.default_rng(seed)
        self.augment = augment if train else None
        self._photos: list[str] | None = None

    def __len__(self) -> int:
        return len(self.prefixes)

    def __getitem__(self, index: int):
        import torch

        prefix = self.prefixes[index]
        rgb, instances = load_targets(prefix)
        masks = np.array([m for _, m in instances], dtype=bool).reshape(-1, *rgb.shape[:2])
        labels = [c for c, _ in instances]
        if self.augment is not None:
            if self._photos is None:
                self._photos = sorted(photo_library().values())
            background = nd.read_mask(prefix + "_mask.png") == nd.BACKGROUND_ID
            rgb, masks, labels = augment_sample(rgb, masks, labels, background, self.rng, self.augment, self._photos)
        if self.train and self.rng.random() < 0.5:
            rgb, masks = rgb[:, ::-1], masks[:, :, ::-1]
        boxes = []
        for m in masks:
            ys, xs = np.nonzero(m)
            boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
        image = torch.as_tensor(np.ascontiguousarray(rgb)).permute(2, 0, 1).float() / 255.0
        target = {"boxes": torch.as_tensor(np.array(boxes, np.float32).reshape(-1, 4)),
                  "labels": torch.as_tensor(labels, dtype=torch.int64),
                  "masks": torch.as_tensor(np.ascontiguousarray(masks.astype(np.uint8)))}
        return image, target


def collate(batch):
    return tuple(zip(*batch))
