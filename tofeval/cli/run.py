"""``tofeval run CONFIG.toml --out DIR``: run an experiment config, write its results folder."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer


class _RichProgress:
    """The runner's progress protocol on a rich progress bar (one bar per stage)."""

    def __init__(self, progress) -> None:
        self._p = progress
        self._tasks: dict[str, int] = {}

    def stage(self, name: str, total: int) -> None:
        self._tasks[name] = self._p.add_task(name, total=total)

    def advance(self, name: str, n: int = 1) -> None:
        self._p.advance(self._tasks[name], n)


def _term_as_interrupt() -> None:
    """SIGTERM (``kill PID``) stops a run like Ctrl-C: finished tasks kept for ``--resume``."""
    import signal

    def handler(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, handler)


def run_command(
    config: Annotated[Path, typer.Argument(
        help="experiment TOML (e.g. experiments/paper_fig11.toml)")],
    out: Annotated[Path, typer.Option("--out", "-o",
                                      help="results root: writes OUT/<experiment>/<timestamp>/")],
    workers: Annotated[int | None, typer.Option(
        "--workers", "-j", min=1,
        help="worker processes of 'local' or 'dask-local' (local: 1 runs serially; default: "
        "the CPUs this process may use)")] = None,
    executor_spec: Annotated[str, typer.Option(
        "--executor", "-x", metavar="local|serial|dask-local|dask://HOST:PORT",
        help="where tasks run: a local process pool (default), this process, a Dask "
        "LocalCluster started for the run, or a running Dask scheduler")] = "local",
    resume: Annotated[bool, typer.Option(
        "--resume", help="finish the newest interrupted run of this config (same seed and "
        "library versions) in OUT, reusing its finished tasks; none: start a new run")] = False,
    seed: Annotated[int | None, typer.Option(
        help="override \\[experiment] seed (recorded in the resolved config)")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress bar")] = False,
) -> None:
    """Run an experiment sweep; results never overwrite an earlier run (new timestamp).

    Interrupted (Ctrl-C, kill, kill -9), a run leaves a hidden folder
    OUT/<experiment>/.<stamp>.<pid>.partial with its finished tasks; run the same command with
    --resume to finish it.
    """
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from tofeval.errors import InputError
    from tofeval.io import check_parent
    from tofeval.runner import run as runner
    from tofeval.runner.executors import executor_from_spec
    from tofeval.runner.experiment import load_experiment

    exp = load_experiment(config)
    if seed is not None:
        if seed < 0:
            raise InputError("--seed", None, f"must be >= 0 (got {seed})")
        exp = exp.model_copy(update={"experiment": exp.experiment.model_copy(
            update={"seed": seed})})
    if out.exists() and not out.is_dir():  # refused before any task runs
        raise InputError(out, None, "exists and is not a folder (--out is the results root)")
    check_parent(out)
    spec = executor_spec.strip()
    if workers is None and spec in ("local", "dask-local"):
        import os

        workers = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") \
            else (os.cpu_count() or 1)
    _term_as_interrupt()
    console = Console(stderr=True)
    with executor_from_spec(spec, workers=workers) as executor:
        if quiet:
            folder = runner.run_experiment(exp, out, executor=executor, resume=resume)
        else:
            columns = (TextColumn("{task.description:<24}"), BarColumn(), MofNCompleteColumn(),
                       TimeElapsedColumn())
            with Progress(*columns, console=console, transient=False) as bar:
                folder = runner.run_experiment(exp, out, executor=executor, resume=resume,
                                               progress=_RichProgress(bar))
    info = runner.LAST_RUN
    if resume:
        if info.resumed_from is None:
            console.print("nothing to resume: ran it from the start")
        else:
            console.print(f"resumed {info.resumed_from.name}: {info.reused_tasks} finished "
                          f"task(s) reused")
    console.print(f"wrote {folder}")


def register(app: typer.Typer) -> None:
    app.command("run")(run_command)
