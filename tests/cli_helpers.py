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
