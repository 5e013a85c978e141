"""Packaging: manifest, Blender's build + validate, zip install/enable/uninstall, no torch, no writes."""
import os
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

bpy = pytest.importorskip("bpy")

import lapose  # noqa: E402
from pipeline.extension import VENDOR_DIR, check_imports, repo_root  # noqa: E402
from pipeline.cli import addon as addon_cli  # noqa: E402
from pipeline.cli.main import CommandError  # noqa: E402

pytestmark = pytest.mark.blender

OPERATORS = ["import_scene.lapose_poses", "lapose.export_poses", "lapose.export_training", "lapose.render_preview",
             "lapose.next_uncertain", "lapose.set_flag", "lapose.nudge", "lapose.key_pose", "lapose.set_track_size",
             "lapose.copy_pose"]


#: ``lapose addon ...`` through this module's own parser only, so these tests do not depend on the
#: other sub-commands registered in pipeline/cli/main.py.
ADDON_CLI = """import argparse, sys
from pipeline.cli import addon
parser = argparse.ArgumentParser(prog="lapose")
addon.register(parser.add_subparsers(dest="command"))
args = parser.parse_args(sys.argv[1:])
sys.exit(args.func(args))
"""


def addon_command(argv: list[str]) -> int:
    import argparse
    parser = argparse.ArgumentParser(prog="lapose")
    addon_cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(argv)
    return args.func(args)


def _registered(idname: str) -> bool:
    group, name = idname.split(".")
    try:
        getattr(getattr(bpy.ops, group), name).get_rna_type()
        return True
    except (KeyError, AttributeError):
        return False


def test_manifest_fields():
    manifest = tomllib.loads((repo_root() / "blender_manifest.toml").read_text())
    assert manifest["id"] == "lapose_studio" and manifest["version"] == lapose.__version__
    assert manifest["blender_version_min"] == "4.2.0" and manifest["license"] == ["SPDX:GPL-3.0-or-later"]
    assert manifest["type"] == "add-on" and "files" in manifest["permissions"]
    assert "network" not in manifest["permissions"]
    assert len(manifest["tagline"]) <= 64 and manifest["tagline"][-1].isalnum()


def test_build_contents(built):
    names = zipfile.ZipFile(built.zip_path).namelist()
    for required in ("blender_manifest.toml", "__init__.py", f"{VENDOR_DIR}/formats/poses_schema.json",
                     f"{VENDOR_DIR}/formats/poses.py", f"{VENDOR_DIR}/geometry/camera.py", f"{VENDOR_DIR}/categories.py"):
        assert required in names, required
    assert not any("__pycache__" in n or n.startswith(".") for n in names)
    # The vendored modules are byte copies of the repository's (one source of truth).
    root = repo_root()
    for rel in ("formats/poses.py", "geometry/camera.py", "categories.py"):
        assert (built.staging / VENDOR_DIR / rel).read_bytes() == (root / "lapose" / rel).read_bytes()
    assert check_imports(built.staging) == []


def test_check_imports_flags_torch(tmp_path):
    (tmp_path / "bad.py").write_text("import torch\nimport numpy\n\ndef f():\n    import cv2\n")
    assert check_imports(tmp_path) == ["bad.py: imports torch"]


def test_cli_build_refuses_foreign_folder(tmp_path):
    (tmp_path / "lapose_studio").mkdir()
    (tmp_path / "lapose_studio" / "mine.txt").write_text("user data")
    with pytest.raises(CommandError, match="was not made by"):
        addon_command(["addon", "build", "--out", str(tmp_path)])
    assert (tmp_path / "lapose_studio" / "mine.txt").read_text() == "user data"


def test_zip_installs_registers_and_uninstalls(built, tmp_path):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    user_ext = Path(bpy.utils.user_resource("EXTENSIONS"))
    assert str(user_ext).startswith(os.environ["BLENDER_USER_RESOURCES"])   # never the real home
    assert bpy.ops.extensions.package_install_files(filepath=str(built.zip_path), repo="user_default",
                                                    enable_on_install=True) == {"FINISHED"}
    installed = user_ext / "user_default" / "lapose_studio"
    assert (installed / "blender_manifest.toml").is_file()
    import addon_utils
    assert "bl_ext.user_default.lapose_studio" in {m.__name__ for m in addon_utils.modules() if
                                                   addon_utils.check(m.__name__)[1]}
    for idname in OPERATORS:
        assert _registered(idname), idname
    assert hasattr(bpy.types.Scene, "lapose")
    before = sorted(p.relative_to(installed) for p in installed.rglob("*") if "__pycache__" not in p.parts)
    # Use it once: nothing may be written into the add-on folder.
    from addon_testdata import write_sequence
    path = write_sequence(tmp_path / "seq", n_frames=2, footage=False)
    assert bpy.ops.import_scene.lapose_poses(filepath=path) == {"FINISHED"}
    bpy.ops.lapose.export_poses(filepath=str(tmp_path / "out.jsonl"))
    after = sorted(p.relative_to(installed) for p in installed.rglob("*") if "__pycache__" not in p.parts)
    assert after == before
    idx = [r.module for r in bpy.context.preferences.extensions.repos].index("user_default")
    assert bpy.ops.extensions.package_uninstall(repo_index=idx, pkg_id="lapose_studio") == {"FINISHED"}
    assert not installed.exists()
    for idname in OPERATORS:
        assert not _registered(idname), idname
    assert not hasattr(bpy.types.Scene, "lapose")
    bpy.ops.wm.read_factory_settings(use_empty=True)


def test_addon_never_imports_torch(built, tmp_path):
    """Enable, import, export and render in a fresh process: torch (and cv2) must never load."""
    script = f"""
import sys, bpy, addon_utils
sys.path.insert(0, {str(Path(__file__).parent)!r})
from addon_testdata import write_sequence, enable_from
from pathlib import Path
enable_from({str(built.staging.parent)!r})
path = write_sequence(Path({str(tmp_path)!r}) / "seq", n_frames=2, footage=False)
assert bpy.ops.import_scene.lapose_poses(filepath=path) == {{'FINISHED'}}
for item in bpy.context.scene.lapose.items: item.verified = True
assert bpy.ops.lapose.export_poses(filepath={str(tmp_path / 'o.jsonl')!r}) == {{'FINISHED'}}
bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'torchvision', 'timm', 'scipy', 'cv2', 'trimesh'))
print('HEAVY', bad)
sys.exit(1 if bad else 0)
"""
    # The helper module writes footage with cv2; disable footage so cv2 is not needed.
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(repo_root())})
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "HEAVY []" in proc.stdout


def test_cli_scene_writes_blend_and_preview(tmp_path):
    from addon_testdata import write_sequence
    path = write_sequence(tmp_path / "seq", n_frames=2)
    blend = tmp_path / "out" / "preview.blend"
    # A fresh process, as the pipeline or a user runs it (bpy not imported yet).
    env = {**os.environ, "BLENDER_USER_RESOURCES": str(tmp_path / "bur"), "XDG_CACHE_HOME": str(tmp_path / "cache")}
    proc = subprocess.run([sys.executable, "-c", ADDON_CLI, "addon", "scene", path, "--blend", str(blend),
                           "--preview", str(tmp_path / "out" / "png"), "--samples", "1"],
                          capture_output=True, text=True, timeout=180, env=env, cwd=str(repo_root()))
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "2 frames, 3 tracks" in proc.stdout
    assert sorted(p.name for p in (tmp_path / "out" / "png").iterdir()) == ["preview_0000.png", "preview_0001.png"]
    # The add-on is gone again; the saved scene opens with its camera, footage and keyed proxies.
    assert not _registered("import_scene.lapose_poses")
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    roles = sorted(o.get("lapose_role") for o in bpy.data.objects)
    assert roles == ["camera", "light", "proxy", "proxy", "proxy"]
    cam = bpy.context.scene.camera
    assert cam.data.background_images[0].image.filepath.startswith("//")    # relative to the .blend
    assert os.path.normpath(bpy.path.abspath(cam.data.background_images[0].image.filepath)) == \
        str(tmp_path / "seq" / "frames" / "000000.png")
    bpy.ops.wm.read_factory_settings(use_empty=True)
