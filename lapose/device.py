"""The one device resolver of the project: ``auto`` (the default everywhere), ``cpu`` or ``cuda[:N]``."""
from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

#: The default device of every command and API: a visible CUDA GPU, else the CPU.
DEFAULT_DEVICE = "auto"


def resolve_device(device: "str | torch.device" = DEFAULT_DEVICE) -> "torch.device":
    """``torch.device`` of ``device``.

    ``auto`` → ``cuda`` when torch sees a CUDA GPU, else ``cpu``.  ``ValueError`` when CUDA is
    asked for but none is visible, or for any other device type (the message names the choices).
    """
    import torch  # here, so that the command line can read DEFAULT_DEVICE without loading torch (2.6 s)

    if isinstance(device, str) and device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise ValueError(f"device must be 'auto', 'cpu' or 'cuda[:N]', got {str(device)!r}") from None
    if dev.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'auto', 'cpu' or 'cuda[:N]', got {str(device)!r}")
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"device {str(device)!r} requested but no CUDA GPU is visible to torch "
                         "(use --device cpu or auto)")
    return dev
