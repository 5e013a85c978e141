"""``--engine local``: the sequences one after another in this process, models loaded once."""
from __future__ import annotations

import logging

from pipeline.run.models import Estimator, InstanceDetector, load_detector, load_estimator
from pipeline.run.prepare import PreparedRun
from pipeline.run.runner import run_pipeline

from .jobs import BatchReport, SequenceJob

LOG = logging.getLogger("lapose.batch")


def run_local(jobs: list[SequenceJob], preps: list[PreparedRun], report: BatchReport,
              estimator: Estimator | None = None, detector: InstanceDetector | None = None) -> BatchReport:
    """Run every job with :func:`pipeline.run.runner.run_pipeline`; a sequence that raises is recorded
    as failed and the next one runs.  ``estimator`` / ``detector``: as for ``run_pipeline``."""
    first = preps[0]
    cfg = first.config
    if estimator is None:
        estimator = load_estimator(first.checkpoint, first.scale_checkpoint, cfg.device, cfg.batch_size)
    if detector is None and any(p.detections is None for p in preps):
        detector = load_detector(first.detector_checkpoint, cfg.device)
    for k, job in enumerate(jobs, 1):
        LOG.info("[%d/%d] %s: %s -> %s", k, len(jobs), job.name, job.input, job.config.out)
        try:
            summary = run_pipeline(job.config, estimator, detector)
        except KeyboardInterrupt:
            report.fail(job.name, "interrupted; re-run the same command to resume")
            raise
        except Exception as exc:  # noqa: BLE001 - one sequence's failure must not stop the others
            LOG.error("[%d/%d] %s failed: %s", k, len(jobs), job.name, exc)
            report.fail(job.name, exc)
            continue
        r = report.record(job.name, summary)
        LOG.info("[%d/%d] %s: %s, %d/%d frames, %d objects, %d tracks (%.1f s)", k, len(jobs), job.name,
                 r.status, r.done, r.frames, r.objects, r.tracks, r.seconds)
    return report
