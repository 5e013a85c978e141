"""``lapose batch``: many sequences with the same ``lapose run`` options (docs/batch.md).

``jobs`` plans and validates a job and keeps its record (``OUT/batch.json``); ``local`` runs the
sequences one after another in this process; ``ray_engine`` spreads their frames over a Ray
cluster with Ray Data.  Both run the same per-chunk inference and the same writers as ``lapose run``
(:mod:`pipeline.run.runner`).
"""
from __future__ import annotations

from .jobs import BatchConfig, BatchReport, SequenceJob, parse_sequence, plan_jobs, read_sequence_list, validate_jobs
from .local import run_local
from .ray_engine import check_address, run_ray


def run_batch(cfg: BatchConfig, progress: str = "auto", **engine_options) -> BatchReport:
    """Plan, validate (every sequence, before any work) and run a batch; returns its report.

    Raises ValueError for a job that cannot start (nothing written then); failures of single
    sequences while running are recorded in the report (``report.ok`` False), not raised.
    ``engine_options`` go to the engine (tests: ``estimator=``/``detector=`` for local,
    ``estimator_factory=``/``on_rows=`` for ray).
    """
    jobs = plan_jobs(cfg)
    preps = validate_jobs(jobs)
    if cfg.engine == "ray":
        try:
            import ray.data  # noqa: F401
        except ImportError as exc:
            raise ValueError("--engine ray needs Ray Data: pip install -c constraints.txt 'ray[data]' "
                             "(or use --engine local)") from exc

        if cfg.address:
            check_address(cfg.address)  # before OUT/batch.json is written
        report = BatchReport.start(cfg, jobs)
        return run_ray(cfg, jobs, preps, report, progress=progress, **engine_options)

    report = BatchReport.start(cfg, jobs)
    return run_local(jobs, preps, report, **engine_options)


__all__ = ["BatchConfig", "BatchReport", "SequenceJob", "parse_sequence", "plan_jobs", "read_sequence_list",
           "validate_jobs", "run_batch"]
