"""The run manifest: what a run was given, which frames are finished, and which files it owns.

``OUT/manifest.json`` records the inputs (with a key per frame: file name, size and
modification time), the configuration, the model checksums, one completion record per frame
(``done`` with its object count, or ``failed`` with the error) and the list of every file
the run writes under OUT (``outputs``, written *before* the files are).  Completion is
decided from this record, never from a file merely existing, and the manifest is rewritten
atomically (temp file in OUT, then ``os.replace``) after each chunk of frames, so a kill
leaves either the previous or the next state.

Ownership: ``lapose run`` writes only into a folder it creates, an empty one, or one that
holds its own manifest; a planned output path already taken by a file the manifest does not
list is an error before any work.  ``--overwrite`` deletes exactly the files the manifest
lists (and folders left empty by that); nothing else in OUT is ever touched.

``--resume`` continues a run whose *inference key* (input, camera, detections, model
checksums: everything that changes per-frame model outputs) is unchanged; a frame whose key
changed (another file at that position, edited or replaced) is redone, as are unfinished and
failed ones.  Options that only change the post-processing (scale, smoothing, overlays) may
differ, and the final outputs are then rebuilt.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from lapose.formats.atomic import atomic_write_json as atomic_write_json_file
from lapose.formats.atomic import check_output_folder

MANIFEST_NAME = "manifest.json"
MANIFEST_FORMAT = "lapose-run-manifest"
MANIFEST_VERSION = 2

#: Files every run writes at the top of OUT (the rest depends on the frames and options).
BASE_OUTPUTS: tuple[str, ...] = (MANIFEST_NAME, "poses.jsonl", "summary.json")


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


def _is_temp_of_manifest(name: str) -> bool:
    """A temp file of :mod:`lapose.formats.atomic` left by a kill during the very first manifest write."""
    return name.startswith(f".{MANIFEST_NAME}.") and name.endswith(".tmp")


def _read_existing_manifest(out: Path) -> RunManifest | None:
    """The manifest in OUT, or None when OUT holds none; a file that is not ours is an error."""
    path = out / MANIFEST_NAME
    if not path.exists():
        return None
    if not path.is_file():
        raise RunStateError(f"{path} is not a file, so {out} holds no lapose run; choose an empty or new folder")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RunStateError(f"{path} is not a lapose run manifest ({exc}); {out} is not a lapose run folder: "
                            f"choose an empty or new folder") from exc
    if not isinstance(data, dict) or data.get("format") != MANIFEST_FORMAT:
        raise RunStateError(f"{path} is not a lapose run manifest (no \"format\": \"{MANIFEST_FORMAT}\"), so "
                            f"{out} holds no lapose run; choose an empty or new folder (nothing was changed)")
    return RunManifest(path, data)


def owned_outputs(manifest: RunManifest, planned: list[str]) -> list[str]:
    """Files (relative to OUT) this run folder's manifest lists as its own.

    Manifests written before version 2 have no list: their outputs are taken to be the paths
    the current run would write (the same names, as the layout is fixed by the frames).
    """
    listed = manifest.data.get("outputs")
    return sorted(set(listed if isinstance(listed, list) else planned) | set(BASE_OUTPUTS))


def _collisions(out: Path, planned: list[str], owned: set[str]) -> list[str]:
    """Planned outputs whose path is taken by something the run does not own."""
    problems = []
    parents: set[str] = set()
    for rel in planned:
        if rel not in owned and os.path.lexists(out / rel):
            problems.append(f"{out / rel} (a file the run would write, not written by lapose run)")
        parents.update(str(p) for p in Path(rel).parents if str(p) != ".")
    for rel in sorted(parents):
        target = out / rel
        if os.path.lexists(target) and not target.is_dir():
            problems.append(f"{target} (a file where the run needs a folder)")
    return problems


def check_output(out: str | os.PathLike, planned: list[str], resume: bool, overwrite: bool) -> str:
    """Check, without changing anything, that a run may write ``planned`` (paths relative to OUT).

    Returns the state: ``"new"`` (missing or empty folder) or ``"run"`` (holds a lapose run
    that ``--resume``/``--overwrite`` may continue or replace).  Raises :class:`RunStateError`
    naming the problem otherwise: OUT or a parent is a file, OUT holds other things and no
    manifest, a run is there but neither flag was given, or a planned output path is taken by
    a user's file.
    """
    if resume and overwrite:
        raise RunStateError("give either --resume or --overwrite, not both")
    out = check_output_folder(out, "--out")
    if not out.exists():
        return "new"
    manifest = _read_existing_manifest(out)
    if manifest is None:
        leftovers = sorted(p.name for p in out.iterdir() if not _is_temp_of_manifest(p.name))
        if leftovers:
            raise RunStateError(f"output folder {out} is not empty and holds no lapose run "
                                f"({', '.join(leftovers[:5])}{', ...' if len(leftovers) > 5 else ''}); "
                                f"choose an empty or new folder (nothing was changed)")
        return "new"
    if not (resume or overwrite):
        raise RunStateError(f"{out} already holds a run (status: {manifest.data.get('status', 'unknown')}); pass "
                            f"--resume to finish or update it, or --overwrite to start afresh")
    owned = set(owned_outputs(manifest, planned))
    problems = _collisions(out, planned, owned)
    if problems:
        raise RunStateError(f"cannot write the run in {out}: " + "; ".join(problems[:3])
                            + (f" (+{len(problems) - 3} more)" if len(problems) > 3 else "")
                            + "; move these away or choose another output folder (nothing was changed)")
    return "run"


def remove_outputs(out: Path, owned: list[str]) -> int:
    """Delete the listed files (and temp files of their atomic writes), then folders left empty.

    Only paths in ``owned`` (relative to OUT) are removed; a folder goes only when it is
    empty after that.  Returns the number of files removed.
    """
    removed = 0
    folders: set[Path] = set()
    for rel in owned:
        target = out / rel
        folders.update(p for p in (out / rel).parents if p != out and out in p.parents)
        if target.is_file() or target.is_symlink():
            target.unlink()
            removed += 1
        folder = target.parent
        if folder.is_dir():  # temp siblings of writes a kill interrupted: .<name>.<random>.tmp, .<stem>.<random><ext>
            for pattern in (f".{target.name}.*.tmp", f".{target.stem}.*{target.suffix}"):
                for tmp in folder.glob(pattern):
                    if tmp.is_file():
                        tmp.unlink()
    for folder in sorted(folders, key=lambda p: len(p.parts), reverse=True):
        try:
            folder.rmdir()  # only when empty
        except OSError:
            pass
    return removed


def prepare_output(out: str | os.PathLike, inference: dict, post: dict, frames: list[dict], lapose_version: str,
                   resume: bool, overwrite: bool, outputs: list[str] | None = None) -> tuple[RunManifest, bool]:
    """Set up OUT for a run; returns (manifest, resumed).

    ``frames``: one ``{"index", "image", "key"}`` per input frame (``key`` identifies the
    frame's file: name, size, modification time); ``outputs``: every file the run will write,
    relative to OUT (recorded in the manifest before any is written).

    * new or empty OUT → a fresh manifest;
    * OUT with a manifest → ``--resume`` (same inference key) continues it, redoing frames
      whose key changed; ``--overwrite`` removes the files its manifest lists first;
    * anything else → :class:`RunStateError` from :func:`check_output` (nothing is changed).
    """
    out = Path(out)
    planned = sorted(set(outputs or []) | set(BASE_OUTPUTS))
    state = check_output(out, planned, resume, overwrite)
    if state == "run":
        manifest = RunManifest.load(out)
        if overwrite:
            remove_outputs(out, owned_outputs(manifest, planned))
        else:
            if manifest.data.get("inference_key") != config_hash(inference):
                diff = _differences(manifest.data.get("inference", {}), inference)
                raise RunStateError(f"cannot resume the run in {out}: it was started with different "
                                    f"{', '.join(diff) or 'settings'}; use --overwrite to start afresh")
            _forget_changed_frames(manifest, frames)
            manifest.data["post"] = post
            manifest.data["inputs"] = frames
            manifest.data["outputs"] = sorted(set(owned_outputs(manifest, planned)) | set(planned))
            manifest.data["version"] = MANIFEST_VERSION
            manifest.save()
            return manifest, True
    out.mkdir(parents=True, exist_ok=True)
    manifest = RunManifest.new(out, inference, post, frames, lapose_version)
    manifest.data["outputs"] = planned
    manifest.save()
    return manifest, False


def _forget_changed_frames(manifest: RunManifest, frames: list[dict]) -> list[int]:
    """Drop the completion record of every frame whose file changed since it was processed.

    A frame keeps its record only when the manifest's input at its index has the same key
    (file name, size, modification time); frames past the end of the new input are dropped.
    Returns the indices whose records were dropped.
    """
    old = {int(item["index"]): item for item in manifest.data.get("inputs", []) if isinstance(item, dict)}
    new = {int(item["index"]): item for item in frames}
    dropped = []
    for key in list(manifest.data.get("frames", {})):
        index = int(key)
        before, now = old.get(index), new.get(index)
        if now is None or before is None or before.get("key") != now.get("key") or before.get("image") != now.get("image"):
            del manifest.data["frames"][key]
            dropped.append(index)
    return sorted(dropped)
