"""``ambient_light``: background irradiance on the target adds unmodulated electrons (noise, no
bias)."""

from __future__ import annotations

import numpy as np

from tofeval.effects.base import Effect


class AmbientLight(Effect):
    name = "ambient_light"
    covariates = ("ambient_w_m2",)
    signature = "more variance, no bias (test the variance, not the mean)"

    def background(self, offset_e, ctx):
        e_amb = ctx.conditions.ambient_w_m2
        if e_amb <= 0 or ctx.etendue_m2sr is None:
            return offset_e
        # Lambertian target: radiance rho E / pi, collected over the pixel's etendue.
        radiance = ctx.conditions.reflectivity * e_amb / np.pi
        power_w = radiance * ctx.etendue_m2sr
        power_w = np.where(ctx.truth.valid, power_w, 0.0)
        return offset_e + power_w * ctx.electrons_per_w
