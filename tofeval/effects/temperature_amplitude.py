"""``temperature_amplitude``: the VCSEL's optical power falls as the module warms.

A VCSEL's slope efficiency (optical power per drive current) falls with its junction
temperature, so at a fixed drive the illumination, and with it the amplitude and the offset
that the light brings, changes with the module temperature. Forward model: every light path's
electrons (direct and indirect: they all come from the emitter) scale by

    P(T) / P(T_ref) = max(0, 1 + power_rel_per_c * (T - t_ref_c))

with T the frame's ``temperature_c`` (the ``returns`` hook; ambient light and dark current are
unchanged). The amplitude ratio between two temperatures is
``(1 + k (T2 - T_ref)) / (1 + k (T1 - T_ref))``.

The VCSEL's wavelength drifts too (about 0.07 nm/degC), through the receiver's band-pass
filter: with ``filter_fwhm_nm`` set, the filter is a Gaussian of that full width at half
maximum, and the light it passes scales by

    tau(T) / tau(T_ref),   tau = exp(-4 ln 2 (d(T) / FWHM)^2),
    d(T) = filter_offset_nm + wavelength_shift_nm_per_c (T - T_ref)

(``d``: the emission's distance from the filter's centre, nm). Unset (the default), the filter
passes every wavelength alike. Temperature acting on the wobble's harmonics is the
``wobble_temperature`` effect.

A separate effect rather than a parameter of ``temperature_drift``: that one is a delay (the
``delay`` hook: a distance residual with a correction), which the simulator keeps apart so that
a temperature sweep reuses the light paths; this one changes the light, not its phase. Its
signature is in the amplitude (and the noise), not in the distance: it has no distance basis.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tofeval.effects.base import Effect


class TemperatureAmplitudeParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    power_rel_per_c: float = Field(
        -0.004, ge=-0.05, le=0.05, description="relative optical power change per degC "
        "(1/degC); 940 nm VCSEL arrays lose about 0.3-0.5 %/degC at a fixed drive")
    t_ref_c: float = Field(25.0, description="temperature of the nominal optical power")
    wavelength_shift_nm_per_c: float = Field(
        0.07, ge=-1.0, le=1.0, description="the emission wavelength's drift (nm/degC); 940 nm "
        "VCSELs drift about 0.06-0.07 nm/degC")
    filter_fwhm_nm: float | None = Field(
        None, gt=0, description="full width at half maximum of the receiver's band-pass filter "
        "as a Gaussian (nm); None: the filter passes every wavelength alike")
    filter_offset_nm: float = Field(
        0.0, ge=-100.0, le=100.0, description="the emission's distance from the filter's centre "
        "at t_ref_c (nm)")


class TemperatureAmplitude(Effect):
    """Optical power (amplitude) as a function of the module temperature."""

    name = "temperature_amplitude"
    Params = TemperatureAmplitudeParams
    covariates = ("temperature_c",)
    signature = "amplitude (and noise) change with temperature at fixed geometry; no distance bias"
    separating_hint = ("captures at several module temperatures with the geometry, albedo and "
                       "integration time fixed: the amplitude follows the temperature")
    #: draws no random numbers (the simulator may keep its signal)
    deterministic_signal = True

    def power_ratio(self, temperature_c) -> np.ndarray:
        """``P(T) / P(t_ref_c)`` times the band filter's ``tau(T) / tau(t_ref_c)``."""
        p = self.params
        dt = np.asarray(temperature_c, dtype=np.float64) - p.t_ref_c
        ratio = np.maximum(0.0, 1.0 + p.power_rel_per_c * dt)
        if p.filter_fwhm_nm is not None:
            d0 = p.filter_offset_nm
            d = d0 + p.wavelength_shift_nm_per_c * dt
            ratio = ratio * np.exp(-4.0 * np.log(2.0) * (d**2 - d0**2) / p.filter_fwhm_nm**2)
        return ratio

    def returns(self, returns, ctx):
        factor = float(self.power_ratio(ctx.conditions.temperature_c))
        return returns if factor == 1.0 else returns.scaled(factor)

    def identifiable(self, points) -> bool:
        """The temperature must take two values among captures of the same geometry, albedo
        and integration time (the amplitude changes with each of those too)."""
        if "capture_index" not in points or "temperature_c" not in points:
            return False
        keys = [k for k in ("scene", "capture_distance_m", "tilt_x_deg", "tilt_y_deg",
                            "reflectivity", "integration_time_us") if k in points]
        per_capture = points.groupby("capture_index", sort=False).agg(
            {"temperature_c": "median", **{k: "first" for k in keys}})
        groups = (per_capture.groupby(keys, dropna=False, sort=False) if keys
                  else [(None, per_capture)])
        for _, grp in groups:
            t = grp["temperature_c"].to_numpy(dtype=np.float64)
            t = t[np.isfinite(t)]
            if np.unique(np.round(t, 6)).size >= 2:
                return True
        return False
