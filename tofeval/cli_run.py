"""``tofeval run CONFIG.toml --out DIR``: run an experiment config, write its results folder."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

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


def run_command(
    config: Annotated[Path, typer.Argument(help="experiment TOML (e.g. experiments/paper_fig11.toml)")],
    out: Annotated[Path, typer.Option("--out", "-o",
                                      help="results root: writes OUT/<experiment>/<timestamp>/")],
    workers: Annotated[int, typer.Option("--workers", "-j", min=1,
                                         help="worker processes (1: serial)")] = 1,
    seed: Annotated[Optional[int], typer.Option(  # noqa: UP007 (typer needs Optional)
        help="override [experiment] seed (recorded in the resolved config)")] = None,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="no progress bar")] = False,
) -> None:
    """Run an experiment sweep; results never overwrite an earlier run (new timestamp)."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from tofeval.experiment import load_experiment
    from tofeval.runner import make_executor, run_experiment

    exp = load_experiment(config)
    if seed is not None:
        if seed < 0:
            from tofeval.errors import InputError

            raise InputError("--seed", None, f"must be >= 0 (got {seed})")
        exp = exp.model_copy(update={"experiment": exp.experiment.model_copy(
            update={"seed": seed})})
    console = Console(stderr=True)
    with make_executor(workers) as executor:
        if quiet:
            folder = run_experiment(exp, out, executor=executor)
        else:
            columns = (TextColumn("{task.description:<24}"), BarColumn(), MofNCompleteColumn(),
                       TimeElapsedColumn())
            with Progress(*columns, console=console, transient=False) as bar:
                folder = run_experiment(exp, out, executor=executor,
                                        progress=_RichProgress(bar))
    console.print(f"wrote {folder}")


def register(app: typer.Typer) -> None:
    app.command("run")(run_command)
