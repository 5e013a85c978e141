"""Checkpoint files: one file restores the pose network (and optionally the scale net).

A checkpoint is a ``torch.save`` dict, loaded with ``weights_only=True``:

* ``format`` = ``"lapose-posenet"`` (or ``"lapose-scalenet"`` for a scale net alone),
  ``format_version``, ``lapose_version``;
* ``preset``, ``config_json`` (the full :class:`~lapose.model.config.ModelConfig`),
  ``architecture`` (a hash of the config's architecture and of every parameter name/shape);
* ``category_mean_sizes`` (6, 3) metres, ``frozen_streams``;
* ``state_dict`` — every tensor of the network, including a frozen DINOv2 stream;
* ``scale_net`` — optional ``{"config_json", "state_dict"}``;
* ``depth_calibration_json`` — optional per-category factors on t/d (:mod:`.calibration`), applied at
  inference; a training run from it drops them unless told to keep them (``--keep-depth-calibration``).

Files are written atomically (temp file in the same folder, then ``os.replace``).
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass, field

import torch

from lapose import __version__
from lapose.formats.atomic import atomic_write

from .calibration import DepthCalibration
from .config import ModelConfig, ScaleNetConfig, preset
from .network import LaPoseNet
from .scale_net import ScaleNet

POSE_FORMAT = "lapose-posenet"
SCALE_FORMAT = "lapose-scalenet"
FORMAT_VERSION = 1


def _arch_hash(state: dict[str, torch.Tensor], config_part: dict) -> str:
    h = hashlib.sha256(json.dumps(config_part, sort_keys=True).encode())
    for name in sorted(state):
        h.update(f"{name}:{tuple(state[name].shape)};".encode())
    return h.hexdigest()[:16]


def architecture_id(model: LaPoseNet) -> str:
    """Short hash identifying the architecture (config without its preset name + tensor shapes)."""
    cfg = model.config.to_dict()
    cfg.pop("preset")
    cfg.pop("scale_net")
    return _arch_hash(model.state_dict(), cfg)


def _atomic_save(obj: dict, path: str | os.PathLike) -> None:
    atomic_write(path, lambda handle: torch.save(obj, handle))


def _scale_entry(scale_net: ScaleNet) -> dict:
    return {"config_json": json.dumps(asdict(scale_net.cfg)),
            "state_dict": {k: v.detach().cpu() for k, v in scale_net.state_dict().items()}}


def save_checkpoint(path: str | os.PathLike, model: LaPoseNet, scale_net: ScaleNet | None = None,
                    extra: dict | None = None, depth_calibration: DepthCalibration | None = None) -> None:
    """Write ``model`` (and optionally ``scale_net``) to ``path`` atomically.

    ``extra`` (JSON-serialisable: e.g. training step, data description) is stored as JSON;
    ``depth_calibration`` (:mod:`.calibration`) is stored beside the weights when given.
    """
    state = {k: v.detach().cpu() for k, v in model.state_dict().items()}
    obj = {
        "format": POSE_FORMAT,
        "format_version": FORMAT_VERSION,
        "lapose_version": __version__,
        "preset": model.config.preset,
        "config_json": json.dumps(model.config.to_dict()),
        "architecture": architecture_id(model),
        "category_mean_sizes": model.mean_sizes.detach().cpu().clone(),
        "frozen_streams": list(model.frozen_streams),
        "state_dict": state,
        "scale_net": _scale_entry(scale_net) if scale_net is not None else None,
        "extra_json": json.dumps(extra or {}),
    }
    if depth_calibration is not None:
        obj["depth_calibration_json"] = json.dumps(depth_calibration.to_dict())
    _atomic_save(obj, path)


def save_scale_checkpoint(path: str | os.PathLike, scale_net: ScaleNet, extra: dict | None = None) -> None:
    """Write a scale net alone to ``path`` atomically."""
    obj = {"format": SCALE_FORMAT, "format_version": FORMAT_VERSION, "lapose_version": __version__,
           **_scale_entry(scale_net), "extra_json": json.dumps(extra or {})}
    _atomic_save(obj, path)


def _read(path: str | os.PathLike) -> dict:
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint not found: {path}")
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"cannot read checkpoint {path}: {exc}") from exc
    if not isinstance(obj, dict) or "format" not in obj:
        raise ValueError(f"{path} is not a LaPose checkpoint (no 'format' entry); for backbone weights use "
                         "build_model(..., dino_weights=/conv_weights=)")
    if obj.get("format_version", 0) > FORMAT_VERSION:
        raise ValueError(f"{path} has checkpoint format version {obj['format_version']}; this lapose "
                         f"({__version__}) reads up to {FORMAT_VERSION}")
    return obj


def _state_mismatch(expected: dict, got: dict) -> str:
    missing = sorted(set(expected) - set(got))
    unexpected = sorted(set(got) - set(expected))
    shapes = [f"{k} {tuple(got[k].shape)} vs {tuple(expected[k].shape)}" for k in sorted(set(expected) & set(got))
              if tuple(got[k].shape) != tuple(expected[k].shape)]
    parts = []
    if missing:
        parts.append(f"missing keys {missing[:6]}{' …' if len(missing) > 6 else ''} ({len(missing)})")
    if unexpected:
        parts.append(f"unexpected keys {unexpected[:6]}{' …' if len(unexpected) > 6 else ''} ({len(unexpected)})")
    if shapes:
        parts.append(f"shape mismatches {shapes[:4]}{' …' if len(shapes) > 4 else ''} ({len(shapes)})")
    return "; ".join(parts)


@dataclass
class LoadedCheckpoint:
    """What :func:`load_checkpoint` returns."""

    model: LaPoseNet
    scale_net: ScaleNet | None
    config: ModelConfig
    lapose_version: str
    extra: dict = field(default_factory=dict)
    #: The checkpoint's depth calibration (already set on ``model.depth_scale``), or ``None``.
    depth_calibration: DepthCalibration | None = None


def _build_scale_net(entry: dict, path: str) -> ScaleNet:
    cfg = ScaleNetConfig(**json.loads(entry["config_json"]))
    net = ScaleNet(cfg)
    problem = _state_mismatch(net.state_dict(), entry["state_dict"])
    if problem:
        raise ValueError(f"scale net in {path} does not match its own config ({cfg.arch}): {problem}")
    net.load_state_dict(entry["state_dict"])
    return net


def load_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu") -> LoadedCheckpoint:
    """Rebuild the network (and scale net, if stored) of a pose checkpoint, in eval mode."""
    path = os.fspath(path)
    obj = _read(path)
    if obj["format"] == SCALE_FORMAT:
        raise ValueError(f"{path} is a scale-net checkpoint; expected a pose-network checkpoint "
                         f"(format {POSE_FORMAT!r}); pass it as the scale checkpoint instead")
    if obj["format"] != POSE_FORMAT:
        raise ValueError(f"{path} has unknown checkpoint format {obj['format']!r}; expected {POSE_FORMAT!r}")
    config = ModelConfig.from_dict(json.loads(obj["config_json"]))
    model = LaPoseNet(config)
    if "dino" in obj.get("frozen_streams", []) and model.extractor is not None:
        model.extractor.freeze()
    problem = _state_mismatch(model.state_dict(), obj["state_dict"])
    if problem:
        raise ValueError(f"checkpoint {path} (preset {obj.get('preset')!r}) does not match the architecture "
                         f"its config describes: {problem}")
    model.load_state_dict(obj["state_dict"])
    calibration = _calibration_of(obj, path)
    if calibration is not None:
        model.depth_scale, model.depth_edges = calibration.tensors()
    scale = _build_scale_net(obj["scale_net"], path) if obj.get("scale_net") else None
    model.to(device).eval()
    if scale is not None:
        scale.to(device).eval()
    return LoadedCheckpoint(model, scale, config, str(obj.get("lapose_version")),
                            json.loads(obj.get("extra_json", "{}")), calibration)


def _read_pose(path: str | os.PathLike) -> dict:
    """:func:`_read`, refusing anything but a pose checkpoint."""
    obj = _read(path)
    if obj["format"] != POSE_FORMAT:
        raise ValueError(f"{os.fspath(path)} has format {obj['format']!r}; expected a pose checkpoint "
                         f"({POSE_FORMAT!r})")
    return obj


def _calibration_of(obj: dict, path: str | os.PathLike) -> DepthCalibration | None:
    if not obj.get("depth_calibration_json"):
        return None
    return DepthCalibration.from_dict(json.loads(obj["depth_calibration_json"]),
                                      f"{os.fspath(path)}: depth_calibration_json")


def read_depth_calibration(path: str | os.PathLike) -> DepthCalibration | None:
    """The depth calibration stored in pose checkpoint ``path``, or ``None`` (no model is built)."""
    return _calibration_of(_read_pose(path), path)


def read_checkpoint_extra(path: str | os.PathLike) -> dict:
    """The ``extra`` provenance stored in pose checkpoint ``path`` (e.g. ``train_config``); no model is built."""
    return json.loads(_read_pose(path).get("extra_json") or "{}")


def checkpoint_config(path: str | os.PathLike) -> ModelConfig:
    """The :class:`ModelConfig` stored in pose checkpoint ``path`` (no model is built)."""
    return ModelConfig.from_dict(json.loads(_read_pose(path)["config_json"]))


def load_into(model: LaPoseNet, path: str | os.PathLike, partial: bool = False) -> list[str]:
    """Load the weights of checkpoint ``path`` into an existing ``model`` (e.g. to resume training).

    Raises ``ValueError`` when the checkpoint was saved for another architecture, naming both
    presets and the differing keys.  With ``partial`` every tensor whose name and shape match is
    loaded and the others keep the model's own values; returns the names of those (empty list
    when everything was loaded).  A partial load that matches under half of the model's tensors
    is refused: that is another model, not a changed head.
    """
    path = os.fspath(path)
    obj = _read_pose(path)
    mine = architecture_id(model)
    if partial and obj.get("architecture") != mine:
        own = model.state_dict()
        theirs = obj["state_dict"]
        matching = {k: v for k, v in theirs.items() if k in own and tuple(v.shape) == tuple(own[k].shape)}
        if len(matching) < len(own) / 2:
            raise ValueError(f"checkpoint {path} (preset {obj.get('preset')!r}) shares only {len(matching)} of "
                             f"{len(own)} tensors with this model (preset {model.config.preset!r}); a partial "
                             "init needs the same backbone")
        model.load_state_dict(matching, strict=False)
        return sorted(set(own) - set(matching))
    if obj.get("architecture") != mine:
        theirs = _flatten(json.loads(obj["config_json"]))
        own = _flatten(model.config.to_dict())
        fields = [f"{k}: {theirs.get(k)!r} vs {own.get(k)!r}" for k in sorted(set(theirs) | set(own))
                  if theirs.get(k) != own.get(k) and k != "preset" and not k.startswith("scale_net.")]
        detail = _state_mismatch(model.state_dict(), obj["state_dict"]) or "same tensors"
        raise ValueError(f"checkpoint {path} was saved for another architecture (preset {obj.get('preset')!r}, "
                         f"id {obj.get('architecture')}) than this model (preset {model.config.preset!r}, id {mine}); "
                         f"config differs in {'; '.join(fields[:8]) or 'nothing'}; {detail}")
    model.load_state_dict(obj["state_dict"])
    return []


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = list(v) if isinstance(v, tuple) else v
    return out


def load_scale_checkpoint(path: str | os.PathLike, device: str | torch.device = "cpu") -> ScaleNet:
    """A scale net from a scale-net checkpoint or from a pose checkpoint that embeds one."""
    path = os.fspath(path)
    obj = _read(path)
    if obj["format"] == SCALE_FORMAT:
        net = _build_scale_net(obj, path)
    elif obj["format"] == POSE_FORMAT and obj.get("scale_net"):
        net = _build_scale_net(obj["scale_net"], path)
    else:
        raise ValueError(f"{path} holds no scale net (format {obj['format']!r})")
    return net.to(device).eval()


def write_random_checkpoint(path: str | os.PathLike, preset_name: str = "tiny", with_scale_net: bool = True,
                            seed: int = 0) -> str:
    """Write a randomly initialised pose network (+ scale net) of a preset — for tests and demos.

    Returns ``path``.  The weights are not trained; poses it predicts are meaningless.
    """
    torch.manual_seed(seed)
    config = preset(preset_name)
    model = LaPoseNet(config)
    scale = ScaleNet(config.scale_net) if with_scale_net else None
    save_checkpoint(path, model, scale, extra={"note": "random initialisation, untrained", "seed": seed})
    return os.fspath(path)
