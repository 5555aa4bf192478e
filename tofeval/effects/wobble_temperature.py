"""``wobble_temperature``: the wobble's shape changes as the module warms.

The wobble's harmonics come from the drive's low pass (docs/physics.md section 7.1): a square
drive through a driver and VCSEL of 10-90 % rise time t_r. Both slow down as they warm (the
VCSEL's differential resistance and the driver's transistors), so the rise time, and with it
every harmonic's amplitude and phase, depends on the module temperature:

    t_r(T) = t_r0 * max(0, 1 + rise_time_rel_per_c * (T - t_ref_c))

Forward model (the ``correlation`` hook, listed after ``wobble``): every harmonic h >= 3 that the
model holds is moved by the low pass's own change between t_r0 and t_r(T): its relative
amplitude scales by ``a_h(t_r(T)) / a_h(t_r0)`` and its phase shifts by
``psi_h(t_r(T)) - psi_h(t_r0)`` at each frequency, with ``a_h``, ``psi_h`` the terms of
``tofeval.sim.waveform.relative_terms`` (the camera's ``light.rise_time_s`` and
``light.drive_response``). For the ``low_pass`` wobble this is exactly the waveform at t_r(T);
for a ``square`` or ``custom`` wobble it is the same relative change applied to its terms.
The default coefficient is an assumption, not a measured value.

Signature: the wobble's Fourier series of the demodulator's phase (orders 2, 4, 8, ... per
frequency), each column times the capture's temperature offset ``T - mean(T)``: a wobble
whose shape moves with temperature. It needs a distance (or delay) sweep at two or more
temperatures.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tofeval.effects.base import Effect
from tofeval.effects.wobble import Wobble
from tofeval.sim.forward import Harmonic
from tofeval.sim.waveform import relative_terms


class WobbleTemperatureParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    rise_time_rel_per_c: float = Field(
        0.003, ge=-0.05, le=0.05, description="relative change of the drive's 10-90 % rise "
        "time per degC (1/degC); an assumption: a driver and VCSEL slowing by 0.3 %/degC")
    t_ref_c: float = Field(25.0, description="temperature of the nominal rise time "
                           "(light.rise_time_s)")


class WobbleTemperature(Effect):
    """The wobble's harmonics as a function of the module temperature (drive rise time)."""

    name = "wobble_temperature"
    Params = WobbleTemperatureParams
    covariates = ("distance_m", "temperature_c")
    signature = ("a wobble (period d_amb / 4) whose amplitude and phase change with the "
                 "module temperature")
    separating_hint = ("a distance sweep over a quarter of the unambiguous range at each of "
                       "two or more module temperatures")
    reads_demod_phase = True
    #: draws no random numbers (the simulator may keep its signal)
    deterministic_signal = True

    def rise_time_s(self, rise_time_s: float, temperature_c: float) -> float:
        p = self.params
        return float(rise_time_s) * max(0.0, 1.0 + p.rise_time_rel_per_c
                                        * (float(temperature_c) - p.t_ref_c))

    def correlation(self, harmonics, ctx):
        light = ctx.config.light
        t0 = float(light.rise_time_s)
        t1 = self.rise_time_s(t0, ctx.conditions.temperature_c)
        if t1 == t0 or not harmonics:
            return harmonics
        max_order = max(int(h.order) for h in harmonics)
        if max_order < 3:
            return harmonics
        freqs = [float(f) for f in ctx.config.sensor.frequencies_hz]
        dem = float(ctx.config.sensor.demodulation_rise_time_s)
        # per frequency: order -> (amplitude ratio, phase shift) of the low pass's change
        change = []
        for f in freqs:
            kw = dict(response=light.drive_response, demodulation_rise_time_s=dem,
                      max_order=max_order if max_order % 2 else max_order - 1)
            old = {n: (a, p) for n, a, p in relative_terms(f, t0, **kw)}
            new = {n: (a, p) for n, a, p in relative_terms(f, t1, **kw)}
            change.append({n: (new[n][0] / old[n][0] if old[n][0] else 1.0,
                               new[n][1] - old[n][1]) for n in old})
        out = []
        for h in harmonics:
            if h.order < 3 or h.order not in change[0]:
                out.append(h)
                continue
            terms = []
            for k in range(len(freqs)):
                a, p = h.at(k)
                ratio, shift = change[k][h.order]
                terms.append((a * ratio, p + shift))
            out.append(Harmonic(h.order, terms[0][0], terms[0][1], tuple(terms)))
        return out

    # ---- signature ---------------------------------------------------------------------------
    def basis(self, points):
        if "temperature_c" not in points:
            return None
        t = np.asarray(points["temperature_c"], dtype=np.float64)
        if not np.all(np.isfinite(t)) or np.ptp(t) == 0:
            return None
        cols = Wobble().basis(points)
        return cols * (t - t.mean())[:, None]

    def parameters_from_fit(self, coef):
        """The wobble's Fourier coefficients per degC (rad/degC), as ``wobble`` names them."""
        return {f"{k}_per_c": v for k, v in Wobble().parameters_from_fit(coef).items()}

    def identifiable(self, points) -> bool:
        """A wobble-identifying distance sweep, at two or more module temperatures."""
        if "temperature_c" not in points:
            return False
        t = np.asarray(points["temperature_c"], dtype=np.float64)
        return bool(np.unique(np.round(t[np.isfinite(t)], 6)).size >= 2
                    and Wobble().identifiable(points))
