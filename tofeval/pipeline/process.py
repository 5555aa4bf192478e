"""Raw frame to points: the two orchestrators, one per illumination mode, on ONE raw frame.

Order (both modes): amplitude -> (spots) spot selection -> phase per frequency at the spot pixels
(spots) or every pixel (flood) -> wobble correction with the pixel's own table -> temperature
correction (in each frequency's phase) -> dual-frequency unwrapping (one frequency: the wrapped
distance) -> light path ``L = 2 d`` -> range ``t`` along the pixel's (or the spot's sub-pixel)
ray from the exact bistatic geometry ``|x - e| + |x| = L`` -> ``xyz = t * ray``.

A point is valid when its amplitude reaches ``amplitude_threshold_dn`` at every frequency, no raw
sample it uses is saturated (``reject_saturated`` with ``full_scale_dn`` given), the two
frequencies agree within ``max_unwrap_residual_m`` (if set), its calibration entries exist and the
range is finite and positive.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tofeval.camera import Intrinsics, bistatic_range
from tofeval.errors import InputError
from tofeval.pipeline.corrections import Calibration
from tofeval.pipeline.options import PipelineConfig
from tofeval.pipeline.phasor import (
    amplitude_image,
    demodulate,
    phase_from_iq,
    phase_to_distance_m,
    saturated_mask,
    wrap_phase,
)
from tofeval.pipeline.spots import select_spots, spot_phasor, spot_saturated
from tofeval.pipeline.unwrap import unwrap_two_frequency

_DEFAULT_CONFIG = PipelineConfig()


@dataclass(frozen=True, eq=False)
class SpotCloud:
    """Points of one spot-mode frame, one entry per detected spot (valid or not).

    Attributes
    ----------
    xyz : ndarray of shape (N, 3)
        Camera-frame points (m).
    radial_m : ndarray of shape (N,)
        Range ``t`` along the spot's unit ray (m): ``xyz = radial_m * ray``.
    u, v : ndarray of shape (N,)
        Sub-pixel spot position (column, row), the ray's pixel coordinates.
    row, col : ndarray of int, shape (N,)
        Representative pixel.
    amplitude_dn : ndarray of shape (n_freq, N)
        Amplitude of the phasor used (``spot_phasor`` mode: peak pixel or 3 x 3 sum).
    phase_rad : ndarray of shape (n_freq, N)
        Corrected (wobble, temperature) wrapped phase.
    valid : ndarray of bool, shape (N,)
    unwrap_residual_m : ndarray of shape (N,)
        ``d1 - d2`` of the unwrapped pair; NaN with one frequency.

    Invalid entries keep their computed values (for diagnosis); use ``valid``.
    """

    xyz: NDArray[np.float64]
    radial_m: NDArray[np.float64]
    u: NDArray[np.float64]
    v: NDArray[np.float64]
    row: NDArray[np.intp]
    col: NDArray[np.intp]
    amplitude_dn: NDArray[np.float64]
    phase_rad: NDArray[np.float64]
    valid: NDArray[np.bool_]
    unwrap_residual_m: NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.row)

    def to_open3d(self):  # -> open3d.geometry.PointCloud (lazy import keeps the core light)
        """The valid points as an ``open3d.geometry.PointCloud``."""
        import open3d as o3d

        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.xyz[self.valid]))

    def to_frame(self):  # -> pandas.DataFrame
        """One row per spot: position, point, range, validity, and per-frequency amplitude/phase.

        Columns ``u, v, row, col, x_m, y_m, z_m, radial_m, valid, unwrap_residual_m``, then
        ``amplitude_dn_<k>`` and ``phase_rad_<k>`` for frequency index ``k``.
        """
        import pandas as pd

        cols = {
            "u": self.u,
            "v": self.v,
            "row": self.row,
            "col": self.col,
            "x_m": self.xyz[:, 0],
            "y_m": self.xyz[:, 1],
            "z_m": self.xyz[:, 2],
            "radial_m": self.radial_m,
            "valid": self.valid,
            "unwrap_residual_m": self.unwrap_residual_m,
        }
        for k in range(self.amplitude_dn.shape[0]):
            cols[f"amplitude_dn_{k}"] = self.amplitude_dn[k]
            cols[f"phase_rad_{k}"] = self.phase_rad[k]
        return pd.DataFrame(cols)


@dataclass(frozen=True, eq=False)
class FloodDepth:
    """Depth of one flood-mode frame.

    Attributes
    ----------
    radial_m : ndarray of shape (H, W)
        Range along each pixel's unit ray (m); NaN where invalid.
    z_m : ndarray of shape (H, W)
        Optical-axis coordinate (m); NaN where invalid.
    xyz : ndarray of shape (H, W, 3)
        Camera-frame points (m); NaN where invalid.
    amplitude_dn : ndarray of shape (n_freq, H, W)
    phase_rad : ndarray of shape (n_freq, H, W)
        Corrected wrapped phase.
    unwrap_residual_m : ndarray of shape (H, W)
        ``d1 - d2``; NaN with one frequency.
    valid : ndarray of bool, shape (H, W)
    """

    radial_m: NDArray[np.float64]
    z_m: NDArray[np.float64]
    xyz: NDArray[np.float64]
    amplitude_dn: NDArray[np.float64]
    phase_rad: NDArray[np.float64]
    unwrap_residual_m: NDArray[np.float64]
    valid: NDArray[np.bool_]

    def to_open3d(self):  # -> open3d.geometry.PointCloud
        """The valid points as an ``open3d.geometry.PointCloud`` (raster order)."""
        import open3d as o3d

        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.xyz[self.valid]))


def _check(
    raw: ArrayLike,
    intrinsics: Intrinsics,
    frequencies_hz: Sequence[float] | ArrayLike,
    emitter_offset_m: ArrayLike,
    calibration: Calibration | None,
    temperature_c: float | None,
) -> tuple[np.ndarray, tuple[float, ...], NDArray[np.float64]]:
    freqs = tuple(float(f) for f in np.atleast_1d(np.asarray(frequencies_hz, dtype=np.float64)))
    if len(freqs) not in (1, 2) or not all(np.isfinite(f) and f > 0 for f in freqs):
        raise InputError(
            "frequencies_hz", None, f"{list(freqs)} is not 1 or 2 positive frequencies"
        )
    raw = np.asarray(raw)
    h, w = intrinsics.shape
    if raw.ndim != 4 or raw.shape != (len(freqs), 4, h, w):
        msg = f"{raw.shape} is not (n_freq={len(freqs)}, 4, H={h}, W={w})"
        raise InputError("raw", "shape", msg)
    e = np.asarray(emitter_offset_m, dtype=np.float64)
    if e.shape != (3,) or not np.all(np.isfinite(e)):
        raise InputError("emitter_offset_m", None, f"{e.tolist()} is not a finite (x, y, z) in m")
    if calibration is not None and calibration.wobble is not None:
        wob = calibration.wobble
        if len(wob.frequencies_hz) != len(freqs) or not np.allclose(
            wob.frequencies_hz, freqs, rtol=1e-9, atol=0.0
        ):
            msg = f"wobble tables for {list(wob.frequencies_hz)} Hz, frame at {list(freqs)} Hz"
            raise InputError("calibration", "wobble.frequencies_hz", msg)
        if wob.shape != (h, w):
            raise InputError(
                "calibration", "wobble.shape", f"{wob.shape} is not the sensor's {(h, w)}"
            )
    if calibration is not None and calibration.temperature is not None:
        if temperature_c is None or not np.isfinite(temperature_c):
            msg = "the calibration has a temperature model: give the module temperature_c"
            raise InputError("temperature_c", None, msg)
        k = calibration.temperature.k_t_m_per_c
        if np.ndim(k) == 2 and np.shape(k) != (h, w):
            msg = f"per-pixel coefficient shape {np.shape(k)} is not the sensor's {(h, w)}"
            raise InputError("calibration", "temperature.k_t_m_per_c", msg)
    return raw, freqs, e


def _correct_phases(
    phase: NDArray[np.float64],
    freqs: tuple[float, ...],
    calibration: Calibration | None,
    temperature_c: float | None,
    rows=None,
    cols=None,
) -> NDArray[np.float64]:
    """Wobble (at the measured phase, the pixel's own table), then temperature, per frequency."""
    if calibration is None:
        return phase
    out = np.empty_like(phase)
    for k, f in enumerate(freqs):
        p = phase[k]
        if calibration.wobble is not None:
            p = calibration.wobble.correct(p, k, rows, cols)
        if calibration.temperature is not None:
            p = wrap_phase(
                p - calibration.temperature.phase_offset_rad(f, temperature_c, rows, cols)
            )
        out[k] = p
    return out


def _distances(
    phase: NDArray[np.float64],
    amplitude: NDArray[np.float64],
    freqs: tuple[float, ...],
    config: PipelineConfig,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Distance (half path) and unwrap residual; NaN residual with one frequency."""
    if len(freqs) == 1:
        d = phase_to_distance_m(phase[0], freqs[0])
        return d, np.full(d.shape, np.nan)
    u = unwrap_two_frequency(
        phase[0],
        phase[1],
        freqs[0],
        freqs[1],
        combine=config.unwrap_combine,
        weight1=amplitude[0] ** 2 * freqs[0] ** 2,
        weight2=amplitude[1] ** 2 * freqs[1] ** 2,
    )
    return u.distance_m, u.residual_m


def _validity(
    amplitude: NDArray,
    residual: NDArray,
    radial: NDArray,
    saturated: NDArray | None,
    config: PipelineConfig,
) -> NDArray[np.bool_]:
    with np.errstate(invalid="ignore"):
        valid = np.all(amplitude >= config.amplitude_threshold_dn, axis=0)
        valid &= np.isfinite(radial) & (radial > 0)
        if config.max_unwrap_residual_m is not None:
            valid &= ~(np.abs(residual) > config.max_unwrap_residual_m)
    if saturated is not None:
        valid &= ~saturated
    return valid


def process_spots(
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
) -> SpotCloud:
    """Spot-mode pipeline (the paper's multi-point projector) on one raw frame.

    Parameters
    ----------
    raw : array_like of shape (n_freq, 4, H, W)
        Four-phase samples (DN) per frequency; ``(H, W) == intrinsics.shape``.
    intrinsics : Intrinsics
    frequencies_hz : sequence of 1 or 2 float
        Modulation frequency of each raw plane.
    emitter_offset_m : array_like of shape (3,), optional
        Emitter position ``e`` in the camera frame (m); the path is ``|x - e| + |x|``.
    calibration : Calibration, optional
        Wobble tables (per frequency, per pixel) and/or temperature model.
    temperature_c : float, optional
        Module temperature; required when the calibration has a temperature model.
    config : PipelineConfig, optional
    full_scale_dn : float, optional
        ADC full scale for the saturation test; None skips it.

    Returns
    -------
    SpotCloud

    Notes
    -----
    Spots are found on the float32 amplitude image (of the highest frequency, or the sum over
    frequencies, per ``config.spot_amplitude``); phases are computed in float64 at the spot
    pixels only. Validity uses the peak pixel's amplitude at each frequency.
    """
    raw, freqs, e = _check(
        raw, intrinsics, frequencies_hz, emitter_offset_m, calibration, temperature_c
    )
    if config.spot_amplitude == "highest_frequency":
        amp_img = amplitude_image(raw[int(np.argmax(freqs))])
    else:
        amp_img = amplitude_image(raw[0])
        for k in range(1, len(freqs)):
            amp_img += amplitude_image(raw[k])
    spots = select_spots(
        amp_img,
        sigma_px=config.gaussian_sigma_px,
        threshold_dn=config.amplitude_threshold_dn,
        window_px=config.max_filter_window_px,
        border_px=config.border_px,
        subpixel=config.subpixel,
        centroid_radius_px=config.centroid_radius_px,
    )
    rows, cols = spots.rows, spots.cols
    check_saturation = config.reject_saturated and full_scale_dn is not None
    peak_samples = raw[:, :, rows, cols]  # (n_freq, 4, N): gathered once
    s = peak_samples.astype(np.float64, copy=False)
    zp = (s[:, 0] - s[:, 2]) + 1j * (s[:, 1] - s[:, 3])
    peak_amplitude = 0.5 * np.abs(zp)
    saturated = None
    if config.spot_phasor == "peak":
        z, amplitude = zp, peak_amplitude
        if check_saturation:
            saturated = np.any(peak_samples >= full_scale_dn, axis=(0, 1))
    else:
        z = spot_phasor(raw, rows, cols, mode=config.spot_phasor)
        amplitude = 0.5 * np.abs(z)
        if check_saturation:
            saturated = spot_saturated(
                raw, rows, cols, full_scale_dn=full_scale_dn, mode=config.spot_phasor
            )
    phase = _correct_phases(
        phase_from_iq(z.real, z.imag), freqs, calibration, temperature_c, rows, cols
    )
    d, residual = _distances(phase, amplitude, freqs, config)
    rays = intrinsics.rays_at(spots.u, spots.v).reshape(-1, 3)
    radial = bistatic_range(2.0 * d, rays, e)
    valid = _validity(peak_amplitude, residual, radial, saturated, config)
    return SpotCloud(
        xyz=radial[:, None] * rays,
        radial_m=radial,
        u=spots.u,
        v=spots.v,
        row=rows,
        col=cols,
        amplitude_dn=amplitude,
        phase_rad=phase,
        valid=valid,
        unwrap_residual_m=residual,
    )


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
    dm = demodulate(raw)
    phase = _correct_phases(dm.phase_rad, freqs, calibration, temperature_c)
    d, residual = _distances(phase, dm.amplitude, freqs, config)
    rays = intrinsics.pixel_rays
    radial = bistatic_range(2.0 * d, rays, e)
    saturated = None
    if config.reject_saturated and full_scale_dn is not None:
        saturated = saturated_mask(raw, full_scale_dn)
    valid = _validity(dm.amplitude, residual, radial, saturated, config)
    radial = np.where(valid, radial, np.nan)
    xyz = radial[..., None] * rays
    return FloodDepth(
        radial_m=radial,
        z_m=xyz[..., 2],
        xyz=xyz,
        amplitude_dn=dm.amplitude,
        phase_rad=phase,
        unwrap_residual_m=residual,
        valid=valid,
    )


__all__ = ["FloodDepth", "SpotCloud", "process_flood", "process_spots"]
