"""``lapose addon build``: assemble the Blender extension and build its zip with Blender's own tool.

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
from pipeline.cli.main import CommandError

EXTENSION_DIR = "lapose_studio"
VENDOR_DIR = "_lapose"
#: Files and folders of the lapose package the add-on ships (relative to the package folder).
VENDORED = ("categories.py", "geometry", "blender", "formats/atomic.py", "formats/schema_check.py", "formats/poses.py",
            "formats/poses_schema.json", "formats/world.py", "formats/world_schema.json",
            "formats/png.py", "formats/nocs_dataset.py", "formats/safe_pickle.py")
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
        raise CommandError(f"{root} is not a LaPose Studio source checkout (needs addon/ and blender_manifest.toml)")
    return root


def blender_ext_script() -> tuple[Path, Path]:
    """(blender_ext.py, tags.py) of the installed bpy module, found without importing bpy."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        raise CommandError("the bpy module is not installed: `pip install -c constraints.txt bpy` "
                           "(needed for Blender's extension build)")
    base = Path(list(spec.submodule_search_locations)[0])
    scripts = sorted(base.glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
    if not scripts:
        raise CommandError(f"Blender's extension tool (bl_pkg/cli/blender_ext.py) not found under {base}")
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
    staging = out / EXTENSION_DIR
    if staging.exists():
        if not (staging / STAGING_MARKER).exists():
            raise CommandError(f"{staging} exists and was not made by `lapose addon build`; choose another --out")
        shutil.rmtree(staging)
    staging.mkdir(parents=True)
    (staging / STAGING_MARKER).write_text("staging folder of lapose addon build\n")
    for path in sorted((root / "addon").iterdir()):
        if path.name == "__pycache__" or path.name.startswith("."):
            continue
        _copy(path, staging / path.name)
    shutil.copy2(root / "blender_manifest.toml", staging / "blender_manifest.toml")
    package = root / "lapose"
    vendor = staging / VENDOR_DIR
    for rel in VENDORED:
        if (package / rel).exists():
            _copy(package / rel, vendor / rel)
    (vendor / "__init__.py").write_text(
        '"""numpy-only modules of LaPose Studio, copied here by `lapose addon build` (do not edit)."""\n')
    (vendor / "formats" / "__init__.py").write_text('"""Copied file-format modules (see lapose.formats)."""\n')
    problems = check_imports(staging)
    if problems:
        raise CommandError("the add-on would import modules Blender lacks: " + "; ".join(problems))
    origin = "generator" if write_proxy_meshes(staging / "proxy_meshes.npz") else "built-in"
    return staging, origin


def _run_blender_ext(args: list[str]) -> str:
    script, tags = blender_ext_script()
    cmd = [sys.executable, str(script), *args, "--valid-tags", str(tags)] if args[0] == "build" else \
        [sys.executable, str(script), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    if proc.returncode != 0:
        raise CommandError(f"Blender extension {args[0]} failed:\n{proc.stdout}{proc.stderr}")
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
        raise CommandError(f"--blend must end in .blend, got {blend.name}")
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


def _cmd_scene(args) -> int:
    result = write_preview_scene(args.poses, args.blend, args.proxy, args.preview, args.video, args.samples)
    print(f"scene: {result['blend']} ({result['frames']} frames, {result['tracks']} tracks)")
    for key in ("preview", "video"):
        if key in result:
            print(f"{key}: {len(result[key])} file(s), first {result[key][0]}")
    return 0


def _cmd_build(args) -> int:
    result = build_extension(args.out, validate=not args.no_validate)
    print(f"staging: {result.staging}")
    print(f"proxy meshes: {result.proxy_meshes}")
    print(f"extension: {result.zip_path}{'' if args.no_validate else ' (validated)'}")
    return 0


def register(subparsers) -> None:
    parser = subparsers.add_parser("addon", help="Blender extension tools",
                                   description="Build the LaPose Studio Blender extension.")
    sub = parser.add_subparsers(dest="addon_command", metavar="ACTION")
    build = sub.add_parser("build", help="build the installable extension zip with Blender's extension tool")
    build.add_argument("--out", required=True, help="output folder (gets lapose_studio/ and the .zip)")
    build.add_argument("--no-validate", action="store_true", help="skip `extension validate` of the zip")
    build.set_defaults(func=_cmd_build)
    scene = sub.add_parser("scene", help="save the AR-preview .blend of a poses.jsonl (headless), optionally render it")
    scene.add_argument("poses", help="poses.jsonl written by `lapose run` (or exported by the add-on)")
    scene.add_argument("--blend", required=True, help="output .blend file")
    scene.add_argument("--proxy", choices=("BOX", "MESH"), default="BOX", help="proxy shape (default: BOX)")
    scene.add_argument("--preview", help="also render the AR preview as PNGs into this folder")
    scene.add_argument("--video", help="also render the AR preview as an MP4 to this file")
    scene.add_argument("--samples", type=int, default=16, help="Cycles samples of the preview (default 16)")
    scene.set_defaults(func=_cmd_scene)
