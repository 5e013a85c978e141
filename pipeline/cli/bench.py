"""``lapose bench model``: parameters, GMACs per object, throughput and matmul peak of a preset.

Throughput is the forward pass of the pose network plus the scale net on random inputs of the
preset's sizes (no cropping, no I/O), median of ``--runs`` timed runs after ``--warmup`` runs.
The matmul figure (float32 square matmul, same device, same run) is the practical peak, so
``utilisation = achieved GFLOP/s / matmul GFLOP/s``.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import time

from lapose.model.config import preset


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser("bench", help="benchmarks (model: parameters, GMACs, objects/s)")
    sub = parser.add_subparsers(dest="bench_target", metavar="TARGET")
    model = sub.add_parser("model", help="benchmark the LaPose network of a preset on random inputs")
    model.add_argument("--preset", required=True, help="model preset (paper, small, tiny)")
    model.add_argument("--batch", type=int, default=16, help="the larger batch size to time besides 1 (default 16)")
    model.add_argument("--device", default="cpu", help="cpu or cuda (default cpu)")
    model.add_argument("--runs", type=int, default=5, help="timed runs per batch size (median reported; default 5)")
    model.add_argument("--warmup", type=int, default=2, help="untimed runs before timing (default 2)")
    model.add_argument("--threads", type=int, default=None,
                       help="torch intra-op threads (default: torch's own choice)")
    model.add_argument("--json", action="store_true", help="print one JSON object")
    model.set_defaults(func=run_model)
    parser.set_defaults(func=lambda args: (parser.print_help(), 2)[1])


def _sync(device) -> None:
    import torch

    if device.type == "cuda":
        torch.cuda.synchronize(device)


def matmul_gflops(device, n: int = 2048, runs: int = 5) -> float:
    """Median float32 GFLOP/s of an n×n matmul on ``device``."""
    import torch

    a = torch.randn(n, n, device=device)
    b = torch.randn(n, n, device=device)
    for _ in range(2):
        a @ b
    _sync(device)
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        a @ b
        _sync(device)
        times.append(time.perf_counter() - t0)
    return 2 * n ** 3 / statistics.median(times) / 1e9


def _count_macs(module, fn, depth: int = 2) -> tuple[float, dict[str, float]]:
    from torch.utils.flop_counter import FlopCounterMode

    from timm.layers import Attention

    # torch's FLOP counter has no formula for the fused CPU attention kernel, so count timm's
    # explicit q·kᵀ / attn·v path instead (same arithmetic).
    modules = [m for m in module.modules() if isinstance(m, Attention) and m.fused_attn]
    for m in modules:
        m.fused_attn = False
    try:
        with FlopCounterMode(display=False, depth=depth) as counter:
            fn()
    finally:
        for m in modules:
            m.fused_attn = True
    per_module = {name: sum(ops.values()) / 2 for name, ops in counter.get_flop_counts().items()}
    return counter.get_total_flops() / 2, per_module


def benchmark_model(preset_name: str, batch: int = 16, device: str = "cpu", runs: int = 5,
                    warmup: int = 2) -> dict:
    """The benchmark figures as a JSON-serialisable dict (see module docstring)."""
    import torch

    from lapose.model.inference import resolve_device
    from lapose.model.network import build_model
    from lapose.model.scale_net import ScaleNet

    if batch < 1 or runs < 1 or warmup < 0:
        raise ValueError(f"--batch and --runs must be >= 1 and --warmup >= 0, got {batch}, {runs}, {warmup}")
    dev = resolve_device(device)
    cfg = preset(preset_name)
    torch.manual_seed(0)
    model = build_model(cfg, announce=False).to(dev).eval()
    scale = ScaleNet(cfg.scale_net).to(dev).eval()
    s = cfg.scale_net.img_size

    def inputs(b: int):
        inp = model.example_inputs(b, dev)
        sc = (torch.randn(b, 3, s, s, device=dev), torch.randn(b, 3, s, s, device=dev),
              inp["cat_index"], torch.full((b, 2), 100.0, device=dev))
        return inp, sc

    def forward(inp, sc):
        model(**inp)
        scale(*sc)

    with torch.no_grad():
        inp1, sc1 = inputs(1)
        pose_macs, per_module = _count_macs(model, lambda: model(**inp1))
        scale_macs, _ = _count_macs(scale, lambda: scale(*sc1))
        throughput = {}
        for b in sorted({1, batch}):
            inp, sc = inputs(b)
            for _ in range(warmup):
                forward(inp, sc)
            _sync(dev)
            times = []
            for _ in range(runs):
                t0 = time.perf_counter()
                forward(inp, sc)
                _sync(dev)
                times.append(time.perf_counter() - t0)
            med = statistics.median(times)
            throughput[f"batch_{b}"] = {"batch": b, "median_s": med, "objects_per_s": b / med,
                                        "runs_s": times}
        peak = matmul_gflops(dev)
    total_macs = pose_macs + scale_macs
    for entry in throughput.values():
        achieved = 2 * total_macs * entry["objects_per_s"] / 1e9
        entry["achieved_gflops"] = achieved
        entry["utilisation"] = achieved / peak
    modules = {name.split(".", 1)[1]: macs / 1e9 for name, macs in per_module.items()
               if name.count(".") == 1}
    count = lambda m: sum(p.numel() for p in m.parameters())
    return {
        "preset": cfg.preset,
        "device": str(dev),
        "device_name": (torch.cuda.get_device_name(dev) if dev.type == "cuda" else os.uname().machine),
        "torch_threads": torch.get_num_threads(),
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "parameters": {"pose_net": count(model), "scale_net": count(scale),
                       "by_module": {n: count(m) for n, m in model.named_children()}},
        "gmacs_per_object": {"pose_net": pose_macs / 1e9, "scale_net": scale_macs / 1e9,
                             "total": total_macs / 1e9, "pose_net_by_module": modules},
        "throughput": throughput,
        "matmul_gflops": peak,
        "timing": {"runs": runs, "warmup": warmup, "what": "pose net + scale net forward, random inputs, no_grad"},
    }


def run_model(args: argparse.Namespace) -> int:
    if args.threads is not None:
        import torch

        if args.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {args.threads}")
        torch.set_num_threads(args.threads)
    result = benchmark_model(args.preset, args.batch, args.device, args.runs, args.warmup)
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    p, g = result["parameters"], result["gmacs_per_object"]
    print(f"preset {result['preset']} on {result['device']} ({result['device_name']}, "
          f"{result['torch_threads']} threads)")
    print(f"parameters: pose net {p['pose_net']:,}  scale net {p['scale_net']:,}")
    print(f"GMACs per object: pose net {g['pose_net']:.3f}  scale net {g['scale_net']:.3f}  total {g['total']:.3f}")
    for entry in result["throughput"].values():
        print(f"batch {entry['batch']:3d}: {entry['objects_per_s']:9.2f} objects/s  (median {entry['median_s']*1e3:.1f} ms,"
              f" {entry['achieved_gflops']:.1f} GFLOP/s, utilisation {100 * entry['utilisation']:.1f}%)")
    print(f"matmul peak: {result['matmul_gflops']:.1f} GFLOP/s")
    return 0
