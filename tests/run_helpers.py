"""Shared pieces of the reliability tests: a small experiment and the CLI subprocess helpers."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def small_experiment_toml(*, name: str = "small", distances_m=(0.6, 1.2), frames: int = 2,
                          seed: int = 3) -> str:
    """A paper_fig11 experiment on a 64 x 48 camera with a 9 x 12 spot lattice, no calibration.

    The paper module's optics scaled to fewer, larger pixels (the runner tests' tiny module), so
    that one wall task (automatic exposure, ``frames`` frames, the spot or flood pipeline) takes
    a fraction of a second and a sweep of ``2 x len(distances_m)`` tasks a few seconds.
    """
    w, h = 64, 48
    start, stop = distances_m[0], distances_m[-1]
    step = round(distances_m[1] - distances_m[0], 9) if len(distances_m) > 1 else 0.2
    return f"""
[experiment]
name = "{name}"
kind = "paper_fig11"
seed = {seed}

[model.camera]
width_px = {w}
height_px = {h}
fx_px = {228.7 * w / 320!r}
fy_px = {228.8 * w / 320!r}
cx_px = {(w - 1) / 2!r}
cy_px = {(h - 1) / 2!r}

[model.light]
optical_power_w = 0.3

[model.light.spots]
rows = 9
cols = 12
pitch_x_deg = 5.75
pitch_y_deg = 5.75
divergence_deg = 1.0

[model.sensor]
adc_gain_e_per_dn = 3.0

[model.exposure]
percentile = 50.0
integration_time_min_s = 1e-06

[model.effects]
enabled = ["noise", "saturation", "parallax"]

[model.effects.params.noise]
poisson_exact_below_e = 0.0

[sweep]
distance_start_m = {start!r}
distance_stop_m = {stop!r}
distance_step_m = {step!r}
frames_per_distance = {frames}
temperature_c = 35.0

[calibration.wobble]
enabled = false

[calibration.temperature]
enabled = false

[analysis]
accuracy_metric = "rmse"
accuracy_threshold_m = 0.02
"""


def cli_env() -> dict[str, str]:
    """The subprocess environment: the project importable whatever the working directory."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.pop("FORCE_COLOR", None)
    env["NO_COLOR"] = "1"
    env["COLUMNS"] = "200"
    return env


def cli_command(*args: str) -> list[str]:
    return [sys.executable, "-m", "tofeval.cli", *args]


def run_cli(args: list[str], cwd: Path, timeout_s: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run(cli_command(*args), cwd=cwd, capture_output=True, text=True,
                          timeout=timeout_s, env=cli_env())


def result_files(folder: Path) -> dict[str, bytes]:
    """The files that must be byte-identical between runs: results.json and every table."""
    names = ["results.json", *sorted(p.name for p in folder.iterdir()
                                     if p.suffix in (".csv", ".parquet"))]
    return {n: (folder / n).read_bytes() for n in names}
