"""Flood-mode pipeline: every pixel of ONE raw frame to depth (see :mod:`tofeval.pipeline.process`
for the order of the steps and the validity rules, shared with the spot mode).

Speed (issue 8): every step runs on blocks of ``_BLOCK_PX`` pixels, so that the temporaries stay
in cache. What remains is memory traffic: each pixel reads one or two cache lines of its wobble
table per frequency and writes its float64 results.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from tofeval.camera import Intrinsics
from tofeval.pipeline.corrections import Calibration
from tofeval.pipeline.options import PipelineConfig
from tofeval.pipeline.phasor import _amplitude_from_iq, _wrap_atan2
from tofeval.pipeline.process import (
    _DEFAULT_CONFIG,
    FloodDepth,
    _bistatic_range_inplace,
    _check,
    _correct_phases,
    _distances,
    _dot3,
    _validity,
)

_BLOCK_PX = 1 << 15  # blocks of this many pixels (temporaries stay in cache)


def process_flood(
    raw: ArrayLike,
    /,
    *,
    intrinsics: Intrinsics,
    frequencies_hz: Sequence[float] | ArrayLike,
    emitter_offset_m: ArrayLike = (0.0, 0.0, 0.0),
    calibration: Calibration | None = None,
    temperature_c: float | None = None,
    config: PipelineConfig = _DEFAULT_CONFIG,
    full_scale_dn: float | None = None,
) -> FloodDepth:
    """Flood-mode pipeline on one raw frame: every pixel; parameters as :func:`process_spots`.

    The spot-selection options of ``config`` are not used.

    Returns
    -------
    FloodDepth
    """
    raw, freqs, e = _check(
        raw, intrinsics, frequencies_hz, emitter_offset_m, calibration, temperature_c
    )
    n_freq, _, h, w = raw.shape
    n_px = h * w
    samples = np.ascontiguousarray(raw).reshape(n_freq, 4, n_px)
    small_int = raw.dtype.kind in "biu" and raw.dtype.itemsize <= 4  # no NaN, no tiny atan2
    full_scale = full_scale_dn if config.reject_saturated else None
    rays = intrinsics.pixel_rays.reshape(n_px, 3)
    ray_dot_e = _ray_dot_emitter(intrinsics, e)
    amplitude = np.empty((n_freq, n_px))
    phase = np.empty((n_freq, n_px))
    radial = np.empty(n_px)
    residual = np.empty(n_px)
    valid = np.empty(n_px, dtype=bool)
    xyz = np.empty((n_px, 3))
    for start in range(0, n_px, _BLOCK_PX):
        px = slice(start, min(start + _BLOCK_PX, n_px))
        for k in range(n_freq):
            i, q = _iq_block(samples[k, :, px], small_int)
            if small_int:  # exact I^2 + Q^2: OpenCV's fused multiply-add rounds the same
                amp = cv2.magnitude(i, q).reshape(-1)
                np.multiply(amp, 0.5, out=amplitude[k, px])
            else:
                _amplitude_from_iq(i, q, out=amplitude[k, px])
            _wrap_atan2(np.arctan2(q, i, out=phase[k, px]), tiny_negative=not small_int)
        _correct_phases(
            phase[:, px], freqs, calibration, temperature_c, px, may_be_nan=not small_int
        )
        d, residual[px] = _distances(phase[:, px], amplitude[:, px], freqs, config)
        t = _bistatic_range_inplace(d, None if ray_dot_e is None else ray_dot_e[px], e)
        saturated = None
        if full_scale is not None:
            block = samples[:, :, px]
            peak = (np.max if small_int else np.fmax.reduce)(block, axis=(0, 1))
            saturated = peak >= full_scale
        valid[px] = v = _validity(amplitude[:, px], residual[px], t, saturated, config)
        t[~v] = np.nan
        radial[px] = t
        for j in range(3):  # column by column: a broadcast with an inner axis of 3 is 2.5x slower
            np.multiply(t, rays[px, j], out=xyz[px, j])
    xyz = xyz.reshape(h, w, 3)
    return FloodDepth(
        radial_m=radial.reshape(h, w),
        z_m=xyz[..., 2],
        xyz=xyz,
        amplitude_dn=amplitude.reshape(n_freq, h, w),
        phase_rad=phase.reshape(n_freq, h, w),
        unwrap_residual_m=residual.reshape(h, w),
        valid=valid.reshape(h, w),
    )


def _iq_block(s: NDArray, small_int: bool) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``I = S1 - S3``, ``Q = S2 - S4`` in float64 from samples ``(4, M)``."""
    if small_int and s.dtype.itemsize <= 2:  # OpenCV converts 8/16-bit integers 2x faster
        i = cv2.subtract(s[0], s[2], dtype=cv2.CV_64F).reshape(-1)
        q = cv2.subtract(s[1], s[3], dtype=cv2.CV_64F).reshape(-1)
        return i, q
    return np.subtract(s[0], s[2], dtype=np.float64), np.subtract(s[1], s[3], dtype=np.float64)


_RAY_DOT_CACHE: dict[tuple[int, tuple[float, float, float]], tuple[Intrinsics, NDArray]] = {}


def _ray_dot_emitter(intrinsics: Intrinsics, e: NDArray) -> NDArray[np.float64] | None:
    """``ray . e`` of every pixel (raster order), cached per intrinsics and emitter; None if 0."""
    if float(e @ e) == 0.0:
        return None
    key = (id(intrinsics), tuple(float(x) for x in e))
    hit = _RAY_DOT_CACHE.get(key)
    if hit is not None and hit[0] is intrinsics:
        return hit[1]
    value = _dot3(intrinsics.pixel_rays, e).reshape(-1)
    value.setflags(write=False)
    if len(_RAY_DOT_CACHE) >= 8:
        _RAY_DOT_CACHE.pop(next(iter(_RAY_DOT_CACHE)))
    _RAY_DOT_CACHE[key] = (intrinsics, value)
    return value


__all__ = ["process_flood"]
