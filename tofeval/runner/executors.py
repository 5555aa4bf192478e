"""Where a sweep's tasks run: in this process, on a local process pool, or on a Dask cluster.

Every executor implements :class:`Executor`: ``map(fn, shared, params, seeds,
on_result=...)`` returns ``[fn(shared, params[i], seeds[i]) for i in ...]`` in task order, and
calls ``on_result(i, result)`` in the calling process as each task finishes. A task's noise
stream is its own ``SeedSequence`` (keyed by stage and task index, never by worker), so the
results do not depend on the executor or on the number of workers.

``--executor`` spellings (:func:`executor_from_spec`):

=====================  ==========================================================================
``local`` (default)    a process pool of ``--workers`` processes (default: the CPUs this
                       process may use; ``--workers 1`` runs in this process, serially)
``serial``             every task in the calling process, in order (debugging, profiling)
``dask-local``         starts a ``distributed.LocalCluster`` of ``--workers`` single-threaded
                       worker processes on 127.0.0.1, closed at the end of the run
``dask://HOST:PORT``   a running Dask scheduler (``dask scheduler`` / ``dask worker`` on other
                       machines, each with this tofeval installed): tasks are sent there; the
                       results folder is written here
=====================  ==========================================================================
"""

from __future__ import annotations

import contextlib
import os
import pickle
import shutil
import zlib
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from pathlib import Path
from typing import Any

import numpy as np

from tofeval.errors import InputError, RunInterrupted

EXECUTOR_SPECS = ("local", "serial", "dask-local", "dask://HOST:PORT")

TaskFn = Callable[[Any, dict[str, Any], np.random.SeedSequence], Any]

#: the packages whose version can change a task's numbers: a Dask worker must have this
#: process's (``results.json``'s reproducibility rests on it); ``cv2`` is opencv
NUMERIC_PACKAGES = ("tofeval", "numpy", "scipy", "pandas", "numba", "llvmlite", "open3d", "cv2",
                    "pyarrow", "threadpoolctl")


def package_versions(names: Sequence[str] = NUMERIC_PACKAGES) -> dict[str, str | None]:
    """``{name: version}`` of the importable packages among ``names`` (None: not installed),
    and ``python``. Runs in a Dask worker too (:class:`DaskExecutor` compares them)."""
    import platform

    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in names:
        try:
            mod = __import__(name)
        except ImportError:
            out[name] = None
            continue
        out[name] = str(getattr(mod, "__version__", "?"))
    return out

_WORKER_SHARED: dict[str, Any] = {}


def _worker_init() -> None:
    import signal

    # Ctrl-C reaches the whole process group: only the parent handles it (it stops the pool,
    # keeps the finished tasks' files and exits); a worker just finishes or is shut down.
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def _worker_call(fn: TaskFn, token: str, payload_path: str, params: dict[str, Any],
                 seed: np.random.SeedSequence) -> Any:
    shared = _WORKER_SHARED.get(token)
    if shared is None:  # first task of this stage in this worker: read the stage's shared value
        _WORKER_SHARED.clear()  # one stage at a time: the previous stage's value can go
        with open(payload_path, "rb") as f:
            shared = _WORKER_SHARED[token] = pickle.load(f)
    return fn(shared, params, seed)


class Executor(ABC):
    """Maps a task function over a stage's tasks; results come back in task order.

    ``on_result(index, result)`` is called in the calling process as each task finishes (in
    completion order): progress bars and task files hang there.
    """

    workers: int = 1

    @abstractmethod
    def map(self, fn: TaskFn, shared: Any, params: Sequence[dict[str, Any]],
            seeds: Sequence[np.random.SeedSequence], *,
            on_result: Callable[[int, Any], None] | None = None) -> list[Any]:
        """``[fn(shared, params[i], seeds[i]) for i in range(len(params))]``."""

    def close(self) -> None:  # noqa: B027 (optional hook: most executors hold nothing)
        """Release workers."""

    def __enter__(self) -> Executor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class SerialExecutor(Executor):
    """Every task in the calling process, in order."""

    workers = 1

    def map(self, fn, shared, params, seeds, *, on_result=None):
        out = []
        for i, (p, s) in enumerate(zip(params, seeds, strict=True)):
            r = fn(shared, p, s)
            if on_result is not None:
                on_result(i, r)
            out.append(r)
        return out


class ProcessExecutor(Executor):
    """A local process pool (``concurrent.futures.ProcessPoolExecutor``, spawn start method).

    One pool serves every stage of a run (a spawned worker spends seconds importing numpy,
    SciPy and Open3D, and keeps its simulators cached across stages). Each stage's ``shared`` is
    pickled once to a private temporary file; a worker reads it on its first task of the stage,
    so tasks carry only their small params.
    """

    def __init__(self, workers: int) -> None:
        if workers < 1:
            raise InputError("--workers", None, f"must be at least 1 (got {workers})")
        self.workers = int(workers)
        self._pool: ProcessPoolExecutor | None = None
        self._dir: str | None = None
        self._payloads: dict[str, str] = {}

    def _pool_for(self, shared: Any) -> tuple[ProcessPoolExecutor, str, str]:
        import multiprocessing as mp
        import tempfile

        payload = pickle.dumps(shared, protocol=pickle.HIGHEST_PROTOCOL)
        token = f"{zlib.crc32(payload):08x}-{len(payload)}"
        if self._pool is None:
            self._pool = ProcessPoolExecutor(
                max_workers=self.workers, mp_context=mp.get_context("spawn"),
                initializer=_worker_init)
            self._dir = tempfile.mkdtemp(prefix="tofeval-shared-")
        path = self._payloads.get(token)
        if path is None:
            path = str(Path(self._dir) / f"{token}.pickle")
            with open(path, "wb") as f:
                f.write(payload)
            self._payloads[token] = path
        return self._pool, token, path

    def map(self, fn, shared, params, seeds, *, on_result=None):
        if len(params) != len(seeds):
            msg = f"{len(params)} params but {len(seeds)} seeds"
            raise ValueError(msg)
        if not params:
            return []
        pool, token, path = self._pool_for(shared)
        futures = {pool.submit(_worker_call, fn, token, path, p, s): i
                   for i, (p, s) in enumerate(zip(params, seeds, strict=True))}
        out: list[Any] = [None] * len(params)
        pending = set(futures)
        try:
            while pending:
                done, pending = wait(pending, return_when=FIRST_COMPLETED)
                for fut in sorted(done, key=futures.__getitem__):
                    i = futures[fut]
                    out[i] = fut.result()
                    if on_result is not None:
                        on_result(i, out[i])
        except BaseException:
            for fut in pending:
                fut.cancel()
            self.close()
            raise
        return out

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._dir is not None:
            shutil.rmtree(self._dir, ignore_errors=True)
            self._dir = None
            self._payloads.clear()


def make_executor(workers: int) -> Executor:
    """Serial for one worker, else a process pool of ``workers``."""
    return SerialExecutor() if workers == 1 else ProcessExecutor(workers)




def _call_shared(fn: TaskFn, shared: Any, params: dict[str, Any],
                 seed: np.random.SeedSequence) -> Any:
    """Run one task on a Dask worker (``shared`` arrives resolved from its scattered future)."""
    return fn(shared, params, seed)


class DaskExecutor(Executor):
    """Tasks on a Dask ``distributed`` cluster: a scheduler at ``address``, or a LocalCluster.

    Parameters
    ----------
    address : str or None
        Scheduler address (``tcp://HOST:PORT``; ``dask://HOST:PORT`` is accepted and means
        the same). None: start a ``distributed.LocalCluster`` of ``workers`` worker processes
        with one thread each, on 127.0.0.1, its HTTP server on a free port (two clusters never
        collide on 8787); it is closed by :meth:`close`.
    workers : int or None
        LocalCluster only: the number of worker processes (default: the usable CPUs).
    timeout_s : float
        How long to wait for the scheduler (and, for a remote one, for a first worker).

    Notes
    -----
    ``shared`` is scattered once per distinct value to every worker (``broadcast=True``) and
    tasks carry only their small params and seed. Tasks are submitted with ``pure=False`` and
    keys unique to this executor, so a re-run never picks up another client's results.

    A worker lost mid-stage (killed, out of memory) is replaced (by its nanny, or the rest of
    the cluster takes over) and Dask runs its tasks again: the same seeds, the same results.
    A scheduler lost, or one that drops the tasks, raises :class:`~tofeval.errors.RunInterrupted`
    naming its address (the runner keeps the finished tasks for ``--resume``). While the
    executor is open, Dask's log lines below ERROR are not shown in this process.
    """

    def __init__(self, address: str | None = None, *, workers: int | None = None,
                 timeout_s: float = 60.0) -> None:
        try:
            from distributed import Client, LocalCluster
        except ImportError:  # pragma: no cover - dask[distributed] is a declared extra
            raise InputError("--executor", None, "the Dask executors need dask[distributed] "
                             "(pip install 'tofeval[dask]')") from None
        import logging

        from distributed.utils import silence_logging_cmgr

        self._cluster = None
        self._address = address
        self._quiet = contextlib.ExitStack()
        if address is None:
            n = int(workers) if workers is not None else _usable_cpus()
            if n < 1:
                raise InputError("--workers", None, f"must be at least 1 (got {n})")
            self._cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                         host="127.0.0.1", dashboard_address=":0",
                                         silence_logs=logging.ERROR)
            self._address = self._cluster.scheduler_address
            try:
                self._client = Client(self._cluster, timeout=timeout_s)
            except BaseException:
                self._cluster.close()
                raise
        else:
            self._address = address.strip()  # as the user wrote it, for the messages
            address = dask_address(address)
            try:
                self._client = Client(address, timeout=timeout_s)
            except OSError as e:
                raise InputError("--executor", None,
                                 f"no Dask scheduler at {address} ({e})") from None
            try:
                self._client.wait_for_workers(1, timeout=timeout_s)
            except (TimeoutError, OSError):
                self._client.close()
                raise InputError("--executor", None, f"the Dask scheduler at {address} has no "
                                 f"worker after {timeout_s:g} s") from None
        self._shared_token: str | None = None
        self._shared_future: Any = None
        try:
            self._check_versions()
        except BaseException:
            self.close()
            raise
        self.workers = max(1, len(self._client.scheduler_info()["workers"]))
        self._tag = f"{os.getpid()}-{id(self):x}"
        self._calls = 0
        # Dask's warnings in this process (a worker lost and restarted, a key rescheduled) are
        # not the command's output: its errors still show, and tofeval's one line says the rest
        self._quiet.enter_context(silence_logging_cmgr(logging.ERROR))

    def _check_versions(self) -> None:
        """Refuse a cluster whose workers run other versions than this process: Dask's own
        packages (``Client.get_versions(check=True)``) and the ones that shape the numbers."""
        where = "--executor" if self._cluster is None else "dask-local"
        try:
            self._client.get_versions(check=True)
        except ValueError as e:  # distributed's mismatch report: several lines, made one
            raise InputError(where, None, "the Dask workers' packages differ from this "
                             f"process's: {' '.join(str(e).split())}") from None
        here = package_versions()
        theirs = self._client.run(package_versions)
        bad = [f"{worker}: {name} {got} (here {here[name]})"
               for worker, versions in sorted(theirs.items())
               for name, got in versions.items() if got != here.get(name)]
        if bad:
            raise InputError(where, None, "the Dask workers would compute with other versions "
                             f"than this process ({'; '.join(bad[:6])}"
                             f"{' ...' if len(bad) > 6 else ''}): install the same versions "
                             "on every worker")

    @property
    def client(self):
        """The ``distributed.Client`` (for inspection and tests)."""
        return self._client

    def _scatter(self, shared: Any) -> Any:
        payload = pickle.dumps(shared, protocol=pickle.HIGHEST_PROTOCOL)
        token = f"{zlib.crc32(payload):08x}-{len(payload)}"
        if token != self._shared_token:
            if self._shared_future is not None:
                self._shared_future.release()
            # a list of one: scattering a dict would scatter its values one by one
            (self._shared_future,) = self._client.scatter([shared], broadcast=True, hash=False)
            self._shared_token = token
        return self._shared_future

    def map(self, fn: TaskFn, shared: Any, params: Sequence[dict[str, Any]],
            seeds: Sequence[np.random.SeedSequence], *,
            on_result: Callable[[int, Any], None] | None = None) -> list[Any]:
        from distributed import as_completed

        if len(params) != len(seeds):
            msg = f"{len(params)} params but {len(seeds)} seeds"
            raise ValueError(msg)
        if not params:
            return []
        self._calls += 1
        try:
            shared_f = self._scatter(shared)
            futures = [self._client.submit(_call_shared, fn, shared_f, p, s, pure=False,
                                           key=f"tofeval-{self._tag}-{self._calls}-{i}")
                       for i, (p, s) in enumerate(zip(params, seeds, strict=True))]
        except Exception as e:
            lost = self._lost(e)
            if lost is not None:
                raise RunInterrupted("--executor", None, f"{lost} before the stage's "
                                     "tasks were submitted") from None
            raise
        index = {f.key: i for i, f in enumerate(futures)}
        out: list[Any] = [None] * len(params)
        finished = 0
        try:
            for fut in as_completed(futures):
                i = index[fut.key]
                out[i] = fut.result()
                fut.release()  # fetched: a worker lost later makes Dask recompute only the rest
                finished += 1
                if on_result is not None:
                    on_result(i, out[i])
        except BaseException as e:
            lost = self._lost(e)
            with contextlib.suppress(Exception):  # a lost scheduler cannot cancel anything
                self._client.cancel(futures)
            if lost is not None:
                raise RunInterrupted("--executor", None, f"{lost} after {finished} of "
                                     f"{len(futures)} tasks of the stage") from None
            raise
        finally:
            for f in futures:
                with contextlib.suppress(Exception):
                    f.release()
        return out

    def _lost(self, exc: BaseException) -> str | None:
        """What went wrong, when ``exc`` says that the cluster, not a task, failed: the
        scheduler's connection lost or the scheduler closing (every future cancelled,
        ``reason`` says why), or a task whose workers kept dying (``KilledWorker``: Dask's
        ``allowed-failures`` exhausted; a worker lost once is replaced, by its nanny or the
        rest of the cluster, and its tasks run again). None otherwise."""
        from concurrent.futures import CancelledError

        from distributed import KilledWorker

        if isinstance(exc, KilledWorker):
            return (f"the Dask workers of the scheduler at {self._address} died while running "
                    f"a task, again and again ({' '.join(str(exc).split())[:200]})")
        status = getattr(getattr(self, "_client", None), "status", "running")
        if isinstance(exc, CancelledError):  # only the cluster cancels them (this map never)
            reason = getattr(exc, "reason", None)
            if reason == "scheduler-connection-lost" or status != "running":
                return f"lost the Dask scheduler at {self._address}"
            return (f"the Dask scheduler at {self._address} dropped the run's tasks ("
                    f"{reason or 'cancelled'}: closed or restarted?)")
        if isinstance(exc, (OSError, TimeoutError)) and status != "running":
            return f"lost the Dask scheduler at {self._address}"
        return None

    def close(self) -> None:
        if getattr(self, "_client", None) is not None:
            if self._shared_future is not None:
                self._shared_future.release()
                self._shared_future = None
                self._shared_token = None
            self._client.close()
            self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None
        self._quiet.close()


def dask_address(spec: str) -> str:
    """``dask://HOST:PORT`` -> ``tcp://HOST:PORT``; ``tcp://`` / ``tls://`` addresses as given."""
    s = spec.strip()
    for scheme in ("dask://", "tcp://", "tls://"):
        if s.startswith(scheme):
            rest = s[len(scheme):]
            host, sep, port = rest.rpartition(":")
            if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
                raise InputError("--executor", None,
                                 f"{spec!r} is not {scheme}HOST:PORT (a port 1..65535)")
            return ("tcp://" if scheme == "dask://" else scheme) + rest
    raise InputError("--executor", None, f"{spec!r} is not a Dask address (dask://HOST:PORT)")


def _usable_cpus() -> int:
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def executor_from_spec(spec: str = "local", *, workers: int | None = None) -> Executor:
    """The executor that an ``--executor`` value names (see the module docstring).

    ``workers``: processes of a local pool or a LocalCluster (default: the usable CPUs); a
    remote cluster has the workers it has (giving ``workers`` there is refused).
    """
    if workers is not None and workers < 1:
        raise InputError("--workers", None, f"must be at least 1 (got {workers})")
    s = spec.strip()
    if s == "serial":
        if workers not in (None, 1):
            raise InputError("--workers", None, f"--executor serial runs one task at a time "
                             f"(got --workers {workers})")
        return SerialExecutor()
    if s == "local":
        return make_executor(workers or _usable_cpus())
    if s == "dask-local":
        return DaskExecutor(None, workers=workers)
    if "://" in s:
        if workers is not None:
            raise InputError("--workers", None, "a running Dask cluster has the workers it "
                             "has; start more with `dask worker` instead")
        return DaskExecutor(s)
    raise InputError("--executor", None,
                     f"{spec!r} is not one of {', '.join(EXECUTOR_SPECS)}")


__all__ = ["EXECUTOR_SPECS", "NUMERIC_PACKAGES", "DaskExecutor", "dask_address",
           "executor_from_spec", "package_versions"]
