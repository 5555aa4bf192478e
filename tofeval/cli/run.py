"""``tofeval run CONFIG.toml --out DIR``: run an experiment config, write its results folder."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from tofeval.cli.display import QuietOpt, VerboseOpt, command_display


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
    wait: Annotated[bool, typer.Option(
        "--wait", help="another run writing into OUT/<experiment>: wait for it to finish "
        "instead of refusing")] = False,
    quiet: QuietOpt = False,
    verbose: VerboseOpt = 0,
) -> None:
    """Run an experiment sweep; results never overwrite an earlier run (new timestamp).

    Interrupted (Ctrl-C, kill, kill -9), a run leaves a hidden folder
    OUT/<experiment>/.<stamp>.<pid>.partial with its finished tasks; run the same command with
    --resume to finish it. One run at a time writes into OUT/<experiment> (a lock file there,
    released when the run ends, however it ends): another is refused, or waits with --wait.
    """
    from rich.console import Console

    from tofeval.errors import InputError
    from tofeval.io import check_parent
    from tofeval.locks import folder_lock
    from tofeval.progress import current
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
    # the stages' bars stay on screen afterwards: a record of where the run spent its time
    # locked before any worker starts: a second run into the same folder is refused at once
    with folder_lock(out / exp.experiment.name, "run", wait=wait,
                     on_wait=lambda line: typer.echo(line, err=True)), \
            executor_from_spec(spec, workers=workers) as executor, \
            command_display(quiet=quiet, verbose=verbose, transient=False):
        folder = runner.run_experiment(exp, out, executor=executor, resume=resume,
                                       progress=current())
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
