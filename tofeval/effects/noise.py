"""``noise``: shot noise (Poisson per tap), read noise (Gaussian per sample), ADC quantisation."""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from tofeval.effects.base import Effect
from tofeval.forward import Taps


class NoiseParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    shot: bool = Field(True, description="Poisson noise on each tap's electrons")
    read: bool = Field(True, description="Gaussian read noise sensor.read_noise_e per tap")
    quantisation: bool = Field(True, description="round to whole DN")
    poisson_exact_below_e: float = Field(
        1000.0, ge=0,
        description="exact Poisson draws below this mean; above it the Gaussian limit "
        "(skewness 1/sqrt(mean) < 3 %) which is much faster",
    )


class Noise(Effect):
    name = "noise"
    Params = NoiseParams
    signature = "zero-mean; variance (B + read^2 + gain^2/12) per sample (physics.md section 3)"

    def taps(self, taps: Taps, ctx) -> Taps:
        p = self.params
        rng = ctx.rng
        read = ctx.config.sensor.read_noise_e if p.read else 0.0
        return Taps(*(_noisy(t, rng, p.shot, read, p.poisson_exact_below_e) for t in (taps.a, taps.b)))

    def raw(self, raw_dn, ctx):
        return np.round(raw_dn) if self.params.quantisation else raw_dn


def _noisy(mean_e, rng, shot: bool, read_e: float, exact_below: float):
    mean_e = np.maximum(mean_e, 0.0)
    if shot:
        out = np.empty_like(mean_e)
        low = mean_e < exact_below
        out[low] = rng.poisson(mean_e[low])
        high = ~low
        n_high = int(np.count_nonzero(high))
        if n_high:
            m = mean_e[high]
            out[high] = m + np.sqrt(m) * rng.standard_normal(n_high)
    else:
        out = mean_e.copy()
    if read_e > 0:
        out += read_e * rng.standard_normal(out.shape)
    return out
