"""``warmup``: the module heats itself after power-on and drifts through the temperature drift.

A module's own dissipation (VCSEL driver, sensor, processor) warms it for tens of minutes after
power-on (docs/physics.md section 10: an Azure Kinect needs 40-50 min). A first-order thermal
model (one heat capacity, one conductance to ambient):

    T(t) = T_ambient + rise_step_c * (1 - exp(-t / tau_s))

with t the time since power-on (the conditions' ``time_since_power_on_s``: the extra
captures.csv column of that name, docs/measurement-format.md keeps it) and T_ambient the frame's
``temperature_c`` (what the bench logged: the room or the incubator, when the module's own
temperature is not logged). It acts through the temperature drift of section 6,
``d_meas = d_true + k_T (T - T_ref)``: this effect adds the self-heating part
``k_T * rise_step_c * (1 - exp(-t / tau_s))`` as an electronic delay (the ``delay`` hook), and
``temperature_drift`` (when enabled) the ambient part ``k_T (temperature_c - T_ref)``, so that
both together drift by ``k_T (T(t) - T_ref)``. ``k_T`` is ``temperature_drift``'s (its parameter
table, or its default) unless ``k_t_m_per_c`` is given. A frame without a time since power-on
gets no self-heating term.

Signature: per frequency, ``1 - exp(-t / tau_s)`` and its derivative in ``ln tau``,
``-(t / tau_s) exp(-t / tau_s)`` (a first-order correction of a wrong ``tau_s``), in the
``time_since_power_on_s`` column. It can only be told apart from the temperature drift when the
times vary at a fixed logged temperature: a module whose own temperature is logged carries the
warm-up in ``temperature_c`` already.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tofeval.conditions import POWER_ON_COLUMN
from tofeval.effects.base import Effect, per_frequency
from tofeval.effects.temperature import TemperatureParams


class WarmupParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    tau_s: float = Field(
        600.0, gt=0, description="thermal time constant (s); 600 s: 95 % settled after 30 min, "
        "99 % after 46 min (an Azure Kinect settles in 40-50 min)")
    rise_step_c: float = Field(
        15.0, description="final self-heating above ambient, dT_inf (degC); an assumption of "
        "a few watts into a small module")
    k_t_m_per_c: float | None = Field(
        None, description="distance drift per degC; None: temperature_drift's (its parameter "
        "table, or its default 0.005)")


def drift_coefficient(params: WarmupParams, config) -> float:
    """``k_T`` (m/degC) of the warm-up: its own, else ``temperature_drift``'s in ``config``."""
    if params.k_t_m_per_c is not None:
        return float(params.k_t_m_per_c)
    table = dict(getattr(getattr(config, "effects", None), "params", None) or {})
    return float(TemperatureParams(**table.get("temperature_drift", {})).k_t_m_per_c)


def heating_fraction(t_s, tau_s: float):
    """``1 - exp(-t / tau)``: the fraction of the final self-heating reached at ``t``."""
    return -np.expm1(-np.asarray(t_s, dtype=np.float64) / float(tau_s))


class Warmup(Effect):
    """Self-heating after power-on, through the temperature drift."""

    name = "warmup"
    Params = WarmupParams
    covariates = (POWER_ON_COLUMN,)
    signature = ("offset rising as 1 - exp(-t/tau) with the time since power-on, global, "
                 "the same in metres at every frequency")
    separating_hint = ("a recording from power-on (time_since_power_on_s logged) at a fixed "
                       "ambient temperature and fixed geometry")
    delays_light = True
    reduced_by = ("capturing after 4-5 time constants, or logging the module's own temperature "
                  "(temperature_drift then corrects it)")
    #: draws no random numbers before the taps (the simulator may keep its signal)
    deterministic_signal = True

    def heating_c(self, t_s) -> np.ndarray:
        """Self-heating above ambient (degC) at ``t_s`` seconds after power-on."""
        return self.params.rise_step_c * heating_fraction(t_s, self.params.tau_s)

    def delay(self, delay_m, ctx):
        t_on = ctx.conditions.time_since_power_on_s
        if t_on is None:
            return delay_m
        k_t = drift_coefficient(self.params, ctx.config)
        return delay_m + 2.0 * k_t * float(self.heating_c(t_on))

    def _times(self, points) -> np.ndarray:
        t = np.asarray(points[POWER_ON_COLUMN], dtype=np.float64)
        return np.where(np.isfinite(t), t, np.nan)

    def basis(self, points):
        """``1 - e^(-x)`` and ``-x e^(-x)`` (``x = t / tau_s``) per frequency; coefficients: the
        final drift ``k_T rise_step_c`` (m) and ``k_T rise_step_c * dtau / tau`` (m), ``dtau`` the
        error of ``tau_s``. Points without a
        time get zero columns."""
        if POWER_ON_COLUMN not in points:
            return None
        x = self._times(points) / self.params.tau_s
        ok = np.isfinite(x)
        x = np.where(ok, x, 0.0)
        e = np.exp(-x)
        cols = np.column_stack([np.where(ok, -np.expm1(-x), 0.0), np.where(ok, -x * e, 0.0)])
        return per_frequency(points, cols)

    def parameters_from_fit(self, coef):
        coef = np.atleast_1d(np.asarray(coef, dtype=np.float64))
        out = {}
        for j in range(len(coef) // 2):
            a, b = coef[2 * j], coef[2 * j + 1]
            out[f"final_drift_m_f{j}"] = float(a)
            # a (1 - e^(-t/tau')) ~ a (1 - e^(-x)) + a (dtau/tau) (-x e^(-x)): b = a dtau / tau
            out[f"tau_s_f{j}"] = float(self.params.tau_s * (1.0 + b / a)) if a else float("nan")
        finals = [v for n, v in out.items() if n.startswith("final_drift_m_f")]
        if finals:
            out["final_drift_m"] = float(np.mean(finals))
        return out

    def identifiable(self, points) -> bool:
        """At least 3 distinct times since power-on spanning a tenth of ``tau_s`` among the
        captures of one logged temperature (times that vary only together with the logged
        temperature are the temperature drift's)."""
        if POWER_ON_COLUMN not in points:
            return False
        t = self._times(points)
        temp = (np.asarray(points["temperature_c"], dtype=np.float64)
                if "temperature_c" in points else np.zeros(len(t)))
        ok = np.isfinite(t)
        for value in np.unique(np.round(temp[ok], 6)):
            sel = ok & (np.round(temp, 6) == value)
            times = np.unique(np.round(t[sel], 6))
            if times.size >= 3 and times.max() - times.min() >= 0.1 * self.params.tau_s:
                return True
        return False
