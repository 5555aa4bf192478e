"""``noise``: shot noise (Poisson per tap), read noise (Gaussian per sample), ADC quantisation.

A tap expecting ``m`` electrons reads ``Poisson(m) + r n`` (``r`` the read noise, ``n`` standard
normal). Where the Gaussian limit of that sum is good, it is drawn as ``m + sqrt(m + r^2) n``: the
same mean and variance, one normal per sample. "Good" is decided by the sum's skewness
``m / (m + r^2)^(3/2)`` (the Poisson part's third cumulant ``m`` over the total sigma cubed): it
peaks at ``2 / (3 sqrt(3) r)`` for ``m = 2 r^2``, so with 20 e- of read noise it never exceeds
1.9 % and every sample is drawn Gaussian; without read noise it falls below 3 % only above
1100 e-, and samples below that are exact Poisson draws. ``poisson_exact_below_e`` sets a plain
threshold instead.

Draws (float32): one standard normal per tap sample of the frame, in the raw frame's order, then
the Poisson draws of the exact samples in the same order. In ``single_tap`` output only tap A is
read out, so only tap A is drawn; tap B keeps its expected value. ``differential`` output draws
tap A, then tap B. The simulator's fused readout (``tofeval.sim.simulate``) computes the same
numbers from the same draws without materialising the taps.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from tofeval.effects.base import Effect
from tofeval.sim.forward import Taps

_F32_MAX = 3.0e38


class NoiseParams(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    shot: bool = Field(True, description="Poisson noise on each tap's electrons")
    read: bool = Field(True, description="Gaussian read noise sensor.read_noise_e per tap")
    quantisation: bool = Field(True, description="round to whole DN")
    poisson_exact_below_e: float | None = Field(
        None, ge=0,
        description="exact Poisson draws for taps expecting fewer electrons than this; None: "
        "wherever the Gaussian limit of shot plus read noise fails (skewness above max_skewness)",
    )
    max_skewness: float = Field(
        0.03, gt=0, le=1,
        description="largest skewness m / (m + read^2)^1.5 of a sample drawn from the Gaussian "
        "limit (used when poisson_exact_below_e is None; 0.03: m > 1100 e- without read noise)",
    )


class Noise(Effect):
    name = "noise"
    Params = NoiseParams
    signature = ("zero-mean; variance (B + read^2 + gain^2/12) per sample "
                 "(docs/physics.md section 3)")

    def read_e(self, sensor_cfg) -> float:
        return float(sensor_cfg.read_noise_e) if self.params.read else 0.0

    def active(self, sensor_cfg) -> bool:
        """Draws anything (shot noise, or read noise above zero)."""
        return self.params.shot or self.read_e(sensor_cfg) > 0

    def exact_interval(self, sensor_cfg) -> tuple[float, float]:
        """Taps whose expected electrons ``m`` satisfy ``lo < m < hi`` get exact Poisson draws."""
        p = self.params
        return exact_interval(p.shot, self.read_e(sensor_cfg), p.poisson_exact_below_e,
                              p.max_skewness)

    def taps(self, taps: Taps, ctx) -> Taps:
        s = ctx.config.sensor
        if not self.active(s):
            return Taps(np.maximum(taps.a, 0.0), np.maximum(taps.b, 0.0))
        read = self.read_e(s)
        lo_hi = self.exact_interval(s)
        a = noisy_taps(taps.a, ctx.rng, shot=self.params.shot, read_e=read, exact=lo_hi)
        if s.output == "differential":
            b = noisy_taps(taps.b, ctx.rng, shot=self.params.shot, read_e=read, exact=lo_hi)
        else:
            b = taps.b  # not read out
        return Taps(a, b)

    def raw(self, raw_dn, ctx):
        return np.round(raw_dn) if self.params.quantisation else raw_dn


@lru_cache(maxsize=64)
def exact_interval(shot: bool, read_e: float, below_e: float | None,
                   max_skewness: float) -> tuple[float, float]:
    """``(lo, hi)``: expected tap electrons ``lo < m < hi`` are drawn as exact Poisson.

    Empty (``lo >= hi``) without shot noise, or when read noise keeps the skewness of every
    sample below ``max_skewness``.
    """
    if not shot:
        return (math.inf, -math.inf)
    if below_e is not None:
        return (-math.inf, min(float(below_e), _F32_MAX))
    s = float(max_skewness)
    r2 = float(read_e) ** 2
    if r2 == 0.0:
        return (-math.inf, 1.0 / s**2)
    m_peak = 2.0 * r2
    if m_peak / (m_peak + r2) ** 1.5 <= s:
        return (math.inf, -math.inf)
    from scipy.optimize import brentq

    def excess(m: float) -> float:
        return m - s * (m + r2) ** 1.5

    lo = brentq(excess, 0.0, m_peak, xtol=1e-12, rtol=1e-14)
    hi = brentq(excess, m_peak, 1.0 / s**2, xtol=1e-12, rtol=1e-14)
    return (lo, hi)


def clamp32(mean_e: NDArray, out: NDArray[np.float32] | None = None) -> NDArray[np.float32]:
    """Expected electrons as float32, negative values (no light) set to 0."""
    if out is None:
        out = np.asarray(mean_e).astype(np.float32)
    else:
        np.copyto(out, mean_e, casting="same_kind")
    np.maximum(out, np.float32(0.0), out=out)
    return out


def noise_sigma(m32: NDArray[np.float32], read_e: float, *,
                out: NDArray[np.float32] | None = None) -> NDArray[np.float32]:
    """``sqrt(m + r^2)``: the sigma of shot plus read noise, float32."""
    out = np.add(m32, np.float32(read_e * read_e), out=out)
    np.sqrt(out, out=out)
    return out


def gaussian_part(m32: NDArray[np.float32], normal32: NDArray[np.float32], *, shot: bool,
                  read_e: float, out: NDArray[np.float32],
                  sigma32: NDArray[np.float32] | None = None) -> NDArray[np.float32]:
    """``m + sqrt(m + r^2) n`` (shot and read noise) or ``m + r n`` (read only), float32.

    ``sigma32``: :func:`noise_sigma` of ``m32`` if already known (the same numbers).
    """
    if shot:
        if sigma32 is None:
            noise_sigma(m32, read_e, out=out)
            out *= normal32
        else:
            np.multiply(sigma32, normal32, out=out)
    else:
        np.multiply(normal32, np.float32(read_e), out=out)
    out += m32
    return out


def exact_mask(m32: NDArray[np.float32], interval: tuple[float, float]) -> NDArray[np.bool_] | None:
    """Samples to draw exactly (None: none can be)."""
    lo, hi = interval
    if not lo < hi:
        return None
    if lo == -math.inf:
        return m32 < np.float32(hi)
    return (m32 > np.float32(lo)) & (m32 < np.float32(hi))


def exact_part(m32: NDArray[np.float32], normal32: NDArray[np.float32], rng: np.random.Generator,
               read_e: float) -> NDArray[np.float32]:
    """``Poisson(m) + r n`` for the exact samples (one Poisson draw each, in order), float32."""
    x = rng.poisson(m32.astype(np.float64)).astype(np.float32)
    if read_e > 0:
        x += np.float32(read_e) * normal32
    return x


def noisy_taps(mean_e: NDArray, rng: np.random.Generator, *, shot: bool, read_e: float,
               exact: tuple[float, float]) -> NDArray[np.float32]:
    """Noisy tap electrons (float32) for expected electrons ``mean_e`` (any shape)."""
    m32 = clamp32(mean_e)
    normal = rng.standard_normal(m32.shape, dtype=np.float32)
    out = gaussian_part(m32, normal, shot=shot, read_e=read_e, out=np.empty_like(m32))
    mask = exact_mask(m32, exact)
    if mask is not None:
        idx = np.flatnonzero(mask)
        if len(idx):
            flat = out.reshape(-1)
            flat[idx] = exact_part(m32.reshape(-1)[idx], normal.reshape(-1)[idx], rng, read_e)
    return out
