"""Flood-mode pipeline: every pixel of ONE raw frame to depth (see :mod:`tofeval.pipeline.process`
for the order of the steps and the validity rules, shared with the spot mode).

Speed (issue 8): one fused numba kernel (:mod:`tofeval.pipeline.flood_kernel`) does every step
block by block: the raw samples are read once and every result written once, nothing else goes
through memory except the wobble table. With a per-pixel :class:`WobbleTable` each
pixel reads one or two cache lines of its own table per frequency (246 MB at 640 x 480 x 2: far
beyond any cache); a :class:`GlobalWobbleTable` reads one small table (in L1) and one offset per
pixel and frequency. Rays are computed per pixel when the intrinsics have no distortion.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tofeval.camera import Intrinsics
from tofeval.pipeline.corrections import Calibration, GlobalWobbleTable
from tofeval.pipeline.options import PipelineConfig
from tofeval.pipeline.phasor import SPEED_OF_LIGHT_M_PER_S, TWO_PI
from tofeval.pipeline.process import _DEFAULT_CONFIG, _check
from tofeval.pipeline.unwrap import _pair_distance_table, _pair_table, coprime_ratio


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
    threads: int = 1,
) -> FloodDepth:
    """Flood-mode pipeline on one raw frame: every pixel; parameters as :func:`process_spots`.

    The spot-selection options of ``config`` are not used. ``threads``: threads of the kernel
    (default 1: on the shared 2-core machine a second thread did not pay, benchmarks/
    bench_flood_pipeline.py measures both; the runner's workers are processes already). The
    results do not depend on it.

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
    if samples.dtype not in _KERNEL_DTYPES:  # one compiled kernel per dtype: the usual three
        samples = samples.astype(np.float64)  # exact for up to 32-bit integers, float16, bool
    amplitude = np.empty((n_freq, n_px))
    phase = np.empty((n_freq, n_px))
    radial = np.empty(n_px)
    residual = np.empty(n_px)
    valid = np.empty(n_px, dtype=bool)
    xyz = np.empty((n_px, 3))
    args = (
        samples,
        *_wobble_args(calibration, n_freq),
        *_temperature_args(calibration, freqs, temperature_c, n_px),
        *_unwrap_args(freqs, config),
        *_geometry_args(intrinsics, e),
        float(config.amplitude_threshold_dn),
        np.nan if config.max_unwrap_residual_m is None else float(config.max_unwrap_residual_m),
        _full_scale(full_scale_dn, config, samples.dtype),
        amplitude,
        phase,
        radial,
        residual,
        valid,
        xyz,
    )
    from tofeval.pipeline.flood_kernel import flood_kernel  # numba: imported when first used

    flood_kernel(*args, threads=threads)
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


_KERNEL_DTYPES = (np.dtype(np.uint16), np.dtype(np.float32), np.dtype(np.float64))
_NO_F32 = np.zeros((1, 1), dtype=np.float32)
_NO_F64 = np.zeros(1)
_NO_RAYS = np.zeros((1, 3))
_NO_OFFSETS = np.zeros((2, 1))


def _wobble_args(calibration: Calibration | None, n_freq: int) -> tuple:
    """``wob_kind, wob_table, wob_stride, wob_nodes, wob_linear, wob_offset`` of the kernel."""
    wob = None if calibration is None else calibration.wobble
    if wob is None:
        return 0, _NO_F32, 0, 4, False, _NO_F32
    linear = wob.interpolation == "linear"
    if isinstance(wob, GlobalWobbleTable):
        return 2, wob._padded, 0, wob.n_nodes, linear, wob._offset_flat
    return 1, wob._padded, wob.n_nodes + 4, wob.n_nodes, linear, _NO_F32


def _temperature_args(calibration, freqs, temperature_c, n_px: int) -> tuple:
    """``temp_kind, temp_off, temp_k, temp_dt, four_pi_f`` of the kernel (the operations of
    :meth:`TemperatureModel._phase_offset_flat`)."""
    four_pi_f = np.array([4.0 * np.pi * f for f in freqs])
    model = None if calibration is None else calibration.temperature
    if model is None:
        return 0, _NO_F64, _NO_F64, 0.0, four_pi_f
    k = model.k_t_m_per_c
    dt = float(temperature_c) - model.t_ref_c
    if np.ndim(k) == 2:
        return 2, _NO_F64, np.ascontiguousarray(k, dtype=np.float64).reshape(n_px), dt, four_pi_f
    off = np.array([model._phase_offset_flat(f, temperature_c, slice(None)) for f in freqs])
    return 1, off, _NO_F64, dt, four_pi_f


def _unwrap_args(freqs, config: PipelineConfig) -> tuple:
    """``one_freq_scale, n1, n2, c_min, offsets, r1_2pi, r2_2pi, combine, f1sq, f2sq``."""
    if len(freqs) == 1:
        return (SPEED_OF_LIGHT_M_PER_S / (4.0 * np.pi * freqs[0]), 1, 1, 0, _NO_OFFSETS,
                0.0, 0.0, 0, 0.0, 0.0)  # fmt: skip
    f1, f2 = freqs
    n1, n2 = coprime_ratio(f1, f2)
    r1 = SPEED_OF_LIGHT_M_PER_S / (2.0 * f1)
    r2 = SPEED_OF_LIGHT_M_PER_S / (2.0 * f2)
    c_min = _pair_table(n1, n2)[0]
    offsets = np.stack(_pair_distance_table(n1, n2, r1, r2))
    if config.unwrap_combine == "high":
        combine = 0 if f1 >= f2 else 1
    else:
        combine = 2
    return (0.0, n1, n2, c_min, offsets, r1 / TWO_PI, r2 / TWO_PI, combine, f1**2, f2**2)


def _geometry_args(intrinsics: Intrinsics, e: NDArray) -> tuple:
    """``e0, e1, e2, ee, has_e, rays_kind, rays, fx, fy, cx, cy, width`` of the kernel: rays
    computed per pixel without distortion (the formula of ``Intrinsics.rays_at``), else read."""
    ee = float(e @ e)
    if intrinsics.has_distortion:
        rays_kind, rays = 1, intrinsics.pixel_rays.reshape(-1, 3)
    else:
        rays_kind, rays = 0, _NO_RAYS
    k = intrinsics
    return (float(e[0]), float(e[1]), float(e[2]), ee, ee != 0.0, rays_kind, rays,
            float(k.fx), float(k.fy), float(k.cx), float(k.cy), int(k.width))  # fmt: skip


def _full_scale(full_scale_dn: float | None, config: PipelineConfig, dtype: np.dtype) -> float:
    """The saturation level as the kernel compares it (NaN: no test). Float samples compare
    with the level rounded to their dtype, as numpy does with a Python float."""
    if full_scale_dn is None or not config.reject_saturated:
        return np.nan
    if dtype.kind == "f":
        return float(dtype.type(full_scale_dn))
    return float(full_scale_dn)




__all__ = ["FloodDepth", "process_flood"]
