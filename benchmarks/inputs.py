"""Benchmark inputs: simulated raw frames of the default camera model and a matching calibration.

The frame is the default model (noise, ambient light, saturation, square-wave wobble to order
15, temperature drift, parallax) scaled to the requested resolution, a plane at 1.5 m, module at
35 degC, automatic exposure. The calibration holds the model's own wobble (a table fitted by
``tofeval.pipeline.fit_wobble_table`` to the noise-free correlation, the same for every pixel)
and its temperature coefficient, so that the pipeline runs every correction it has.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from benchmarks.common import camera_config

DISTANCE_M = 1.5
TEMPERATURE_C = 35.0


@dataclass(frozen=True, eq=False)
class PipelineInput:
    raw: np.ndarray  # (F, 4, H, W) float32 DN
    intrinsics: object
    frequencies_hz: tuple[float, ...]
    emitter_offset_m: np.ndarray
    calibration: object
    temperature_c: float
    config: object  # PipelineConfig
    full_scale_dn: float
    distance_m: float

    def kwargs(self) -> dict:
        """Keyword arguments of ``process_spots`` / ``process_flood`` (and the references)."""
        return {"intrinsics": self.intrinsics, "frequencies_hz": self.frequencies_hz,
                "emitter_offset_m": self.emitter_offset_m, "calibration": self.calibration,
                "temperature_c": self.temperature_c, "config": self.config,
                "full_scale_dn": self.full_scale_dn}


def simulator(width: int, height: int, kind: str):
    from tofeval.sim.simulate import Simulator

    return Simulator(camera_config(width, height, kind=kind))


def model_wobble_profile(config, *, n_steps: int = 24, n_nodes: int = 96):
    """The model's wobble as a per-frequency table ``(F, n_nodes)`` of error at measured phase."""
    from tofeval.conditions import Conditions
    from tofeval.pipeline.corrections import fit_wobble_table
    from tofeval.sim.simulate import Simulator

    sim = Simulator(config)
    ctx = sim.context(Conditions(), np.random.default_rng(0))
    terms = sim.harmonics(ctx)
    freqs = tuple(float(f) for f in config.sensor.frequencies_hz)
    x = 2 * np.pi * (np.arange(n_steps) + 0.5) / n_steps  # true phases of the sweep

    def corr(p):
        return sum(t.amplitude * np.cos(t.order * p + t.phase_rad) for t in terms)

    theta = np.arange(4) * np.pi / 2
    s = np.stack([corr(x - th) for th in theta])  # (4, steps)
    meas = np.mod(np.arctan2(s[1] - s[3], s[0] - s[2]), 2 * np.pi)
    shape = (len(freqs), n_steps, 1, 1)
    table = fit_wobble_table(np.broadcast_to(meas[None, :, None, None], shape),
                             np.broadcast_to(x[None, :, None, None], shape),
                             frequencies_hz=freqs, n_nodes=n_nodes)
    return table.error_rad[:, :, 0, 0], freqs


@lru_cache(maxsize=8)
def pipeline_input(width: int = 640, height: int = 480, kind: str = "spots",
                   seed: int = 1) -> PipelineInput:
    """A raw frame and everything the pipeline needs to turn it into points (cached)."""
    from tofeval.conditions import Conditions
    from tofeval.config import PipelineConfig
    from tofeval.pipeline.corrections import Calibration, TemperatureModel, WobbleTable
    from tofeval.sim.simulate import auto_exposure

    sim = simulator(width, height, kind)
    cfg = sim.config
    cond = Conditions(distance_m=DISTANCE_M, temperature_c=TEMPERATURE_C, reflectivity=0.8)
    _, cond = auto_exposure(sim, cond)
    raw = sim.frame(cond, seed=seed, dtype=np.float32).raw
    profile, freqs = model_wobble_profile(cfg)
    table = np.broadcast_to(profile[:, :, None, None], (*profile.shape, height, width))
    drift = next(e for e in sim.effects if e.name == "temperature_drift").params
    cal = Calibration(temperature=TemperatureModel(drift.k_t_m_per_c, drift.t_ref_c),
                      wobble=WobbleTable(freqs, table))
    return PipelineInput(raw=raw, intrinsics=sim.intrinsics, frequencies_hz=freqs,
                         emitter_offset_m=np.asarray(cfg.light.emitter_offset_m, dtype=np.float64),
                         calibration=cal, temperature_c=TEMPERATURE_C, config=PipelineConfig(),
                         full_scale_dn=float(cfg.sensor.full_scale_dn), distance_m=DISTANCE_M)
