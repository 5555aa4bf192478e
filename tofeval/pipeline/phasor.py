"""Four-phase demodulation: raw samples to I/Q, phase, amplitude, offset and radial distance.

Conventions (docs/physics.md section 2): the four samples of one frequency are
``S_k = B + A cos(phi - theta_k)`` with ``theta_k = 0, pi/2, pi, 3pi/2`` in this order along the
sample axis; ``I = S1 - S3 = 2A cos(phi)``, ``Q = S2 - S4 = 2A sin(phi)``,
``phi = atan2(Q, I) mod 2pi`` in ``[0, 2pi)``, ``A = sqrt(I^2 + Q^2) / 2``,
``B = (S1 + S2 + S3 + S4) / 4``. The distance ``d = c phi / (4 pi f)`` is half the light path
(the radial distance for a co-located emitter).

Dtype policy: :func:`demodulate` and :func:`demodulate_at` compute in float64 (phase to 1e-6 m needs
it for float64 input); :func:`amplitude_image` computes in float32 (spot finding only). Inputs are
never modified. NaN samples give NaN results.

Amplitudes are ``sqrt(I^2 + Q^2) / 2`` with IEEE square roots: correctly rounded for integer raw
data (where ``I^2 + Q^2`` is exact) and the same on every call. ``np.hypot`` is 5-10x slower here
and ``cv2.magnitude`` rounds differently depending on the buffer's memory alignment (a float32
amplitude image then changes by one unit in the last place from call to call), so neither is used
on float data.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.constants import c as SPEED_OF_LIGHT_M_PER_S

from tofeval.errors import InputError

TWO_PI = 2.0 * np.pi


@dataclass(frozen=True)
class Demodulated:
    """Demodulated phasor of each pixel; every array has the input's shape without the sample axis.

    Attributes
    ----------
    i, q : ndarray
        ``I = S1 - S3`` and ``Q = S2 - S4`` (DN).
    phase_rad : ndarray
        ``atan2(Q, I)`` wrapped to ``[0, 2 pi)``.
    amplitude : ndarray
        ``A = sqrt(I^2 + Q^2) / 2`` (DN).
    offset : ndarray
        ``B``, the mean of the four samples (DN).
    """

    i: NDArray[np.float64]
    q: NDArray[np.float64]
    phase_rad: NDArray[np.float64]
    amplitude: NDArray[np.float64]
    offset: NDArray[np.float64]


def wrap_phase(phase_rad: ArrayLike, /) -> NDArray[np.float64]:
    """Wrap phases to ``[0, 2 pi)``, exact for values already in range, never returning 2 pi.

    Examples
    --------
    >>> float(wrap_phase(-1e-20)), float(wrap_phase(7.0) - (7.0 - 2 * np.pi)) == 0.0
    (0.0, True)
    """
    x = np.asarray(phase_rad, dtype=np.float64)
    p = x - TWO_PI * np.floor(x * (1.0 / TWO_PI))  # 4x faster than np.mod; exact on [0, 2pi)
    if p.ndim == 0:
        p = float(p)
        p = p + TWO_PI if p < 0 else p
        return np.float64(0.0 if p >= TWO_PI else p)
    p[p < 0] += TWO_PI  # x just below 2pi: x / 2pi may round up to 1
    p[p >= TWO_PI] = 0.0  # x just below 0: x + 2pi may round up to 2pi
    return p


def phase_from_iq(i: ArrayLike, q: ArrayLike, /) -> NDArray[np.float64]:
    """``atan2(q, i)`` wrapped to ``[0, 2 pi)`` (float64); NaN in, NaN out.

    Examples
    --------
    >>> float(phase_from_iq(0.0, 1.0)) == np.pi / 2
    True
    >>> np.round(phase_from_iq([1.0, 0.0], [0.0, -1.0]), 6).tolist()  # -pi/2 wraps to 3 pi/2
    [0.0, 4.712389]
    """
    phase = np.arctan2(np.asarray(q, dtype=np.float64), np.asarray(i, dtype=np.float64))
    if phase.ndim == 0:
        return wrap_phase(phase)
    return wrap_atan2(phase)


def _check_samples(raw: NDArray, axis: int, name: str) -> None:
    if raw.ndim < -axis or raw.shape[axis] != 4:
        msg = f"shape {raw.shape} has no axis of 4 phase samples at position {axis}"
        raise InputError(name, "shape", msg)


def amplitude_from_iq(i: NDArray, q: NDArray, out: NDArray | None = None) -> NDArray:
    """``sqrt(i^2 + q^2) / 2`` in the inputs' float dtype, written into ``out`` if given."""
    amp = np.multiply(i, i, out=out)
    amp += q * q
    np.sqrt(amp, out=amp)
    amp *= amp.dtype.type(0.5)
    return amp


def wrap_atan2(phase_rad: NDArray, *, tiny_negative: bool = True) -> NDArray:
    """In place: ``atan2`` output in ``[-pi, pi]`` to ``[0, 2 pi)``, as :func:`wrap_phase` does.

    ``tiny_negative=False`` skips the test for ``-1e-17 + 2 pi`` rounding to ``2 pi``: a phasor of
    integers below 2^33 (from samples of at most 32 bits) has ``|atan2| > 2^-34`` or exactly 0
    or pi (``atan2(-0.0, 1)`` stays -0.0, equal to wrap_phase's 0.0). Arithmetic, not a masked
    add: 7x faster.
    """
    phase_rad += np.multiply(phase_rad < 0, TWO_PI)
    if tiny_negative:
        top = phase_rad >= TWO_PI
        if top.any():
            phase_rad[top] = 0.0
    return phase_rad


def _demodulate_axis(raw: NDArray, axis: int) -> Demodulated:
    s = [np.take(raw, k, axis=axis) for k in range(4)]
    i = np.subtract(s[0], s[2], dtype=np.float64)
    q = np.subtract(s[1], s[3], dtype=np.float64)
    offset = np.add(s[0], s[1], dtype=np.float64)
    offset += s[2]
    offset += s[3]
    offset *= 0.25
    return Demodulated(
        i=i,
        q=q,
        phase_rad=wrap_atan2(np.arctan2(q, i)),
        amplitude=amplitude_from_iq(i, q),
        offset=offset,
    )


def demodulate(raw: ArrayLike, /) -> Demodulated:
    """Demodulate four-phase raw samples of shape ``(..., 4, H, W)``.

    Parameters
    ----------
    raw : array_like of shape (..., 4, H, W)
        Samples ``S_1..S_4`` at ``theta = 0, 90, 180, 270`` degrees (DN), any real dtype.

    Returns
    -------
    Demodulated
        float64 arrays of shape ``(..., H, W)``.

    Examples
    --------
    A synthetic 2 x 3 frame ``S_k = B + A cos(phi - theta_k)`` with ``B = 100`` DN,
    ``A = 20`` DN and one phase per pixel gives back ``phi``, ``A`` and ``B``:

    >>> phi = np.array([[0.5, 2.0, 4.0], [5.0, 1.0, 3.0]])
    >>> theta = np.deg2rad([0, 90, 180, 270])
    >>> raw = np.stack([100 + 20 * np.cos(phi - t) for t in theta])  # (4, H, W)
    >>> dm = demodulate(raw)
    >>> dm.phase_rad.shape
    (2, 3)
    >>> np.round(dm.phase_rad, 12).tolist()
    [[0.5, 2.0, 4.0], [5.0, 1.0, 3.0]]
    >>> np.round(dm.amplitude, 12).tolist()
    [[20.0, 20.0, 20.0], [20.0, 20.0, 20.0]]
    >>> round(float(dm.offset.mean()), 12)
    100.0
    """
    raw = np.asarray(raw)
    _check_samples(raw, -3, "raw")
    return _demodulate_axis(raw, -3)


def demodulate_at(raw: ArrayLike, rows: ArrayLike, cols: ArrayLike, /) -> Demodulated:
    """Demodulate only the pixels ``(rows[j], cols[j])`` of a frame ``(n_freq, 4, H, W)``.

    Parameters
    ----------
    raw : array_like of shape (n_freq, 4, H, W)
    rows, cols : array_like of int, shape (N,)
        Pixel indices ``[row, col]``.

    Returns
    -------
    Demodulated
        float64 arrays of shape ``(n_freq, N)``.

    Examples
    --------
    >>> raw = np.zeros((2, 4, 3, 3)); raw[:, 1, 2, 0] = 8.0  # S2 = 8 at pixel (2, 0): Q = 8
    >>> dm = demodulate_at(raw, [2, 0], [0, 0])
    >>> dm.amplitude.tolist()
    [[4.0, 0.0], [4.0, 0.0]]
    >>> float(dm.phase_rad[0, 0]) == np.pi / 2
    True
    """
    raw = np.asarray(raw)
    if raw.ndim != 4 or raw.shape[1] != 4:
        raise InputError("raw", "shape", f"{raw.shape} is not (n_freq, 4, H, W)")
    rows = np.asarray(rows, dtype=np.intp)
    cols = np.asarray(cols, dtype=np.intp)
    return _demodulate_axis(raw[:, :, rows, cols], 1)


def amplitude_image(raw_f: ArrayLike, /) -> NDArray[np.float32]:
    """Fast float32 amplitude ``sqrt(I^2 + Q^2) / 2`` of raw samples ``(..., 4, H, W)``.

    Meant for spot finding; for one frequency ``(4, H, W)`` it runs on OpenCV.

    Returns
    -------
    ndarray of shape (..., H, W), float32
    """
    raw_f = np.asarray(raw_f)
    _check_samples(raw_f, -3, "raw_f")
    if raw_f.ndim == 3 and raw_f.shape[-1] > 0 and raw_f.shape[-2] > 0:
        # (S1 - S3) / 2 etc.: halving is exact, and sqrt((I/2)^2 + (Q/2)^2) = A exactly
        s = [np.ascontiguousarray(raw_f[k]) for k in range(4)]
        half_i = cv2.addWeighted(s[0], 0.5, s[2], -0.5, 0.0, dtype=cv2.CV_32F)
        half_q = cv2.addWeighted(s[1], 0.5, s[3], -0.5, 0.0, dtype=cv2.CV_32F)
        np.multiply(half_i, half_i, out=half_i)
        np.multiply(half_q, half_q, out=half_q)
        half_i += half_q
        return np.sqrt(half_i, out=half_i)
    i = np.subtract(raw_f[..., 0, :, :], raw_f[..., 2, :, :], dtype=np.float32)
    q = np.subtract(raw_f[..., 1, :, :], raw_f[..., 3, :, :], dtype=np.float32)
    return amplitude_from_iq(i, q)


def phase_to_distance_m(phase_rad: ArrayLike, frequency_hz: ArrayLike) -> NDArray[np.float64]:
    """Distance ``d = c phi / (4 pi f)`` (m): half the light path; broadcasts its arguments.

    Examples
    --------
    >>> round(float(phase_to_distance_m(np.pi, 100e6)), 9)  # half the 1.499 m ambiguity
    0.749481145
    >>> np.round(phase_to_distance_m(np.pi, [100e6, 80e6]), 6).tolist()  # broadcast
    [0.749481, 0.936851]
    """
    f = np.asarray(frequency_hz, dtype=np.float64)
    return np.asarray(phase_rad, dtype=np.float64) * (SPEED_OF_LIGHT_M_PER_S / (4.0 * np.pi * f))


def distance_to_phase_rad(
    distance_m: ArrayLike, frequency_hz: ArrayLike, *, wrap: bool = False
) -> NDArray[np.float64]:
    """Phase ``4 pi f d / c`` of a distance (half path); ``wrap=True`` wraps it to ``[0, 2 pi)``.

    Examples
    --------
    >>> round(float(distance_to_phase_rad(1.0, 100e6)), 9)  # 1 m at 100 MHz: 4.19 rad
    4.191690044
    >>> round(float(distance_to_phase_rad(1.0, 100e6, wrap=True)), 9)  # less than 2 pi already
    4.191690044
    >>> round(float(distance_to_phase_rad(2.0, 100e6, wrap=True)), 9)  # 8.38 rad - 2 pi
    2.100194781
    """
    f = np.asarray(frequency_hz, dtype=np.float64)
    phase = np.asarray(distance_m, dtype=np.float64) * (4.0 * np.pi * f / SPEED_OF_LIGHT_M_PER_S)
    return wrap_phase(phase) if wrap else phase


def saturated_mask(raw: ArrayLike, full_scale_dn: float) -> NDArray[np.bool_]:
    """Pixels where any sample of any frequency is at or above ``full_scale_dn``.

    Parameters
    ----------
    raw : array_like of shape (..., 4, H, W)
    full_scale_dn : float
        ADC full scale (DN); a sample equal to it counts as clipped.

    Returns
    -------
    ndarray of bool, shape (H, W)
        NaN samples do not count as saturated.

    Examples
    --------
    >>> raw = np.zeros((2, 4, 2, 2)); raw[1, 0, 1, 0] = 4095.0  # one sample of frequency 1
    >>> saturated_mask(raw, 4095).tolist()
    [[False, False], [True, False]]
    """
    raw = np.asarray(raw)
    _check_samples(raw, -3, "raw")
    flat = raw.reshape(-1, *raw.shape[-2:])
    return np.any(flat >= full_scale_dn, axis=0)


__all__ = [
    "SPEED_OF_LIGHT_M_PER_S",
    "Demodulated",
    "amplitude_image",
    "demodulate",
    "demodulate_at",
    "distance_to_phase_rad",
    "phase_from_iq",
    "phase_to_distance_m",
    "saturated_mask",
    "wrap_phase",
]
