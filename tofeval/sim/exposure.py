"""Automatic integration time and the optical energy a depth frame costs.

Signal (and amplitude) grows linearly with integration time, so one noise-free evaluation at
any t_int tells the t_int that puts a chosen statistic of the amplitude on target:
``t_auto = clamp(t * target / stat(A(t)), t_min, t_max)``. The statistic is a percentile of the
spot peak amplitudes (spots) or of the valid pixels' amplitudes (flood): the percentile keeps
most of the image below the target while the brightest few may run higher.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike


@dataclass(frozen=True)
class Exposure:
    integration_time_s: float
    statistic_dn: float  # amplitude statistic at the chosen integration time
    clamped: bool  # True when t_int hit its maximum (or minimum)


def auto_integration_time(amplitude_dn: ArrayLike, integration_time_s: float, /, *,
                          target_dn: float, percentile: float, t_min_s: float,
                          t_max_s: float) -> Exposure:
    """The integration time that brings ``percentile(amplitude)`` to ``target_dn``.

    ``amplitude_dn`` holds the (noise-free) amplitudes that the frame would have at
    ``integration_time_s``; NaN and non-positive entries are ignored. No signal at all gives
    the maximum integration time.
    """
    a = np.asarray(amplitude_dn, dtype=np.float64).ravel()
    a = a[np.isfinite(a) & (a > 0)]
    if a.size == 0:
        return Exposure(t_max_s, 0.0, True)
    stat = float(np.percentile(a, percentile))
    t = integration_time_s * target_dn / stat
    t_c = float(np.clip(t, t_min_s, t_max_s))
    return Exposure(t_c, stat * t_c / integration_time_s, t_c != t)


def energy_per_frame_j(optical_power_w: float, integration_time_s: float, n_samples: int) -> float:
    """Optical energy emitted while integrating one depth frame of ``n_samples`` raw samples."""
    return optical_power_w * integration_time_s * n_samples


def average_power_w(energy_per_frame_j_: float, frame_rate_hz: float) -> float:
    return energy_per_frame_j_ * frame_rate_hz


def spot_peak_amplitudes(amplitude_dn: ArrayLike, spots, intrinsics) -> np.ndarray:
    """Amplitude at each in-image spot's nearest pixel (the pixel the spot pipeline keeps)."""
    a = np.asarray(amplitude_dn)
    inside = spots.in_image(intrinsics)
    r = np.rint(spots.v[inside]).astype(int)
    c = np.rint(spots.u[inside]).astype(int)
    return a[r, c]
