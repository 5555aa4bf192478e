"""Issue 2: the 24-step wobble calibration and the incubator temperature calibration."""

import numpy as np
import pytest

from tofeval.calibration.bench import calibrate_temperature_simulated, calibrate_wobble_simulated
from tofeval.conditions import Conditions
from tofeval.config import EffectsConfig, TofConfig
from tofeval.device import Device
from tofeval.pipeline.frame import process_frame, radial_errors
from tofeval.sim.simulate import Simulator, auto_exposure


def _cfg(enabled, params=None, kind="flood"):
    return TofConfig(effects=EffectsConfig(enabled=enabled, params=params or {})).with_light(kind)


@pytest.fixture(scope="module")
def wobble_calibration():
    """The 24-step sweep of the noise-free module (noise does not change the wobble tables)."""
    cfg = _cfg(("wobble", "parallax"))
    return cfg, *calibrate_wobble_simulated(cfg)


def test_wobble_calibration_removes_90_percent_of_peak_to_peak(wobble_calibration):
    cfg, cal, report = wobble_calibration
    for before, after in zip(report.peak_to_peak_before_m, report.peak_to_peak_after_m,
                             strict=True):
        assert before > 0.02  # square-wave wobble: several centimetres at 80-100 MHz
        assert after < 0.1 * before
    # held out: distances the sweep never saw, corrected by the tables
    sim = Simulator(cfg)
    dev = Device.from_config(cfg)
    errs_before, errs_after = [], []
    for d in np.linspace(0.6, 1.9, 23):
        cond = auto_exposure(sim, Conditions(distance_m=float(d)))[1]
        frame = sim.frame(cond)
        scene = sim.scene_for(cond)
        raw_res = process_frame(frame.raw, dev, config=cfg.pipeline)
        cor_res = process_frame(frame.raw, dev, calibration=cal, config=cfg.pipeline)
        errs_before.append(np.nanmedian(radial_errors(raw_res, dev, scene)))
        errs_after.append(np.nanmedian(radial_errors(cor_res, dev, scene)))
    pp_before = np.ptp(errs_before)
    pp_after = np.ptp(errs_after)
    assert pp_after < 0.1 * pp_before


def test_temperature_coefficient_within_two_percent_and_corrected_depth_flat(wobble_calibration):
    k_true = 0.005
    params = {"temperature_drift": {"k_t_m_per_c": k_true, "t_ref_c": 25.0}}
    cfg = _cfg(("noise", "wobble", "temperature_drift", "parallax"), params, kind="spots")
    _, wob, _ = wobble_calibration  # same camera, sensor and waveform; swept at T_ref
    cal, report = calibrate_temperature_simulated(cfg, calibration=wob)
    assert abs(report.k_t_m_per_c / k_true - 1) < 0.02
    # corrected depth is flat in temperature within the noise of a frame's mean
    sim = Simulator(cfg)
    dev = Device.from_config(cfg)
    means, sems = [], []
    for t in (12.0, 33.0, 47.0, 68.0):
        cond = auto_exposure(sim, Conditions(distance_m=1.0, temperature_c=t))[1]
        frame = sim.frame(cond, seed=int(t))
        res = process_frame(frame.raw, dev, calibration=cal, temperature_c=t, config=cfg.pipeline)
        e = radial_errors(res, dev, sim.scene_for(cond))
        e = e[np.isfinite(e)]
        means.append(e.mean())
        sems.append(e.std() / np.sqrt(len(e)))
    spread = np.ptp(means)
    # the slope's own uncertainty over +-30 degC plus 4 standard errors of the frame means
    allowed = 4 * np.hypot(max(sems), report.k_stderr_m_per_c * 30)
    assert spread < allowed
