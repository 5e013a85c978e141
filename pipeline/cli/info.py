"""``lapose info``: versions, presets, threads and accelerator visibility."""
from __future__ import annotations

import argparse
import importlib.metadata as md
import json
import os
import platform

from lapose import __version__
from lapose.model.config import PRESETS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("info", help="print versions, presets, threads and whether a GPU is visible")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    parser.set_defaults(func=run)


def collect() -> dict:
    """Environment facts as a JSON-serialisable dict."""
    def version(dist: str) -> str | None:
        try:
            return md.version(dist)
        except md.PackageNotFoundError:
            return None

    info: dict = {
        "lapose": __version__,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu_count": os.cpu_count(),
        "packages": {name: version(name) for name in (
            "torch", "torchvision", "timm", "numpy", "opencv-python-headless", "OpenImageIO", "trimesh",
            "scipy", "bpy")},
    }
    try:
        import torch

        info["torch_threads"] = torch.get_num_threads()
        info["cuda_available"] = bool(torch.cuda.is_available())
        info["gpus"] = [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())]
    except ImportError:
        info["cuda_available"] = False
        info["gpus"] = []
    info["presets"] = sorted(PRESETS)
    return info


def run(args: argparse.Namespace) -> int:
    info = collect()
    if args.json:
        print(json.dumps(info, indent=2))
        return 0
    print(f"lapose {info['lapose']}  (python {info['python']}, {info['platform']})")
    print(f"cpu cores: {info['cpu_count']}  torch threads: {info.get('torch_threads', '-')}")
    print("gpu: " + (", ".join(info["gpus"]) if info["gpus"] else "none visible (running on CPU)"))
    print("presets: " + (", ".join(info["presets"]) or "-"))
    for name, ver in info["packages"].items():
        print(f"  {name:24s} {ver or 'not installed'}")
    return 0
