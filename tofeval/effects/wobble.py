"""``wobble``: harmonics in the correlation waveform alias onto the fundamental (cyclic error).

With four samples, harmonics 3, 5, 7 ... of the correlation alias onto the fundamental and the
measured phase errs by a function periodic in 2 pi / 4 (distance period d_amb / 4). ``square``
models ideal square-wave modulation and demodulation: a triangle correlation, odd harmonics of
relative amplitude 1 / h^2. ``custom`` takes the terms as given.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.constants import c as SPEED_OF_LIGHT

from tofeval.effects.base import Effect
from tofeval.forward import Harmonic


class WobbleParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    waveform: Literal["square", "custom"] = "square"
    max_order: int = Field(
        15, ge=3, le=63,
        description="highest odd harmonic kept (square); 15 is within 0.5 % of the ideal triangle",
    )
    harmonics: tuple[tuple[int, float, float], ...] = Field(
        (), description="custom terms (order, relative amplitude, phase rad)"
    )


class Wobble(Effect):
    name = "wobble"
    Params = WobbleParams
    covariates = ("distance_m",)
    signature = "periodic in distance with period d_amb/4, the same at every pixel"
    orders = (4, 8)

    def correlation(self, harmonics, ctx):
        p = self.params
        if p.waveform == "square":
            extra = [Harmonic(h, 1.0 / h**2) for h in range(3, p.max_order + 1, 2)]
        else:
            extra = [Harmonic(int(o), float(a), float(ph)) for o, a, ph in p.harmonics]
        return [*harmonics, *extra]

    def basis(self, points):
        phase = np.asarray(points["phase_rad"], dtype=np.float64)
        scale = SPEED_OF_LIGHT / (4 * np.pi * np.asarray(points["frequency_hz"], dtype=np.float64))
        cols = []
        for k in self.orders:
            cols += [scale * np.sin(k * phase), scale * np.cos(k * phase)]
        return np.column_stack(cols)

    def parameters_from_fit(self, coef):
        names = [f"{t}{k}_rad" for k in self.orders for t in ("sin", "cos")]
        return dict(zip(names, map(float, coef), strict=True))
