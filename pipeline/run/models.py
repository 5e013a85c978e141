"""The bundled models of ``lapose run`` (and the API): where they are looked for, and loading them.

Search path, read when this module is imported:

* the folder named by the environment variable ``LAPOSE_MODELS``, when it is set (only that one);
* otherwise ``models/`` of a source checkout, then ``<prefix>/share/lapose-studio/models``, where
  ``pip install`` puts them (the wheel carries them as data files: pyproject.toml).

File names: :data:`POSE_MODEL` (the pose network), :data:`SCALE_MODEL` (its scale net, used with
the bundled pose model only) and :data:`DETECTOR_MODEL` (the instance segmentation).  ``--ckpt``,
``--scale-ckpt`` and ``--detector`` name other files (docs/pipeline.md).
"""
from __future__ import annotations

import os
import sysconfig
from pathlib import Path
from typing import Any, Protocol, Sequence

import numpy as np

from lapose.formats.detections import InstanceDetection
from pipeline.detector import Detector

#: Environment variable naming the folder of the bundled models.
MODELS_ENV = "LAPOSE_MODELS"
POSE_MODEL = "lapose_default.pt"
SCALE_MODEL = "scale_default.pt"
DETECTOR_MODEL = "detector_default.pt"
#: Where ``pip install`` puts the models, relative to an installation scheme's data folder.
INSTALLED_SUBDIR = Path("share") / "lapose-studio" / "models"
CHECKOUT_MODELS = Path(__file__).resolve().parents[2] / "models"


def model_folders(environ: dict[str, str] | None = None) -> tuple[Path, ...]:
    """The folders searched for the bundled models, in order (see the module docstring)."""
    environ = os.environ if environ is None else environ
    if environ.get(MODELS_ENV):
        return (Path(environ[MODELS_ENV]).expanduser(),)
    installed = [Path(sysconfig.get_path("data", scheme)) / INSTALLED_SUBDIR
                 for scheme in (sysconfig.get_default_scheme(), sysconfig.get_preferred_scheme("user"))]
    return tuple(dict.fromkeys([CHECKOUT_MODELS, *installed]))


MODEL_FOLDERS: tuple[Path, ...] = model_folders()
DEFAULT_POSE_CHECKPOINTS: tuple[Path, ...] = tuple(folder / POSE_MODEL for folder in MODEL_FOLDERS)
DEFAULT_SCALE_CHECKPOINTS: tuple[Path, ...] = tuple(folder / SCALE_MODEL for folder in MODEL_FOLDERS)
DEFAULT_DETECTOR_CHECKPOINTS: tuple[Path, ...] = tuple(folder / DETECTOR_MODEL for folder in MODEL_FOLDERS)


class Estimator(Protocol):
    """What the runner needs of ``lapose.model.inference.PoseEstimator``."""

    model_id: str
    version: str

    def predict(self, frames: Sequence[tuple[np.ndarray, Any, list]]) -> list[list[Any]]: ...


class InstanceDetector(Protocol):
    """What the runner needs of ``pipeline.detector.Detector``."""

    def detect(self, images: Sequence[np.ndarray]) -> list[list[InstanceDetection]]: ...


def resolve_checkpoint(path: str | None, defaults: tuple[Path, ...], what: str, help_text: str) -> str:
    """The checkpoint to use: ``path`` (must exist) or the first bundled default that exists."""
    if path is not None:
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{what} checkpoint {path!r} does not exist")
        return path
    for candidate in defaults:
        if candidate.is_file():
            return str(candidate)
    raise ValueError(f"no {what} checkpoint given and no bundled one found "
                     f"({', '.join(str(p) for p in defaults)}; set {MODELS_ENV} to the folder holding them); "
                     f"{help_text}")


def load_estimator(checkpoint: str, scale_checkpoint: str | None, device: str, batch_size: int) -> Estimator:
    """``PoseEstimator.from_checkpoint`` with a clear error for a wrong or corrupt file."""
    from lapose.model.inference import PoseEstimator

    try:
        return PoseEstimator.from_checkpoint(checkpoint, scale_checkpoint=scale_checkpoint, device=device,
                                             batch_size=batch_size)
    except (FileNotFoundError, ValueError) as exc:
        raise ValueError(f"cannot use pose checkpoint {checkpoint!r}: {exc}") from exc
    except Exception as exc:  # torch.load / state-dict errors on a file that is not a LaPose checkpoint
        raise ValueError(f"cannot use pose checkpoint {checkpoint!r}: not a LaPose checkpoint "
                         f"({type(exc).__name__}: {str(exc)[:200]})") from exc


def load_detector(checkpoint: str, device: str, min_score: float = 0.0) -> InstanceDetector:
    """The built-in detector; candidates below ``min_score`` are dropped inside it (fewer full-size masks).

    Pass the least score the run uses (:func:`candidate_floor`).  Greedy NMS decides a box
    only from higher-scored ones, so dropping low scores early changes nothing above it.
    """
    try:
        return Detector.from_checkpoint(checkpoint, device=device,
                                        score_threshold=max(Detector.score_threshold, float(min_score)))
    except (FileNotFoundError, ValueError) as exc:
        raise ValueError(f"cannot use detector checkpoint {checkpoint!r}: {exc}") from exc
    except Exception as exc:
        raise ValueError(f"cannot use detector checkpoint {checkpoint!r}: not a lapose detector checkpoint "
                         f"({type(exc).__name__}: {str(exc)[:200]})") from exc


def bundled_scale_checkpoint() -> str | None:
    """The bundled scale net, if one is installed (it goes with the bundled pose model only)."""
    return next((str(p) for p in DEFAULT_SCALE_CHECKPOINTS if p.is_file()), None)
