"""Inference API: detections in RGB frames → 9DoF poses (the pipeline's entry point).

>>> est = PoseEstimator.from_checkpoint("model.pt", scale_checkpoint="scale.pt")   # doctest: +SKIP
>>> poses = est.predict([(rgb, intrinsics, detections)])                          # doctest: +SKIP

All instances of all given frames are cropped (test-time window, ×1.5, nearest warps) and run
in batches of ``batch_size``.  Frames: OpenCV camera frame, metres, pixel centres at integers.
"""
from __future__ import annotations

import hashlib
import logging
import os
import warnings
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import torch

from lapose import __version__
from lapose.categories import category, mean_diagonal
from lapose.device import resolve_device
from lapose.data.crop import inference_crop, instance_inputs, normalise_rgb
from lapose.formats.detections import InstanceDetection
from lapose.geometry import Intrinsics

from .calibration import depth_factors
from .checkpoint import load_checkpoint, load_scale_checkpoint, save_checkpoint, write_random_checkpoint
from .config import ModelConfig
from .decoding import decode_pose, normalise_size
from .network import LaPoseNet, build_model
from .precision import check_precision, forward_context, outputs_to_fp32
from .scale_net import MIN_DIAGONAL_M, ScaleNet

__all__ = ["Detection", "PoseResult", "PoseEstimator", "build_model", "save_checkpoint",
           "write_random_checkpoint", "resolve_device", "forward_poses", "pose_confidence"]

#: σ̄ (NOCS units, i.e. fractions of the box diagonal) at which :func:`pose_confidence` is ½.
CONFIDENCE_SIGMA = 0.05

logger = logging.getLogger("lapose.model")


#: One detected object (1-based NOCS ``class_id``, ``bbox`` [y1, x1, y2, x2] int pixels with x2/y2
#: exclusive, ``mask`` (H, W) bool, ``score``): the record every detections source yields.
Detection = InstanceDetection


@dataclass
class PoseResult:
    """9DoF pose of one detection.

    ``R`` (3, 3) egocentric rotation object → camera (OpenCV camera frame); ``t`` (3,) metres;
    ``size`` (3,) box extents in metres; ``t_norm`` = t/d and ``s_norm`` = size/d (unit diagonal);
    ``d`` the box diagonal in metres (from the scale net, or the category mean without one);
    ``uncertainty``: mean predicted σ² (= exp of the log-variance) over the mask, per stream
    present ("conv", "dino"); empty when the model has no variance head.
    """

    R: np.ndarray
    t: np.ndarray
    size: np.ndarray
    t_norm: np.ndarray
    s_norm: np.ndarray
    d: float
    uncertainty: dict[str, float] = field(default_factory=dict)
    #: :func:`pose_confidence` of ``uncertainty`` in (0, 1]; 1.0 when the model has no variance head.
    confidence: float = 1.0


def pose_confidence(mean_variances: torch.Tensor) -> torch.Tensor:
    """Confidence in (0, 1] of a pose from its predicted NOCS uncertainty: 1 / (1 + σ̄ / σ₀).

    ``mean_variances`` (B, S): the masked mean σ² per stream (NOCS units²); σ̄ is the square root
    of their mean over the streams, σ₀ = :data:`CONFIDENCE_SIGMA` (5 % of the box diagonal).
    Monotone in σ̄, so ranking by it is ranking by LaPose's own uncertainty (the evaluation's AP
    then measures whether the model knows which of its poses are good)."""
    sigma = mean_variances.float().mean(dim=1).clamp_min(0).sqrt()
    return 1.0 / (1.0 + sigma / CONFIDENCE_SIGMA)


def forward_poses(model: LaPoseNet, scale_net: ScaleNet | None, inputs: dict[str, torch.Tensor],
                  precision: str = "fp32", keep_maps: bool = False) -> dict[str, torch.Tensor]:
    """The one inference core: a batch of prepared crops → decoded poses (used by
    :class:`PoseEstimator` and ``lapose eval``).

    ``inputs`` holds the network inputs (``rgb_conv``/``rgb_dino``, ``coord2d``, ``mask``,
    ``cat_index``), the crop geometry (``crop_center``, ``crop_size``, ``box_wh``, ``K``) and,
    with a scale net, ``scale_crop`` and ``scale_full``.  The networks run at ``precision``
    (:mod:`lapose.model.precision`); decoding runs in fp32.  Returns ``R`` (B, 3, 3) object →
    camera (OpenCV camera frame), ``t_norm`` (B, 3) = t/d, ``s_norm`` (B, 3) unit-diagonal extents,
    ``d`` (B,) metres (scale net, clamped to :data:`MIN_DIAGONAL_M`; the category mean without a
    scale net; ‖size‖ in metric mode), ``var_<stream>`` (B,) masked mean σ² per stream,
    ``confidence`` (B,) (:func:`pose_confidence`), and with ``keep_maps`` the μ / log σ² maps.
    """
    check_precision(precision)
    cfg = model.config
    device = inputs["coord2d"].device
    with forward_context(device, precision):
        raw = model(rgb_conv=inputs.get("rgb_conv"), rgb_dino=inputs.get("rgb_dino"), coord2d=inputs["coord2d"],
                    mask=inputs["mask"], cat_index=inputs["cat_index"])
    out = outputs_to_fp32(raw)
    cat, wh = inputs["cat_index"], inputs["box_wh"]
    R, t_dec = decode_pose(out["rot6d"], out["delta_t"], inputs["crop_center"], inputs["crop_size"], wh,
                           inputs["K"], cfg.out_res)
    mask = inputs["mask"].float()
    area = mask.sum(dim=(1, 2, 3))
    res: dict[str, torch.Tensor] = {}
    variances = []
    for stream in ("conv", "dino"):
        key = f"log_var_{stream}"
        if key in out:
            var = out[key].exp()
            masked = (var * mask).sum(dim=(1, 2, 3)) / area.clamp_min(1)
            res[f"var_{stream}"] = torch.where(area > 0, masked, var.mean(dim=(1, 2, 3)))
            variances.append(res[f"var_{stream}"])
    confidence = (pose_confidence(torch.stack(variances, dim=1)) if variances
                  else torch.ones(len(cat), dtype=torch.float32, device=device))
    if cfg.scale_agnostic:
        # The depth calibration moves each object along its own viewing ray (factor 1 when uncalibrated).
        factor = depth_factors(model.depth_scale, model.depth_edges, cat, confidence)
        t_norm, s_norm = t_dec * factor[:, None], normalise_size(out["size"])
        if scale_net is not None:
            with forward_context(device, precision):
                d = scale_net(inputs["scale_crop"], inputs["scale_full"], cat, wh)
            d = d.float().clamp_min(MIN_DIAGONAL_M)
        else:
            d = torch.as_tensor([mean_diagonal(int(c) + 1) for c in cat.tolist()], dtype=torch.float32,
                                device=device)
    else:  # ablation B: the network predicts metric translation and size directly
        d = out["size"].norm(dim=1).clamp_min(MIN_DIAGONAL_M)
        t_norm, s_norm = t_dec / d[:, None], out["size"] / d[:, None]
    res.update(R=R, t_norm=t_norm, s_norm=s_norm, d=d, confidence=confidence)
    if keep_maps:
        for key in ("mu_conv", "mu_dino", "log_var_conv", "log_var_dino"):
            if key in out:
                res[key] = out[key]
    return res


def _file_id(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:12]


class PoseEstimator:
    """Batched LaPose inference on whole frames with detections."""

    def __init__(self, model: LaPoseNet, scale_net: ScaleNet | None = None, device: str | torch.device = "auto",
                 batch_size: int = 16, model_id: str = "unsaved", version: str = __version__,
                 precision: str = "fp32") -> None:
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        #: Network precision (``fp32`` or ``bf16`` autocast; decoding stays fp32).
        self.precision = check_precision(precision)
        self.device = resolve_device(device)
        self.model = model.to(self.device).eval()
        self.scale_net = scale_net.to(self.device).eval() if scale_net is not None else None
        self.batch_size = int(batch_size)
        self._model_id = model_id
        self._version = version
        if self.scale_net is None and model.config.scale_agnostic:
            warnings.warn("no scale net available: metric t and size use the category mean box diagonal as d "
                          "(scale-agnostic t_norm, s_norm and R are unaffected)", UserWarning, stacklevel=2)

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, scale_checkpoint: str | os.PathLike | None = None,
                        device: str = "auto", batch_size: int = 16, precision: str = "fp32") -> "PoseEstimator":
        """Load a pose checkpoint; the scale net comes from ``scale_checkpoint`` or, if absent,
        from the pose checkpoint itself when it embeds one."""
        path = os.fspath(path)
        dev = resolve_device(device)
        loaded = load_checkpoint(path, device=dev)
        scale = load_scale_checkpoint(scale_checkpoint, device=dev) if scale_checkpoint is not None \
            else loaded.scale_net
        return cls(loaded.model, scale, dev, batch_size, model_id=_file_id(path), version=loaded.lapose_version,
                   precision=precision)

    @property
    def model_id(self) -> str:
        """sha256 prefix (12 hex digits) of the checkpoint file ("unsaved" for an in-memory model)."""
        return self._model_id

    @property
    def version(self) -> str:
        """lapose version that wrote the checkpoint."""
        return self._version

    @property
    def config(self) -> ModelConfig:
        return self.model.config

    # -- preparation ----------------------------------------------------------------------
    @staticmethod
    def _check_detection(rgb: np.ndarray, det: Detection, frame_index: int, det_index: int):
        """(category, crop) of one detection, or ``ValueError`` naming the frame and detection."""
        h, w = rgb.shape[:2]
        where = f"frame {frame_index}, detection {det_index}"
        try:
            cat = category(int(det.class_id))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{where}: {exc}") from None
        if np.shape(det.mask) != (h, w):
            raise ValueError(f"{where}: mask must have the frame's shape ({h}, {w}), got {np.shape(det.mask)}")
        try:
            crop = inference_crop(det.bbox, w, h)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
        return cat, crop

    def _prepare(self, rgb: np.ndarray, intr: Intrinsics, det: Detection, cat, crop, frame_index: int) -> dict:
        cfg = self.model.config
        item = instance_inputs(rgb, det.mask, crop, cfg.out_res, cfg.conv.img_size if cfg.uses_conv else None,
                               cfg.dino.img_size if cfg.uses_dino else None,
                               self.scale_net.cfg.img_size if self.scale_net is not None else None)
        item["cat_index"] = cat.index
        item["K"] = intr.K.astype(np.float32)
        item["frame"] = frame_index  # the resized full frame for the scale net is shared per frame
        return item

    @staticmethod
    def _check_frame(index: int, frame) -> tuple[np.ndarray, Intrinsics, list[Detection]]:
        if not isinstance(frame, (tuple, list)) or len(frame) != 3:
            raise ValueError(f"frame {index}: expected a (rgb, intrinsics, detections) tuple")
        rgb, intr, dets = frame
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
            raise ValueError(f"frame {index}: rgb must be an HxWx3 uint8 array, got {rgb.dtype} {rgb.shape}")
        if not isinstance(intr, Intrinsics):
            raise ValueError(f"frame {index}: intrinsics must be lapose.geometry.Intrinsics, got {type(intr).__name__}")
        if (int(intr.width), int(intr.height)) != (rgb.shape[1], rgb.shape[0]):
            raise ValueError(f"frame {index}: intrinsics are for {intr.width}x{intr.height} but the image is "
                             f"{rgb.shape[1]}x{rgb.shape[0]}")
        return rgb, intr, list(dets)

    # -- prediction -----------------------------------------------------------------------
    @torch.no_grad()
    def predict(self, frames: Sequence[tuple[np.ndarray, Intrinsics, list[Detection]]]) -> list[list[PoseResult]]:
        """Poses of every detection of every frame, in the same nesting and order."""
        checked = [self._check_frame(i, f) for i, f in enumerate(frames)]
        # Validate every detection first (cheap), then crop batch by batch to bound memory.
        jobs = [(fi, det, *self._check_detection(rgb, det, fi, di))
                for fi, (rgb, _, dets) in enumerate(checked) for di, det in enumerate(dets)]
        full_cache: dict[int, np.ndarray] = {}
        results: list[PoseResult] = []
        for start in range(0, len(jobs), self.batch_size):
            chunk = [self._prepare(checked[fi][0], checked[fi][1], det, cat, crop, fi)
                     for fi, det, cat, crop in jobs[start:start + self.batch_size]]
            if self.scale_net is not None:
                s = self.scale_net.cfg.img_size
                for fi in {it["frame"] for it in chunk} - set(full_cache):
                    full_cache[fi] = normalise_rgb(cv2.resize(checked[fi][0], (s, s), interpolation=cv2.INTER_LINEAR))
            results.extend(self._run(chunk, full_cache))
        owners = [fi for fi, *_ in jobs]
        out: list[list[PoseResult]] = [[] for _ in checked]
        for fi, res in zip(owners, results):
            out[fi].append(res)
        return out

    def _run(self, chunk: list[dict], full_cache: dict[int, np.ndarray]) -> list[PoseResult]:
        cfg, dev = self.model.config, self.device

        def stack(key: str, dtype=torch.float32) -> torch.Tensor:
            return torch.as_tensor(np.stack([it[key] for it in chunk]), dtype=dtype, device=dev)

        inputs = {k: stack(k) for k in ("coord2d", "mask", "crop_center", "crop_size", "box_wh", "K")}
        inputs["cat_index"] = stack("cat_index", torch.int64)
        if cfg.uses_conv:
            inputs["rgb_conv"] = stack("rgb_conv")
        if cfg.uses_dino:
            inputs["rgb_dino"] = stack("rgb_dino")
        if self.scale_net is not None and cfg.scale_agnostic:
            inputs["scale_crop"] = stack("scale_crop")
            inputs["scale_full"] = torch.as_tensor(np.stack([full_cache[it["frame"]] for it in chunk]), device=dev)
        res = forward_poses(self.model, self.scale_net, inputs, self.precision)
        streams = [s for s in ("conv", "dino") if f"var_{s}" in res]
        unc = {s: res[f"var_{s}"].cpu().numpy() for s in streams}
        conf = res["confidence"].double().cpu().numpy()
        R, t_norm, s_norm, d = (res[k].double().cpu().numpy() for k in ("R", "t_norm", "s_norm", "d"))
        results = []
        for i in range(len(chunk)):
            results.append(PoseResult(R=R[i], t=t_norm[i] * d[i], size=s_norm[i] * d[i], t_norm=t_norm[i],
                                      s_norm=s_norm[i], d=float(d[i]),
                                      uncertainty={k: float(v[i]) for k, v in unc.items()},
                                      confidence=float(conf[i])))
        return results
