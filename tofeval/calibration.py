"""The two calibrations of the paper's Section 3.2, on a simulated bench or on a measurement set.

1. Wobble tables (paper 3.2 step 2, Fig. 7). Target plane at 100 cm; the internal modulation
   delay is stepped through ``steps`` equal steps of one modulation period per frequency, each
   emulating a known shift ``c * delay / 2``. The spots are diffused into a flood (the paper's
   diffuser) so that every pixel gets its own table. Per pixel and frequency, measured versus true
   phase gives the error table (``tofeval.pipeline.corrections.fit_wobble_table``).
2. Temperature coefficient (paper 3.2 step 1). Module in an incubator from 10 to 70 degC in 5 degC
   steps facing a fixed target; the mean distance error at each temperature, after the wobble
   correction, is fitted by a line. Order: the wobble sweep runs at one fixed temperature (the
   reference), then the temperature sweep is corrected for wobble. The paper calibrates
   temperature first; but a temperature sweep moves the measured phase across the wobble cycle
   (k_T * 60 degC is a large fraction of d_amb / 4), which biases a slope fitted on uncorrected
   data, so tofeval corrects wobble first.

The fits are pure; the benches (simulated or read from a set) feed them ``(Conditions, raw)``.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.constants import c as SPEED_OF_LIGHT

from tofeval.conditions import Conditions
from tofeval.device import Device
from tofeval.errors import InputError
from tofeval.pipeline.corrections import (
    Calibration,
    TemperatureModel,
    fit_global_wobble_table,
    fit_temperature,
    fit_wobble_table,
    wrap_signed,
)
from tofeval.pipeline.phasor import demodulate
from tofeval.processing import process_frame, radial_errors
from tofeval.scene import Scene, ground_truth

Frames = Iterable[tuple[Conditions, NDArray[np.float64]]]


# ---- benches: the conditions each calibration steps through ---------------------------------


def wobble_sweep_conditions(frequencies_hz, *, steps: int = 24, distance_m: float = 1.0,
                            temperature_c: float = 25.0, integration_time_s: float = 1e-3
                            ) -> list[Conditions]:
    """``steps`` internal delays ``k / (steps f)`` covering one period of EACH frequency."""
    out = []
    for f in frequencies_hz:
        for k in range(steps):
            out.append(Conditions(distance_m=distance_m, temperature_c=temperature_c,
                                  integration_time_s=integration_time_s,
                                  delay_s=k / (steps * float(f))))
    return out


def temperature_sweep_conditions(*, temperatures_c=tuple(range(10, 71, 5)), distance_m: float = 1.0,
                                 integration_time_s: float = 1e-3, frames: int = 1
                                 ) -> list[Conditions]:
    """The incubator: 10 to 70 degC in 5 degC steps at a fixed target (paper 3.2 step 1 b)."""
    return [Conditions(distance_m=distance_m, temperature_c=float(t),
                       integration_time_s=integration_time_s)
            for t in temperatures_c for _ in range(frames)]


def simulate_bench(config, conditions: list[Conditions], *, seed: int = 0,
                   auto_exposure: bool = True) -> Iterator[tuple[Conditions, NDArray]]:
    """Simulated frames for a bench; one noise stream per frame (``SeedSequence.spawn``).

    With ``auto_exposure`` the integration time of each distinct target geometry is set once by
    the model's automatic exposure (the same for all delays/temperatures of the sweep).
    """
    from tofeval.simulate import Simulator
    from tofeval.simulate import auto_exposure as ae

    sim = Simulator(config)
    seeds = np.random.SeedSequence(seed).spawn(len(conditions))
    t_cache: dict[tuple, float] = {}
    for cond, ss in zip(conditions, seeds, strict=True):
        if auto_exposure:
            key = (cond.scene, cond.distance_m, cond.tilt_x_deg, cond.tilt_y_deg, cond.reflectivity)
            if key not in t_cache:
                t_cache[key] = ae(sim, cond.replace(delay_s=0.0))[0].integration_time_s
            cond = cond.replace(integration_time_s=t_cache[key])
        yield cond, sim.frame(cond, seed=np.random.default_rng(ss)).raw


# ---- wobble ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class WobbleReport:
    n_frames: int
    frequencies_hz: tuple[float, ...]
    #: per frequency: peak-to-peak (m) of the error versus true phase, before / after correction
    #: (median over pixels of the per-pixel range, on the calibration frames themselves)
    peak_to_peak_before_m: tuple[float, ...]
    peak_to_peak_after_m: tuple[float, ...]
    rms_before_m: tuple[float, ...]
    rms_after_m: tuple[float, ...]
    thin_pixels: int  # pixels whose table misses nodes (no signal at some steps)
    empty_pixels: int  # pixels with no table at all
    per_pixel_rms_after_m: NDArray[np.float64]  # (n_freq, H, W)

    def as_dict(self) -> dict:
        d = {k: v for k, v in self.__dict__.items() if k != "per_pixel_rms_after_m"}
        d["frequencies_hz"] = list(self.frequencies_hz)
        for k in ("peak_to_peak_before_m", "peak_to_peak_after_m", "rms_before_m", "rms_after_m"):
            d[k] = list(d[k])
        return d


def _true_path_m(scene: Scene, device: Device) -> NDArray[np.float64]:
    """Per-pixel light path ``|x - e| + |x|`` of the scene hit along each pixel ray."""
    truth = ground_truth(scene, device.intrinsics)
    return np.linalg.norm(truth.points - device.emitter, axis=-1) + truth.radial_m


def sweep_phases(frames: Frames, device: Device, *, scene_for: Callable[[Conditions], Scene],
                 amplitude_threshold_dn: float) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Measured and true phase of every pixel in delay-sweep frames of a known plane.

    Returns ``(phase_meas, phase_true)``, each float32 ``(n_freq, n_frames, H, W)``, NaN where
    the amplitude is below the threshold; the true phase is that of the exact light path
    ``|x - e| + |x|`` plus the frame's internal delay.
    """
    freqs = np.asarray(device.frequencies_hz, dtype=np.float64)
    meas, true = [], []
    path_cache: dict[tuple, NDArray] = {}
    for cond, raw in frames:
        dem = demodulate(raw)
        key = (cond.scene, cond.distance_m, cond.tilt_x_deg, cond.tilt_y_deg)
        if key not in path_cache:
            path_cache[key] = _true_path_m(scene_for(cond), device)
        path = path_cache[key] + SPEED_OF_LIGHT * cond.delay_s
        phase_true = np.mod(2 * np.pi * freqs[:, None, None] * path / SPEED_OF_LIGHT, 2 * np.pi)
        ok = dem.amplitude >= amplitude_threshold_dn
        meas.append(np.where(ok, dem.phase_rad, np.nan).astype(np.float32))
        true.append(np.where(ok, phase_true, np.nan).astype(np.float32))
    if not meas:
        raise InputError("wobble sweep", "frames", "no frames")
    return np.stack(meas, axis=1), np.stack(true, axis=1)


WOBBLE_MODELS = ("per_pixel", "global_offset")


def fit_wobble(frames: Frames, device: Device, *, scene_for: Callable[[Conditions], Scene],
               amplitude_threshold_dn: float, harmonics: int = 8, n_nodes: int = 96,
               method: str = "fourier", steps: int | None = None, model: str = "per_pixel"):
    """Wobble tables from delay-sweep frames of a known plane (any order, any delays).

    Every frame contributes a node to every frequency's table; the frames of a paper-style sweep
    (``wobble_sweep_conditions``) give each frequency 24 evenly spaced nodes of its own period
    plus the other frequency's 24. ``model``: 'per_pixel' (the paper: every pixel its own table,
    ``fit_wobble_table`` with ``method`` and ``harmonics``) or 'global_offset' (one table per
    frequency plus a phase offset per pixel, ``fit_global_wobble_table``; ``method`` and
    ``harmonics`` are not used). Returns ``(table, WobbleReport)``.
    """
    if model not in WOBBLE_MODELS:
        raise InputError("fit_wobble", "model", f"{model!r} is not {' | '.join(WOBBLE_MODELS)}")
    freqs = np.asarray(device.frequencies_hz, dtype=np.float64)
    pm, pt = sweep_phases(frames, device, scene_for=scene_for,
                          amplitude_threshold_dn=amplitude_threshold_dn)
    if model == "global_offset":
        table = fit_global_wobble_table(pm, pt, frequencies_hz=freqs, n_nodes=n_nodes)
    else:
        if pm.shape[1] < 2 * harmonics + 1:
            raise InputError("wobble sweep", "frames",
                             f"{pm.shape[1]} frames; a Fourier fit of order {harmonics} needs "
                             f"{2 * harmonics + 1} or more")
        table = fit_wobble_table(pm, pt, frequencies_hz=freqs, harmonics=harmonics,
                                 n_nodes=n_nodes, method=method)
    n_steps = pm.shape[1] if steps is None else steps
    report = _wobble_report(table, pm, pt, freqs, n_steps)
    return table, report


def _wobble_report(table, pm, pt, freqs, n_steps) -> WobbleReport:
    # pixels without signal are all-NaN: they are counted (empty_pixels), not warned about
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return _wobble_report_body(table, pm, pt, freqs, n_steps)


def _wobble_report_body(table, pm, pt, freqs, n_steps) -> WobbleReport:
    scale = SPEED_OF_LIGHT / (4 * np.pi * freqs)
    pp_b, pp_a, rms_b, rms_a, per_pix = [], [], [], [], []
    for i in range(len(freqs)):
        err_b = wrap_signed(pm[i].astype(np.float64) - pt[i])
        corr = np.stack([table.correct(pm[i, k].astype(np.float64), i) for k in range(pm.shape[1])])
        err_a = wrap_signed(corr - pt[i])
        # the constant part of the error is an offset, not wobble: remove it per pixel
        eb = err_b - np.nanmean(err_b, axis=0)
        ea = err_a - np.nanmean(err_a, axis=0)
        pp_b.append(float(np.nanmedian(np.nanmax(eb, 0) - np.nanmin(eb, 0)) * scale[i]))
        pp_a.append(float(np.nanmedian(np.nanmax(ea, 0) - np.nanmin(ea, 0)) * scale[i]))
        rms_b.append(float(np.sqrt(np.nanmean(eb**2)) * scale[i]))
        rms_a.append(float(np.sqrt(np.nanmean(err_a**2)) * scale[i]))
        per_pix.append(np.sqrt(np.nanmean(err_a**2, axis=0)) * scale[i])
    finite = np.isfinite(pm).sum(axis=1).min(axis=0)
    return WobbleReport(pm.shape[1], tuple(map(float, freqs)), tuple(pp_b), tuple(pp_a),
                        tuple(rms_b), tuple(rms_a), int(((finite > 0) & (finite < n_steps)).sum()),
                        int((finite == 0).sum()), np.stack(per_pix))


# ---- temperature -----------------------------------------------------------------------------


@dataclass(frozen=True)
class TemperatureReport:
    k_t_m_per_c: float
    k_stderr_m_per_c: float
    t_ref_c: float
    temperatures_c: list[float]
    mean_error_before_m: list[float]  # per capture, wobble-corrected, before temperature correction
    mean_error_after_m: list[float]
    residual_rms_m: float

    def as_dict(self) -> dict:
        return dict(self.__dict__)


def fit_temperature_from_frames(frames: Frames, device: Device, *,
                                scene_for: Callable[[Conditions], Scene],
                                calibration: Calibration | None, pipeline_config,
                                t_ref_c: float | None = None):
    """Global temperature coefficient from incubator frames of a known target.

    The distance error of each frame (mean over its valid points of measured minus true radial,
    after the wobble correction already in ``calibration``) is fitted by a line in temperature.
    ``t_ref_c``: the temperature where the correction is zero; default the wobble calibration's
    temperature (its tables absorb the offset there), else the sweep's mean temperature.
    """
    base = calibration or Calibration()
    no_temp = Calibration(temperature=None, wobble=base.wobble, meta=base.meta)
    temps, errs = [], []
    for cond, raw in frames:
        res = process_frame(raw, device, calibration=no_temp, temperature_c=cond.temperature_c,
                            config=pipeline_config)
        e = radial_errors(res, device, scene_for(cond))
        temps.append(cond.temperature_c)
        errs.append(float(np.nanmean(e)) if np.isfinite(e).any() else np.nan)
    temps_a = np.asarray(temps)
    errs_a = np.asarray(errs)
    if np.isfinite(errs_a).sum() < 3 or np.ptp(temps_a[np.isfinite(errs_a)]) <= 0:
        raise InputError("temperature sweep", "temperature_c",
                         "needs valid points at three or more distinct temperatures")
    if t_ref_c is None:
        t_ref_c = float(base.meta.get("wobble_temperature_c", np.mean(temps_a)))
    fit = fit_temperature(temps_a, errs_a, t_ref_c=t_ref_c)
    model = TemperatureModel(float(fit.k_t_m_per_c), t_ref_c)
    after = errs_a - model.drift_m(0.0) - float(fit.k_t_m_per_c) * temps_a
    report = TemperatureReport(float(fit.k_t_m_per_c), float(fit.k_stderr), t_ref_c,
                               temps_a.tolist(), errs_a.tolist(), after.tolist(),
                               float(fit.residual_rms_m))
    return model, report


# ---- the simulated bench, end to end ---------------------------------------------------------


def _diffused(config):
    """The module with the paper's diffuser in front of the spot projector: a flood source."""
    return config.with_light("flood")


def calibrate_wobble_simulated(config, *, steps: int = 24, distance_m: float = 1.0,
                               temperature_c: float | None = None, seed: int = 0,
                               harmonics: int = 8, n_nodes: int = 96, method: str = "fourier",
                               model: str = "per_pixel"):
    """Paper 3.2 step 2 on the simulated bench: returns ``(Calibration, WobbleReport)``.

    ``model``: 'per_pixel' (the paper's per-pixel tables) or 'global_offset' (one table per
    frequency and a phase offset per pixel); see :func:`fit_wobble`.
    """
    t_ref = _reference_temperature(config) if temperature_c is None else temperature_c
    cfg = _diffused(config)
    device = Device.from_config(cfg)
    conds = wobble_sweep_conditions(cfg.sensor.frequencies_hz, steps=steps, distance_m=distance_m,
                                    temperature_c=t_ref)
    from tofeval.scene import Plane

    table, report = fit_wobble(
        simulate_bench(cfg, conds, seed=seed), device,
        scene_for=lambda c: Plane(c.distance_m, c.tilt_x_deg, c.tilt_y_deg),
        amplitude_threshold_dn=config.pipeline.amplitude_threshold_dn, harmonics=harmonics,
        n_nodes=n_nodes, method=method, steps=len(conds), model=model)
    meta = {"wobble_temperature_c": t_ref, "wobble_distance_m": distance_m,
            "wobble_steps": steps, "wobble_method": method, "wobble_model": model,
            "source": "simulated bench"}
    return Calibration(temperature=None, wobble=table, meta=meta), report


def calibrate_temperature_simulated(config, *, calibration: Calibration | None = None,
                                    temperatures_c=tuple(range(10, 71, 5)), distance_m: float = 1.0,
                                    frames: int = 1, seed: int = 1):
    """Paper 3.2 step 1 on the simulated incubator (module's own light, wobble-corrected).

    Returns ``(Calibration with both corrections, TemperatureReport)``.
    """
    from tofeval.scene import Plane

    device = Device.from_config(config)
    conds = temperature_sweep_conditions(temperatures_c=temperatures_c, distance_m=distance_m,
                                         frames=frames)
    model, report = fit_temperature_from_frames(
        simulate_bench(config, conds, seed=seed), device,
        scene_for=lambda c: Plane(c.distance_m, c.tilt_x_deg, c.tilt_y_deg),
        calibration=calibration, pipeline_config=config.pipeline)
    base = calibration or Calibration()
    meta = {**base.meta, "temperature_t_ref_c": model.t_ref_c,
            "temperature_k_stderr_m_per_c": report.k_stderr_m_per_c}
    return Calibration(temperature=model, wobble=base.wobble, meta=meta), report


def _reference_temperature(config) -> float:
    p = config.effects.params.get("temperature_drift", {})
    return float(p.get("t_ref_c", 25.0))
