"""Three or more modulation frequencies (Kinect-class cameras): unwrapping and the flood pipeline.

With frequencies ``f_j`` (whole Hz) of greatest common divisor ``g``, the wrapped distances
``d_j(n_j) = r_j (phi_j / 2 pi + n_j)``, ``r_j = c / (2 f_j)``, agree at the true distance for one
tuple of wrap counts within the combined unambiguous range ``D = c / (2 g)`` (100, 80, 60 MHz:
7.49 m). The search runs over the ``N = f_h / g`` wrap counts of the highest frequency: each
gives a candidate ``d = d_h(n_h)``, every other frequency takes the wrap count nearest to it,
and the candidate whose disagreement ``sum_j w_j (d_j - d)^2`` is smallest wins (``w_j`` the
inverse variance of ``d_j``, ``(A_j f_j)^2``: shot-noise-limited phase noise goes as ``1 / A``).
Two frequencies keep the exact table search of :mod:`tofeval.pipeline.unwrap`.

The flood pipeline for three or more frequencies runs the one-frequency kernel per frequency
(demodulation, amplitude threshold, saturation per tap), unwraps here and turns the half path
into the range along each pixel's ray (the bistatic geometry). A calibration file holds
per-frequency tables of a one- or two-frequency camera and is refused for such a frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tofeval.errors import InputError
from tofeval.pipeline.phasor import SPEED_OF_LIGHT_M_PER_S, TWO_PI
from tofeval.pipeline.unwrap import whole_hz

#: at most this many wrap counts of the highest frequency are searched
MAX_CANDIDATES = 1000


@dataclass(frozen=True)
class MultiUnwrapped:
    """``distance_m`` (half path, m, in [0, D)); ``counts`` (F, ...) the wrap count of each
    frequency (-1 where a phase is NaN); ``residual_m`` the largest ``|d_j - d|``."""

    distance_m: NDArray[np.float64]
    counts: NDArray[np.int64]
    residual_m: NDArray[np.float64]


def candidate_count(frequencies_hz: Sequence[float], /) -> int:
    """Wrap counts of the highest frequency in the combined range (``f_max / gcd``)."""
    ints = whole_hz(frequencies_hz)
    n = max(ints) // math.gcd(*ints)
    if n > MAX_CANDIDATES:
        raise InputError("frequencies_hz", None,
                         f"{[float(f) for f in frequencies_hz]} Hz have a greatest common divisor "
                         f"of {math.gcd(*ints)} Hz: {n} wrap counts of the highest frequency in "
                         f"the combined range, more than {MAX_CANDIDATES} (choose frequencies "
                         "with a larger common divisor)")
    return n


def unwrap_multi_frequency(phases_rad: ArrayLike, frequencies_hz: Sequence[float], /, *,
                           weights: ArrayLike | None = None,
                           combine: str = "high") -> MultiUnwrapped:
    """Unwrap the wrapped phases of one distance measured at any number of frequencies.

    Parameters
    ----------
    phases_rad : array_like, shape (F, ...)
        Wrapped phases (rad), wrapped to ``[0, 2 pi)`` first.
    frequencies_hz : sequence of F floats
    weights : array_like, shape (F, ...), optional
        Inverse variances of the frequencies' distances (default ``f^2``: equal phase noise).
    combine : {'high', 'weighted'}
        'high': the highest frequency's unwrapped distance; 'weighted': the weighted mean of
        all frequencies' unwrapped distances.
    """
    phi = np.mod(np.asarray(phases_rad, dtype=np.float64), TWO_PI)
    bad = ~np.all(np.isfinite(phi), axis=0)
    phi = np.where(np.isfinite(phi), phi, 0.0)  # NaN phases: searched as 0, reported as NaN
    f = np.asarray(frequencies_hz, dtype=np.float64)
    if phi.shape[0] != f.size:
        raise InputError("phases_rad", "shape", f"{phi.shape} has not one row per frequency "
                         f"({f.size})")
    n_cand = candidate_count(f)
    r = SPEED_OF_LIGHT_M_PER_S / (2.0 * f)
    shape = (-1,) + (1,) * (phi.ndim - 1)
    w = (np.broadcast_to((f**2).reshape(shape), phi.shape) if weights is None
         else np.asarray(weights, dtype=np.float64))
    w = np.where(np.isfinite(w) & (w > 0), w, 0.0)
    h = int(np.argmax(f))
    frac = phi / TWO_PI
    best_cost = np.full(phi.shape[1:], np.inf)
    best_n = np.zeros(phi.shape[1:], dtype=np.int64)
    for n in range(n_cand):
        d = r[h] * (frac[h] + n)
        cost = np.zeros(phi.shape[1:])
        for j in range(f.size):
            if j == h:
                continue
            nj = np.round(d / r[j] - frac[j])
            cost += w[j] * (r[j] * (frac[j] + nj) - d) ** 2
        better = cost < best_cost
        best_cost = np.where(better, cost, best_cost)
        best_n = np.where(better, n, best_n)
    d_h = r[h] * (frac[h] + best_n)
    counts = np.empty(phi.shape, dtype=np.int64)
    dists = np.empty(phi.shape)
    for j in range(f.size):
        nj = best_n if j == h else np.round(d_h / r[j] - frac[j])
        counts[j] = nj
        dists[j] = r[j] * (frac[j] + nj)
    if combine == "weighted":
        sw = w.sum(axis=0)
        dist = np.where(sw > 0, (w * dists).sum(axis=0) / np.maximum(sw, 1e-300), d_h)
    elif combine == "high":
        dist = d_h
    else:
        raise InputError("combine", None, f"{combine!r} is not 'high' or 'weighted'")
    residual = np.max(np.abs(dists - d_h), axis=0)
    counts[:, bad] = -1
    return MultiUnwrapped(np.where(bad, np.nan, dist), counts, np.where(bad, np.nan, residual))


def process_flood_multi(raw: NDArray, /, *, intrinsics, frequencies_hz, emitter_offset_m,
                        calibration, temperature_c, config, full_scale_dn, threads=1,
                        conditions=None):
    """Flood pipeline for three or more frequencies (module docstring); a ``FloodDepth``."""
    from tofeval.camera import bistatic_range
    from tofeval.pipeline.flood_mode import FloodDepth, process_flood

    freqs = tuple(float(x) for x in np.atleast_1d(np.asarray(frequencies_hz, np.float64)))
    raw = np.asarray(raw)
    h, w = intrinsics.shape
    if raw.ndim != 4 or raw.shape != (len(freqs), 4, h, w):
        raise InputError("raw", "shape", f"{raw.shape} is not (n_freq={len(freqs)}, 4, H={h}, "
                         f"W={w})")
    if calibration is not None:
        raise InputError("calibration", None, f"a frame of {len(freqs)} frequencies: tofeval's "
                         "calibration files describe one- or two-frequency cameras")
    candidate_count(freqs)
    parts = [process_flood(raw[k:k + 1], intrinsics=intrinsics, frequencies_hz=(f,),
                           emitter_offset_m=emitter_offset_m, temperature_c=temperature_c,
                           config=config, full_scale_dn=full_scale_dn, threads=threads)
             for k, f in enumerate(freqs)]
    amplitude = np.stack([p.amplitude_dn[0] for p in parts])
    phase = np.stack([p.phase_rad[0] for p in parts])
    # validity from the light alone: the one-frequency kernel also refuses a wrapped range
    # (a half path near a wrap is shorter than the baseline), which unwrapping moves on
    valid = np.all(np.isfinite(phase) & (amplitude >= float(config.amplitude_threshold_dn)),
                   axis=0)
    if config.reject_saturated and full_scale_dn is not None:  # any tap of any frequency full
        valid &= ~np.any(raw >= float(full_scale_dn), axis=(0, 1))
    f = np.asarray(freqs)
    weights = (amplitude.astype(np.float64) * f[:, None, None]) ** 2
    combine = "weighted" if config.unwrap_combine == "weighted" else "high"
    un = unwrap_multi_frequency(phase.astype(np.float64), freqs, weights=weights,
                                combine=combine)
    valid &= np.isfinite(un.distance_m)
    if config.max_unwrap_residual_m is not None:
        valid &= un.residual_m <= float(config.max_unwrap_residual_m)
    radial = bistatic_range(2.0 * un.distance_m, intrinsics.pixel_rays, emitter_offset_m)
    return FloodDepth(radial_m=np.where(valid, radial, np.nan), amplitude_dn=amplitude,
                      phase_rad=phase, unwrap_residual_m=un.residual_m.astype(np.float32),
                      valid=valid, pixel_rays=intrinsics.pixel_rays)
