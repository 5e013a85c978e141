"""What a ``lapose batch`` job is: its sequences, their run configs, and its record ``OUT/batch.json``.

A job is N sequences run with the same ``lapose run`` options, each into ``OUT/<name>/`` (a
complete ``lapose run`` output folder with its own manifest).  ``OUT/batch.json`` records the
job and one result per sequence; it is rewritten atomically after every sequence, so a killed
job leaves an accurate record.  Re-running the same command skips finished sequences (their run
manifest says complete) and resumes half-finished ones frame by frame; ``--overwrite`` redoes
everything the job wrote and nothing else.
"""
from __future__ import annotations

import os
import re
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from pipeline.run.manifest import MANIFEST_NAME, RunManifest, RunStateError, atomic_write_json, config_hash
from pipeline.run.config import RUN_OPTIONS, RunConfig
from pipeline.run.prepare import PreparedRun, prepare_run
from pipeline.run.runner import RunSummary

BATCH_MANIFEST = "batch.json"
BATCH_FORMAT = "lapose-batch-manifest"
NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
ENGINES = ("local", "ray")
#: ``lapose batch``'s own options (besides SEQUENCES and --out), with their defaults.
BATCH_OPTIONS = {"sequence_list": None, "engine": "local", "workers": None, "address": None, "cpus_per_worker": 1.0,
                 "gpus_per_worker": None}
#: ``lapose run`` options that describe one sequence, so not options of a batch (a batch always resumes).
PER_SEQUENCE_OPTIONS = ("detections", "blend", "resume")


@dataclass(frozen=True)
class BatchConfig:
    """A ``lapose batch`` job.

    ``sequences``: (name, input) pairs, input as ``lapose run`` takes it (folder, video, glob);
    ``run``: the shared ``lapose run`` options (its ``input`` / ``out`` are replaced per sequence);
    ``workers``: Ray actors (None: one per ``cpus_per_worker`` CPUs of the cluster);
    ``address``: an existing Ray cluster (None: a local instance for the job's duration);
    ``gpus_per_worker``: None = 1 when ``run.device`` is CUDA, else 0.
    """

    sequences: tuple[tuple[str, str], ...]
    out: str
    run: RunConfig
    engine: str = "local"
    workers: int | None = None
    address: str | None = None
    cpus_per_worker: float = 1.0
    gpus_per_worker: float | None = None


    @classmethod
    def from_options(cls, sequences, out: str, **options) -> "BatchConfig":
        """The config of ``lapose batch SEQUENCES --out OUT`` with ``options`` under the command's long
        names: :data:`BATCH_OPTIONS` and the ``lapose run`` options (:data:`pipeline.run.config.RUN_OPTIONS`)
        but the per-sequence ones.  ``sequences``: ``[NAME=]PATH`` strings or ``(name, path)`` pairs."""
        run_names = [n for n in RUN_OPTIONS if n not in PER_SEQUENCE_OPTIONS]
        unknown = sorted(set(options) - set(BATCH_OPTIONS) - set(run_names))
        if unknown:
            raise ValueError(f"unknown option(s) {', '.join(unknown)}; expected some of "
                             f"{', '.join([*BATCH_OPTIONS, *run_names])}")
        own = {**BATCH_OPTIONS, **{k: v for k, v in options.items() if k in BATCH_OPTIONS}}
        items = [f"{s[0]}={os.fspath(s[1])}" if isinstance(s, tuple) else os.fspath(s) for s in sequences]
        parsed = [parse_sequence(s) for s in items]
        if own["sequence_list"]:
            parsed += read_sequence_list(own["sequence_list"])
        run = RunConfig.from_options("<per sequence>", out, resume=True,
                                     **{k: v for k, v in options.items() if k not in BATCH_OPTIONS})
        return cls(tuple(parsed), out, run, engine=own["engine"], workers=own["workers"], address=own["address"],
                   cpus_per_worker=own["cpus_per_worker"], gpus_per_worker=own["gpus_per_worker"])


@dataclass(frozen=True)
class SequenceJob:
    """One sequence of the job: its name, input and the full run config (``out`` = OUT/name)."""

    name: str
    input: str
    config: RunConfig


# ------------------------------------------------------------------------------------ planning
def parse_sequence(text: str, base: str | os.PathLike | None = None) -> tuple[str, str]:
    """``NAME=PATH`` or ``PATH`` → (name, path).  The default name is the folder name, or a video's
    file stem; a glob needs an explicit name.  Relative paths are taken relative to ``base``."""
    text = text.strip()
    name = None
    if "=" in text and not os.path.exists(text):
        name, text = (part.strip() for part in text.split("=", 1))
    path = text if base is None or os.path.isabs(text) else os.path.join(os.fspath(base), text)
    if name is None:
        if any(ch in text for ch in "*?["):
            raise ValueError(f"sequence {text!r} is a glob: name it, e.g. shot01={text}")
        p = Path(path.rstrip("/\\"))
        name = p.stem if p.is_file() else p.name
    if not NAME_PATTERN.match(name or ""):
        raise ValueError(f"sequence name {name!r} (from {text!r}) must be letters, digits, '.', '_' or '-' "
                         f"and start with a letter or digit; give one as NAME=PATH")
    return name, path


def read_sequence_list(path: str | os.PathLike) -> list[tuple[str, str]]:
    """A list file: one ``PATH`` or ``NAME=PATH`` per line, ``#`` comments and blank lines ignored;
    relative paths are relative to the list file's folder."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"sequence list {path} does not exist")
    out = []
    for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if line:
            try:
                out.append(parse_sequence(line, path.parent))
            except ValueError as exc:
                raise ValueError(f"{path} line {n}: {exc}") from exc
    if not out:
        raise ValueError(f"sequence list {path} names no sequences")
    return out


def plan_jobs(cfg: BatchConfig) -> list[SequenceJob]:
    """One :class:`SequenceJob` per sequence; raises ValueError for an unusable job (no sequences,
    duplicate names, an unknown engine, OUT holding something else)."""
    if cfg.engine not in ENGINES:
        raise ValueError(f"--engine must be one of {', '.join(ENGINES)}, got {cfg.engine!r}")
    if cfg.workers is not None and cfg.workers < 1:
        raise ValueError(f"--workers must be at least 1, got {cfg.workers}")
    if cfg.cpus_per_worker <= 0 or (cfg.gpus_per_worker is not None and cfg.gpus_per_worker < 0):
        raise ValueError("--cpus-per-worker must be > 0 and --gpus-per-worker >= 0")
    if cfg.engine == "local" and (cfg.address or cfg.workers):
        raise ValueError("--address and --workers are options of --engine ray")
    if not cfg.sequences:
        raise ValueError("no sequences given: name folders/videos, or --list FILE")
    seen: dict[str, str] = {}
    dups = []
    for name, path in cfg.sequences:
        if name in seen:
            dups.append(f"{name!r} ({seen[name]} and {path})")
        seen.setdefault(name, path)
    if dups:
        raise ValueError("duplicate sequence names: " + "; ".join(dups) + "; name them apart as NAME=PATH")
    out = Path(cfg.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} exists and is not a folder")
    if out.is_dir() and not (out / BATCH_MANIFEST).exists():
        foreign = sorted(p.name for p in out.iterdir() if p.name not in seen)
        if foreign:
            raise ValueError(f"--out {out} is not empty and holds no lapose batch ({', '.join(foreign[:5])}); "
                             f"choose an empty or new folder")
    resume = not cfg.run.overwrite  # a batch always picks up where it stopped
    return [SequenceJob(name, path, replace(cfg.run, input=path, out=str(out / name), resume=resume))
            for name, path in cfg.sequences]


def validate_jobs(jobs: list[SequenceJob]) -> list[PreparedRun]:
    """``prepare_run`` for every sequence before any work starts; one ValueError naming every bad one."""
    preps, errors = [], []
    for job in jobs:
        try:
            preps.append(prepare_run(job.config))
        except (ValueError, FileNotFoundError, PermissionError) as exc:
            errors.append(f"{job.name} ({job.input}): {exc}")
    if errors:
        raise ValueError(f"{len(errors)} of {len(jobs)} sequence(s) cannot run, nothing was started:\n  "
                         + "\n  ".join(errors))
    for job, prep in zip(jobs, preps):  # what prepare_output would refuse mid-job, refused now
        seq_out = Path(job.config.out)
        if not seq_out.is_dir() or not any(seq_out.iterdir()):
            continue
        if not (seq_out / MANIFEST_NAME).exists():
            errors.append(f"{job.name}: {seq_out} is not empty and holds no lapose run; move it away")
        elif job.config.resume:
            try:
                key = RunManifest.load(seq_out).data.get("inference_key")
            except RunStateError as exc:
                errors.append(f"{job.name}: {exc}")
                continue
            if key != config_hash(prep.inference):
                errors.append(f"{job.name}: {seq_out} holds a run made with other inputs or model settings; "
                              f"pass --overwrite to redo it, or choose another --out")
    if errors:
        raise ValueError("cannot continue the batch in its output folder, nothing was started:\n  "
                         + "\n  ".join(errors))
    return preps


# ------------------------------------------------------------------------------------ the record
@dataclass
class SequenceResult:
    """The outcome of one sequence: ``status`` is complete, complete_with_failures (some frames
    failed), skipped (already complete), failed (the sequence could not finish: ``error``) or pending."""

    name: str
    input: str
    out: str
    status: str = "pending"
    frames: int = 0
    done: int = 0
    failed_frames: int = 0
    objects: int = 0
    tracks: int = 0
    seconds: float = 0.0
    error: str | None = None


@dataclass
class BatchReport:
    """Per-sequence results of a job, mirrored to ``OUT/batch.json`` after each update."""

    out: Path
    engine: str
    results: dict[str, SequenceResult] = field(default_factory=dict)
    started: float = field(default_factory=time.perf_counter)
    extra: dict = field(default_factory=dict)  # engine figures (Ray start-up seconds, workers)

    @classmethod
    def start(cls, cfg: BatchConfig, jobs: list[SequenceJob]) -> "BatchReport":
        report = cls(Path(cfg.out), cfg.engine)
        for job in jobs:
            report.results[job.name] = SequenceResult(job.name, os.path.abspath(job.input), job.config.out)
        report.out.mkdir(parents=True, exist_ok=True)
        report.save()
        return report

    def record(self, name: str, summary: RunSummary) -> SequenceResult:
        r = self.results[name]
        r.status = "skipped" if summary.nothing_to_do else (
            "complete_with_failures" if summary.failed else "complete")
        r.frames, r.done, r.failed_frames = summary.frames, summary.done, len(summary.failed)
        r.objects, r.tracks, r.seconds, r.error = summary.objects, summary.tracks, round(summary.seconds, 2), None
        self.save()
        return r

    def fail(self, name: str, error: BaseException | str) -> SequenceResult:
        r = self.results[name]
        r.status = "failed"
        r.error = error if isinstance(error, str) else f"{type(error).__name__}: {error}"
        self.save()
        return r

    @property
    def ok(self) -> bool:
        return all(r.status in ("complete", "skipped") for r in self.results.values())

    def save(self) -> None:
        atomic_write_json(self.out / BATCH_MANIFEST, {
            "format": BATCH_FORMAT, "engine": self.engine,
            "updated": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "seconds": round(time.perf_counter() - self.started, 2), **self.extra,
            "sequences": {name: asdict(r) for name, r in self.results.items()}})

    def table(self) -> str:
        """The summary table printed at the end of ``lapose batch``."""
        head = ("sequence", "status", "frames", "failed", "objects", "tracks", "seconds")
        rows = [(r.name, r.status, f"{r.done}/{r.frames}", str(r.failed_frames), str(r.objects), str(r.tracks),
                 f"{r.seconds:.1f}") for r in self.results.values()]
        widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(head)]
        line = lambda cells: "  ".join(c.ljust(w) if i < 2 else c.rjust(w)  # noqa: E731
                                       for i, (c, w) in enumerate(zip(cells, widths)))
        lines = [line(head), line(tuple("-" * w for w in widths))] + [line(row) for row in rows]
        total_frames = sum(r.done for r in self.results.values())
        n_ok = sum(r.status in ("complete", "skipped") for r in self.results.values())
        lines.append(f"lapose batch ({self.engine}): {n_ok}/{len(self.results)} sequences complete, "
                     f"{total_frames} frames in {time.perf_counter() - self.started:.1f} s; outputs in {self.out}")
        for r in self.results.values():
            if r.error:
                lines.append(f"  FAILED {r.name}: {r.error}")
        return "\n".join(lines)
