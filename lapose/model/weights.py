"""Reading pretrained backbone weights from local files (never from the network).

Supported formats:

* DINOv2 — the official release ``.pth`` (``dinov2_vits14_pretrain.pth``: ``cls_token``,
  ``pos_embed`` 1×1370×384, ``mask_token``, ``blocks.N.…``, ``norm.…``; chunked ``blocks.C.N.``
  too) and timm's format (the same names without ``mask_token``, ``.pth`` or ``.safetensors``).
* ConvNeXt — timm classifier checkpoints (``stem.0.…``, ``stages.K.…``, ``head.…``) and timm
  ``features_only`` names (``stem_0.…``, ``stages_K.…``).

Any mismatch raises ``ValueError`` naming the missing and unexpected keys.
"""
from __future__ import annotations

import os
import re
from collections.abc import Iterable, Mapping

import torch

#: Wrapper keys under which training scripts nest a state dict.
_NESTING_KEYS = ("state_dict", "model", "teacher", "module", "model_state")
#: Prefixes stripped when every key carries them.
_PREFIXES = ("module.", "model.", "backbone.", "teacher.", "encoder.", "extractor.", "vit.", "body.")


def read_state_dict(path: str | os.PathLike) -> dict[str, torch.Tensor]:
    """Tensors of a ``.pth``/``.pt``/``.bin`` (torch) or ``.safetensors`` file, un-nested.

    ``FileNotFoundError`` for a missing file, ``ValueError`` when it holds no tensors.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"weights file not found: {path}")
    if path.endswith(".safetensors"):
        from safetensors.torch import load_file

        data: object = load_file(path, device="cpu")
    else:
        try:
            data = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # unpickling errors carry unhelpful types; name the file
            raise ValueError(f"cannot read weights file {path}: {exc}") from exc
    for _ in range(3):
        if isinstance(data, Mapping):
            nested = [k for k in _NESTING_KEYS if isinstance(data.get(k), Mapping)]
            if nested and not any(torch.is_tensor(v) for v in data.values()):
                data = data[nested[0]]
                continue
        break
    if not isinstance(data, Mapping) or not any(torch.is_tensor(v) for v in data.values()):
        raise ValueError(f"weights file {path} holds no state dict (a mapping of parameter names to tensors)")
    state = {str(k): v for k, v in data.items() if torch.is_tensor(v)}
    changed = True
    while changed:
        changed = False
        for prefix in _PREFIXES:
            if state and all(k.startswith(prefix) for k in state):
                state = {k[len(prefix):]: v for k, v in state.items()}
                changed = True
    return state


def _preview(keys: Iterable[str], limit: int = 8) -> str:
    keys = sorted(keys)
    shown = ", ".join(keys[:limit])
    return f"{shown}{', …' if len(keys) > limit else ''} ({len(keys)} in all)"


def load_checked(module: torch.nn.Module, state: Mapping[str, torch.Tensor], *, what: str, path: str,
                 ignored: Iterable[str] = (), hint: str = "") -> None:
    """Load ``state`` into ``module`` exactly, or raise ``ValueError`` naming the mismatch.

    ``ignored`` are regular expressions of file keys that are known and deliberately unused
    (e.g. the final LayerNorm, a classifier head).
    """
    patterns = [re.compile(p) for p in ignored]
    state = {k: v for k, v in state.items() if not any(p.fullmatch(k) for p in patterns)}
    own = module.state_dict()
    missing = set(own) - set(state)
    unexpected = set(state) - set(own)
    problems = []
    if missing:
        problems.append(f"missing keys: {_preview(missing)}")
    if unexpected:
        problems.append(f"unexpected keys: {_preview(unexpected)}")
    shape_errors = [f"{k} file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
                    for k in sorted(set(own) & set(state)) if state[k].shape != own[k].shape]
    if shape_errors:
        problems.append("shape mismatches: " + "; ".join(shape_errors[:6])
                        + (" …" if len(shape_errors) > 6 else ""))
    if problems:
        raise ValueError(f"{what} weights file {path} does not match the model: " + " | ".join(problems)
                         + (f". {hint}" if hint else ""))
    module.load_state_dict({k: v.to(own[k].dtype) for k, v in state.items()}, strict=True)


def convert_dinov2_state(state: Mapping[str, torch.Tensor], grid: int) -> dict[str, torch.Tensor]:
    """Official DINOv2 / timm ViT names → our timm ViT names, position embedding resampled to ``grid``²."""
    from timm.layers import resample_abs_pos_embed

    out: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        if key == "mask_token":  # only used by DINOv2's masked-image training
            continue
        key = re.sub(r"^blocks\.\d+\.(\d+)\.", r"blocks.\1.", key)  # block_chunks > 0 layout
        out[key] = value
    pos = out.get("pos_embed")
    if pos is not None and pos.ndim == 3:
        n_patches = pos.shape[1] - 1
        if n_patches != grid * grid:
            out["pos_embed"] = resample_abs_pos_embed(pos.float(), new_size=[grid, grid], num_prefix_tokens=1,
                                                      interpolation="bicubic", antialias=True)
    return out


def convert_convnext_state(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """timm ConvNeXt classifier names → timm ``features_only`` names (``stem.0`` → ``stem_0``)."""
    out: dict[str, torch.Tensor] = {}
    for key, value in state.items():
        key = re.sub(r"^stem\.(\d+)\.", r"stem_\1.", key)
        key = re.sub(r"^stages\.(\d+)\.", r"stages_\1.", key)
        out[key] = value
    return out
