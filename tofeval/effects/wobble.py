"""``wobble``: harmonics in the correlation waveform alias onto the fundamental (cyclic error).

With four samples, harmonics 3, 5, 7 ... of the correlation alias onto the fundamental and the
measured phase errs by a function periodic in 2 pi / 4 (distance period d_amb / 4). ``square``
models ideal square-wave modulation and demodulation: a triangle correlation, odd harmonics of
relative amplitude 1 / h^2. ``low_pass`` (the default) is a square drive through the driver and
VCSEL's low pass (``light.rise_time_s``, ``light.drive_response``) correlated with the pixel's
square demodulation (``sensor.demodulation_rise_time_s``): the harmonics and the wobble follow
from the rise times and the frequency (``tofeval.sim.waveform``, docs/physics.md section 7.1).
``custom`` takes the terms as given.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.constants import c as SPEED_OF_LIGHT

from tofeval.effects.base import (
    DEMOD_PHASE_COLUMN,
    Effect,
    Inverse,
    per_frequency,
    phases_cover,
)
from tofeval.sim.forward import Harmonic
from tofeval.sim.waveform import low_pass_harmonics


class WobbleParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    waveform: Literal["square", "custom", "low_pass"] = Field(
        "low_pass",
        description="square: ideal square drive and demodulation (a triangle correlation); "
        "low_pass: the square drive through light.rise_time_s; custom: harmonics as given",
    )
    max_order: int = Field(
        15, ge=3, le=63,
        description="highest odd harmonic kept (square, low_pass); 15 is within 0.5 % of the "
        "ideal triangle",
    )
    harmonics: tuple[tuple[int, float, float], ...] = Field(
        (), description="custom terms (order, relative amplitude, phase rad)"
    )


class Wobble(Effect):
    name = "wobble"
    Params = WobbleParams
    covariates = ("distance_m",)
    signature = "periodic in distance with period d_amb/4, the same at every pixel"
    #: 2: unequal phase steps (a 90-degree step that is not); 4, 8, ..: the harmonics' aliases
    orders = (2, *range(4, 44, 4))
    separating_hint = ("a distance sweep over at least a quarter of the unambiguous range "
                       "(or a delay sweep): wobble is periodic in distance, nothing else is")
    #: the demodulator's error is a function of the phase it receives, delays included
    reads_demod_phase = True

    def correlation(self, harmonics, ctx):
        p = self.params
        if p.waveform == "square":
            extra = [Harmonic(h, 1.0 / h**2) for h in range(3, p.max_order + 1, 2)]
        elif p.waveform == "low_pass":
            extra = low_pass_harmonics(ctx.config, p.max_order)
        else:
            extra = [Harmonic(int(o), float(a), float(ph)) for o, a, ph in p.harmonics]
        return [*harmonics, *extra]

    def basis(self, points):
        """A Fourier series of the phase the demodulator sees, orders 2, 4, 8, ..., 40, per
        frequency: the ideal phase plus the model's fitted delays (``DEMOD_PHASE_COLUMN``, during
        a fit), else the ideal phase.

        Coefficients are phase errors in rad (columns are scaled by c / (4 pi f) to metres). The
        four-sample aliasing puts every odd harmonic of any waveform on multiples of 4 phi; the
        phase error arg(1 + sum a_h e^(i (h -/+ 1) phi)) of strong harmonics (sum a_h ~ 0.7)
        still converges to < 1 % by order 40. Order 2 is the error of phase steps that are not
        exactly 90 degrees.
        """
        key = next(k for k in (DEMOD_PHASE_COLUMN, "model_phase_rad", "phase_rad")
                   if k in points or k == "phase_rad")
        phase = np.asarray(points[key], dtype=np.float64)
        scale = SPEED_OF_LIGHT / (4 * np.pi * np.asarray(points["frequency_hz"], dtype=np.float64))
        cols = np.empty((len(phase), 2 * len(self.orders)))
        step = np.exp(4j * phase)  # the multiples of 4 by recurrence, others directly
        z4 = np.ones_like(step)
        k_now = 0
        for i, k in enumerate(self.orders):
            if k % 4 == 0 and k >= k_now:
                while k_now < k:
                    z4 = z4 * step
                    k_now += 4
                z = z4
            else:
                z = np.exp(1j * k * phase)
            cols[:, 2 * i] = scale * z.imag
            cols[:, 2 * i + 1] = scale * z.real
        return per_frequency(points, cols)

    def parameters_from_fit(self, coef):
        coef = np.atleast_1d(np.asarray(coef, dtype=np.float64))
        per = [f"{t}{k}_rad" for k in self.orders for t in ("sin", "cos")]
        out = {}
        for j in range(len(coef) // len(per)):
            block = coef[j * len(per):(j + 1) * len(per)]
            out.update({f"f{j}_{n}": float(v) for n, v in zip(per, block, strict=True)})
            amp = np.hypot(block[0::2], block[1::2])
            if 4 in self.orders:
                out[f"f{j}_amplitude4_rad"] = float(amp[self.orders.index(4)])
        return out

    def correction(self, coef, cov, offsets):
        """The fitted Fourier series of the demodulator's phase, per frequency (a table of the
        measured phase in the calibration)."""
        coef = np.asarray(coef, dtype=np.float64)
        per = 2 * len(self.orders)
        if coef.size == 0 or coef.size % per:
            return None
        return Inverse.phase_series(self.orders, coef.reshape(-1, per), cov)

    def identifiable(self, points) -> bool:
        """The ideal phases of each frequency must cover at least 3 of 8 eighths of the wobble
        period (2 pi / 4), from at least 3 different distances or internal delays."""
        return phases_cover(points, multiple=4, min_eighths=3)
