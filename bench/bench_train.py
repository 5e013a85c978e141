"""Training-step throughput of the pose network: fp32 vs bf16 autocast (and channels_last), interleaved.

    .venv/bin/python bench/bench_train.py --data DIR [--split test] [--preset small] [--rounds 5]
                                          [--steps 3] [--batch-size 16] [--threads 2] [--frame-size 640x480]

Batches are built once from ``--data`` (a NOCS-layout folder, e.g. the benchmark split or
examples/sample_sequence) so that the timed part is the step alone: forward, losses, backward,
gradient clipping + centralisation and the Ranger step.  Variants run in turns, ``--steps`` steps
each per round, over ``--rounds`` rounds, so load from other processes hits every variant alike;
the median over rounds is printed, both as wall-clock samples/s and as samples per CPU-second
of this process (``time.process_time``: on a shared machine the CPU time a step costs is far
steadier than its wall time, which other processes stretch).  The data loader is timed separately (samples/s of one process
building training samples: DZI, colour augmentation, crops).
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", default=str(REPO / "examples" / "sample_sequence"))
    parser.add_argument("--split", default="test")
    parser.add_argument("--preset", default="small")
    parser.add_argument("--ablation", default=None,
                        help="paper ablation row A-G on top of --preset (E: the stage-4 default)")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--frame-size", default=None, help="WIDTHxHEIGHT resampling of the frames")
    parser.add_argument("--variants", default="fp32,bf16,bf16+cl", help="comma list of fp32, bf16, bf16+cl, fp32+cl")
    args = parser.parse_args(argv)

    import torch

    from pipeline.cli.train import parse_frame_size
    from lapose.data.dataset import NocsInstanceDataset, SampleConfig, SourceSpec, collate
    from lapose.model.config import ablation_config, preset
    from lapose.model.network import build_model
    from lapose.training.trainer import OptimConfig, build_optimizer, centralise_gradients, pose_losses

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    config = ablation_config(args.ablation, args.preset) if args.ablation else preset(args.preset)
    base = build_model(config, announce=False)
    sample_cfg = SampleConfig.for_model(base.config, train=True, augment=True)
    dataset = NocsInstanceDataset([SourceSpec(args.data, args.split, frame_size=parse_frame_size(args.frame_size))],
                                  sample_cfg, seed=0)
    n = min(len(dataset), args.batch_size * 4)
    t0, c0 = time.perf_counter(), time.process_time()
    samples = [dataset[i] for i in range(n)]
    data_rate = n / (time.perf_counter() - t0)
    data_cpu_rate = n / max(time.process_time() - c0, 1e-9)
    batches = [collate(samples[i:i + args.batch_size]) for i in range(0, n - args.batch_size + 1, args.batch_size)]

    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    state = {k: v.clone() for k, v in base.state_dict().items()}
    setups = {}
    for name in variants:
        model = build_model(config, announce=False)
        model.load_state_dict(state)
        model.train()
        channels_last = name.endswith("+cl")
        if channels_last:
            model = model.to(memory_format=torch.channels_last)
        params = [p for p in model.parameters() if p.requires_grad]
        setups[name] = (model, params, build_optimizer(params, OptimConfig()), name.split("+")[0], channels_last)

    def prepared(batch, channels_last):
        if not channels_last:
            return batch
        return {k: (v.contiguous(memory_format=torch.channels_last) if v.ndim == 4 else v) for k, v in batch.items()}

    def run_steps(name: str, count: int) -> tuple[float, float]:
        model, params, opt, precision, cl = setups[name]
        t, c = time.perf_counter(), time.process_time()
        for i in range(count):
            batch = prepared(batches[i % len(batches)], cl)
            terms = pose_losses(model, batch, precision)
            opt.zero_grad(set_to_none=True)
            terms["total"].backward()
            torch.nn.utils.clip_grad_norm_(params, 5.0)
            centralise_gradients(params)
            opt.step()
        n = count * args.batch_size
        return n / (time.perf_counter() - t), n / max(time.process_time() - c, 1e-9)

    for name in variants:   # warm-up: oneDNN kernel selection, allocator
        run_steps(name, 2)
    rates: dict[str, list[float]] = {name: [] for name in variants}
    cpu_rates: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(args.rounds):
        for name in variants:
            wall, cpu = run_steps(name, args.steps)
            rates[name].append(wall)
            cpu_rates[name].append(cpu)

    model_name = args.preset + (f" + ablation {args.ablation}" if args.ablation else "")
    print(f"preset {model_name}, batch {args.batch_size}, {args.threads} threads, torch {torch.__version__}, "
          f"{args.rounds} rounds x {args.steps} steps per variant, interleaved")
    print(f"data loader (one process, training samples): {data_rate:.1f} samples/s wall, "
          f"{data_cpu_rate:.1f} samples per CPU-second")
    ref = statistics.median(rates[variants[0]])
    ref_cpu = statistics.median(cpu_rates[variants[0]])
    for name in variants:
        med, med_cpu = statistics.median(rates[name]), statistics.median(cpu_rates[name])
        print(f"{name:10s} wall {med:6.2f} samples/s (min {min(rates[name]):.2f}, max {max(rates[name]):.2f}) "
              f"x{med / ref:.2f} | {med_cpu:6.2f} samples per CPU-s x{med_cpu / ref_cpu:.2f}  vs {variants[0]}")

    # Inference: the one inference core (forward_poses, decoding in fp32), no gradients, interleaved.
    from lapose.model.inference import forward_poses

    infer = {k: v for k, v in batches[0].items()}
    base.eval()
    precisions = [p for p in ("fp32", "bf16")]
    with torch.no_grad():
        for p in precisions:
            forward_poses(base, None, infer, p)
        infer_rates: dict[str, list[float]] = {p: [] for p in precisions}
        for _ in range(args.rounds):
            for p in precisions:
                t = time.perf_counter()
                for _ in range(args.steps):
                    forward_poses(base, None, infer, p)
                infer_rates[p].append(args.steps * args.batch_size / (time.perf_counter() - t))
    ref_inf = statistics.median(infer_rates["fp32"])
    for p in precisions:
        med = statistics.median(infer_rates[p])
        print(f"inference {p:5s} wall {med:6.1f} objects/s (min {min(infer_rates[p]):.1f}, "
              f"max {max(infer_rates[p]):.1f}) x{med / ref_inf:.2f} vs fp32")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
