"""``pip install .`` as a real (non-editable) wheel into a fresh environment, then ``lapose`` from a
folder outside the checkout: the bundled models come from the wheel, the sample's absence is explained.

Kept fast and offline: the wheel is built without build isolation from a copy of the packaged files,
installed with ``--no-deps --no-index``, and the new environment reaches the dependencies (torch, …)
through a ``.pth`` line naming this environment's site-packages — nothing is downloaded or compiled.
"""
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SAMPLE = REPO / "examples" / "sample_sequence"
PACKAGED_MODELS = ("lapose_default.pt", "scale_default.pt", "detector_default.pt", "README.md", "detector_default.json")


def _run(cmd, **kw):
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "LAPOSE_MODELS")}
    proc = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, env=env, timeout=300, **kw)
    return proc


@pytest.fixture(scope="module")
def installed(tmp_path_factory):
    if not all((REPO / "models" / name).is_file() for name in PACKAGED_MODELS):
        pytest.skip("the bundled models are not in this checkout")
    root = tmp_path_factory.mktemp("install")
    src = root / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy2(REPO / name, src / name)
    for package in ("lapose", "pipeline"):
        shutil.copytree(REPO / package, src / package, ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    (src / "models").mkdir()
    for name in PACKAGED_MODELS:
        shutil.copy2(REPO / "models" / name, src / "models" / name)
    proc = _run([sys.executable, "-m", "pip", "wheel", "--quiet", "--no-deps", "--no-build-isolation", "--no-index",
                 "-w", root / "dist", "./src"], cwd=root)
    assert proc.returncode == 0, proc.stderr
    (wheel,) = (root / "dist").glob("lapose_studio-*.whl")
    venv = root / "venv"
    proc = _run([sys.executable, "-m", "venv", "--without-pip", venv])
    assert proc.returncode == 0, proc.stderr
    python = venv / "bin" / "python"
    proc = _run([sys.executable, "-m", "pip", "--python", python, "install", "--quiet", "--no-deps", "--no-index", wheel])
    assert proc.returncode == 0, proc.stderr
    site = Path(_run([python, "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"]).stdout.strip())
    (site / "lapose_test_deps.pth").write_text(sysconfig.get_path("purelib") + "\n")
    work = root / "elsewhere"  # no checkout around: not the repository, not its parent
    work.mkdir()
    return {"wheel": wheel, "venv": venv, "python": python, "lapose": venv / "bin" / "lapose", "work": work}


def test_the_wheel_carries_code_and_models_but_no_tests(installed):
    names = zipfile.ZipFile(installed["wheel"]).namelist()
    data = "lapose_studio-0.1.0.data/data/share/lapose-studio/models/"
    assert all(data + name in names for name in PACKAGED_MODELS)
    assert "pipeline/cli/main.py" in names and "lapose/formats/poses_schema.json" in names
    assert not any(n.startswith(("tests/", "addon/", "examples/", "bench/")) for n in names)


@pytest.mark.slow
def test_lapose_run_outside_the_checkout_uses_the_installed_models(installed):
    proc = _run([installed["python"], "-c", "import lapose, pipeline; print(lapose.__file__); print(pipeline.__file__)"],
                cwd=installed["work"])
    assert all(line.startswith(str(installed["venv"])) for line in proc.stdout.split()), proc.stdout
    frames = installed["work"] / "frames"
    frames.mkdir()
    for name in ("000000.jpg", "000001.jpg"):
        shutil.copy2(SAMPLE / "frames" / name, frames / name)
    shutil.copy2(SAMPLE / "camera.json", frames / "camera.json")
    proc = _run([installed["lapose"], "run", "frames", "--out", "out", "--progress", "none", "--no-video"],
                cwd=installed["work"])
    assert proc.returncode == 0, proc.stderr
    assert "2/2 frames done" in proc.stdout
    inference = json.loads((installed["work"] / "out" / "manifest.json").read_text())["inference"]
    models = installed["venv"] / "share" / "lapose-studio" / "models"
    assert inference["model"]["path"] == str(models / "lapose_default.pt")
    assert inference["scale_model"]["path"] == str(models / "scale_default.pt")
    assert inference["detector"]["path"] == str(models / "detector_default.pt")


def test_lapose_run_without_input_explains_where_the_sample_is(installed, tmp_path):
    proc = _run([installed["lapose"], "run"], cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.startswith("lapose: error: no INPUT given, and the bundled sample sequence is not installed")
    assert "examples/sample_sequence" in proc.stderr and "lapose run FRAMES --out OUT" in proc.stderr
    assert list(tmp_path.iterdir()) == []  # nothing written


def test_lapose_models_names_another_folder(installed, tmp_path):
    """With LAPOSE_MODELS set, only that folder is searched (here an empty one: the run stops before any work)."""
    elsewhere = tmp_path / "my models"
    elsewhere.mkdir()
    frames = tmp_path / "frames"
    frames.mkdir()
    shutil.copy2(SAMPLE / "frames" / "000000.jpg", frames / "000000.jpg")
    shutil.copy2(SAMPLE / "camera.json", frames / "camera.json")
    env = {**{k: v for k, v in os.environ.items() if k != "PYTHONPATH"}, "LAPOSE_MODELS": str(elsewhere)}
    proc = subprocess.run([str(installed["lapose"]), "run", str(frames), "--out", str(tmp_path / "out")],
                          capture_output=True, text=True, timeout=300, env=env, cwd=installed["work"])
    assert proc.returncode == 2
    assert f"no detector checkpoint given and no bundled one found ({elsewhere / 'detector_default.pt'}; " \
           f"set LAPOSE_MODELS" in proc.stderr
    assert not (tmp_path / "out").exists()
