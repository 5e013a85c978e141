"""Numeric precision of the network's forward pass: ``fp32`` or ``bf16`` (autocast).

``bf16`` runs the streams, heads and conv-PnP under ``torch.autocast(dtype=torch.bfloat16)``
(AMX/AVX-512-BF16 on recent x86 CPUs, tensor cores on GPUs).  Everything numerically delicate
stays in fp32 by construction: the outputs are cast back to fp32 (:func:`outputs_to_fp32`) before
the pose is decoded (Gram–Schmidt of rot6d, ray rotation, δz → t), before the Laplace/Gaussian
NOCS losses (exp of −log σ²) and before the pose losses; autocast itself keeps reductions,
normalisations and softmax in fp32.  docs/training.md gives the measured speed and accuracy.
"""
from __future__ import annotations

import contextlib
from typing import Literal

import torch

Precision = Literal["fp32", "bf16"]
PRECISIONS: tuple[str, ...] = ("fp32", "bf16")


def check_precision(precision: str) -> str:
    """``precision`` if it is one of :data:`PRECISIONS`, else ``ValueError`` naming the choices."""
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")
    return precision


def has_fast_bf16(device: torch.device | str) -> bool:
    """Whether ``device`` runs bf16 matmuls natively: a CUDA GPU with bf16 support, or a CPU
    whose flags (``/proc/cpuinfo``) include AMX-BF16 or AVX-512-BF16.  Elsewhere bf16 is
    emulated and slower than fp32."""
    dev = torch.device(device)
    if dev.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    try:
        with open("/proc/cpuinfo") as handle:
            flags = set(next((line for line in handle if line.startswith("flags")), "").split())
    except OSError:
        return False
    return bool({"amx_bf16", "avx512_bf16"} & flags)


def resolve_precision(precision: str, device: torch.device | str) -> str:
    """``auto`` → ``bf16`` where :func:`has_fast_bf16`, else ``fp32``; other values are checked."""
    if precision == "auto":
        return "bf16" if has_fast_bf16(device) else "fp32"
    return check_precision(precision)


def forward_context(device: torch.device | str, precision: str):
    """Context manager for the network forward: bf16 autocast on ``device``, or nothing for fp32."""
    check_precision(precision)
    if precision == "fp32":
        return contextlib.nullcontext()
    return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)


def outputs_to_fp32(outputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Floating-point tensors of ``outputs`` as fp32 (the decoding and the losses run in fp32)."""
    return {k: (v.float() if torch.is_tensor(v) and v.is_floating_point() else v) for k, v in outputs.items()}
