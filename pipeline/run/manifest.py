"""The run manifest: what a run was given, and which frames are finished.

``OUT/manifest.json`` records the inputs, the configuration, the model checksums and one
completion record per frame (``done`` with its object count, or ``failed`` with the
error).  Completion is decided from this record, never from a file merely existing, and
the manifest is rewritten atomically (temp file in OUT, then ``os.replace``) after each
chunk of frames, so a kill leaves either the previous or the next state.

``--resume`` continues a run whose *inference key* (inputs, camera, detections, model
checksums: everything that changes per-frame model outputs) is unchanged; options that
only change the post-processing (scale, smoothing, overlays) may differ, and the final
outputs are then rebuilt.  ``--overwrite`` deletes this run's own outputs and starts
afresh; files in OUT that the pipeline did not write are never deleted.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from lapose.formats.atomic import atomic_write_json as atomic_write_json_file

MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = "lapose-run-manifest"
MANIFEST_VERSION = 1

#: Everything the pipeline writes under OUT (removed by --overwrite, nothing else is).
OWNED_PATHS: tuple[str, ...] = ("manifest.json", "poses.jsonl", "world.json", "summary.json", "cache", "overlays",
                                "heatmaps", "overlay.mp4", "exports", "scene.blend", "scene.blend1")


class RunStateError(ValueError):
    """OUT holds something that conflicts with the requested run (message says what to do)."""


def atomic_write_json(path: str | os.PathLike, data: object) -> None:
    """The pipeline's JSON style (indent 1, sorted keys), written atomically."""
    atomic_write_json_file(path, data, indent=1, sort_keys=True)


def file_sha256(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file (a folder: of its sorted file names and contents)."""
    digest = hashlib.sha256()
    path = Path(path)
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    for f in files:
        if path.is_dir():
            digest.update(str(f.relative_to(path)).encode())
        with open(f, "rb") as fh:
            while block := fh.read(chunk):
                digest.update(block)
    return digest.hexdigest()


def config_hash(data: object) -> str:
    """Stable short hash of a JSON-able object (sorted keys)."""
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:16]


@dataclass
class RunManifest:
    """In-memory manifest; :meth:`save` writes it atomically to ``OUT/manifest.json``."""

    path: Path
    data: dict = field(default_factory=dict)

    # ---- construction
    @classmethod
    def new(cls, out: str | os.PathLike, inference: dict, post: dict, frames: list[dict],
            lapose_version: str) -> "RunManifest":
        now = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        data = {
            "format": MANIFEST_FORMAT, "version": MANIFEST_VERSION, "lapose_version": lapose_version,
            "created": now, "updated": now, "status": "running",
            "inference": inference, "inference_key": config_hash(inference),
            "post": post, "inputs": frames, "frames": {}, "summary": None,
        }
        return cls(Path(out) / MANIFEST_NAME, data)

    @classmethod
    def load(cls, out: str | os.PathLike) -> "RunManifest":
        path = Path(out) / MANIFEST_NAME
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise RunStateError(f"cannot read run manifest {path}: {exc}; use --overwrite to start afresh") from exc
        if data.get("format") != MANIFEST_FORMAT:
            raise RunStateError(f"{path} is not a lapose run manifest")
        return cls(path, data)

    # ---- per-frame records
    def frame_record(self, index: int) -> dict | None:
        return self.data["frames"].get(str(index))

    def is_done(self, index: int) -> bool:
        rec = self.frame_record(index)
        return rec is not None and rec.get("status") == "done"

    def mark_done(self, index: int, objects: int, seconds: float) -> None:
        self.data["frames"][str(index)] = {"status": "done", "objects": int(objects), "seconds": round(seconds, 4)}

    def mark_failed(self, index: int, error: str) -> None:
        self.data["frames"][str(index)] = {"status": "failed", "error": error}

    def failed(self) -> dict[int, str]:
        return {int(k): v.get("error", "") for k, v in self.data["frames"].items() if v.get("status") == "failed"}

    def save(self) -> None:
        self.data["updated"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        atomic_write_json(self.path, self.data)


def _differences(old: dict, new: dict, prefix: str = "") -> list[str]:
    keys = sorted(set(old) | set(new))
    out = []
    for key in keys:
        a, b = old.get(key), new.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}")
    return out


def prepare_output(out: str | os.PathLike, inference: dict, post: dict, frames: list[dict], lapose_version: str,
                   resume: bool, overwrite: bool) -> tuple[RunManifest, bool]:
    """Set up OUT for a run; returns (manifest, resumed).

    * new or empty OUT → a fresh manifest;
    * OUT with a manifest → ``--resume`` (same inference key) continues it, ``--overwrite``
      removes the run's own files first, neither is an error;
    * OUT with other content and no manifest → an error (nothing is deleted).
    """
    if resume and overwrite:
        raise RunStateError("give either --resume or --overwrite, not both")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RunStateError(f"output {out} exists and is not a folder")
    manifest_path = out / MANIFEST_NAME
    if manifest_path.exists():
        if overwrite:
            for name in OWNED_PATHS:
                target = out / name
                if target.is_dir():
                    shutil.rmtree(target)
                elif target.exists():
                    target.unlink()
        elif resume:
            manifest = RunManifest.load(out)
            if manifest.data.get("inference_key") != config_hash(inference):
                diff = _differences(manifest.data.get("inference", {}), inference)
                raise RunStateError(f"cannot resume the run in {out}: it was started with different "
                                    f"{', '.join(diff) or 'settings'}; use --overwrite to start afresh")
            manifest.data["post"] = post
            return manifest, True
        else:
            status = json.loads(manifest_path.read_text(encoding="utf-8")).get("status", "unknown") \
                if manifest_path.stat().st_size else "unknown"
            raise RunStateError(f"{out} already holds a run (status: {status}); pass --resume to finish or "
                                f"update it, or --overwrite to start afresh")
    elif out.exists() and any(out.iterdir()):
        leftovers = sorted(p.name for p in out.iterdir())
        if not all(name.startswith(".manifest.json.") or name in OWNED_PATHS for name in leftovers):
            raise RunStateError(f"output folder {out} is not empty and holds no lapose run "
                                f"({', '.join(leftovers[:5])}); choose an empty or new folder")
    elif resume:
        pass  # nothing to resume: a plain fresh run
    out.mkdir(parents=True, exist_ok=True)
    manifest = RunManifest.new(out, inference, post, frames, lapose_version)
    manifest.save()
    return manifest, False
