"""``lapose batch``: many sequences with the same ``lapose run`` options, locally or on Ray (docs/batch.md)."""
from __future__ import annotations

import argparse

# Each command imports its implementation when it runs: `lapose --help` 0.14 s, not 0.6 s (docs/architecture.md).
from pipeline.cli.run import _set_threads, _setup_logging, add_run_options


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "batch", help="run `lapose run` on many sequences: one after another, or spread over a Ray cluster",
        description="One `lapose run` per sequence with the same options, each into OUT/<name>/, and a summary "
                    "table (also OUT/batch.json). Re-running the same command skips finished sequences and "
                    "resumes half-finished ones. See docs/batch.md.")
    p.add_argument("sequences", nargs="*", metavar="[NAME=]SEQUENCE",
                   help="sequence folders, videos or quoted globs; NAME= sets the output folder name "
                        "(default: the folder name / video stem)")
    p.add_argument("--list", dest="sequence_list", metavar="FILE",
                   help="text file with one [NAME=]SEQUENCE per line (# comments; paths relative to the file)")
    p.add_argument("--out", required=True, help="output folder: OUT/<name>/ per sequence and OUT/batch.json")
    eng = p.add_argument_group("engine")
    eng.add_argument("--engine", choices=("local", "ray"), default="local",
                     help="local: in this process, one sequence after another; ray: frames spread over Ray Data "
                          "workers (default local)")
    eng.add_argument("--workers", type=int, help="Ray workers (default: one per --cpus-per-worker CPUs of the cluster)")
    eng.add_argument("--address", help="join this Ray cluster (HOST:PORT of `ray start --head`, ray://HOST:10001, "
                                       "or auto); default: a local Ray instance for the job's duration")
    eng.add_argument("--cpus-per-worker", type=float, default=1.0, help="CPUs (and torch threads) per Ray worker")
    eng.add_argument("--gpus-per-worker", type=float, default=None,
                     help="GPUs per Ray worker (default: 1 with --device cuda, else 0)")
    add_run_options(p, batch=True)
    p.set_defaults(func=batch_command)


def batch_config_from_args(args: argparse.Namespace) -> BatchConfig:
    """The :class:`pipeline.batch.BatchConfig` of parsed ``lapose batch`` arguments (ValueError on bad ones)."""
    from pipeline.batch import BatchConfig
    from pipeline.batch.jobs import BATCH_OPTIONS, PER_SEQUENCE_OPTIONS
    from pipeline.run.config import RUN_OPTIONS

    names = [n for n in (*BATCH_OPTIONS, *RUN_OPTIONS) if n not in PER_SEQUENCE_OPTIONS]
    return BatchConfig.from_options(args.sequences, args.out, **{n: getattr(args, n) for n in names})


def batch_command(args: argparse.Namespace) -> int:
    from pipeline.batch import run_batch

    _setup_logging()
    if args.engine == "local":
        _set_threads(args.threads)
    cfg = batch_config_from_args(args)
    report = run_batch(cfg, progress=args.progress)
    print(report.table())
    return 0 if report.ok else 1
