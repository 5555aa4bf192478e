"""``saturation``: each tap clips at its full well; the ADC clips at its full scale."""

from __future__ import annotations

import numpy as np

from tofeval.effects.base import Effect
from tofeval.sim.forward import Taps


class Saturation(Effect):
    name = "saturation"
    covariates = ("amplitude_dn",)
    signature = "large errors only at high signal (short range, long t_int, bright targets)"

    def taps(self, taps: Taps, ctx) -> Taps:
        fw = ctx.config.sensor.full_well_e
        return Taps(np.minimum(taps.a, fw), np.minimum(taps.b, fw))

    def raw(self, raw_dn, ctx):
        s = ctx.config.sensor
        fs = s.adc_max_dn
        if s.output == "single_tap":
            return np.clip(raw_dn, 0.0, fs)
        half = (fs + 1) / 2
        return np.clip(raw_dn, -half, half - 1)
