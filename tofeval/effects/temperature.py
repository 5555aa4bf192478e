"""``temperature_drift``: driver and pixel delays grow with module temperature (physics.md 6).

Measured distance = true + k_T (T - T_ref), the same at every pixel and frequency; modelled as
an electronic delay of 2 k_T (T - T_ref) of path length.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tofeval.effects.base import Effect


class TemperatureParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    k_t_m_per_c: float = Field(
        0.005, description="distance drift per degC (EPC660 ~13-15 mm/degC; 5 mm/degC default)"
    )
    t_ref_c: float = Field(25.0, description="temperature at which the drift is zero")


class TemperatureDrift(Effect):
    name = "temperature_drift"
    Params = TemperatureParams
    covariates = ("temperature_c",)
    signature = "offset linear (or smooth) in temperature, global"

    def returns(self, returns, ctx):
        dt = ctx.conditions.temperature_c - self.params.t_ref_c
        return returns.with_delay(2.0 * self.params.k_t_m_per_c * dt)

    def basis(self, points):
        t = np.asarray(points["temperature_c"], dtype=np.float64) - self.params.t_ref_c
        return t[:, None]

    def parameters_from_fit(self, coef):
        return {"k_t_m_per_c": float(np.atleast_1d(coef)[0])}
