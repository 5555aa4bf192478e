"""Two-tap demodulation pixel: correlation waveform, four phase samples, readout to DN.

Tap A integrates while the demodulation signal is high, tap B while it is low. For phase offset
theta_k, with ``N`` the signal electrons of a pixel (sum over its light paths) and ``N_bg`` the
unmodulated background (ambient, dark), the expected electrons are

    tap A = (N + N_bg) / 2 + m_k,   tap B = (N + N_bg) / 2 - m_k,
    m_k   = (C_d / 2) * sum_h a_h Re(Z_h exp(-i h theta_k + i psi_h)),   Z_h = sum_paths N_p e^{i h phi_p}

where ``a_h cos(h psi + psi_h)`` are the correlation's terms (a_1 = 1; wobble adds h = 3, 5, ...)
and C_d the demodulation contrast. Output ``single_tap`` is tap A / gain (so S_k = B + A cos(phi -
theta_k) with B = (N + N_bg) / 2 / gain and A = C_d N / 2 / gain); ``differential`` is (A - B) / gain.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.constants import c as SPEED_OF_LIGHT

from tofeval.forward import PHASE_OFFSETS_RAD, Harmonic, Phasors, Returns, Taps


def aggregate(returns: Returns, shape: tuple[int, int], frequencies_hz, orders) -> Phasors:
    """Sum light paths into per-pixel phasors for each harmonic order and frequency."""
    h, w = shape
    npix = h * w
    f = np.asarray(frequencies_hz, dtype=np.float64)
    electrons = np.bincount(returns.pixel, weights=returns.electrons, minlength=npix)
    total = returns.path_m + returns.delay_m
    harmonic = {}
    for order in sorted(set(orders)):
        z = np.empty((len(f), h, w), dtype=np.complex128)
        for i, fi in enumerate(f):
            phi = (2.0 * np.pi * fi * order / SPEED_OF_LIGHT) * total
            re = np.bincount(returns.pixel, weights=returns.electrons * np.cos(phi), minlength=npix)
            im = np.bincount(returns.pixel, weights=returns.electrons * np.sin(phi), minlength=npix)
            z[i] = (re + 1j * im).reshape(h, w)
        harmonic[order] = z
    return Phasors(harmonic, electrons.reshape(h, w))


def expected_taps(phasors: Phasors, offset_e: NDArray[np.float64], harmonics: list[Harmonic],
                  demodulation_contrast: float) -> Taps:
    """Expected electrons per tap, ``(n_freq, 4, H, W)`` each."""
    first = next(iter(phasors.harmonic.values()))
    n_f = first.shape[0]
    mod = np.zeros((n_f, 4, *first.shape[1:]))
    for term in harmonics:
        z = phasors.harmonic[term.order]
        rot = np.exp(1j * (term.phase_rad - term.order * PHASE_OFFSETS_RAD))  # (4,)
        mod += term.amplitude * (z[:, None] * rot[None, :, None, None]).real
    mod *= demodulation_contrast / 2.0
    mean = (phasors.electrons + offset_e) / 2.0
    return Taps(mean + mod, mean - mod)


def taps_to_raw(taps: Taps, sensor_cfg) -> NDArray[np.float64]:
    """Raw samples in DN, before quantisation and clipping (those are effects)."""
    if sensor_cfg.output == "single_tap":
        return taps.a / sensor_cfg.adc_gain_e_per_dn
    return (taps.a - taps.b) / sensor_cfg.adc_gain_e_per_dn


def sample_variance_e2(offset_total_e, sensor_cfg) -> NDArray[np.float64]:
    """Shot + read variance of one raw sample in e^2 (physics.md section 3), for a pixel whose
    taps hold ``offset_total_e / 2`` each on average (signal plus background, both taps)."""
    r2 = sensor_cfg.read_noise_e**2
    if sensor_cfg.output == "single_tap":
        return np.asarray(offset_total_e) / 2.0 + r2
    return np.asarray(offset_total_e) + 2.0 * r2
