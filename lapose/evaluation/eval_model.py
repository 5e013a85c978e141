"""``lapose eval``: run a trained model on a test split and score it with the metrics of ``lapose metrics``.

For every test image the detections (ground-truth boxes and masks, or a DualPoseNet/NOCS
detection pkl) are cropped with the test window (:func:`lapose.data.dataset.detection_sample`
= the crops of :class:`lapose.model.inference.PoseEstimator`) and run in batches.  Outputs in
``OUT``:

* ``results.pkl`` — NOCS-format records (:mod:`lapose.formats.nocs_results`), one per image;
* ``metrics.json``, ``curves.json``, ``ap_curves_{norm,abs}.png`` — from
  :func:`lapose.evaluation.metrics.evaluate_results` (the code behind ``lapose metrics``); the PNGs
  draw the PnP-RANSAC baseline dotted;
* ``baseline_pnp/`` — the same files for the PnP-RANSAC baseline (:mod:`.baseline_pnp`) on the same
  network outputs;
* ``uncertainty_NN.png`` — input crop, μ, σ² and |μ − GT| per stream for a few objects (paper Fig. 5);
* ``eval_summary.json`` — counts, timings (objects/s) and the headline metrics.
"""
from __future__ import annotations

import io
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from lapose.categories import CATEGORIES
from lapose.data.crop import IMAGENET_MEAN, IMAGENET_STD
from lapose.data.dataset import (NocsSource, SampleConfig, SourceSpec, collate, detection_sample, iter_test_images,
                                 make_sample)
from lapose.device import resolve_device
from lapose.evaluation.baseline_pnp import PnPConfig, solve_pnp_ransac
from lapose.evaluation.curves import plot_ap_curves
from lapose.evaluation.metrics import atomic_write_json, evaluate_results, write_metrics
from lapose.formats.atomic import atomic_write_bytes, check_output_folder
from lapose.formats.nocs_dataset import COLOR_SUFFIXES
from lapose.formats.nocs_results import load_results_pickle, make_record, write_results

logger = logging.getLogger("lapose.evaluation")


@dataclass(frozen=True)
class EvalConfig:
    """One evaluation.  ``detections``: ``"gt"`` or a detection pkl file/folder (NOCS results layout
    with ``pred_class_ids``, ``pred_bboxes``, ``pred_scores``, ``pred_masks`` (H, W, N))."""

    ckpt: str
    data: str
    out: str
    split: str = "test"
    scale_ckpt: str | None = None
    detections: str = "gt"
    frame_size: tuple[int, int] | None = None
    device: str = "auto"
    batch_size: int = 16
    #: Network precision: ``fp32`` or ``bf16`` autocast (decoding stays fp32).
    precision: str = "fp32"
    limit: int | None = None
    baseline: bool = True
    visualise: int = 4
    progress: bool = True


# ------------------------------------------------------------------------------------------
# Detections files
# ------------------------------------------------------------------------------------------
def read_detections(path: str | os.PathLike) -> list[dict]:
    """Detection records of a pkl file (list or dict) or of a folder of ``results_*.pkl`` files.

    Read with the restricted unpickler of :mod:`lapose.formats.nocs_results` (no code runs).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"detections not found: {path}")
    files = sorted(path.glob("results_*.pkl")) if path.is_dir() else [path]
    if not files:
        raise ValueError(f"{path}: no results_*.pkl detection files in this folder")
    records = []
    for file in files:
        obj = load_results_pickle(file)
        items = [obj] if isinstance(obj, dict) else list(obj)
        for i, rec in enumerate(items):
            for key in ("pred_class_ids", "pred_bboxes", "pred_scores", "pred_masks", "image_path"):
                if key not in rec:
                    raise ValueError(f"{file} record {i}: detection records need {key!r}")
            records.append(rec)
    return records


def _match_key(text: str) -> str:
    return str(text).replace("\\", "/").rstrip("/").lower()


def detections_by_image(records: list[dict], prefixes: list[str], root: str) -> dict[int, dict]:
    """Map test-image numbers to detection records by their ``image_path`` (matched on the path suffix)."""
    keys = {}
    for i, prefix in enumerate(prefixes):
        rel = os.path.relpath(prefix, root)
        keys[_match_key(rel)] = i
    out: dict[int, dict] = {}
    for rec in records:
        path = _match_key(rec["image_path"])
        for suffix in (*COLOR_SUFFIXES, "_color"):
            if path.endswith(suffix):
                path = path[: -len(suffix)]
        parts = path.split("/")
        for n in range(min(len(parts), 4), 0, -1):
            key = "/".join(parts[-n:])
            if key in keys:
                out[keys[key]] = rec
                break
    return out


# ------------------------------------------------------------------------------------------
# Model outputs → poses
# ------------------------------------------------------------------------------------------
def _forward(model, scale_net, batch: dict, device, precision: str = "fp32") -> dict:
    """:func:`lapose.model.inference.forward_poses` of a collated batch, as float64 numpy arrays."""
    from lapose.model.inference import forward_poses

    inputs = {k: v.to(device) for k, v in batch.items()}
    res = forward_poses(model, scale_net, inputs, precision, keep_maps=True)
    return {k: v.detach().double().cpu().numpy() for k, v in res.items()}


def _rt(R: np.ndarray, t: np.ndarray, d: float) -> np.ndarray:
    RT = np.eye(4)
    RT[:3, :3] = d * R
    RT[:3, 3] = t
    return RT


# ------------------------------------------------------------------------------------------
# Visualisation (paper Fig. 5)
# ------------------------------------------------------------------------------------------
def plot_uncertainty(path: str | os.PathLike, items: list[dict], dpi: int = 110) -> Path:
    """One row per object: input crop, then per stream μ (as RGB), σ² (log colour scale) and |μ − GT|₁."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.colors import LogNorm
    from matplotlib.figure import Figure
    from matplotlib.ticker import NullFormatter


    streams = [s for s in ("conv", "dino") if f"mu_{s}" in items[0]]
    cols = 1 + 3 * len(streams)
    fig = Figure(figsize=(2.1 * cols, 2.2 * len(items)))
    FigureCanvasAgg(fig)
    axes = np.asarray(fig.subplots(len(items), cols, squeeze=False))
    for row, it in enumerate(items):
        rgb = it["rgb"].transpose(1, 2, 0) * IMAGENET_STD + IMAGENET_MEAN
        panels = [(np.clip(rgb, 0, 1), "input crop", None)]
        mask = it["mask_gt"][0] > 0.5 if "mask_gt" in it else it["mask"][0] > 0.5
        for s in streams:
            mu = it[f"mu_{s}"]
            panels.append((np.clip(mu.transpose(1, 2, 0) + 0.5, 0, 1) * mask[..., None], f"μ {s}", None))
            if f"log_var_{s}" in it:
                var = np.exp(it[f"log_var_{s}"][0])
                panels.append((np.where(mask, var, np.nan), f"σ² {s}", "var"))
            else:
                panels.append((None, f"σ² {s} (none)", None))
            if "nocs" in it:
                err = np.abs(mu - it["nocs"]).sum(axis=0)
                panels.append((np.where(mask, err, np.nan), f"|μ−GT|₁ {s}", "err"))
            else:
                panels.append((None, "no GT", None))
        for ax, (img, title, kind) in zip(axes[row], panels):
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(title, fontsize=8)
            if img is None:
                continue
            if kind == "var":
                finite = img[np.isfinite(img)]
                lo, hi = (float(finite.min()), float(finite.max())) if finite.size else (1e-3, 1.0)
                im = ax.imshow(img, cmap="magma", norm=LogNorm(vmin=max(lo, 1e-6), vmax=max(hi, lo * 1.01, 1e-5)))
                bar = fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
                bar.ax.yaxis.set_minor_formatter(NullFormatter())
                bar.ax.tick_params(labelsize=6)
            elif kind == "err":
                im = ax.imshow(img, cmap="viridis", vmin=0, vmax=0.3)
                fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02).ax.tick_params(labelsize=6)
            else:
                ax.imshow(img)
        axes[row][0].set_ylabel(it.get("label", ""), fontsize=8)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, dpi=dpi, format="png")
    return atomic_write_bytes(path, buffer.getvalue())


# ------------------------------------------------------------------------------------------
# The evaluation
# ------------------------------------------------------------------------------------------
@dataclass
class _EvalTally:
    """What the loop over test images collects: NOCS records, counts and timings (seconds)."""

    records: list = field(default_factory=list)
    baseline_records: list = field(default_factory=list)
    vis_items: list = field(default_factory=list)
    n_objects: int = 0
    pnp_failures: int = 0
    model_seconds: float = 0.0
    pnp_seconds: float = 0.0


def _load_models(config: EvalConfig, device):
    """The pose network (eval mode) and the scale net (``None`` when there is none)."""
    from lapose.model.checkpoint import load_checkpoint, load_scale_checkpoint

    loaded = load_checkpoint(config.ckpt, device=device)
    model = loaded.model.eval()
    scale_net = (load_scale_checkpoint(config.scale_ckpt, device=device) if config.scale_ckpt
                 else loaded.scale_net)
    if scale_net is None and model.config.scale_agnostic:
        logger.warning("no scale net: metric poses use the category mean diagonal (the normalised metrics are "
                       "unaffected)")
    return model, scale_net


def _read_detections(config: EvalConfig, source: NocsSource) -> dict | None:
    """Detection records by test image, or ``None`` for ground-truth masks (``config.detections == "gt"``)."""
    if config.detections == "gt":
        return None
    dets = detections_by_image(read_detections(config.detections), source.prefixes, str(source.root))
    if not dets:
        raise ValueError(f"no detection record of {config.detections} matches an image of {config.data} "
                         "(matched on the image_path suffix, e.g. test/00000/0000)")
    return dets


def _image_samples(test, dets: dict | None, sample_cfg: SampleConfig, source: NocsSource):
    """Crops of one test image: ``(samples, scores, boxes)``; ``scores`` is ``None`` for ground-truth masks
    (the pose's own confidence ranks them).  Detections are (class_id, bbox, mask, score) in the
    (resampled) frame."""
    frame = test.frame
    if dets is None:
        samples = [make_sample(frame, row, sample_cfg, None, source, bool(hv))
                   for row, hv in zip(test.rows, test.handle_visibility)]
        return samples, None, test.bboxes
    rec = dets.get(test.image)
    if rec is None:
        return [], np.zeros(0), np.zeros((0, 4), np.int64)
    rgb = frame.rgb
    if frame.scale != 1.0:
        rgb = cv2.resize(rgb, (frame.intrinsics.width, frame.intrinsics.height), interpolation=cv2.INTER_LINEAR)
    masks = np.asarray(rec["pred_masks"]).astype(bool)
    det_boxes = np.asarray(rec["pred_bboxes"], np.int64).reshape(-1, 4)
    scores = np.asarray(rec["pred_scores"], np.float64).reshape(-1)
    samples = [detection_sample(rgb, frame.intrinsics.K, det_boxes[j], masks[..., j],
                                int(rec["pred_class_ids"][j]), sample_cfg)
               for j in range(len(det_boxes))]
    return samples, scores, det_boxes


def _predict(model, scale_net, samples: list, config: EvalConfig, device, tally: _EvalTally):
    """Run the network over ``samples`` in batches: per-object predictions and NOCS/variance maps."""
    import torch

    pred = {"R": [], "t_norm": [], "s_norm": [], "d": [], "confidence": []}
    maps: dict[str, list] = {}
    for i in range(0, len(samples), config.batch_size):
        chunk = samples[i:i + config.batch_size]
        keys = [k for k in ("rgb_conv", "rgb_dino", "coord2d", "mask", "cat_index", "crop_center", "crop_size",
                            "box_wh", "K", "scale_crop", "scale_full") if k in chunk[0]]
        batch = collate([{k: s[k] for k in keys} for s in chunk])
        tick = time.perf_counter()
        with torch.no_grad():
            res = _forward(model, scale_net, batch, device, config.precision)
        tally.model_seconds += time.perf_counter() - tick
        for k in pred:
            pred[k].extend(res[k])
        for k in ("mu_conv", "mu_dino", "log_var_conv", "log_var_dino"):
            if k in res:
                maps.setdefault(k, []).extend(res[k])
    return pred, maps


def _pnp_baseline_rts(samples: list, pred: dict, maps: dict, rts: np.ndarray, stream: str, pnp_cfg: PnPConfig,
                      tally: _EvalTally) -> np.ndarray:
    """PnP-RANSAC poses from the network's NOCS maps (4x4 each); a failure keeps the network's pose."""
    brts = []
    tick = time.perf_counter()
    for j in range(len(samples)):
        sol = solve_pnp_ransac(maps[f"mu_{stream}"][j], samples[j]["mask"], samples[j]["crop_center"],
                               float(samples[j]["crop_size"]), samples[j]["K"], pred["d"][j], pnp_cfg)
        if sol is None:
            tally.pnp_failures += 1
            brts.append(rts[j])  # no solution: keep the network's pose (counted in the summary)
        else:
            brts.append(_rt(sol[0], sol[1], pred["d"][j]))
    tally.pnp_seconds += time.perf_counter() - tick
    return np.asarray(brts).reshape(-1, 4, 4)


def _collect_visuals(samples: list, class_ids: np.ndarray, maps: dict, frame, limit: int, vis_items: list) -> None:
    """Append crops and maps for the uncertainty figures until ``limit`` objects are collected."""
    for j in range(len(samples)):
        if len(vis_items) >= limit:
            break
        item = {"rgb": samples[j].get("rgb_conv", samples[j].get("rgb_dino")), "mask": samples[j]["mask"],
                "label": f"{CATEGORIES[int(class_ids[j]) - 1]} · {Path(frame.prefix).name}"}
        for k in ("nocs", "mask_gt"):
            if k in samples[j]:
                item[k] = samples[j][k]
        for k, v in maps.items():
            item[k] = v[j]
        vis_items.append(item)


def _evaluate_image(test, model, scale_net, dets, sample_cfg, source, config: EvalConfig, device, pnp_cfg,
                    tally: _EvalTally) -> None:
    """Poses of one test image as NOCS records (network and, with ``config.baseline``, PnP-RANSAC)."""
    frame = test.frame
    samples, scores, det_boxes = _image_samples(test, dets, sample_cfg, source)
    pred, maps = _predict(model, scale_net, samples, config, device, tally)
    n = len(samples)
    tally.n_objects += n
    if scores is None:
        scores = np.asarray(pred["confidence"], np.float64).reshape(-1)
    class_ids = np.asarray([int(s["class_id"]) for s in samples], np.int64)
    rts = np.asarray([_rt(pred["R"][j], pred["t_norm"][j] * pred["d"][j], pred["d"][j]) for j in range(n)])
    common = dict(gt_class_ids=test.class_ids, gt_RTs=test.gt_RTs, gt_scales=test.gt_scales,
                  gt_handle_visibility=test.handle_visibility, gt_bboxes=test.bboxes,
                  pred_class_ids=class_ids, pred_scores=scores, pred_scales=np.asarray(pred["s_norm"]).reshape(-1, 3),
                  pred_bboxes=det_boxes, image_path=os.path.relpath(frame.prefix, str(source.root)))
    tally.records.append(make_record(pred_RTs=rts.reshape(-1, 4, 4), **common))
    if config.baseline:
        stream = "conv" if model.config.uses_conv else "dino"
        brts = _pnp_baseline_rts(samples, pred, maps, rts, stream, pnp_cfg, tally)
        tally.baseline_records.append(make_record(pred_RTs=brts, **common))
    if len(tally.vis_items) < config.visualise:
        _collect_visuals(samples, class_ids, maps, frame, config.visualise, tally.vis_items)


def _write_outputs(out: Path, tally: _EvalTally, baseline: bool):
    """results.pkl, metrics, AP curves, the baseline's files and the uncertainty figures in ``out``:
    ``(metrics, baseline_metrics or None, written files by key)``."""
    write_results(out / "results.pkl", tally.records)
    metrics, curves = evaluate_results(tally.records, return_curves=True)
    write_metrics(out, metrics, curves)
    written = {"results": str(out / "results.pkl"), "metrics": str(out / "metrics.json")}
    baselines, bmetrics = {}, None
    if baseline:
        bdir = out / "baseline_pnp"
        write_results(bdir / "results.pkl", tally.baseline_records)
        bmetrics, bcurves = evaluate_results(tally.baseline_records, return_curves=True)
        write_metrics(bdir, bmetrics, bcurves, plots=True)
        baselines["PnP-RANSAC"] = bcurves
        written["baseline_metrics"] = str(bdir / "metrics.json")
    for i, path in enumerate(plot_ap_curves(curves, out, label="LaPose (learned PnP)", baselines=baselines)):
        written[f"curves_png_{i}"] = str(path)
    for i in range(0, len(tally.vis_items), 4):
        path = plot_uncertainty(out / f"uncertainty_{i // 4:02d}.png", tally.vis_items[i:i + 4])
        written[f"uncertainty_{i // 4:02d}"] = str(path)
    return metrics, bmetrics, written


def evaluate_model(config: EvalConfig) -> dict:
    """Run the model of ``config.ckpt`` on ``config.data`` and write everything into ``config.out``."""
    check_output_folder(config.out, "--out")  # before the model loads: a bad --out is a user error, not a late crash
    if not Path(config.data).is_dir():
        raise FileNotFoundError(f"--data {config.data!r} is not a folder (expected a NOCS-layout dataset root)")
    device = resolve_device(config.device)
    model, scale_net = _load_models(config, device)
    out = Path(config.out)
    source = NocsSource(SourceSpec(root=config.data, split=config.split, frame_size=config.frame_size))
    sample_cfg = SampleConfig.for_model(model.config, train=False, augment=False,
                                        scale_size=scale_net.cfg.img_size if scale_net is not None else None)
    dets = _read_detections(config, source)
    out.mkdir(parents=True, exist_ok=True)
    pnp_cfg = PnPConfig()
    tally = _EvalTally()
    start = time.perf_counter()
    bar = None
    if config.progress:
        bar = tqdm(total=config.limit or len(source.prefixes), desc="eval", unit="img", dynamic_ncols=True)
    for test in iter_test_images(source, limit=config.limit):
        _evaluate_image(test, model, scale_net, dets, sample_cfg, source, config, device, pnp_cfg, tally)
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    if not tally.records:
        raise ValueError(f"{config.data}: no test image with a labelled instance in {config.split}_list.txt")
    total_seconds = time.perf_counter() - start

    metrics, bmetrics, written = _write_outputs(out, tally, config.baseline)
    n_objects, records = tally.n_objects, tally.records
    summary = {
        "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()},
        "device": str(device), "images": len(records), "objects": n_objects,
        "ground_truths": int(sum(len(r["gt_class_ids"]) for r in records)),
        "model_seconds": tally.model_seconds, "objects_per_s_model": n_objects / max(tally.model_seconds, 1e-9),
        "total_seconds": total_seconds, "objects_per_s_total": n_objects / max(total_seconds, 1e-9),
        "pnp_failures": tally.pnp_failures, "pnp_seconds": tally.pnp_seconds, "files": written,
        "norm_mAP": metrics["norm"]["mAP"], "abs_mAP": metrics["abs"]["mAP"],
    }
    if config.baseline:
        summary["baseline_norm_mAP"] = bmetrics["norm"]["mAP"]
        summary["baseline_abs_mAP"] = bmetrics["abs"]["mAP"]

    atomic_write_json(out / "eval_summary.json", summary)
    return summary
