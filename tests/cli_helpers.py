"""Running the ``tofeval`` command line inside a test (``pythonpath = ["tests"]`` in
pyproject.toml makes this module importable from every test directory)."""

from __future__ import annotations

import sys

from tofeval.cli import main as cli

#: the optics of a 24 x 18 px camera (the default's, scaled): the body of a ``[camera]`` table
TINY_OPTICS = """width_px = 24
height_px = 18
fx_px = 17.15
fy_px = 17.16
cx_px = 11.5
cy_px = 8.5
"""


#: a simulate-set config of 4 frames: a flood wall at 0.6 and 0.9 m, 2 repeats each (seconds)
TINY_FLOOD_SET = """
seed = 4
[model.camera]
""" + TINY_OPTICS + """[model.light]
kind = "flood"
optical_power_w = 4.0
[model.effects]
enabled = ["noise"]
[design]
kind = "factorial"
distance_m = [0.6, 0.9]
repeats = 2
"""


def run(monkeypatch, capsys, *args, cwd=None) -> tuple[int, str, str]:
    """``tofeval ARGS`` through the console entry point: (exit code, stdout, stderr)."""
    monkeypatch.setattr(sys, "argv", ["tofeval", *map(str, args)])
    if cwd is not None:
        monkeypatch.chdir(cwd)
    code = 0
    try:
        cli.main()
    except SystemExit as e:
        code = e.code
    out = capsys.readouterr()
    return code, out.out, out.err


def run_in_process(*args, cwd=None):
    """``tofeval ARGS`` through the console entry point ``tofeval.cli.main.main``, in this
    process (one-line errors and exit codes as in a shell; a child interpreter would add seconds
    per call): ``returncode``, ``stdout``, ``stderr`` and ``output`` (both)."""
    import contextlib
    import io
    import os
    import types

    from tofeval.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    argv, here = sys.argv, os.getcwd()
    code = 0
    try:
        sys.argv = ["tofeval", *map(str, args)]
        if cwd is not None:
            os.chdir(cwd)
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                main()
            except SystemExit as e:
                code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        sys.argv = argv
        os.chdir(here)
    return types.SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue(),
                                 output=out.getvalue() + err.getvalue())


def _cli_in_worker(commands: tuple, cwd: str | None) -> list[tuple[int, str, str]]:
    out = []
    for args in commands:
        r = run_in_process(*args, cwd=cwd)
        out.append((r.returncode, r.stdout, r.stderr))
    return out


class CliPool:
    """``tofeval ARGS`` in a few long-lived worker processes: each imports the toolkit once
    (about 2 s a child interpreter would pay per call) and runs the console entry point as
    :func:`run_in_process` does, one command at a time. ``run`` returns what
    ``subprocess.run(..., capture_output=True, text=True)`` would: ``returncode``, ``stdout``,
    ``stderr``. Workers are started with ``spawn`` (a fork of the test process would copy its
    threads' state)."""

    def __init__(self, workers: int = 2) -> None:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor

        self._pool = ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))

    def submit(self, *args, cwd=None):
        """A future of the result of ``tofeval ARGS``."""
        return _One(self.submit_in_turn([args], cwd=cwd))

    def submit_in_turn(self, commands, cwd=None):
        """A future of the results (a list) of several commands run one after the other in the
        same worker: what one command keeps in memory (the toolkit's caches) the next sees."""
        import types

        fut = self._pool.submit(_cli_in_worker, tuple(tuple(map(str, a)) for a in commands),
                                None if cwd is None else str(cwd))

        class _Results:
            def result(self, timeout=None):
                return [types.SimpleNamespace(returncode=c, stdout=o, stderr=e)
                        for c, o, e in fut.result(timeout)]

        return _Results()

    def run(self, *args, cwd=None, timeout=600):
        return self.submit(*args, cwd=cwd).result(timeout)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> CliPool:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _One:
    def __init__(self, many) -> None:
        self._many = many

    def result(self, timeout=None):
        return self._many.result(timeout)[0]


_SHARED: list[CliPool] = []


def shared_pool() -> CliPool:
    """The session's :class:`CliPool` (two workers, started on first use, closed at exit)."""
    if not _SHARED:
        import atexit
        import os

        _SHARED.append(CliPool(max(1, min(2, os.cpu_count() or 1))))
        atexit.register(_SHARED[0].close)
    return _SHARED[0]


def run_pooled(*args, cwd=None, timeout=600):
    """``tofeval ARGS`` on the :func:`shared_pool`: what ``subprocess.run([python, "-m",
    "tofeval.cli", *ARGS], capture_output=True, text=True)`` returns (``args`` included),
    without a child interpreter's seconds of imports per call. For tests of a command's
    results; a test of the process itself (signals, kill -9, locks between processes, a
    terminal) runs a real one."""
    proc = shared_pool().run(*args, cwd=cwd, timeout=timeout)
    proc.args = [sys.executable, "-m", "tofeval.cli", *map(str, args)]
    return proc
