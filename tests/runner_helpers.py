"""Shared helpers for the runner tests: a tiny but complete experiment (fast) and the paper's."""

from __future__ import annotations

import datetime as dt
from pathlib import Path

import pytest

from tofeval.runner.experiment import parse_experiment

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "experiments" / "paper_fig11.toml"
MECHANISM = ROOT / "experiments" / "mechanism.toml"


def tiny_experiment_data(*, calibrate: bool = True, frames: int = 3,
                         distances=(0.6, 1.2, 1.8), name: str = "tiny") -> dict:
    """A paper_fig11-kind experiment on a 64 x 48 camera with a 9 x 12 spot lattice.

    The optics are the paper module's scaled to fewer, larger pixels (same field of view), so
    the whole pipeline (calibration, automatic exposure, spots, unwrapping) runs in seconds.
    """
    w, h = 64, 48
    effects = ["noise", "saturation", "parallax"]
    if calibrate:
        effects += ["wobble", "temperature_drift"]
    start, stop = distances[0], distances[-1]
    step = round(distances[1] - distances[0], 9) if len(distances) > 1 else 0.2
    return {
        "experiment": {"name": name, "kind": "paper_fig11", "seed": 3},
        "model": {
            "camera": {"width_px": w, "height_px": h, "fx_px": 228.7 * w / 320,
                       "fy_px": 228.8 * w / 320, "cx_px": (w - 1) / 2, "cy_px": (h - 1) / 2},
            "light": {"optical_power_w": 0.3,
                      "spots": {"rows": 9, "cols": 12, "pitch_x_deg": 5.75,
                                "pitch_y_deg": 5.75, "divergence_deg": 1.0}},
            "sensor": {"adc_gain_e_per_dn": 3.0},
            "exposure": {"percentile": 50.0, "integration_time_min_s": 1e-6},
            "effects": {"enabled": effects,
                        "params": {"noise": {"poisson_exact_below_e": 0.0}}
                        | ({"wobble": {"max_order": 7}} if calibrate else {})},
        },
        "sweep": {"distance_start_m": start, "distance_stop_m": stop, "distance_step_m": step,
                  "frames_per_distance": frames, "temperature_c": 35.0},
        "calibration": {"wobble": {"enabled": calibrate, "pixels": "pooled",
                                   "pool_stride_px": 2},
                        "temperature": {"enabled": calibrate, "step_c": 15.0}},
        "analysis": {"accuracy_metric": "rmse", "accuracy_threshold_m": 0.02},
    }


@pytest.fixture
def tiny():
    """Factory: ``tiny(**options) -> ExperimentConfig``."""

    def make(**kw):
        return parse_experiment(tiny_experiment_data(**kw), "tiny")

    return make


FIXED_NOW = dt.datetime(2024, 5, 17, 12, 0, 0)
