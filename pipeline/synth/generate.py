"""Generate a NOCS-layout dataset: worker processes, completion record, resume, manifest.

Layout (docs/data_generator.md): image ``i`` of split ``s`` has the prefix
``<out>/<s>/<i // 10:05d>/<i % 10:04d>`` (CAMERA25 style: ten images per folder), plus
``camera.json``, ``<s>_list.txt``, ``manifest.json`` and ``obj_models/`` at the root.

Determinism: image ``i`` is drawn from ``SeedSequence([seed, split code, i])`` and rendered with
a fixed Cycles seed, so its labels do not depend on the worker count, the order of work or
on resuming.  Resume: each worker appends one JSON line per finished image to its own file
under ``<out>/.progress/`` *after* all six files are in place (each written atomically); a
restarted run skips exactly the images found there.
"""
from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import glob
import importlib.util
import json
import logging
import multiprocessing as mp
import os
import pickle
import re
import sys
import tempfile
import time
from dataclasses import dataclass, field
from typing import Callable, Iterable

import numpy as np
from tqdm import tqdm

from lapose import __version__
from lapose.categories import CATEGORIES, category
from lapose.errors import UserError
from lapose.formats import nocs_dataset as nd

from .appearance import appearance_sources, check_appearance
from .render import RenderConfig
from .scene import SceneConfig, sample_scene
from .shapes import (DEFAULT_POOL_SIZE, SPLIT_CODES, Shape, find_user_meshes, load_user_mesh, make_shape,
                     parse_shape_id)

GENERATOR_VERSION = "1.0.0"
#: Version of the user-mesh handling (2: mugs split into body + handle, ±20 % size, own materials);
#: in the run settings of runs with ``--meshes`` only, so other folders resume as before.
USER_MESH_VERSION = 2
#: Scene settings added after 1.0.0, left out of the run settings at these values (the earlier behaviour).
LATER_SCENE_DEFAULTS = {"appearance": "plain", "focal_jitter": 0.0, "principal_jitter": 0.0, "object_looks": "scene"}
PROGRESS_DIR = ".progress"
STAGING_DIR = ".staging"
log = logging.getLogger("lapose.synth")


class GeneratorError(UserError, RuntimeError):
    """A run cannot start or go on for a reason the user can fix (printed without a traceback)."""


@dataclass(frozen=True)
class GenerateConfig:
    """A dataset generation run.  ``out`` is the dataset root; ``images`` the split's total."""

    out: str
    images: int
    seed: int = 0
    split: str = "train"
    workers: int = 2
    #: Cycles threads per worker; 0 = cores // workers.
    threads_per_worker: int = 0
    render: RenderConfig = field(default_factory=RenderConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    #: Shapes per category in the split's pool, and the seed of the shape library.
    pool_size: int = 0
    library_seed: int = 0
    #: Optional folder of user meshes ``<folder>/<category>/*.obj|glb|ply``.
    meshes: str | None = None
    #: Render user meshes with their own materials/textures/colours where the file has them.
    mesh_materials: bool = True
    #: Stop after rendering this many new images (None = all); the run can be resumed.
    limit: int | None = None
    #: Pin each worker process to its own cores when workers × threads fits (see ``worker_core_sets``).
    pin_workers: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        if self.split not in SPLIT_CODES:
            raise ValueError(f"--split must be one of {', '.join(SPLIT_CODES)}, got {self.split!r}")
        if self.images < 1:
            raise ValueError(f"--images must be >= 1, got {self.images}")
        if self.workers < 1:
            raise ValueError(f"--workers must be >= 1, got {self.workers}")
        if self.seed < 0:
            raise ValueError(f"--seed must be >= 0, got {self.seed}")
        if self.pool_size < 0:
            raise ValueError(f"pool size must be >= 0, got {self.pool_size}")
        if self.library_seed < 0:
            raise ValueError(f"--library-seed must be >= 0, got {self.library_seed}")
        if self.limit is not None and self.limit < 0:
            raise ValueError(f"--limit must be >= 0, got {self.limit}")

    @property
    def effective_pool_size(self) -> int:
        return self.pool_size or DEFAULT_POOL_SIZE[self.split]

    def fingerprint(self) -> dict:
        """Everything that changes the images (not the count, workers, threads or limit)."""
        scene = dataclasses.asdict(self.scene)
        scene["intrinsics"] = self.scene.intrinsics.to_dict()
        for name, default in LATER_SCENE_DEFAULTS.items():  # recorded only when used: earlier folders resume
            if scene[name] == default:
                scene.pop(name)
        scene.pop("appearance", None)
        scene.update(appearance_settings(self.scene.appearance))
        render = dataclasses.asdict(self.render)
        render.pop("threads")
        return {"generator_version": GENERATOR_VERSION, "seed": self.seed, "split": self.split,
                "pool_size": self.effective_pool_size, "library_seed": self.library_seed,
                "meshes": os.path.abspath(self.meshes) if self.meshes else None,
                **({"user_meshes": {"version": USER_MESH_VERSION, "materials": self.mesh_materials}}
                   if self.meshes else {}),
                "scene": json.loads(json.dumps(scene)), "render": render}


def appearance_settings(appearance: str) -> dict:
    """The run-settings entries of an appearance preset: none for "plain" (so folders made before
    the presets existed keep their settings and resume), else its name and photo/HDRI sources."""
    if appearance == "plain":
        return {}
    return {"appearance": appearance, "appearance_sources": appearance_sources()}


def image_prefix(split: str, index: int) -> str:
    """Root-relative prefix of image ``index`` (``train/00012/0003``)."""
    return f"{split}/{index // 10:05d}/{index % 10:04d}"


def image_rng(seed: int, split: str, index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([int(seed), SPLIT_CODES[split], int(index)]))


class ShapeLibrary:
    """Picks shapes for a split: procedural pool members, or user meshes where given.

    A user mesh is loaded once per process and drawn at the category mean size × U(0.8, 1.2),
    like the procedural shapes.
    """

    def __init__(self, split: str, pool_size: int, library_seed: int = 0, meshes: str | None = None,
                 mesh_materials: bool = True):
        self.split, self.pool_size, self.library_seed = split, pool_size, library_seed
        self.user = find_user_meshes(meshes) if meshes else {}
        self.mesh_materials = mesh_materials
        self._loaded: dict[str, Shape] = {}

    def user_shape(self, path: str, category_name: str) -> Shape:
        """The normalised user mesh at ``path`` (cached), at the category mean size."""
        if path not in self._loaded:
            self._loaded[path] = load_user_mesh(path, category_name, keep_materials=self.mesh_materials)
        return self._loaded[path]

    def __call__(self, category_name: str, rng: np.random.Generator) -> Shape:
        paths = self.user.get(category_name)
        if paths:
            shape = self.user_shape(paths[int(rng.integers(len(paths)))], category_name)
            return dataclasses.replace(shape, diagonal=shape.diagonal * float(rng.uniform(0.8, 1.2)))
        return make_shape(category_name, self.split, int(rng.integers(self.pool_size)), self.library_seed)

    def check_user_meshes(self) -> None:
        """Load every user mesh once; raises ``ValueError`` naming the first file that cannot be used."""
        for name, paths in self.user.items():
            for path in paths:
                self.user_shape(path, name)


# --------------------------------------------------------------------------------------
# Completion record
# --------------------------------------------------------------------------------------
def read_records(out: str, split: str) -> dict[int, dict]:
    """Finished images of ``split`` by index, from every worker's record file.

    A line cut short by a kill is ignored (that image is rendered again).
    """
    done: dict[int, dict] = {}
    for path in sorted(glob.glob(os.path.join(out, PROGRESS_DIR, f"{split}.*.jsonl"))):
        with open(path, encoding="utf-8") as handle:
            for line in handle:
                try:
                    record = json.loads(line)
                except json.JSONDecodeError:
                    continue
                if isinstance(record, dict) and "index" in record:
                    done[int(record["index"])] = record
    return done


def _append_record(out: str, split: str, record: dict) -> None:
    path = os.path.join(out, PROGRESS_DIR, f"{split}.{os.getpid()}.jsonl")
    with open(path, "a", encoding="utf-8") as handle:
        handle.write(json.dumps(record, sort_keys=True) + "\n")
        handle.flush()
        os.fsync(handle.fileno())


# --------------------------------------------------------------------------------------
# Worker side (runs in a spawned process that imports bpy itself)
# --------------------------------------------------------------------------------------
def _worker_render(config: GenerateConfig, indices: list[int]) -> list[dict]:
    """Render ``indices`` in this process; returns their records (also appended to the record file)."""
    from .render import Renderer  # noqa: PLC0415 - imports bpy

    library = ShapeLibrary(config.split, config.effective_pool_size, config.library_seed, config.meshes,
                           config.mesh_materials)
    renderer = Renderer(config.render, os.path.join(config.out, STAGING_DIR))
    records = []
    for index in indices:
        start = time.perf_counter()
        spec = draw_scene(config, library, index)
        renderer.build(spec)
        prefix = os.path.join(config.out, image_prefix(config.split, index))
        if spec.intrinsics != config.scene.intrinsics:  # intrinsics variety: this image's own K
            os.makedirs(os.path.dirname(prefix), exist_ok=True)
            nd.write_image_camera(prefix, spec.intrinsics)
        record = renderer.render_to_prefix(prefix, cycles_seed=index)
        record["prefix"] = image_prefix(config.split, index)
        record["index"] = index
        record["seconds"]["total"] = round(time.perf_counter() - start, 4)
        record["finished_at"] = round(time.time(), 3)
        if hasattr(os, "sched_getaffinity"):  # which cores rendered it (worker pinning, for the benchmark)
            record["cpus"] = sorted(os.sched_getaffinity(0))
        _append_record(config.out, config.split, record)
        records.append(record)
    return records


def draw_scene(config: GenerateConfig, library: ShapeLibrary, index: int, attempts: int = 8):
    """Scene of image ``index``; a draw that cannot be framed is redrawn from a derived seed (deterministic)."""
    for attempt in range(attempts):
        rng = image_rng(config.seed, config.split, index) if attempt == 0 else np.random.default_rng(
            np.random.SeedSequence([int(config.seed), SPLIT_CODES[config.split], int(index), attempt]))
        try:
            return sample_scene(rng, config.scene, library)
        except RuntimeError:
            continue
    raise GeneratorError(f"image {index}: no scene could be framed in {attempts} draws; allow fewer objects "
                         f"or another camera")


def _quiet_worker_init(counter=None, core_sets: list[list[int]] | None = None) -> None:
    """Prepare a spawned worker before it imports bpy.

    * A parent that imported bpy itself passes on Blender's ``scripts/modules`` path, where a
      ``bpy`` package that needs Blender's built-in ``_bpy`` would shadow the bpy wheel: drop it.
    * Keep Blender's per-render chatter off the parent's terminal (Blender writes to fd 1).
    * With ``core_sets``, pin this worker to the next set of cores (see :func:`worker_core_sets`).
    """
    sys.path[:] = [p for p in sys.path if not re.search(r"[\\/]bpy[\\/]\d+\.\d+[\\/]scripts", p)]
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    if counter is not None and core_sets:
        with counter.get_lock():
            slot = counter.value
            counter.value += 1
        try:
            os.sched_setaffinity(0, core_sets[slot % len(core_sets)])
        except OSError:
            pass  # a container that forbids it: run unpinned


def worker_core_sets(workers: int, threads: int) -> list[list[int]] | None:
    """Disjoint CPU sets, one per worker, when ``workers × threads`` fits the cores this process may use.

    Why: a Cycles process rendering with ``threads`` threads keeps one more thread busy-waiting;
    unpinned, those spinners take CPU from the other workers' render threads.  Pinned, each
    worker's spinner only competes with its own threads (docs/benchmarks.md, "Data generator").
    Returns None (no pinning) for one worker, when the threads do not fit the cores, or off Linux.
    """
    if workers < 2 or not hasattr(os, "sched_getaffinity"):
        return None
    cores = sorted(os.sched_getaffinity(0))
    if workers * threads > len(cores):
        return None
    return [cores[k * threads:(k + 1) * threads] for k in range(workers)]


# --------------------------------------------------------------------------------------
# Driver
# --------------------------------------------------------------------------------------
def check_output_folder(out: str) -> None:
    """Create ``out`` if needed and prove it is writable; raise ``PermissionError``/``ValueError`` otherwise."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise ValueError(f"output {out!r} exists and is not a folder")
    try:
        os.makedirs(out, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write-test-"):
            pass
    except OSError as exc:
        raise PermissionError(f"output folder {out!r} is not writable: {exc.strerror or exc}") from exc


def check_blender() -> None:
    if importlib.util.find_spec("bpy") is None:
        raise GeneratorError("the data generator needs the 'bpy' module (pip install bpy==5.0.1, "
                           "or `make venv`)")


def _check_fingerprint(config: GenerateConfig) -> None:
    path = os.path.join(config.out, PROGRESS_DIR, f"{config.split}.config.json")
    fingerprint = config.fingerprint()
    if os.path.exists(path):
        with open(path, encoding="utf-8") as handle:
            previous = json.load(handle)
        if previous != fingerprint:
            changed = sorted(k for k in set(previous) | set(fingerprint) if previous.get(k) != fingerprint.get(k))
            raise ValueError(f"{config.out} already holds a {config.split} split made with other settings "
                             f"({', '.join(changed)} differ); resume with the same arguments or use a new folder")
    else:
        nd.atomic_write_text(path, json.dumps(fingerprint, indent=2, sort_keys=True) + "\n")
    camera_path = os.path.join(config.out, nd.CAMERA_FILE)
    if os.path.exists(camera_path):
        if nd.read_camera(camera_path) != config.scene.intrinsics:
            raise ValueError(f"{camera_path} has other intrinsics than this run; use a new folder")
    else:
        nd.write_camera(camera_path, config.scene.intrinsics)


def _remove_empty(folder: str) -> None:
    try:
        os.rmdir(folder)
    except OSError:
        pass  # absent, or still holds a file of a concurrent run


class RunLock:
    """``<out>/.progress/<name>.lock`` holding the pid of the run writing that split.

    A second live run on the same split is refused; a lock left by a killed run is taken over,
    and the temporary files that run left behind are removed.
    """

    def __init__(self, out: str, name: str):
        self.path = os.path.join(out, PROGRESS_DIR, f"{name}.lock")

    def __enter__(self) -> "RunLock":
        while True:
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    with open(self.path, encoding="utf-8") as handle:
                        pid = int(handle.read().strip() or 0)
                except (OSError, ValueError):
                    pid = 0
                if pid and pid != os.getpid() and _alive(pid):
                    raise GeneratorError(f"another run (pid {pid}) is writing {self.path[:-5]}; "
                                       f"wait for it or stop it first") from None
                os.unlink(self.path)  # stale lock of a killed run
                continue
            with os.fdopen(fd, "w", encoding="utf-8") as handle:
                handle.write(str(os.getpid()))
            return self

    def __exit__(self, *exc) -> None:
        try:
            os.unlink(self.path)
        except OSError:
            pass


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temporaries(folders: Iterable[str]) -> int:
    """Delete ``.tmp-*`` files (half-written files of a killed run) below ``folders``; returns the count."""
    removed = 0
    for folder in folders:
        for path in glob.glob(os.path.join(folder, "**", ".tmp-*"), recursive=True):
            try:
                os.unlink(path)
                removed += 1
            except OSError:
                pass
    return removed


def _chunks(items: list[int], size: int) -> Iterable[list[int]]:
    for start in range(0, len(items), size):
        yield items[start:start + size]


def generate(config: GenerateConfig, on_progress: Callable[[dict], None] | None = None) -> dict:
    """Render the missing images of ``config`` and write list files + manifest; returns the manifest.

    Bad settings and an unwritable output raise before anything is rendered.
    """
    check_blender()
    check_appearance(config.scene.appearance)
    check_output_folder(config.out)
    if config.meshes:  # fail early on a bad mesh folder or an unusable mesh
        ShapeLibrary(config.split, 1, meshes=config.meshes, mesh_materials=config.mesh_materials).check_user_meshes()
    os.makedirs(os.path.join(config.out, PROGRESS_DIR), exist_ok=True)
    _check_fingerprint(config)
    with RunLock(config.out, config.split):
        remove_stale_temporaries([os.path.join(config.out, config.split), os.path.join(config.out, STAGING_DIR)])
        return _generate_locked(config, on_progress)


def _generate_locked(config: GenerateConfig, on_progress: Callable[[dict], None] | None) -> dict:
    done = read_records(config.out, config.split)
    todo = [i for i in range(config.images) if i not in done]
    if config.limit is not None:
        todo = todo[:config.limit]
    threads = config.threads_per_worker or max(1, (os.cpu_count() or 1) // config.workers)
    worker_config = dataclasses.replace(config, render=dataclasses.replace(config.render, threads=threads))
    workers = min(config.workers, max(1, len(todo)))
    # Small batches: a worker keeps its Blender process, the parent sees steady progress.
    batch = max(1, min(4, len(todo) // (4 * workers) or 1))
    start = time.perf_counter()
    rendered = 0
    bar = _progress(len(todo), config.progress, f"{config.split} images")
    try:
        if todo:
            rendered = run_workers(_worker_render, worker_config, list(_chunks(todo, batch)), workers,
                                   config.out, config.split, bar, on_progress)
    finally:
        bar(None)
        _remove_empty(os.path.join(config.out, STAGING_DIR))
        manifest = finalise(config, seconds=time.perf_counter() - start, rendered=rendered)
    return manifest


def run_workers(function, config, chunks: list[list[int]], workers: int, out: str, record_name: str,
                bar: Callable[[dict | None], None], on_progress: Callable[[dict], None] | None = None) -> int:
    """Run ``function(config, chunk)`` for every chunk in ``workers`` spawned processes.

    Progress is read from the completion record (so it advances per image, not per chunk);
    a worker's exception is re-raised here.  Returns the number of newly finished images.
    """
    seen = set(read_records(out, record_name))
    new = 0

    def poll() -> None:
        nonlocal new
        records = read_records(out, record_name)
        for index in sorted(set(records) - seen):
            seen.add(index)
            new += 1
            bar(records[index])
            if on_progress:
                on_progress(records[index])

    context = mp.get_context("spawn")
    core_sets = worker_core_sets(workers, config.render.threads) if config.pin_workers else None
    with cf.ProcessPoolExecutor(workers, mp_context=context, initializer=_quiet_worker_init,
                                initargs=(context.Value("i", 0), core_sets)) as pool:
        pending = {pool.submit(function, config, chunk) for chunk in chunks}
        try:
            while pending:
                done, pending = cf.wait(pending, timeout=1.0, return_when=cf.FIRST_EXCEPTION)
                for future in done:
                    future.result()
                poll()
        except BaseException:
            for future in pending:
                future.cancel()
            raise
        finally:
            poll()
    return new


def _progress(total: int, enabled: bool, label: str) -> Callable[[dict | None], None]:
    """tqdm on a terminal, plain log lines otherwise; call with a record per image, None to close."""
    if not enabled or total == 0:
        return lambda record: None
    if sys.stderr.isatty():
        bar = tqdm(total=total, desc=label, unit="img")

        def update(record):
            if record is None:
                bar.close()
            else:
                bar.update(1)
        return update
    state = {"n": 0, "t0": time.perf_counter(), "last": 0.0}

    def log_line(record):
        if record is None:
            return
        state["n"] += 1
        now = time.perf_counter()
        if now - state["last"] >= 5.0 or state["n"] == total:
            state["last"] = now
            rate = state["n"] / max(now - state["t0"], 1e-9)
            print(f"{label}: {state['n']}/{total} ({rate:.2f} img/s)", file=sys.stderr, flush=True)
    return log_line


def finalise(config: GenerateConfig, seconds: float = 0.0, rendered: int = 0) -> dict:
    """Write the split's list file, ``obj_models/`` and ``manifest.json`` from the completion record."""
    done = read_records(config.out, config.split)
    indices = sorted(i for i in done if i < config.images)
    nd.write_list(nd.list_file(config.out, config.split), [image_prefix(config.split, i) for i in indices])
    counts = {name: 0 for name in CATEGORIES}
    shape_ids: set[str] = set()
    for i in indices:
        for cls_id, _inst, model in done[i]["instances"]:
            counts[category(cls_id).name] += 1
            shape_ids.add(model)
    write_object_models(config.out, config.split, sorted(shape_ids), config)
    manifest_path = os.path.join(config.out, "manifest.json")
    manifest = {}
    if os.path.exists(manifest_path):
        with open(manifest_path, encoding="utf-8") as handle:
            manifest = json.load(handle)
    manifest.update({"generator": "lapose data generate", "generator_version": GENERATOR_VERSION,
                     "lapose_version": __version__, "camera": config.scene.intrinsics.to_dict()})
    manifest.setdefault("splits", {})[config.split] = {
        "seed": config.seed,
        "images_requested": config.images,
        "images_completed": len(indices),
        "list_file": os.path.basename(nd.list_file(config.out, config.split)),
        "instances_per_category": counts,
        "shape_ids": sorted(shape_ids),
        "settings": config.fingerprint(),
        "last_run": {"rendered": rendered, "seconds": round(seconds, 2),
                     "workers": config.workers},
    }
    nd.atomic_write_text(manifest_path, json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return manifest


def write_object_models(out: str, split: str, shape_ids: list[str], config: GenerateConfig,
                        points: int = 1024) -> None:
    """``obj_models/synth_<split>.pkl`` (model → (1024, 3) NOCS surface points) and ``mug_meta.pkl``.

    Our mugs are modelled in the body-centred frame already, so their ``mug_meta`` entries are
    the identity ``[0, 0, 0], 1``: a loader applying the SPD re-centring changes nothing.
    """
    import trimesh  # noqa: PLC0415

    models = {}
    for shape_id in shape_ids:
        try:
            name, shape_split, number = parse_shape_id(shape_id)
        except ValueError:  # user meshes are the user's own files
            continue
        shape = make_shape(name, shape_split, number, config.library_seed)
        samples, _ = trimesh.sample.sample_surface(shape.mesh(), points, seed=number)
        models[shape_id] = samples.astype(np.float32)
    folder = os.path.join(out, "obj_models")
    os.makedirs(folder, exist_ok=True)
    nd.atomic_write_bytes(os.path.join(folder, f"synth_{split}.pkl"),
                          pickle.dumps(dict(sorted(models.items())), protocol=nd.PICKLE_PROTOCOL))
    meta = nd.read_mug_meta(nd.mug_meta_path(out))
    meta.update({k: (np.zeros(3), 1.0) for k in shape_ids if k.startswith("mug_")})
    nd.write_mug_meta(nd.mug_meta_path(out), meta)
