"""``--engine ray``: the frames of every sequence as rows of one Ray Data dataset.

* **Rows and blocks**: one row per frame still to infer (``sequence``, ``chunk``, ``index``), one
  block per chunk of ``--chunk-frames`` frames: a worker infers a chunk exactly as ``lapose run``
  does (same batching, so the same numbers), whichever worker gets it.
* **Workers**: ``map_batches`` with the stateful :class:`FramePoser` on an actor pool (one actor per
  ``--cpus-per-worker`` CPUs, and a GPU each when ``--device cuda``).  Each actor loads the pose
  model (and detector) once, then runs :func:`pipeline.run.runner._process_chunk` on each chunk: the
  frame caches land in ``OUT/<name>/cache/`` through the runner's own writer, and the per-frame
  completion records come back as rows.
* **Driver**: owns every manifest (one writer per file): it applies the records as they stream
  in, and once a sequence's last frame is back it runs :func:`pipeline.run.runner.finish_run`
  (tracking, scale, poses.jsonl, exports, overlays) in this process, like ``lapose run``.
* **Faults**: Ray Data restarts a dead actor and retries its task (``max_restarts`` /
  ``max_task_retries`` -1: Ray Data's defaults for actor pools); frame
  caches are written atomically, so a retried chunk just rewrites them.  An exception inside a
  worker fails that chunk's frames (recorded with the error), never the job.
"""
from __future__ import annotations

import logging
import os
import socket
import time
from pathlib import Path
from typing import Callable

import numpy as np

from lapose.formats.poses import ModelInfo
from pipeline.run.config import RunConfig
from pipeline.run.inputs import FrameReader
from pipeline.run.models import load_detector, load_estimator
from pipeline.run.prepare import PreparedRun, prepare_run
from pipeline.run.runner import OpenRun, Progress, _process_chunk, finish_run, open_run

from .jobs import BatchConfig, BatchReport, SequenceJob

LOG = logging.getLogger("lapose.batch")
STAGES = ("decode", "detect", "pose", "write")


class _FrameRecords:
    """Stands in for the run manifest inside a worker: collects what ``_process_chunk`` marks."""

    def __init__(self) -> None:
        self.rows: list[dict] = []

    def mark_done(self, index: int, objects: int, seconds: float) -> None:
        self.rows.append({"index": int(index), "status": "done", "objects": int(objects), "seconds": float(seconds),
                          "error": ""})

    def mark_failed(self, index: int, error: str) -> None:
        self.rows.append({"index": int(index), "status": "failed", "objects": 0, "seconds": 0.0, "error": str(error)})


class LazyEstimator:
    """The driver's estimator for the post stage (detections relabelled by the tracking vote are posed
    again there): loaded on first use only, so a job whose tracks keep their categories never loads it."""

    def __init__(self, prep: PreparedRun) -> None:
        self.prep, self._estimator = prep, None

    def predict(self, frames):
        if self._estimator is None:
            cfg = self.prep.config
            self._estimator = load_estimator(self.prep.checkpoint, self.prep.scale_checkpoint, cfg.device,
                                             cfg.batch_size)
        return self._estimator.predict(frames)


class FramePoser:
    """The Ray Data worker: models loaded once in ``__init__``, one chunk of frames per group of rows.

    ``configs``: run config per sequence name; ``models``: (pose checkpoint, scale checkpoint or
    None, detector checkpoint or None); ``threads``: torch CPU threads of this worker;
    ``estimator_factory``: () → estimator, instead of loading the checkpoint (tests).
    """

    def __init__(self, configs: dict[str, RunConfig], models: tuple[str, str | None, str | None],
                 threads: int | None = None, estimator_factory: Callable | None = None) -> None:
        logging.getLogger("lapose").setLevel(logging.WARNING)
        if threads:
            import torch

            torch.set_num_threads(threads)
        any_cfg = next(iter(configs.values()))
        ckpt, scale_ckpt, detector_ckpt = models
        self.estimator = estimator_factory() if estimator_factory is not None else \
            load_estimator(ckpt, scale_ckpt, any_cfg.device, any_cfg.batch_size)
        self.detector = None if detector_ckpt is None else load_detector(detector_ckpt, any_cfg.device)
        self.model_info = (str(getattr(self.estimator, "model_id", Path(ckpt).stem)),
                           str(getattr(self.estimator, "version", "")))
        self.configs = configs
        self.preps: dict[str, PreparedRun] = {}

    def _prep(self, name: str) -> PreparedRun:
        if name not in self.preps:
            self.preps[name] = prepare_run(self.configs[name])
        return self.preps[name]

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        out: list[dict] = []
        keys = list(zip(batch["sequence"].tolist(), batch["chunk"].tolist(), batch["index"].tolist()))
        groups: dict[tuple[str, int], list[int]] = {}
        for seq, chunk, index in keys:
            groups.setdefault((seq, int(chunk)), []).append(int(index))
        with FrameReader() as reader:
            for (seq, chunk), indices in groups.items():
                records = _FrameRecords()
                stage = dict.fromkeys(STAGES, 0.0)
                t0 = time.perf_counter()
                try:
                    prep = self._prep(seq)
                    by_index = {r.index: r for r in prep.frames}
                    refs = [by_index[i] for i in indices]
                    _process_chunk(prep, refs, reader, self.estimator, self.detector, records,
                                   Path(prep.config.out), stage)
                except Exception as exc:  # noqa: BLE001 - the chunk fails, the job goes on
                    marked = {r["index"] for r in records.rows}
                    for i in indices:
                        if i not in marked:
                            records.mark_failed(i, f"worker error: {type(exc).__name__}: {exc}")
                wall = time.perf_counter() - t0
                for row in records.rows:
                    out.append({"sequence": seq, "chunk": chunk, **row, "chunk_seconds": wall / len(indices),
                                **{f"stage_{k}": v / len(indices) for k, v in stage.items()},
                                "model_id": self.model_info[0], "model_version": self.model_info[1]})
        return {k: np.array([row[k] for row in out]) for k in out[0]} if out else {}


# ------------------------------------------------------------------------------------ Ray set-up
def check_address(address: str, timeout: float = 5.0) -> None:
    """Fail fast with a clear message when ``--address`` cannot be reached (Ray itself retries for a minute)."""
    if address == "auto":
        return
    hostport = address.split("://", 1)[-1].rstrip("/")
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"--address {address!r}: expected HOST:PORT (the head's GCS port, 6379 by default), "
                         f"ray://HOST:PORT (Ray Client, 10001) or auto")
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as exc:
        raise ValueError(f"cannot reach the Ray cluster at --address {address} ({exc}); start one with "
                         f"`ray start --head` on the head node, or check the address and firewall") from exc


def connect(address: str | None, num_cpus: int | None = None) -> bool:
    """Join ``address`` or start a local Ray instance; returns True when this call started Ray
    (and so must shut it down).  An already-initialised Ray (tests, notebooks) is reused."""
    import ray

    if ray.is_initialized():
        return False
    if address:
        check_address(address)
    try:
        ray.init(address=address, num_cpus=None if address else num_cpus, include_dashboard=False,
                 configure_logging=False, log_to_driver=True)
    except ConnectionError as exc:
        raise ValueError(f"cannot join the Ray cluster at --address {address}: {exc}") from exc
    return True


def default_workers(cpus_per_worker: float, gpus_per_worker: float) -> int:
    """One actor per ``cpus_per_worker`` CPUs (and per GPU share when GPUs are asked for) of the cluster."""
    import ray

    res = ray.cluster_resources()
    n = int(res.get("CPU", 1) // cpus_per_worker)
    if gpus_per_worker > 0:
        n = min(n, int(res.get("GPU", 0) // gpus_per_worker))
        if n < 1:
            raise ValueError(f"--device asks for GPUs but the Ray cluster has {res.get('GPU', 0)} GPU(s)")
    return max(1, n)


def _default_gpus(ray, device: str) -> float:
    """GPUs per actor when not given: one for ``cuda[:N]``, and for ``auto`` when the cluster has GPUs."""
    if device.startswith("cuda"):
        return 1.0
    return 1.0 if device == "auto" and ray.cluster_resources().get("GPU", 0) > 0 else 0.0


# ------------------------------------------------------------------------------------ the engine
def run_ray(cfg: BatchConfig, jobs: list[SequenceJob], preps: list[PreparedRun], report: BatchReport,
            progress: str = "auto", estimator_factory: Callable | None = None,
            on_rows: Callable[[int], None] | None = None) -> BatchReport:
    """Run ``jobs`` on Ray Data (see the module docstring).  ``on_rows(frames_back_so_far)`` is called
    after every batch of results (tests use it to kill a worker mid-job)."""
    t0 = time.perf_counter()
    started = connect(cfg.address, num_cpus=os.cpu_count())
    try:
        import ray

        report.extra["ray_init_seconds"] = round(time.perf_counter() - t0, 2)
        gpus = cfg.gpus_per_worker if cfg.gpus_per_worker is not None else _default_gpus(ray, cfg.run.device)
        workers = cfg.workers or default_workers(cfg.cpus_per_worker, gpus)
        report.extra.update(workers=workers, cpus_per_worker=cfg.cpus_per_worker, gpus_per_worker=gpus,
                            ray_address=cfg.address or "local")
        return _execute(ray, cfg, jobs, preps, report, workers, gpus, progress, estimator_factory, on_rows)
    finally:
        if started:
            import ray

            ray.shutdown()


def _execute(ray, cfg, jobs, preps, report, workers, gpus, progress_mode, estimator_factory, on_rows):
    import pandas as pd

    runs: dict[str, OpenRun] = {}
    for job, prep in zip(jobs, preps):
        try:
            run = open_run(prep)
        except Exception as exc:  # noqa: BLE001 - e.g. OUT/<name> unwritable: this sequence only
            report.fail(job.name, exc)
            continue
        if run.summary.nothing_to_do:
            report.record(job.name, run.summary)
            LOG.info("%s: already complete, skipped", job.name)
        else:
            runs[job.name] = run
    pending = {name: run.remaining for name, run in runs.items()}
    model_info_box: list[ModelInfo] = []  # the workers report the loaded model's id and version
    driver_estimator = LazyEstimator(preps[0])

    def finish(name: str) -> None:
        run = runs[name]
        try:
            info = model_info_box[0] if model_info_box else ModelInfo(Path(run.prep.checkpoint).stem, "")
            r = report.record(name, finish_run(run, info, driver_estimator))
            LOG.info("%s: %s, %d/%d frames, %d objects, %d tracks", name, r.status, r.done, r.frames, r.objects,
                     r.tracks)
        except Exception as exc:  # noqa: BLE001 - the post stage of one sequence
            report.fail(name, exc)

    for name in [n for n, left in pending.items() if left == 0]:  # inferred before, outputs never written
        pending.pop(name)
        finish(name)
    blocks = [pd.DataFrame({"sequence": [name] * len(refs), "chunk": [k] * len(refs),
                            "index": [r.index for r in refs]})
              for name, run in runs.items() if name in pending for k, refs in run.todo]
    if not blocks:
        return report
    first = preps[0]
    models = (first.checkpoint, first.scale_checkpoint,
              first.detector_checkpoint if any(p.detections is None for p in preps) else None)
    configs = {job.name: job.config for job in jobs if job.name in pending}
    ctx = ray.data.DataContext.get_current()
    ctx.enable_progress_bars = False  # ours below: per job and per sequence
    threads = max(1, int(cfg.cpus_per_worker))
    ds = ray.data.from_pandas(blocks).map_batches(
        FramePoser, batch_size=None, batch_format="numpy", compute=ray.data.ActorPoolStrategy(size=workers),
        num_cpus=cfg.cpus_per_worker, num_gpus=gpus or None,
        fn_constructor_kwargs={"configs": configs, "models": models, "threads": threads,
                               "estimator_factory": estimator_factory})
    progress = Progress(sum(pending.values()), progress_mode, desc="frames (all sequences)")
    try:
        t_dispatch = time.perf_counter()
        _consume(ds, runs, pending, progress, finish, on_rows, model_info_box,
                 lambda: report.extra.setdefault("first_result_seconds", round(time.perf_counter() - t_dispatch, 2)))
    except Exception as exc:  # noqa: BLE001 - e.g. the cluster went away: record, keep what finished
        LOG.error("the Ray job stopped: %s", exc)
        for name, left in pending.items():
            if left and report.results[name].status == "pending":
                report.fail(name, f"Ray job stopped ({type(exc).__name__}: {exc}); re-run to resume")
    finally:
        progress.close()
    for name, left in pending.items():
        if left and report.results[name].status == "pending":
            report.fail(name, f"{left} frame(s) never came back from the workers; re-run to resume")
    return report


def _consume(ds, runs, pending, progress, finish, on_rows, model_info_box, on_first: Callable[[], object]) -> None:
    """Apply the workers' per-frame records as they stream in; finish each sequence when it is complete.
    ``on_first()`` is called when the first results arrive (workers started, models loaded)."""
    back = 0
    seen: set[tuple[str, int]] = set()
    last_log = time.perf_counter()
    for batch in ds.iter_batches(batch_size=None, batch_format="numpy"):
        on_first()
        touched = set()
        for i in range(len(batch["index"])):
            name, index = str(batch["sequence"][i]), int(batch["index"][i])
            if (name, index) in seen:  # a retried chunk is never returned twice, but be sure
                continue
            seen.add((name, index))
            run = runs[name]
            if str(batch["status"][i]) == "done":
                run.manifest.mark_done(index, int(batch["objects"][i]), float(batch["seconds"][i]))
                run.summary.processed_objects += int(batch["objects"][i])
            else:
                run.manifest.mark_failed(index, str(batch["error"][i]))
            run.summary.processed_frames += 1
            run.summary.inference_seconds += float(batch["chunk_seconds"][i])
            for k in run.stage:
                run.stage[k] += float(batch[f"stage_{k}"][i])
            pending[name] -= 1
            touched.add(name)
            if not model_info_box:
                model_info_box.append(ModelInfo(str(batch["model_id"][i]), str(batch["model_version"][i])))
        n = len(batch["index"])
        back += n
        progress.update(n, int(np.sum(batch["objects"])))
        for name in touched:
            runs[name].manifest.save()
        if time.perf_counter() - last_log > 10 and progress.mode != "none":
            last_log = time.perf_counter()
            LOG.info("per sequence: %s", ", ".join(
                f"{nm} {len(r.prep.frames) - pending[nm]}/{len(r.prep.frames)}" for nm, r in runs.items()
                if pending.get(nm, 0) > 0))
        for name in sorted(touched):
            if pending[name] == 0:
                finish(name)
        if on_rows is not None:
            on_rows(back)
