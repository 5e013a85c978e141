"""The Blender extension from Python: build it, and run it headless in this process's ``bpy``.

:func:`build_extension` (``lapose addon build``) assembles the extension and builds its zip with Blender's own tool.

The staging folder ``OUT/lapose_studio/`` gets the manifest (``blender_manifest.toml``), the
add-on code (``addon/``) and, under ``_lapose/``, copies of the numpy-only modules the add-on
imports relatively (``lapose/geometry``, ``lapose/categories.py``, ``lapose/blender``, ``lapose/formats/{poses.py,
poses_schema.json, world.py, world_schema.json, schema_check.py, png.py, nocs_dataset.py, atomic.py}``): one
source of truth, copied at build time.
The category proxy meshes are taken from the data generator's shape library
(``pipeline.synth.shapes``) when it is importable and stored as ``proxy_meshes.npz``.
Then Blender's ``extension build`` and ``extension validate`` run from the installed ``bpy``
module (``bl_pkg/cli/blender_ext.py``, a standalone script).
"""
from __future__ import annotations

import ast
import contextlib
import importlib
import importlib.util
import logging
import os
import shutil
import subprocess
import sys
import tempfile
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import lapose
from lapose.categories import CATEGORIES
from lapose.errors import UserError
from lapose.formats.poses import read_poses

EXTENSION_DIR = "lapose_studio"
VENDOR_DIR = "_lapose"
#: Files and folders of the lapose package the add-on ships (relative to the package folder).
VENDORED = ("categories.py", "geometry", "blender", "formats/atomic.py", "formats/schema_check.py", "formats/poses.py",
            "formats/poses_schema.json", "formats/world.py", "formats/world_schema.json",
            "formats/png.py", "formats/nocs_dataset.py", "formats/safe_pickle.py", "formats/instance_masks.py")
#: Top-level imports allowed in shipped code (Blender's Python has the stdlib and numpy).
ALLOWED_IMPORTS = {"bpy", "bpy_extras", "mathutils", "numpy", "addon_utils", "__future__"}
STAGING_MARKER = ".lapose-staging"


@dataclass(frozen=True)
class BuildResult:
    """Paths produced by :func:`build_extension`."""

    staging: Path
    zip_path: Path
    proxy_meshes: str  # 'generator' or 'built-in'


def repo_root() -> Path:
    """The source checkout holding ``addon/`` and ``blender_manifest.toml``."""
    root = Path(lapose.__file__).resolve().parent.parent
    if not (root / "addon" / "__init__.py").is_file() or not (root / "blender_manifest.toml").is_file():
        raise UserError(f"{root} is not a LaPose Studio source checkout (needs addon/ and blender_manifest.toml)")
    return root


def blender_ext_script() -> tuple[Path, Path]:
    """(blender_ext.py, tags.py) of the installed bpy module, found without importing bpy."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise UserError("the bpy module is not installed: `pip install -c constraints.txt bpy` "
                           "(needed for Blender's extension build)")
    base = Path(list(spec.submodule_search_locations)[0])
    scripts = sorted(base.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not scripts:
        raise UserError(f"Blender's extension tool (bl_pkg/cli/blender_ext.py) not found under {base}")
    script = scripts[-1]
    tags = script.parents[3] / "modules" / "_bpy_internal" / "extensions" / "tags.py"
    return script, tags


def _stdlib_names() -> set[str]:
    return set(getattr(sys, "stdlib_module_names", ()))


def check_imports(folder: Path) -> list[str]:
    """Module-level absolute imports in ``folder``'s .py files that Blender could not satisfy."""
    allowed = ALLOWED_IMPORTS | _stdlib_names()
    problems = []
    for path in sorted(folder.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
        for node in tree.body:  # module level only: lazy imports inside functions are fine
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for name in names:
                if name.split(".")[0] not in allowed:
                    problems.append(f"{path.relative_to(folder)}: imports {name}")
    return problems


def _copy(src: Path, dst: Path) -> None:
    if src.is_dir():
        shutil.copytree(src, dst, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    else:
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst)


def write_proxy_meshes(path: Path) -> bool:
    """Store one generator shape per category (vertices, faces, normalised size) as ``.npz``.

    Returns False when the generator's shape library is not importable (the add-on then uses
    its built-in proxy shapes).
    """
    try:
        from pipeline.synth import shapes
    except Exception:  # noqa: BLE001 - trimesh or the generator missing: fall back, report it
        return False

    arrays = {}
    for name in CATEGORIES:
        shape = shapes.make_shape(name, "test", 0)
        mesh = shape.mesh()
        arrays[f"{name}_vertices"] = np.asarray(mesh.vertices, dtype=np.float64)
        arrays[f"{name}_faces"] = np.asarray(mesh.faces, dtype=np.int64)
        arrays[f"{name}_size"] = np.asarray(shape.size, dtype=np.float64)
        arrays[f"{name}_shape_id"] = np.array(shape.shape_id)
    with open(path, "wb") as fh:
        np.savez_compressed(fh, **arrays)
    return True


def stage_extension(out: Path) -> tuple[Path, str]:
    """Assemble the extension source folder under ``out``; returns (folder, proxy mesh origin)."""
    root = repo_root()
    package = root / "lapose"
    missing = [rel for rel in VENDORED if not (package / rel).exists()]
    if missing:  # the add-on imports every one of them: a build without one would break in Blender
        raise UserError(f"the add-on's shared core file(s) {', '.join(missing)} are missing under {package}; "
                        "restore them, or remove them from VENDORED in pipeline/extension.py")
    staging = out / EXTENSION_DIR
    if staging.exists():
        if not (staging / STAGING_MARKER).exists():
            raise UserError(f"{staging} exists and was not made by `lapose addon build`; choose another --out")
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    (staging / STAGING_MARKER).write_text("staging folder of lapose addon build\n")
    for path in sorted((root / "addon").iterdir()):
        if path.name == "__pycache__" or path.name.startswith("."):
            continue
        _copy(path, staging / path.name)
    shutil.copy2(root / "blender_manifest.toml", staging / "blender_manifest.toml")
    vendor = staging / VENDOR_DIR
    for rel in VENDORED:
        _copy(package / rel, vendor / rel)
    (vendor / "__init__.py").write_text(
        '"""numpy-only modules of LaPose Studio, copied here by `lapose addon build` (do not edit)."""\n')
    (vendor / "formats" / "__init__.py").write_text('"""Copied file-format modules (see lapose.formats)."""\n')
    problems = check_imports(staging)
    if problems:
        raise UserError("the add-on would import modules Blender lacks: " + "; ".join(problems))
    origin = "generator" if write_proxy_meshes(staging / "proxy_meshes.npz") else "built-in"
    return staging, origin


def _run_blender_ext(args: list[str]) -> str:
    script, tags = blender_ext_script()
    cmd = [sys.executable, str(script), *args, "--valid-tags", str(tags)] if args[0] == "build" else \
        [sys.executable, str(script), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        raise UserError(f"Blender extension {args[0]} failed:\n{proc.stdout}{proc.stderr}")
    return proc.stdout


def build_extension(out: str | os.PathLike, validate: bool = True) -> BuildResult:
    """Stage, build (and validate) the extension zip in ``out``."""
    out = Path(out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    staging, origin = stage_extension(out)
    manifest = tomllib.loads((staging / "blender_manifest.toml").read_text(encoding="utf-8"))
    zip_path = out / f"{manifest['id']}-{manifest['version']}.zip"
    _run_blender_ext(["build", "--source-dir", str(staging), "--output-filepath", str(zip_path)])
    if validate:
        _run_blender_ext(["validate", str(zip_path)])
    return BuildResult(staging, zip_path, origin)


#: Environment variables through which Blender finds its user folders (and the XDG caches it also writes).
BLENDER_USER_VARIABLES: tuple[str, ...] = (
    "BLENDER_USER_RESOURCES", "BLENDER_USER_CONFIG", "BLENDER_USER_SCRIPTS", "BLENDER_USER_EXTENSIONS",
    "BLENDER_USER_DATAFILES", "XDG_CACHE_HOME")


@contextlib.contextmanager
def blender_user_folders(root: Path):
    """Point Blender's user folders at sub-folders of ``root`` while the block runs, then restore them.

    Blender reads these variables whenever it looks for a user folder (not only at ``import
    bpy``), so this also works when bpy is already loaded.  Without it a headless save writes
    the extensions cache (``extensions/.cache/compat.dat``) under ``~/.config/blender`` and
    thumbnails under ``~/.cache``.  Variables the user set explicitly are left alone.
    """
    saved = {name: os.environ.get(name) for name in BLENDER_USER_VARIABLES}
    for name in BLENDER_USER_VARIABLES:
        if not saved[name]:
            os.environ[name] = str(root / name.lower())
    try:
        yield root
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


@contextlib.contextmanager
def addon_session():
    """The extension enabled in this process's Blender (``bpy``) on an empty scene; yields its module.

    The extension is staged in a temporary folder, enabled from a temporary local repository,
    and disabled again (factory settings restored) on exit.  Blender's user folders (and the
    thumbnail cache) point at the temporary folder for the duration (:func:`blender_user_folders`),
    so nothing outside the caller's outputs is written.
    """
    with tempfile.TemporaryDirectory(prefix="lapose-addon-") as tmp, blender_user_folders(Path(tmp) / "user"):
        import bpy  # noqa: PLC0415 - bpy on demand; it puts addon_utils on sys.path
        import addon_utils  # noqa: PLC0415

        staging, _ = stage_extension(Path(tmp) / "repo")
        repo_module = "lapose_cli_tmp"
        module = f"bl_ext.{repo_module}.{EXTENSION_DIR}"
        bpy.ops.wm.read_factory_settings(use_empty=True)
        repo = bpy.context.preferences.extensions.repos.new(name=repo_module, module=repo_module,
                                                           custom_directory=str(staging.parent), source="USER")
        try:
            addon_utils.enable(module, default_set=True, handle_error=None)
            yield importlib.import_module(module)
        finally:
            addon_utils.disable(module, default_set=True)
            bpy.context.preferences.extensions.repos.remove(repo)
            bpy.ops.wm.read_factory_settings(use_empty=True)


def write_preview_scene(poses: str | os.PathLike, blend: str | os.PathLike, proxy_shape: str = "BOX",
                        preview_dir: str | os.PathLike | None = None, video: str | os.PathLike | None = None,
                        samples: int = 16) -> dict:
    """Build the AR-preview scene of ``poses`` headless and save it as ``blend`` (and optionally render).

    Runs Blender in this process through the ``bpy`` module (:func:`addon_session`): the add-on
    imports the poses, the scene is saved.  Returns the import summary plus the written paths.
    """
    poses, blend = Path(poses).resolve(), Path(blend).resolve()
    if not poses.is_file():
        raise FileNotFoundError(f"poses file not found: {poses}")
    if blend.suffix != ".blend":
        raise UserError(f"--blend must end in .blend, got {blend.name}")
    with addon_session() as ext:
        import bpy  # noqa: PLC0415

        summary = ext.blender_io.import_poses(bpy.context.scene, str(poses), proxy_shape)
        ext.review.rebuild_items(bpy.context.scene)
        written = {}
        if preview_dir is not None:
            written["preview"] = ext.preview.render_preview(bpy.context.scene, str(preview_dir), "IMAGES",
                                                            samples=samples)
        if video is not None:
            written["video"] = ext.preview.render_preview(bpy.context.scene, str(video), "VIDEO",
                                                          samples=samples)
        blend.parent.mkdir(parents=True, exist_ok=True)
        bpy.ops.wm.save_as_mainfile(filepath=str(blend), relative_remap=True, compress=True)
        written["blend"] = str(blend)
    return {**summary, **written}


def write_run_blend(out: str | os.PathLike) -> str | None:
    """Save OUT/scene.blend with the add-on's AR-preview scene; a missing bpy is reported, not fatal."""
    log = logging.getLogger("lapose.run")
    if importlib.util.find_spec("bpy") is None:  # a probe that does not start Blender (user folders untouched)
        log.warning("bpy is not installed: skipping OUT/scene.blend (pip install bpy, or `lapose addon scene`)")
        return None
    target = os.path.join(out, "scene.blend")
    write_preview_scene(os.path.join(out, "poses.jsonl"), target)
    return target


# ------------------------------------------------------------------------------ AR export (lapose export)
FORMAT_SUFFIXES = {"usdz": ".usdz", "glb": ".glb"}


def resolve_format(out: str, fmt: str | None) -> str:
    """The format asked for (or implied by the suffix of ``out``); UserError when they disagree."""
    suffix = Path(out).suffix.lower()
    implied = next((f for f, s in FORMAT_SUFFIXES.items() if s == suffix), None)
    if fmt is None:
        if implied is None:
            raise UserError(f"--out {out!r}: give --format usdz|glb or an output ending in .usdz or .glb")
        return implied
    if implied != fmt:
        raise UserError(f"--out {out!r} does not end in {FORMAT_SUFFIXES[fmt]} (the suffix of --format {fmt})")
    return fmt


def poses_for(path: str) -> str:
    """The poses file of ``lapose export``'s input: a poses file itself, or the one a world.json belongs
    to (``world.json`` ↔ ``poses.jsonl``, ``NAME.world.json`` ↔ ``NAME.jsonl``, as the add-on pairs them)."""
    p = Path(path)
    if p.name == "world.json":
        return str(p.with_name("poses.jsonl"))
    if p.name.endswith(".world.json"):
        return str(p.with_name(p.name[: -len(".world.json")] + ".jsonl"))
    return path


def check_poses(path: str) -> int:
    """Validate the poses file before Blender starts; returns its number of object instances."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"poses file not found: {path}")
    frames = read_poses(path)  # PoseFormatError (a ValueError) names the line and the field, e.g. a missing K
    if not frames:
        raise UserError(f"{path} holds no frames: nothing to export")
    n = sum(len(f.instances) for f in frames)
    if n == 0:
        raise UserError(f"{path} holds {len(frames)} frame(s) but no objects: nothing to place in an AR viewer")
    return n


def export_for_ar(poses: str | os.PathLike, out: str | os.PathLike, fmt: str | None = None, proxy: str = "BOX",
                  overwrite: bool = False) -> Path:
    """Export ``poses`` (a poses.jsonl, or a world.json) to ``out`` as USDZ or GLB headless; returns
    the written path.  With a world.json (beside the poses file, or given) the add-on's importer builds
    the fused scene: the camera animated along the solved path, one static proxy per fused object.

    ``fmt`` None: from the suffix of ``out``.  ``proxy``: BOX | MESH (category mesh).  The output
    folder must exist; an existing file is replaced only with ``overwrite``.
    """
    given, out = os.fspath(poses), os.fspath(out)
    fmt = resolve_format(out, fmt)
    poses = poses_for(given)
    if poses != given:
        if not os.path.isfile(given):
            raise FileNotFoundError(f"world file not found: {given}")
        if not os.path.isfile(poses):
            raise UserError(f"{given} belongs to the poses file {poses}, which does not exist "
                               f"(world.json pairs with poses.jsonl, NAME.world.json with NAME.jsonl)")
    check_poses(poses)
    folder = Path(out).resolve().parent
    if not folder.is_dir():
        raise UserError(f"the folder of --out {out!r} ({folder}) does not exist; create it first")
    if Path(out).exists() and not overwrite:
        raise UserError(f"{out} already exists; pass --overwrite to replace it")
    try:
        import bpy  # noqa: F401 - probe only
    except ImportError as exc:
        raise UserError("`lapose export` needs the bpy module (pip install -c constraints.txt bpy)") from exc

    with addon_session() as ext:
        import bpy  # noqa: PLC0415

        ext.blender_io.import_poses(bpy.context.scene, str(Path(poses).resolve()), proxy, with_footage=False)
        return ext.ar_export.export_ar(bpy.context.scene, str(Path(out).resolve()), fmt, overwrite)
