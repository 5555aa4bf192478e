"""Experiment runner: experiment config -> sweeps of small tasks -> a results folder.

A study (``tofeval.studies.<kind>``) describes its work as *stages*: lists of small, picklable
tasks, each a pure function ``fn(shared, params, seed) -> result`` of

- ``shared``: what every task of the stage reads (resolved camera models, the calibration);
  shipped once per worker, not once per task;
- ``params``: a small JSON-able dict (system, distance, ...);
- ``seed``: a ``numpy.random.SeedSequence`` keyed by (stage, task index), never by worker:
  ``SeedSequence(root_seed, spawn_key=(crc32(stage), index))``, which is
  ``SeedSequence(root_seed).spawn(...)[crc32(stage)].spawn(...)[index]``.

An :class:`Executor` maps a stage over its tasks and returns the results in task order, so the
same config and seed give byte-identical ``results.json`` and tables with the serial executor
or a process pool of any size. Every result passes through a JSON round trip (or, for array
results, stays in memory unchanged), so a result read back from its task file is exactly the
result computed; each finished JSON task is written atomically to ``tasks/<stage>/<index>.json``
(design for ``--resume``: :class:`TaskStore` answers "is it done, what was it").

Results folder (written to a hidden temporary sibling and renamed into place at the end, so a
crash never leaves a half-written folder)::

    OUT/<experiment>/<YYYYmmdd-HHMMSS>[-k]/
        config.resolved.toml  versions.json  results.json  report.md  report.html
        <table>.parquet  <table>.csv  <figure>.png  tasks/
    OUT/<experiment>/latest -> <YYYYmmdd-HHMMSS>[-k]     (a text file if symlinks fail)

An existing results folder is never overwritten: the timestamp is to the second and a suffix
``-1``, ``-2``, ... is added when the name is taken.
"""

from __future__ import annotations

import datetime as _dt
import errno
import json
import os
import platform
import shutil
import zlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tofeval.errors import InputError, RunInterrupted
from tofeval.io import (
    TMP_SUFFIX,
    atomic_bytes,
    atomic_text,
    canonical_json,
    rename_into_place,
    strict_json,
    write_error,
)
from tofeval.progress import NoProgress, Progress
from tofeval.runner.executors import (
    NUMERIC_PACKAGES,
    Executor,
    SerialExecutor,
    TaskFn,
    package_versions,
)

# ---- seeds -----------------------------------------------------------------------------------


def stage_key(stage: str) -> int:
    """A stable integer for a stage name (CRC-32 of its UTF-8 bytes)."""
    return zlib.crc32(stage.encode("utf-8"))


def task_seed(root_seed: int, stage: str, index: int) -> np.random.SeedSequence:
    """The noise stream of task ``index`` of ``stage``: independent of worker and task count."""
    return np.random.SeedSequence(int(root_seed), spawn_key=(stage_key(stage), int(index)))


# ---- task store ------------------------------------------------------------------------------


class TaskStore:
    """Finished task results as one small JSON file each: ``<root>/<stage>/<index:05d>.json``."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)

    def path(self, stage: str, index: int) -> Path:
        return self.root / stage / f"{index:05d}.json"

    def save(self, stage: str, index: int, result: Any) -> None:
        p = self.path(stage, index)
        p.parent.mkdir(parents=True, exist_ok=True)
        atomic_bytes(p, (canonical_json(result) + "\n").encode("utf-8"))

    def load(self, stage: str, index: int) -> Any | None:
        p = self.path(stage, index)
        if not p.is_file():
            return None
        try:  # written atomically, so always whole; anything else is recomputed
            return json.loads(p.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None


# ---- running stages --------------------------------------------------------------------------


@dataclass
class RunContext:
    """What a study uses to run its stages: seeds, executor, task files, progress."""

    seed: int
    executor: Executor = field(default_factory=SerialExecutor)
    store: TaskStore | None = None
    progress: Progress = field(default_factory=NoProgress)
    reuse_finished: bool = False  # --resume: take a stage's finished tasks from the store
    stages_run: list[str] = field(default_factory=list)
    stage_seconds: dict[str, float] = field(default_factory=dict)  # wall time per stage

    def map(self, stage: str, fn: TaskFn, params: Sequence[dict[str, Any]], *,
            shared: Any = None, json_results: bool = True) -> list[Any]:
        """Run ``fn`` over ``params`` as stage ``stage``; results in order.

        ``json_results``: the results are JSON-able dicts, normalised by a JSON round trip and
        written to the task store; ``False`` for array results (kept in memory only).
        """
        import time

        t0 = time.perf_counter()
        if stage in self.stages_run:
            msg = f"stage {stage!r} run twice (its seeds would repeat)"
            raise ValueError(msg)
        self.stages_run.append(stage)
        params = [dict(p) for p in params]
        seeds = [task_seed(self.seed, stage, i) for i in range(len(params))]
        self.progress.stage(stage, len(params))
        out: list[Any] = [None] * len(params)
        todo = list(range(len(params)))
        if json_results and self.reuse_finished and self.store is not None:
            todo = []
            for i in range(len(params)):
                got = self.store.load(stage, i)
                if got is None:
                    todo.append(i)
                else:
                    out[i] = got
                    self.progress.advance(stage)

        def finished(j: int, result: Any) -> None:
            if json_results and self.store is not None:
                self.store.save(stage, todo[j], result)
            self.progress.advance(stage)

        results = self.executor.map(fn, shared, [params[i] for i in todo],
                                    [seeds[i] for i in todo], on_result=finished)
        for i, r in zip(todo, results, strict=True):
            out[i] = json.loads(canonical_json(r)) if json_results else r
        self.stage_seconds[stage] = time.perf_counter() - t0
        return out


# ---- study output ----------------------------------------------------------------------------


@dataclass
class StudyOutput:
    """What a study hands back: results.json content, tables, figures, the report's text."""

    results: dict[str, Any]
    tables: dict[str, Any]  # name -> pandas.DataFrame
    figures: dict[str, Any]  # name -> matplotlib Figure
    report: Any  # tofeval.report.document.Report
    #: file name (under clouds/) -> ``tofeval.io.write_point_cloud`` keywords: ``xyz`` and any of
    #: ``normals``, ``attributes``, ``colors``
    clouds: dict[str, dict[str, Any]] = field(default_factory=dict)


def study_module(kind: str):
    import importlib

    return importlib.import_module(f"tofeval.studies.{kind}")


# ---- results folder --------------------------------------------------------------------------


def versions(seed: int) -> dict[str, Any]:
    """Versions of the interpreter and the libraries that shape the numbers, and the seed."""
    found = package_versions((*NUMERIC_PACKAGES, "matplotlib", "pydantic", "dask",
                              "distributed"))
    out: dict[str, Any] = {"opencv" if k == "cv2" else k: v for k, v in found.items()}
    return {**out, "platform": platform.platform(), "seed": int(seed)}


def timestamp(now: _dt.datetime | None = None) -> str:
    now = now or _dt.datetime.now()
    return now.strftime("%Y%m%d-%H%M%S")


def _point_latest(parent: Path, target: Path) -> None:
    """``parent/latest`` -> ``target`` (relative symlink, replaced atomically), else a text file."""
    latest = parent / "latest"
    if latest.exists() and latest.is_dir() and not latest.is_symlink():
        raise InputError(latest, None, "is a directory; expected the 'latest' link")
    tmp = parent / f".latest.{os.getpid()}.tmp"
    try:
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        os.symlink(target.name, tmp, target_is_directory=True)
        os.replace(tmp, latest)
    except OSError:
        if tmp.is_symlink() or tmp.exists():
            tmp.unlink()
        atomic_bytes(latest, (target.name + "\n").encode("utf-8"))


def resolve_latest(parent: str | Path) -> Path | None:
    """The folder ``parent/latest`` names (symlink or text file), or None."""
    latest = Path(parent) / "latest"
    if latest.is_symlink():
        return (latest.parent / os.readlink(latest)).resolve()
    if latest.is_file():
        return latest.parent / latest.read_text(encoding="utf-8").strip()
    return None


def write_outputs(folder: Path, out: StudyOutput, *, dpi: int) -> None:
    """results.json, then the tables, figures and reports
    (``tofeval.report.document.write_report``), then the study's point clouds under
    ``clouds/``."""
    from tofeval.report.document import write_report

    atomic_text(folder / "results.json", strict_json(out.results))
    write_report(folder, out.report, out.tables, out.figures, dpi=dpi)
    if out.clouds:  # point clouds (PLY/PCD), each atomically (tofeval.io.write_point_cloud)
        from tofeval.io import write_point_cloud

        for name, cloud in out.clouds.items():
            write_point_cloud(folder / "clouds" / name, **cloud)


def _cpu_seconds() -> float:
    """User + system CPU time of this process and its reaped children (the workers)."""
    import resource

    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


PARTIAL_SUFFIX = ".partial"
_LOCK_NAME = ".lock"


def _lock(folder: Path):
    """An exclusive ``flock`` on ``folder/.lock`` held while a run writes there, else None.

    The kernel drops it when the process dies (even by ``kill -9``), so a locked partial
    folder belongs to a live run and an unlocked one to a finished or dead one.
    """
    import fcntl

    fh = open(folder / _LOCK_NAME, "a+b")  # noqa: SIM115 (held for the whole run)
    try:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        return None
    return fh


def _stamp_of(partial: Path) -> str:
    """``.<stamp>.<pid>.partial`` -> ``<stamp>``."""
    return partial.name[1:].split(".", 1)[0]


def find_resumable(parent: str | Path, config_text: str, versions_text: str | None = None):
    """The newest interrupted run of this exact config in ``parent``, locked for us, or None.

    A candidate is a hidden ``.<stamp>.<pid>.partial`` folder whose ``config.resolved.toml``
    is ``config_text`` byte for byte (same config, same seed) and, when ``versions_text`` is
    given, whose ``versions.json`` equals it (the finished tasks were computed by the same
    libraries), and that no live run holds. Returns ``(folder, lock)`` or None.
    """
    parent = Path(parent)
    if not parent.is_dir():
        return None
    cands = sorted((p for p in parent.iterdir()
                    if p.name.startswith(".") and p.name.endswith(PARTIAL_SUFFIX) and p.is_dir()),
                   key=lambda p: p.name, reverse=True)
    for cand in cands:
        try:
            if (cand / "config.resolved.toml").read_text(encoding="utf-8") != config_text:
                continue
            if versions_text is not None and \
                    (cand / "versions.json").read_text(encoding="utf-8") != versions_text:
                continue
        except (OSError, UnicodeDecodeError):
            continue
        lock = _lock(cand)
        if lock is not None:
            return cand, lock
    return None


def _remove_temporaries(folder: Path) -> int:
    """Delete the hidden ``*.tmp`` files a killed run left (never a finished file)."""
    n = 0
    for tmp in folder.rglob(f".*{TMP_SUFFIX}"):
        if tmp.is_file():
            tmp.unlink(missing_ok=True)
            n += 1
    return n


@dataclass
class RunInfo:
    """How the last :func:`run_experiment` went (what ``--resume`` reports)."""

    folder: Path | None = None
    resumed_from: Path | None = None
    reused_tasks: int = 0
    temporaries_removed: int = 0


LAST_RUN = RunInfo()


#: the errors of a write that the file system refused (disk full, read-only, quota, rights)
_WRITE_ERRNOS = {errno.ENOSPC, errno.EROFS, errno.EDQUOT, errno.EACCES, errno.EPERM,
                 errno.EFBIG}


def run_experiment(config, out_dir: str | Path, *, executor: Executor | None = None,
                   progress: Progress | None = None, now: _dt.datetime | None = None,
                   keep_partial: bool = False, resume: bool = False) -> Path:
    """Run an experiment and write its results folder; returns the folder's path.

    ``config`` is an :class:`tofeval.runner.experiment.ExperimentConfig`. Everything is written
    into a hidden sibling ``.<timestamp>.<pid>.partial`` that is renamed to its final name at the
    end, every file in it atomically (temporary file, then rename), so no half-written file ever
    carries a final name and an existing results folder is never overwritten.

    A failure removes the partial folder (``keep_partial``: leave it, for inspection). An
    interruption (Ctrl-C, ``KeyboardInterrupt``, ``SystemExit``) keeps it, with the finished
    tasks' files, and so does ``kill -9``. ``resume``: continue the newest such folder of the
    same resolved config and library versions (:func:`find_resumable`): its finished tasks
    are read back instead of computed, the rest run with their own seeds, so the results are
    byte-identical to an uninterrupted run; it gets the name of the interrupted run's start
    time. Without one, a new run starts. ``LAST_RUN`` tells what happened.

    The whole run holds ``OUT/<experiment>/.lock`` (:func:`tofeval.locks.folder_lock`): while
    one run (or ``--resume``) writes there, another is refused with
    :class:`tofeval.locks.OutputBusy`. A run that stops with :class:`RunInterrupted` (its Dask
    scheduler went away) keeps its partial folder like an interruption, for ``resume``.
    """
    from tofeval.locks import folder_lock

    parent = Path(out_dir) / config.experiment.name
    if parent.exists() and not parent.is_dir():
        raise InputError(parent, None, "exists and is not a folder")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise write_error(parent, e) from None
    with folder_lock(parent, "run"):
        return _run_locked(config, parent, executor=executor, progress=progress, now=now,
                           keep_partial=keep_partial, resume=resume)


def _run_locked(config, parent: Path, *, executor: Executor | None, progress: Progress | None,
                now: _dt.datetime | None, keep_partial: bool, resume: bool) -> Path:
    """:func:`run_experiment` once its results folder ``parent`` is locked."""
    import time

    from tofeval.runner.experiment import dump_experiment

    executor = executor or SerialExecutor()
    progress = progress or NoProgress()
    config_text = dump_experiment(config)
    versions_text = json.dumps(versions(config.experiment.seed), indent=2, sort_keys=True) + "\n"
    info = RunInfo()
    found = find_resumable(parent, config_text, versions_text) if resume else None
    if found is not None:
        partial, lock = found
        stamp = _stamp_of(partial)
        info.resumed_from = partial
        info.temporaries_removed = _remove_temporaries(partial)
    else:
        stamp = timestamp(now)
        partial = parent / f".{stamp}.{os.getpid()}{PARTIAL_SUFFIX}"
        try:
            if partial.exists():
                shutil.rmtree(partial)
            partial.mkdir()
        except OSError as e:  # a read-only or full results folder
            raise write_error(parent, e) from None
        lock = _lock(partial)
    LAST_RUN.__dict__.update(info.__dict__)
    interrupted = False
    try:
        atomic_text(partial / "config.resolved.toml", config_text)
        atomic_text(partial / "versions.json", versions_text)
        store = TaskStore(partial / "tasks") if config.outputs.task_files else None
        if found is not None and store is not None:
            info.reused_tasks = sum(1 for _ in store.root.rglob("*.json"))
        ctx = RunContext(seed=config.experiment.seed, executor=executor, store=store,
                         progress=progress, reuse_finished=found is not None)
        t0 = time.perf_counter()
        cpu0 = _cpu_seconds()
        out = study_module(config.experiment.kind).run(config, ctx)
        executor.close()  # reap the workers so that their CPU time is counted
        out.report.run_seconds = time.perf_counter() - t0
        out.report.cpu_seconds = _cpu_seconds() - cpu0
        out.report.stage_seconds = dict(ctx.stage_seconds)
        out.report.workers = executor.workers
        write_outputs(partial, out, dpi=config.outputs.figure_dpi)
        final = rename_into_place(partial, parent, stamp)
    except (KeyboardInterrupt, SystemExit):
        interrupted = True
        raise
    except RunInterrupted as e:  # the scheduler went away: the finished tasks stay for --resume
        interrupted = True
        raise RunInterrupted(e.source, e.field, f"{e.message}; the finished tasks are kept in "
                             f"{partial}: run the same command with --resume to finish it") \
            from None
    except BaseException as e:
        if not keep_partial and found is None:
            shutil.rmtree(partial, ignore_errors=True)
        if isinstance(e, OSError) and e.errno in _WRITE_ERRNOS:  # a figure, a rename, ...
            raise write_error(e.filename or parent, e) from None
        raise
    finally:
        if lock is not None:
            lock.close()
        if interrupted:
            _remove_temporaries(partial)
    (final / _LOCK_NAME).unlink(missing_ok=True)
    _point_latest(parent, final)
    info.folder = final
    LAST_RUN.__dict__.update(info.__dict__)
    return final


__all__ = [
    "RunContext",
    "RunInfo",
    "StudyOutput",
    "TaskStore",
    "find_resumable",
    "resolve_latest",
    "run_experiment",
    "stage_key",
    "task_seed",
    "timestamp",
    "versions",
]
