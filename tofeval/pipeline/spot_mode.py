"""Raw frame to points: the two orchestrators, one per illumination mode, on ONE raw frame.

Order (both modes): amplitude -> (spots) spot selection -> phase per frequency at the spot pixels
(spots) or every pixel (flood) -> wobble correction with the pixel's own table -> temperature
correction and the fitted delays (in each frequency's phase: :mod:`tofeval.pipeline.delays`)
-> dual-frequency unwrapping (one frequency: the wrapped
distance) -> light path ``L = 2 d`` -> range ``t`` along the pixel's (or the spot's sub-pixel)
ray from the exact bistatic geometry ``|x - e| + |x| = L`` -> ``xyz = t * ray``.

A point is valid when its amplitude reaches ``amplitude_threshold_dn`` at every frequency, no raw
sample it uses is saturated (``reject_saturated`` with ``full_scale_dn`` given), the two
frequencies agree within ``max_unwrap_residual_m`` (if set), its calibration entries exist and the
range is finite and positive.

Speed: the spot mode finds its spots in one pass over the raw rows of the spot-finding
frequency (:mod:`tofeval.pipeline.spot_kernel`: amplitude image, Gaussian, maximum filter and
threshold, bit for bit the OpenCV path, which stays for the frames the kernel does not cover),
reads the spot pixels' samples in one gather
(:func:`~tofeval.pipeline.spot_kernel.peak_phasors`) and turns them into points in fused numba
kernels (:mod:`tofeval.pipeline.spot_points_kernel`: border, sub-pixel position, phase,
corrections, unwrapping, rays, range, validity; the numpy path stays for
``spot_phasor='sum3x3'``). The flood mode lives in :mod:`tofeval.pipeline.flood_mode`. Everything is
computed in float64 except the per-pixel wobble table's cubic (float32, like the table: about
1e-7 of the table's magnitude, 1e-9 m) and the spot-finding image (float32). No BLAS call (its
threads spin for milliseconds on a busy machine).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tofeval.camera import Intrinsics, bistatic_t, spot_light_origin
from tofeval.config import PipelineConfig
from tofeval.errors import InputError
from tofeval.pipeline.corrections import Calibration, GlobalWobbleTable, WobbleTable
from tofeval.pipeline.delays import (
    check_frequencies,
    condition_value,
    delay_plan,
    needed_conditions,
)
from tofeval.pipeline.phasor import (
    SPEED_OF_LIGHT_M_PER_S,
    TWO_PI,
    amplitude_from_iq,
    amplitude_image,
    phase_to_distance_m,
    wrap_atan2,
    wrap_phase,
)
from tofeval.pipeline.spot_kernel import peak_phasors, spot_candidates
from tofeval.pipeline.spot_points_kernel import (
    SUBPIXEL_GAUSSIAN,
    SUBPIXEL_GIVEN,
    SUBPIXEL_NONE,
    spot_points_fused,
    spot_positions,
)
from tofeval.pipeline.spots import (
    candidate_pixels,
    one_per_plateau,
    spot_phasor,
    spot_saturated,
    spots_from_candidates,
)
from tofeval.pipeline.unwrap import (
    coprime_ratio,
    pair_distance_table,
    pair_table,
    unwrap_wrapped,
)

DEFAULT_CONFIG = PipelineConfig()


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
        Sub-pixel spot position (column, row).
    row, col : ndarray of int, shape (N,)
        Representative pixel.
    amplitude_dn : ndarray of shape (n_freq, N)
        Amplitude of the phasor used (``spot_phasor`` mode: peak pixel or 3 x 3 sum).
    phase_rad : ndarray of shape (n_freq, N)
        Corrected (wobble, temperature) wrapped phase.
    valid : ndarray of bool, shape (N,)
    unwrap_residual_m : ndarray of shape (N,)
        ``d1 - d2`` of the unwrapped pair; NaN with one frequency.
    ray_u, ray_v : ndarray of shape (N,)
        The ray's pixel coordinates: where on the image the surface point lies whose light the
        phasor measured (:func:`tofeval.camera.spot_light_origin`, docs/physics.md section 5.1);
        ``u, v`` when not given.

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
    ray_u: NDArray[np.float64] | None = None
    ray_v: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        if self.ray_u is None:
            object.__setattr__(self, "ray_u", self.u)
        if self.ray_v is None:
            object.__setattr__(self, "ray_v", self.v)

    def __len__(self) -> int:
        return len(self.row)

    def to_open3d(self):  # -> open3d.geometry.PointCloud (lazy import keeps the core light)
        """The valid points as an ``open3d.geometry.PointCloud``."""
        import open3d as o3d

        return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.xyz[self.valid]))

    def to_frame(self):  # -> pandas.DataFrame
        """One row per spot: position, point, range, validity, and per-frequency amplitude/phase.

        Columns ``u, v, ray_u, ray_v, row, col, x_m, y_m, z_m, radial_m, valid,
        unwrap_residual_m``, then
        ``amplitude_dn_<k>`` and ``phase_rad_<k>`` for frequency index ``k``.
        """
        import pandas as pd

        cols = {
            "u": self.u,
            "v": self.v,
            "ray_u": self.ray_u,
            "ray_v": self.ray_v,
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


def check_frame_inputs(
    raw: ArrayLike,
    intrinsics: Intrinsics,
    frequencies_hz: Sequence[float] | ArrayLike,
    emitter_offset_m: ArrayLike,
    calibration: Calibration | None,
    temperature_c: float | None,
    conditions: Mapping[str, Any] | None = None,
) -> tuple[np.ndarray, tuple[float, ...], NDArray[np.float64]]:
    # (plain Python where the input allows: a numpy call costs microseconds per frame)
    if isinstance(frequencies_hz, (tuple, list)) and all(
        isinstance(f, (int, float)) for f in frequencies_hz
    ):
        freqs = tuple(float(f) for f in frequencies_hz)
    else:
        freqs = tuple(
            float(f) for f in np.atleast_1d(np.asarray(frequencies_hz, dtype=np.float64))
        )
    if len(freqs) == 0 or not all(math.isfinite(f) and f > 0 for f in freqs):
        raise InputError(
            "frequencies_hz", None, f"{list(freqs)} is not one or more positive frequencies"
        )
    if len(freqs) >= 3 and calibration is not None:
        raise InputError("calibration", None, f"a frame of {len(freqs)} frequencies: tofeval's "
                         "calibration files describe one- or two-frequency cameras")
    raw = np.asarray(raw)
    h, w = intrinsics.shape
    if raw.ndim != 4 or raw.shape != (len(freqs), 4, h, w):
        msg = f"{raw.shape} is not (n_freq={len(freqs)}, 4, H={h}, W={w})"
        raise InputError("raw", "shape", msg)
    e = np.asarray(emitter_offset_m, dtype=np.float64)
    if e.shape != (3,) or not all(math.isfinite(x) for x in e.tolist()):
        raise InputError("emitter_offset_m", None, f"{e.tolist()} is not a finite (x, y, z) in m")
    if calibration is not None and calibration.wobble is not None:
        wob = calibration.wobble
        if len(wob.frequencies_hz) != len(freqs) or not all(
            abs(a - b) <= 1e-9 * abs(b) for a, b in zip(wob.frequencies_hz, freqs, strict=True)
        ):  # np.allclose(rtol=1e-9, atol=0), 20x cheaper
            msg = f"wobble tables for {list(wob.frequencies_hz)} Hz, frame at {list(freqs)} Hz"
            raise InputError("calibration", "wobble.frequencies_hz", msg)
        if wob.shape != (h, w):
            raise InputError(
                "calibration", "wobble.shape", f"{wob.shape} is not the sensor's {(h, w)}"
            )
    if calibration is not None and calibration.temperature is not None:
        if temperature_c is None or not (
            math.isfinite(temperature_c)
            if isinstance(temperature_c, int | float)
            else np.isfinite(temperature_c)
        ):
            msg = "the calibration has a temperature model: give the module temperature_c"
            raise InputError("temperature_c", None, msg)
        k = calibration.temperature.k_t_m_per_c  # a float or an (H, W) array
        if isinstance(k, np.ndarray) and k.ndim == 2 and k.shape != (h, w):
            msg = f"per-pixel coefficient shape {np.shape(k)} is not the sensor's {(h, w)}"
            raise InputError("calibration", "temperature.k_t_m_per_c", msg)
    if calibration is not None and calibration.camera is not None:
        wrong = calibration.camera.mismatch(intrinsics, freqs)
        if wrong is not None:
            raise InputError("calibration", *wrong)
    if calibration is not None and calibration.delays:
        check_frequencies(calibration.delays, freqs)
        conds = with_temperature(conditions, temperature_c)
        for name, correction in needed_conditions(calibration.delays).items():
            condition_value(conds, name, correction)
    return raw, freqs, e


def with_temperature(conditions: Mapping[str, Any] | None,
                     temperature_c: float | None) -> Mapping[str, Any] | None:
    """The frame's conditions with ``temperature_c`` (when given) as its ``temperature_c``."""
    if temperature_c is None:
        return conditions
    return {**(conditions or {}), "temperature_c": temperature_c}


def _correct_phases(
    phase: NDArray[np.float64],
    freqs: tuple[float, ...],
    calibration: Calibration | None,
    temperature_c: float | None,
    pixels: slice | NDArray[np.intp],
    *,
    may_be_nan: bool = True,
    conditions: Mapping[str, Any] | None = None,
    amplitude: NDArray[np.float64] | None = None,
    shape: tuple[int, int] | None = None,
) -> NDArray[np.float64]:
    """In place: wobble (at the measured phase, the pixel's own table), then temperature, then
    the fitted delays (``calibration.delays``: of the frame's ``conditions``, of the points'
    ``amplitude`` ``(n_freq, M)``, pixel maps of a sensor of ``shape``).

    ``phase`` is ``(n_freq, M)`` in ``[0, 2 pi)`` or NaN, at the raster pixels ``pixels`` (a
    slice or an index array). Wrapped once at the end: ``wrap(phi - e(phi) - drift)``.
    """
    if calibration is None or (calibration.wobble is None and calibration.temperature is None
                               and not calibration.delays):
        return phase
    if calibration.wobble is not None:
        clean = phase
        if may_be_nan:
            bad = np.isnan(phase)
            if bad.any():
                clean = np.where(bad, 0.0, phase)
        phase -= calibration.wobble.error_flat(clean, None, pixels)
    if calibration.temperature is not None:
        for k, f in enumerate(freqs):
            phase[k] -= calibration.temperature.phase_offset_flat(f, temperature_c, pixels)
    if calibration.delays:
        plan = delay_plan(calibration, calibration.delays, freqs, shape)
        phase -= plan.scalar_rad(with_temperature(conditions, temperature_c))[:, None]
        point = plan.point_rad(pixels, amplitude)
        if point is not None:
            phase -= point
    phase[...] = wrap_phase(phase)
    return phase


def _distances(
    phase: NDArray[np.float64],
    amplitude: NDArray[np.float64],
    freqs: tuple[float, ...],
    config: PipelineConfig,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Distance (half path) and unwrap residual of phases in ``[0, 2 pi)``; NaN residual with one
    frequency."""
    if len(freqs) == 1:
        d = phase_to_distance_m(phase[0], freqs[0])
        return d, np.full(d.shape, np.nan)
    if len(freqs) >= 3:
        from tofeval.pipeline.multi_frequency import unwrap_multi_frequency

        f = np.asarray(freqs, dtype=np.float64)
        un = unwrap_multi_frequency(phase, freqs, weights=(amplitude * f[:, None]) ** 2,
                                    combine=config.unwrap_combine)
        return un.distance_m, un.residual_m
    weights = (None, None)
    if config.unwrap_combine == "weighted":
        weights = (amplitude[0] ** 2 * freqs[0] ** 2, amplitude[1] ** 2 * freqs[1] ** 2)
    d, residual, _ = unwrap_wrapped(
        phase[0],
        phase[1],
        freqs[0],
        freqs[1],
        coprime_ratio(freqs[0], freqs[1]),
        config.unwrap_combine,
        *weights,
    )
    return d, residual


def _validity(
    amplitude: NDArray,
    residual: NDArray,
    radial: NDArray,
    saturated: NDArray | None,
    config: PipelineConfig,
) -> NDArray[np.bool_]:
    with np.errstate(invalid="ignore"):
        valid = amplitude[0] >= config.amplitude_threshold_dn
        for a in amplitude[1:]:
            valid &= a >= config.amplitude_threshold_dn
        valid &= np.isfinite(radial)
        valid &= radial > 0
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
    config: PipelineConfig = DEFAULT_CONFIG,
    full_scale_dn: float | None = None,
    threads: int = 1,
    conditions: Mapping[str, Any] | None = None,
    psf_sigma_px: float = 0.0,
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
    threads : int, optional
        Threads of the spot-finding kernel (bands of rows run from a small thread pool); the
        default 1 runs in the calling thread, and the per-spot steps always do (positions,
        numpy's logs, the per-spot kernel). More threads pay only when cores are free: on a
        loaded machine a band waits for a descheduled thread, and a runner's worker processes
        already fill the cores (figures in benchmarks/README.md). Results do not depend on it.
    conditions : mapping, optional
        The frame's conditions (captures.csv names: ``integration_time_us``, ...), read by the
        calibration's fitted delays that are functions of them; ``temperature_c`` wins over
        its ``temperature_c``.
    psf_sigma_px : float, optional
        Gaussian sigma (px) of the lens blur (0: a sharp lens). Each spot's range lies along the
        ray to the surface point its phasor's light came from (:func:`surface_rays`).

    Returns
    -------
    SpotCloud

    Notes
    -----
    Spots are found on the float32 amplitude image (of the highest frequency, or the sum over
    frequencies, per ``config.spot_amplitude``); phases are computed in float64 at the spot
    pixels only. Validity uses the peak pixel's amplitude at each frequency.
    """
    raw, freqs, e = check_frame_inputs(
        raw, intrinsics, frequencies_hz, emitter_offset_m, calibration, temperature_c, conditions
    )
    if isinstance(threads, bool) or not isinstance(threads, int | np.integer) or threads < 1:
        raise InputError("threads", None, f"{threads!r} is not a positive integer")
    if config.spot_amplitude == "highest_frequency":
        spot_freqs = (freqs.index(max(freqs)),)  # the first maximum, as np.argmax
    else:
        spot_freqs = tuple(range(len(freqs)))
    if full_scale_dn is not None:  # one compiled kernel for 4095 and 4095.0 (the same test)
        full_scale_dn = float(full_scale_dn)
    check_saturation = config.reject_saturated and full_scale_dn is not None
    amp_img, flat, cand, touch, records = _find_candidates(
        raw, spot_freqs, config, threads, gather=config.spot_phasor == "peak",
        full_scale_dn=full_scale_dn if check_saturation else None,
    )  # fmt: skip
    args = (raw, amp_img, flat, cand, touch, intrinsics, freqs, e, calibration, temperature_c,
            config, full_scale_dn)  # fmt: skip
    # the fused kernels unwrap one or two frequencies; more: the numpy path
    cloud = None if len(freqs) >= 3 else _fused_spot_cloud(*args, records=records,
                                                           conditions=conditions)
    if cloud is None:
        cloud = _numpy_spot_cloud(*args, conditions=conditions)
    return surface_rays(cloud, amp_img, intrinsics, e, psf_sigma_px=psf_sigma_px,
                        half_width_px=0.5 if config.spot_phasor == "peak" else 1.5)


def surface_rays(cloud: SpotCloud, amplitude: NDArray, intrinsics: Intrinsics,
                 emitter_offset_m: NDArray[np.float64], *, psf_sigma_px: float,
                 half_width_px: float = 0.5) -> SpotCloud:
    """``cloud`` with each range moved onto the ray of the surface point its phasor saw.

    The phasor of a spot's representative pixel (or of its 3 x 3 window: ``half_width_px``
    1.5) measures the path of the surface point imaged at
    :func:`tofeval.camera.spot_light_origin`, not of the spot's centre (docs/physics.md
    section 5.1). The spots' image sigma ``s`` is the frame's median over its valid spots of the
    log-parabola's ``-1 / curvature - 1/12`` (both axes); the footprint's share
    ``w = 1 - psf^2 / s^2``. One width per frame: a footprint that grows across the field or
    stretches on a tilted surface (a few percent in the tests) is taken at its median. The
    measured path stays; only the ray (and so the range along it and the point) changes.
    Without a spot whose width can be read, the rays stay those of ``u, v``.
    """
    if len(cloud) == 0:
        return cloud
    ray_u, ray_v = surface_ray_coords(amplitude, cloud.u, cloud.v, cloud.row, cloud.col,
                                      cloud.valid, psf_sigma_px=psf_sigma_px,
                                      half_width_px=half_width_px)
    if ray_u is cloud.u:
        return cloud
    e = np.asarray(emitter_offset_m, dtype=np.float64)
    # with distortion, rays from the cached pixel-centre rays (< 1e-7 rad; the iterative
    # undistortion of every spot would cost ~3 us each)
    rays = (intrinsics.rays_interpolated(ray_u, ray_v) if _has_distortion(intrinsics)
            else _rays(intrinsics, ray_u, ray_v))
    ee = float(e @ e)
    if ee:
        xyz = cloud.xyz  # its path |x - e| + |x| is the measured one
        path = np.linalg.norm(xyz - e, axis=1) + cloud.radial_m
        radial = bistatic_t(path, _dot3(rays, e), ee)
    else:
        radial = cloud.radial_m
    return dataclasses.replace(cloud, xyz=radial[:, None] * rays, radial_m=radial,
                               ray_u=ray_u, ray_v=ray_v)


def surface_ray_coords(amplitude: NDArray, u: NDArray, v: NDArray, rows: NDArray,
                       cols: NDArray, use: NDArray[np.bool_], *, psf_sigma_px: float,
                       half_width_px: float = 0.5) -> tuple[NDArray, NDArray]:
    """``(ray_u, ray_v)``: where on the image the surface points lie whose light the spots'
    phasors measured (:func:`surface_rays`); ``(u, v)`` themselves when no spot's width can be
    read."""
    s2 = spot_image_variance_px2(amplitude, rows, cols, use)
    if not math.isfinite(s2) or s2 <= 0:
        return u, v
    sigma = math.sqrt(s2)
    weight = max(0.0, 1.0 - float(psf_sigma_px) ** 2 / s2)
    n = len(u)
    both = spot_light_origin(np.concatenate([u, v]), np.concatenate([cols, rows]), sigma,
                             weight, half_width_px)  # one call for both axes
    return both[:n], both[n:]


#: spots read for a frame's spot width (:func:`spot_image_variance_px2`)
MAX_WIDTH_SPOTS = 512


def spot_image_variance_px2(amplitude: NDArray, rows: NDArray, cols: NDArray,
                            use: NDArray[np.bool_]) -> float:
    """The median image variance ``s^2`` (px^2) of the spots at ``rows, cols`` where ``use``.

    From the 3-point log-parabola of the amplitude image on each axis: a pixel-integrated
    Gaussian of sigma s has ``-1 / curvature = s^2 + 1/12`` (within 0.007 px^2 for s in
    0.6-2 px). Spots at the image edge, with a non-positive neighbour or a flat top (clipped)
    are left out; NaN when none is left. Of more than ``MAX_WIDTH_SPOTS`` spots, that many
    evenly spaced in raster order are read (the median of 2 x 512 widths is within ~2 % of
    all of them: more would cost time, not accuracy).
    """
    h, w = amplitude.shape
    rows = np.asarray(rows, dtype=np.intp)
    cols = np.asarray(cols, dtype=np.intp)
    keep = np.asarray(use, dtype=bool) & (rows >= 1) & (rows <= h - 2) & (cols >= 1) \
        & (cols <= w - 2)
    idx = np.flatnonzero(keep)
    if len(idx) > MAX_WIDTH_SPOTS:
        idx = idx[np.linspace(0, len(idx) - 1, MAX_WIDTH_SPOTS).astype(np.intp)]
    r, c = rows[idx], cols[idx]
    if len(r) == 0:
        return float("nan")
    a = np.asarray(amplitude)
    # the five samples of each spot, then float64 (not the whole image)
    centre = a[r, c].astype(np.float64)
    out = []
    for lo, hi in ((a[r, c - 1], a[r, c + 1]), (a[r - 1, c], a[r + 1, c])):
        lo, hi = lo.astype(np.float64), hi.astype(np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            curv = np.log(lo) - 2.0 * np.log(centre) + np.log(hi)
            s2 = -1.0 / curv - 1.0 / 12.0
        ok = (lo > 0) & (hi > 0) & (centre > 0) & np.isfinite(curv) & (curv < 0)
        out.append(s2[ok])
    both = np.concatenate(out)
    return float(np.median(both)) if len(both) else float("nan")


def _subpixel_options(config: PipelineConfig) -> dict:
    return dict(
        border_px=config.border_px,
        subpixel=config.subpixel,
        centroid_radius_px=config.centroid_radius_px,
    )


def _numpy_spot_cloud(
    raw, amp_img, flat, cand, touch, intrinsics, freqs, e, calibration, temperature_c, config,
    full_scale_dn, *, conditions=None,
) -> SpotCloud:  # fmt: skip
    """The spots' points by numpy, a few calls per step on arrays of all the spots: the path of
    the configurations :func:`_fused_spot_cloud` does not cover (``spot_phasor='sum3x3'``)."""
    spots = spots_from_candidates(amp_img, flat, cand, touch=touch, **_subpixel_options(config))
    rows, cols = spots.rows, spots.cols
    w = raw.shape[-1]
    flat = rows * w + cols
    check_saturation = config.reject_saturated and full_scale_dn is not None
    peak_check = check_saturation and config.spot_phasor == "peak"
    i, q, peak_amplitude, saturated = _gather(raw, flat, full_scale_dn if peak_check else None)
    amplitude = peak_amplitude
    if config.spot_phasor != "peak":
        z = spot_phasor(raw, rows, cols, mode=config.spot_phasor)
        i, q = z.real, z.imag
        amplitude = amplitude_from_iq(i, q)
        if check_saturation:
            saturated = spot_saturated(
                raw, rows, cols, full_scale_dn=full_scale_dn, mode=config.spot_phasor
            )
    phase = _correct_phases(wrap_atan2(np.arctan2(q, i)), freqs, calibration, temperature_c, flat,
                            conditions=conditions, amplitude=amplitude, shape=raw.shape[-2:])
    d, residual = _distances(phase, amplitude, freqs, config)
    rays = _rays(intrinsics, spots.u, spots.v)
    radial = bistatic_t(2.0 * d, _dot3(rays, e), float(e @ e)) if float(e @ e) else d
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


def _gather(
    raw: np.ndarray, flat: NDArray[np.intp], full_scale_dn: float | None
) -> tuple[NDArray, NDArray, NDArray, NDArray | None]:
    """``I, Q``, amplitude ``(n_freq, N)`` and saturation ``(N,)`` (None without
    ``full_scale_dn``) of the pixels ``flat``: one numba pass over their samples, numpy for a
    frame it cannot read (strided, non-native byte order)."""
    peak = peak_phasors(raw, flat, full_scale_dn=full_scale_dn)
    if peak is not None:
        return peak
    rows, cols = np.divmod(flat, raw.shape[-1])
    samples = raw[:, :, rows, cols]
    i = np.subtract(samples[:, 0], samples[:, 2], dtype=np.float64)
    q = np.subtract(samples[:, 1], samples[:, 3], dtype=np.float64)
    saturated = None
    if full_scale_dn is not None:
        saturated = np.any(samples >= full_scale_dn, axis=(0, 1))
    return i, q, amplitude_from_iq(i, q), saturated


def _records(raw: np.ndarray, flat: NDArray[np.intp], full_scale_dn: float | None) -> NDArray:
    """The phasor records ``(N, 3 n_freq + 1)`` of :func:`spot_kernel._gather_record` at the
    pixels ``flat``, from :func:`_gather`."""
    i, q, amplitude, saturated = _gather(raw, flat, full_scale_dn)
    n3 = 3 * raw.shape[0]
    rec = np.empty((len(flat), n3 + 1))
    rec[:, 0:n3:3] = i.T
    rec[:, 1:n3:3] = q.T
    rec[:, 2:n3:3] = amplitude.T
    rec[:, n3] = 0.0 if saturated is None else saturated
    return rec


def _placeholder(shape, dtype=np.float64) -> np.ndarray:
    a = np.zeros(shape, dtype=dtype)
    a.setflags(write=False)
    return a


# arguments of the kernel that a configuration does not use (read-only like the tables they
# stand for: one numba type whatever the configuration)
_NO_F64 = _placeholder(1)
_NO_RAYS = _placeholder((1, 3))
_NO_F32 = _placeholder((1, 1), np.float32)
_NO_OFFSETS = _placeholder((2, 1))


def _readonly(a: np.ndarray) -> np.ndarray:
    """``a`` as a read-only C-contiguous array (a view when it can): every table argument of
    the kernel then has the same numba type, whatever its origin (one compiled kernel)."""
    a = np.ascontiguousarray(a)
    if a.flags.writeable:
        a = a.view()
        a.setflags(write=False)
    return a


def _fused_spot_cloud(
    raw, amp_img, flat, cand, touch, intrinsics, freqs, e, calibration, temperature_c, config,
    full_scale_dn, *, records=None, conditions=None,
) -> SpotCloud | None:  # fmt: skip
    """The spots' points by the fused per-spot kernels
    (:mod:`tofeval.pipeline.spot_points_kernel`), or None for a configuration they do not cover
    (``spot_phasor`` other than 'peak', a wobble correction of another type). ``records``: the
    phasor records of the candidates ``flat`` gathered by the spot kernel (None: gathered
    here)."""
    wob = None if calibration is None else calibration.wobble
    if config.spot_phasor != "peak" or not (
        wob is None or isinstance(wob, WobbleTable | GlobalWobbleTable)
    ):
        return None
    n_freq, _, h, w = raw.shape
    rays = _NO_RAYS
    u_in = v_in = _NO_F64
    border = config.border_px
    distortion = _has_distortion(intrinsics)
    if config.subpixel == "centroid" or distortion:
        # positions (and undistorted rays) by numpy, then the kernel from the positions on
        spots = spots_from_candidates(amp_img, flat, cand, touch=touch,
                                       **_subpixel_options(config))  # fmt: skip
        pixels = spots.rows * w + spots.cols
        u_in, v_in, border, subpixel = spots.u, spots.v, 0, SUBPIXEL_GIVEN
        if distortion:
            rays = np.ascontiguousarray(intrinsics.rays_at(u_in, v_in).reshape(-1, 3))
    else:
        pixels = flat
        if touch is not False:  # plateaus to merge (or not tested: the OpenCV path)
            rows, cols = one_per_plateau(flat, cand, amp_img, touch=touch)
            pixels = rows * w + cols
        subpixel = SUBPIXEL_GAUSSIAN if config.subpixel == "gaussian" else SUBPIXEL_NONE
    pixels = np.ascontiguousarray(pixels, dtype=np.intp)
    n_all = len(pixels)
    rows = np.empty(n_all, dtype=np.intp)
    cols = np.empty(n_all, dtype=np.intp)
    kept = np.empty(n_all, dtype=np.intp)
    index = np.empty(n_all, dtype=np.intp)
    gaussian = subpixel == SUBPIXEL_GAUSSIAN
    vals = np.empty((5, n_all if gaussian else 1))
    n = spot_positions(amp_img, pixels, int(border), gaussian, rows, cols, kept, index, vals)
    if n < n_all:  # spots outside the border (views: no copies)
        rows, cols, kept, index = rows[:n], cols[:n], kept[:n], index[:n]
    logs = vals
    if gaussian:  # numpy's logs, as spots._log_parabola takes them (the kernel reads [:, :n])
        with np.errstate(divide="ignore", invalid="ignore"):
            logs = np.log(vals)
    check = config.reject_saturated and full_scale_dn is not None
    record_pixels = flat  # the raster pixel of each record
    if records is None:  # (the OpenCV path, or a frame the spot kernel cannot read)
        records = _records(raw, kept, full_scale_dn if check else None)
        index = np.arange(n, dtype=np.intp)
        record_pixels = kept
    elif pixels is not flat:  # merged plateaus, or positions by numpy: entries of flat
        index = np.searchsorted(flat, pixels)[index]
    index = np.ascontiguousarray(index, dtype=np.intp)
    if wob is None:
        wob_args = (0, _NO_F32, 0, 4, False, _NO_F32)
    elif isinstance(wob, GlobalWobbleTable):
        wob_args = (2, wob.padded_nodes, 0, wob.n_nodes, wob.interpolation == "linear",
                    wob.offset_flat)  # fmt: skip
    else:
        wob_args = (1, wob.padded_nodes, wob.n_nodes + 4, wob.n_nodes,
                    wob.interpolation == "linear", _NO_F32)  # fmt: skip
    temp_kind, temp_off, temp_k, temp_dt = _temperature_kernel_args(
        calibration, freqs, temperature_c, h * w
    )
    if calibration is not None and calibration.delays:
        temp_kind, temp_off, temp_k, temp_dt = _delay_kernel_args(
            calibration, freqs, temperature_c, conditions, records, record_pixels, (h, w))
    ee = _squared_norm(tuple(e.tolist()))
    out = dict(
        u=np.empty(n),
        v=np.empty(n),
        amplitude=np.empty((n_freq, n)),
        phase=np.empty((n_freq, n)),
        radial=np.empty(n),
        residual=np.empty(n),
        valid=np.empty(n, dtype=np.bool_),
        xyz=np.empty((n, 3)),
    )
    spot_points_fused(
        h, w, rows, cols, kept, n, subpixel, vals, logs, _readonly(u_in), _readonly(v_in),
        records, index, check,
        wob_args[0], _readonly(wob_args[1]), *wob_args[2:5], _readonly(wob_args[5]),
        temp_kind, temp_off, _readonly(temp_k), temp_dt, _four_pi_f(freqs),
        *_unwrap_kernel_args(freqs, config.unwrap_combine),
        float(e[0]), float(e[1]), float(e[2]), ee, ee != 0.0,
        0 if rays is _NO_RAYS else 1, _readonly(rays),
        float(intrinsics.fx), float(intrinsics.fy), float(intrinsics.cx), float(intrinsics.cy),
        float(config.amplitude_threshold_dn),
        np.nan if config.max_unwrap_residual_m is None else float(config.max_unwrap_residual_m),
        *out.values(),
    )  # fmt: skip
    return SpotCloud(
        xyz=out["xyz"],
        radial_m=out["radial"],
        u=out["u"],
        v=out["v"],
        row=rows,
        col=cols,
        amplitude_dn=out["amplitude"],
        phase_rad=out["phase"],
        valid=out["valid"],
        unwrap_residual_m=out["residual"],
    )


@lru_cache(maxsize=16)
def _squared_norm(e: tuple[float, float, float]) -> float:
    """``float(e @ e)`` as :func:`_numpy_spot_cloud` computes it (numpy's dot), cached."""
    a = np.array(e)
    return float(a @ a)


def _temperature_kernel_args(calibration, freqs, temperature_c, n_px: int) -> tuple:
    """``temp_kind, temp_off, temp_k, temp_dt`` of the kernel: the operations of
    :meth:`TemperatureModel.phase_offset_flat` (kind 1: a global coefficient, the phase offset
    per frequency; kind 2: per pixel, ``k_T`` and ``T - T_ref``)."""
    model = None if calibration is None else calibration.temperature
    if model is None:
        return 0, _NO_F64, _NO_F64, 0.0
    k = model.k_t_m_per_c
    dt = float(temperature_c) - model.t_ref_c
    if isinstance(k, np.ndarray):  # (H, W): TemperatureModel keeps a float or a 2-D array
        return 2, _NO_F64, np.ascontiguousarray(k, dtype=np.float64).reshape(n_px), dt
    # TemperatureModel.phase_offset_flat of a global k: the same Python float operations
    off = np.array([4.0 * np.pi * f * (k * dt) / SPEED_OF_LIGHT_M_PER_S for f in freqs])
    off.setflags(write=False)
    return 1, off, _NO_F64, dt


def _delay_kernel_args(calibration, freqs, temperature_c, conditions, records, record_pixels,
                       shape) -> tuple:
    """``temp_kind, temp_off, temp_k, temp_dt`` of the kernel with the calibration's fitted
    delays: kind 3, the frame's phase offset per frequency (the corrections of its conditions,
    a global temperature coefficient) and one per record and frequency (pixel maps and a
    per-pixel temperature coefficient read at the record's pixel, amplitude corrections at
    its amplitude), ``(n_freq * n_records,)`` frequency by frequency."""
    plan = delay_plan(calibration, calibration.delays, freqs, shape)
    n_freq = len(freqs)
    off = plan.scalar_rad(with_temperature(conditions, temperature_c))
    pix = np.asarray(record_pixels, dtype=np.intp)
    amp = records[:, 2:3 * n_freq:3].T if plan.amplitude else None
    per = plan.point_rad(pix, amp)
    per = np.zeros((n_freq, len(pix))) if per is None else per
    model = calibration.temperature
    if model is not None:
        k = model.k_t_m_per_c
        dt = float(temperature_c) - model.t_ref_c
        for j, f in enumerate(freqs):
            if isinstance(k, np.ndarray):
                per[j] += 4.0 * np.pi * f * (k.reshape(-1)[pix] * dt) / SPEED_OF_LIGHT_M_PER_S
            else:
                off[j] += 4.0 * np.pi * f * (k * dt) / SPEED_OF_LIGHT_M_PER_S
    off.setflags(write=False)
    return 3, off, np.ascontiguousarray(per).reshape(-1), 0.0


@lru_cache(maxsize=16)
def _four_pi_f(freqs: tuple[float, ...]) -> NDArray[np.float64]:
    out = np.array([4.0 * np.pi * f for f in freqs])  # as 4.0 * np.pi * f * drift / c rounds
    out.setflags(write=False)
    return out


@lru_cache(maxsize=16)
def _unwrap_kernel_args(freqs: tuple[float, ...], combine: str) -> tuple:
    """``one_freq_scale, n1, n2, c_min, offsets, r1_2pi, r2_2pi, combine, f1sq, f2sq`` of the
    kernel: the constants of :func:`_distances` (``phase_to_distance_m``, ``unwrap_wrapped``)."""
    if len(freqs) == 1:
        scale = SPEED_OF_LIGHT_M_PER_S / (4.0 * np.pi * freqs[0])
        return scale, 1, 1, 0, _NO_OFFSETS, 0.0, 0.0, 0, 0.0, 0.0
    f1, f2 = freqs
    n1, n2 = coprime_ratio(f1, f2)
    r1 = SPEED_OF_LIGHT_M_PER_S / (2.0 * f1)
    r2 = SPEED_OF_LIGHT_M_PER_S / (2.0 * f2)
    offsets = np.stack(pair_distance_table(n1, n2, r1, r2))
    offsets.setflags(write=False)
    kind = (0 if f1 >= f2 else 1) if combine == "high" else 2
    c_min = pair_table(n1, n2)[0]
    return 0.0, n1, n2, c_min, offsets, r1 / TWO_PI, r2 / TWO_PI, kind, f1**2, f2**2


def _find_candidates(
    raw: np.ndarray, spot_freqs: tuple[int, ...], config: PipelineConfig, threads: int, *,
    gather: bool = False, full_scale_dn: float | None = None,
) -> tuple:  # fmt: skip
    """Spot candidates on the sum of the amplitude images of ``spot_freqs``: the one-pass kernel
    of :mod:`tofeval.pipeline.spot_kernel` where it reproduces the OpenCV path bit for bit, else
    ``amplitude_image`` and ``spots.candidate_pixels``.

    Returns ``(amplitude, flat, cand, touch, records)``: the amplitude image (finite), the
    candidates' raster indices (ascending), and either ``touch`` (kernel: whether two
    candidates are 8-neighbours; ``cand`` None) or the candidate mask ``cand`` (OpenCV;
    ``touch`` None); ``records``: with ``gather`` and the kernel, the candidates' phasor
    records (saturation at ``full_scale_dn``), else None.
    """
    found = spot_candidates(
        raw,
        spot_freqs,
        sigma_px=config.gaussian_sigma_px,
        threshold_dn=config.amplitude_threshold_dn,
        window_px=config.max_filter_window_px,
        threads=threads,
        gather=gather,
        full_scale_dn=full_scale_dn,
    )
    if found is not None:
        amp_img, flat, touch, *records = found
        return amp_img, flat, None, touch, records[0] if records else None
    amp_img = amplitude_image(raw[spot_freqs[0]])
    for k in spot_freqs[1:]:
        amp_img += amplitude_image(raw[k])
    amp_img, flat, cand = candidate_pixels(
        amp_img,
        sigma_px=config.gaussian_sigma_px,
        threshold_dn=config.amplitude_threshold_dn,
        window_px=config.max_filter_window_px,
        # no NaN/inf: an integer frame, or a finite maximum (an amplitude image is >= 0)
        finite=raw.dtype.kind in "biu" or bool(np.isfinite(amp_img.max())),
    )
    return amp_img, flat, cand, None, None


def _has_distortion(intrinsics: Intrinsics) -> bool:
    """``intrinsics.has_distortion`` from the coefficients' tuple (20x cheaper than its array)."""
    return any(float(x) != 0.0 for x in intrinsics.distortion)


def _rays(intrinsics: Intrinsics, u: NDArray, v: NDArray) -> NDArray[np.float64]:
    """Unit rays ``(N, 3)`` through ``(u, v)``: :meth:`Intrinsics.rays_at`, 5x faster without
    distortion (same values to 1e-16)."""
    if _has_distortion(intrinsics):
        return intrinsics.rays_at(u, v).reshape(-1, 3)
    x = (u - intrinsics.cx) / intrinsics.fx
    y = (v - intrinsics.cy) / intrinsics.fy
    inv = x * x
    inv += y * y
    inv += 1.0
    np.sqrt(inv, out=inv)
    np.divide(1.0, inv, out=inv)
    rays = np.empty((len(inv), 3))
    np.multiply(x, inv, out=rays[:, 0])
    np.multiply(y, inv, out=rays[:, 1])
    rays[:, 2] = inv
    return rays


def _dot3(rays: NDArray[np.float64], e: NDArray) -> NDArray[np.float64]:
    """``rays @ e`` for rays ``(..., 3)``, element-wise (BLAS threads spin on a busy machine)."""
    out = rays[..., 0] * float(e[0])
    out += rays[..., 1] * float(e[1])
    out += rays[..., 2] * float(e[2])
    return out


__all__ = ["SpotCloud", "process_spots"]
