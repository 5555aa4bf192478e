"""Flood-mode pipeline: every pixel of ONE raw frame to depth (see :mod:`tofeval.pipeline.spot_mode`
for the order of the steps and the validity rules, shared with the spot mode).

Speed: one fused numba kernel (:mod:`tofeval.pipeline.flood_kernel`) does every step
block by block: the raw samples are read once and every result written once, nothing else goes
through memory except the wobble table. A per-pixel :class:`WobbleTable` (246 MB at
640 x 480 x 2: far beyond any cache) is read from a copy in tiles of 16 pixels stored node by
node (:func:`_tiled_tables`): pixels of similar phase share cache lines, about 25 bytes per
pixel and frequency on a smooth scene; a :class:`GlobalWobbleTable` reads one small table (in
L1) and one offset per pixel and frequency (its cells' cubic coefficients are computed once per
table). The bistatic range reads ``r . e`` per pixel, computed once per camera and emitter.
Outputs: the range in float64, the validity, and the amplitude, corrected phase and unwrap
residual images in float32; the points ``xyz`` are formed from the range when asked for
(:class:`FloodDepth`).
"""

from __future__ import annotations

import functools
import math
import weakref
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

from tofeval.camera import Intrinsics
from tofeval.config import PipelineConfig
from tofeval.pipeline.corrections import Calibration, GlobalWobbleTable, WobbleTable
from tofeval.pipeline.delays import delay_plan
from tofeval.pipeline.phasor import SPEED_OF_LIGHT_M_PER_S, TWO_PI
from tofeval.pipeline.spot_mode import DEFAULT_CONFIG, check_frame_inputs, with_temperature
from tofeval.pipeline.unwrap import coprime_ratio, pair_distance_table, pair_table


@dataclass(frozen=True, eq=False)
class FloodDepth:
    """Depth of one flood-mode frame.

    Attributes
    ----------
    radial_m : ndarray of float64, shape (H, W)
        Range along each pixel's unit ray (m); NaN where invalid.
    amplitude_dn : ndarray of float32, shape (n_freq, H, W)
    phase_rad : ndarray of float32, shape (n_freq, H, W)
        Corrected wrapped phase (computed in float64, stored in float32: 4e-7 rad).
    unwrap_residual_m : ndarray of float32, shape (H, W)
        ``d1 - d2``; NaN with one frequency.
    valid : ndarray of bool, shape (H, W)
    pixel_rays : ndarray of float64, shape (H, W, 3)
        The unit ray of every pixel (``Intrinsics.pixel_rays``, shared, read-only).

    ``xyz`` and ``z_m`` are formed from ``radial_m`` and ``pixel_rays`` when first read (and
    kept): a frame's points cost as much memory traffic as the whole pipeline, and many uses
    need the range only.
    """

    radial_m: NDArray[np.float64]
    amplitude_dn: NDArray[np.float32]
    phase_rad: NDArray[np.float32]
    unwrap_residual_m: NDArray[np.float32]
    valid: NDArray[np.bool_]
    pixel_rays: NDArray[np.float64]

    @cached_property
    def xyz(self) -> NDArray[np.float64]:
        """Camera-frame points (m), ``ndarray of shape (H, W, 3)``; NaN where invalid."""
        return self.radial_m[..., None] * self.pixel_rays

    @cached_property
    def z_m(self) -> NDArray[np.float64]:
        """Optical-axis coordinate (m), ``ndarray of shape (H, W)``; NaN where invalid."""
        return self.radial_m * self.pixel_rays[..., 2]  # the bits of xyz[..., 2]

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
    config: PipelineConfig = DEFAULT_CONFIG,
    full_scale_dn: float | None = None,
    threads: int = 1,
    conditions: dict | None = None,
) -> FloodDepth:
    """Flood-mode pipeline on one raw frame: every pixel; parameters as :func:`process_spots`.

    The spot-selection options of ``config`` are not used. ``threads``: threads of the kernel
    (default 1: the runner's workers are processes already, and on a busy machine a second
    thread waits for a core; a second thread pays only when a core is free:
    benchmarks/bench_flood_pipeline.py measures both, benchmarks/README.md gives the figures).
    The results do not depend on it.

    Frames of a stream (the same camera, calibration, frequencies, emitter, level and options
    objects) share one preparation of the kernel's arguments, checked when it is made and kept
    as long as the calibration lives; each frame checks its own shape and temperature.

    Returns
    -------
    FloodDepth
    """
    raw = np.asarray(raw)
    if raw.ndim == 4 and raw.shape[0] >= 3:  # Kinect-class: the one-frequency kernel per plane
        from tofeval.pipeline.multi_frequency import process_flood_multi

        check_frame_inputs(raw, intrinsics, frequencies_hz, emitter_offset_m, calibration,
                           temperature_c, conditions)
        return process_flood_multi(raw, intrinsics=intrinsics, frequencies_hz=frequencies_hz,
                                   emitter_offset_m=emitter_offset_m, calibration=calibration,
                                   temperature_c=temperature_c, config=config,
                                   full_scale_dn=full_scale_dn, threads=threads,
                                   conditions=conditions)
    plan = _plan(raw, intrinsics, frequencies_hz, emitter_offset_m, calibration, temperature_c,
                 config, full_scale_dn, conditions)  # fmt: skip
    n_freq, _, h, w = raw.shape
    n_px = h * w
    samples = np.ascontiguousarray(raw).reshape(n_freq, 4, n_px)
    if samples.dtype not in _KERNEL_DTYPES:  # one compiled kernel per dtype: the usual three
        samples = samples.astype(np.float64)  # exact for up to 32-bit integers, float16, bool
    amplitude = np.empty((n_freq, n_px), dtype=np.float32)
    phase = np.empty((n_freq, n_px), dtype=np.float32)
    residual = np.empty(n_px, dtype=np.float32)
    radial = np.empty(n_px)
    valid = np.empty(n_px, dtype=bool)
    delay = (plan.temperature_args(temperature_c) if plan.delays is None
             else plan.delay_args(temperature_c, conditions, samples))
    args = (samples, *plan.wobble, *delay, *plan.rest,
            amplitude, phase, residual, radial, valid)  # fmt: skip
    from tofeval.pipeline.flood_kernel import flood_kernel  # numba: imported when first used

    flood_kernel(*args, threads=threads)
    return FloodDepth(
        radial_m=radial.reshape(h, w),
        amplitude_dn=amplitude.reshape(n_freq, h, w),
        phase_rad=phase.reshape(n_freq, h, w),
        unwrap_residual_m=residual.reshape(h, w),
        valid=valid.reshape(h, w),
        pixel_rays=intrinsics.pixel_rays,
    )


@dataclass(frozen=True, eq=False)
class _FloodPlan:
    """The kernel's arguments that stay the same from frame to frame of one camera: prepared,
    and its inputs checked, once (:func:`_plan`). A frame then costs a look-up, its own checks
    and its temperature's offsets; rebuilding the arguments at every frame would be a
    noticeable part of the frame's time."""

    intrinsics: Intrinsics  # held, so that the identities in the key stay theirs
    config: PipelineConfig
    raw_shape: tuple[int, int, int, int]
    freqs: tuple[float, ...]
    temperature_model: object  # TemperatureModel | None
    #: ``wob_kind, wob_table, wob_stride, wob_nodes, wob_linear, wob_offset``
    wobble: tuple
    #: a per-pixel temperature coefficient in raster order (else unused); ``4 pi f``
    temp_k: NDArray[np.float64]
    four_pi_f: NDArray[np.float64]
    #: the unwrapping, geometry, threshold and saturation arguments (after the temperature's)
    rest: tuple
    #: the calibration's fitted delays (``tofeval.pipeline.delays.DelayPlan``), or None
    delays: object = None

    def temperature_args(self, temperature_c) -> tuple:
        """``temp_kind, temp_off, temp_k, temp_dt, four_pi_f`` of one frame: kind 0 no model,
        1 one coefficient (the phase offsets of :meth:`TemperatureModel.phase_offset_flat`),
        2 a coefficient per pixel (the kernel computes the offsets)."""
        model = self.temperature_model
        if model is None:
            return 0, np.zeros(len(self.freqs)), _NO_F64, 0.0, self.four_pi_f
        dt = float(temperature_c) - model.t_ref_c
        if self.temp_k is not _NO_F64:
            return 2, np.zeros(len(self.freqs)), self.temp_k, dt, self.four_pi_f
        off = np.array([model.phase_offset_flat(f, temperature_c, slice(None))
                        for f in self.freqs])  # fmt: skip
        return 1, off, _NO_F64, dt, self.four_pi_f

    def delay_args(self, temperature_c, conditions, samples) -> tuple:
        """:meth:`temperature_args` with the calibration's fitted delays: kind 1 when they are
        one phase offset per frequency (corrections of the frame's conditions, a global
        temperature coefficient), else kind 3 with the per-pixel offsets (pixel maps, kept;
        amplitude corrections, from the frame's amplitudes computed here in numpy; a per-pixel
        temperature coefficient)."""
        plan = self.delays
        off = plan.scalar_rad(with_temperature(conditions, temperature_c))
        model = self.temperature_model
        pixel = None
        if model is not None and self.temp_k is _NO_F64:
            off += np.array([model.phase_offset_flat(f, temperature_c, slice(None))
                             for f in self.freqs])  # fmt: skip
        amp = None
        if plan.amplitude:  # A = sqrt(I^2 + Q^2) / 2 in float64, in numpy before the kernel
            amp = np.subtract(samples[:, 0], samples[:, 2], dtype=np.float64)
            q = np.subtract(samples[:, 1], samples[:, 3], dtype=np.float64)
            amp *= amp
            q *= q
            amp += q
            np.sqrt(amp, out=amp)
            amp *= 0.5
        pixel = plan.point_rad(None, amp)  # (n_freq, H * W) rad, or None
        if model is not None and self.temp_k is not _NO_F64:
            dt = float(temperature_c) - model.t_ref_c
            k_rad = self.four_pi_f[:, None] * (self.temp_k * dt)[None, :] / SPEED_OF_LIGHT_M_PER_S
            pixel = k_rad if pixel is None else pixel + k_rad
        if pixel is None:
            return 1, off, _NO_F64, 0.0, self.four_pi_f
        return 3, off, np.ascontiguousarray(pixel, dtype=np.float64).reshape(-1), 0.0, \
            self.four_pi_f

    def fits(self, raw: np.ndarray, temperature_c) -> bool:
        """Whether a frame passes the checks of
        :func:`tofeval.pipeline.spot_mode.check_frame_inputs` that depend on the frame (its shape,
        the temperature when the calibration has a model)."""
        if raw.shape != self.raw_shape:
            return False
        if self.temperature_model is None:
            return True
        if isinstance(temperature_c, float | int):
            return math.isfinite(temperature_c)
        try:
            return temperature_c is not None and bool(np.isfinite(temperature_c))
        except TypeError:  # not a number: the full check says so
            return False


#: per calibration (weakly: its plans go with it; ``_NO_CALIBRATION`` for none), the plans of
#: the cameras, frequencies and options it was used with, at most ``_PLANS_PER_CALIBRATION``
_PLANS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_NO_CALIBRATION = type("_NoCalibration", (), {"__slots__": ("__weakref__",)})()
_PLANS_PER_CALIBRATION = 8


def _plan(raw, intrinsics, frequencies_hz, emitter_offset_m, calibration, temperature_c,
          config, full_scale_dn, conditions=None) -> _FloodPlan:  # fmt: skip
    """The :class:`_FloodPlan` of a frame's camera, calibration, frequencies and options: the
    kept one, or one made after every check of
    :func:`tofeval.pipeline.spot_mode.check_frame_inputs` (which raises the one-line error of a
    bad input). The key holds the identities of the frozen
    camera and options (the plan holds them, so that no other object takes their ids) and the
    values of the rest."""
    key = (id(intrinsics), id(config), _frequency_key(frequencies_hz),
           _emitter_key(emitter_offset_m), _level_key(full_scale_dn), raw.dtype)  # fmt: skip
    plans = _PLANS.get(_NO_CALIBRATION if calibration is None else calibration)
    plan = None if plans is None else plans.get(key)
    if plan is not None and plan.fits(raw, temperature_c):
        return plan
    checked, freqs, e = check_frame_inputs(raw, intrinsics, frequencies_hz, emitter_offset_m,
                                           calibration, temperature_c,
                                           conditions)  # fmt: skip
    n_freq, _, h, w = checked.shape
    if plan is not None:  # a kept plan, and this frame passed the checks after all
        return plan
    model = None if calibration is None else calibration.temperature
    per_pixel = model is not None and np.ndim(model.k_t_m_per_c) == 2
    threshold = float(config.amplitude_threshold_dn)
    kernel_dtype = raw.dtype if raw.dtype in _KERNEL_DTYPES else np.dtype(np.float64)
    rest = (
        *_unwrap_args(freqs, config),
        *_geometry_args(intrinsics, e),
        (2.0 * threshold) ** 2 if threshold > 0 else threshold,  # I^2 + Q^2 >= (2 A_min)^2
        np.nan if config.max_unwrap_residual_m is None else float(config.max_unwrap_residual_m),
        _full_scale(full_scale_dn, config, kernel_dtype),
    )
    plan = _FloodPlan(
        intrinsics=intrinsics, config=config, raw_shape=checked.shape, freqs=freqs,
        temperature_model=model, wobble=_wobble_args(calibration, n_freq),
        temp_k=(np.ascontiguousarray(model.k_t_m_per_c, dtype=np.float64).reshape(h * w)
                if per_pixel else _NO_F64),
        four_pi_f=np.array([4.0 * np.pi * f for f in freqs]), rest=rest,
        delays=None if calibration is None else delay_plan(calibration, calibration.delays,
                                                           freqs, (h, w)),
    )  # fmt: skip
    keyed = key[2] is not None and key[3] is not None
    if keyed and (full_scale_dn is None or key[4] is not None):
        owner = _NO_CALIBRATION if calibration is None else calibration
        plans = _PLANS.setdefault(owner, {})
        while len(plans) >= _PLANS_PER_CALIBRATION:  # drop the oldest
            try:
                plans.pop(next(iter(plans)), None)
            except (StopIteration, RuntimeError):  # another thread changed the dict meanwhile
                break
        plans[key] = plan
    return plan


def _frequency_key(frequencies_hz):
    """The frequencies as a tuple of floats for a plan's key (``None``: not a plain sequence
    of numbers; the plan is then made for the frame alone)."""
    if isinstance(frequencies_hz, tuple | list) and all(
        type(f) is float or type(f) is int for f in frequencies_hz
    ):
        return tuple(float(f) for f in frequencies_hz)
    try:
        return tuple(float(f) for f in np.atleast_1d(np.asarray(frequencies_hz, np.float64)))
    except (TypeError, ValueError):
        return None


def _level_key(full_scale_dn):
    """The saturation level as a float for a plan's key (``None``: none, or not a number; a
    level that is not a number is then refused by :func:`_full_scale` as before)."""
    if full_scale_dn is None:
        return None
    try:
        return float(full_scale_dn)
    except (TypeError, ValueError):
        return None


def _emitter_key(emitter_offset_m):
    """The emitter offset as a tuple of floats for a plan's key (``None``: not convertible)."""
    if isinstance(emitter_offset_m, tuple) and all(type(x) is float for x in emitter_offset_m):
        return emitter_offset_m
    try:
        return tuple(np.asarray(emitter_offset_m, dtype=np.float64).ravel().tolist())
    except (TypeError, ValueError):
        return None


_KERNEL_DTYPES = (np.dtype(np.uint16), np.dtype(np.float32), np.dtype(np.float64))
_NO_F32 = np.zeros((1, 1), dtype=np.float32)
_NO_F64 = np.zeros(1)
_NO_OFFSETS = np.zeros(2)


def _wobble_args(calibration: Calibration | None, n_freq: int) -> tuple:
    """``wob_kind, wob_table, wob_stride, wob_nodes, wob_linear, wob_offset`` of the kernel."""
    wob = None if calibration is None else calibration.wobble
    if wob is None:
        return 0, _NO_F32, 0, 4, False, _NO_F32
    linear = wob.interpolation == "linear"
    if isinstance(wob, GlobalWobbleTable):
        return 2, _cell_coefficients(wob), 0, wob.n_nodes, linear, wob.offset_flat
    return 1, _tiled_tables(wob), wob.n_nodes + 4, wob.n_nodes, linear, _NO_F32


#: the tiled copies of per-pixel tables, kept while their table lives
_TILES: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _tiled_tables(wob: WobbleTable) -> NDArray[np.float32]:
    """``(F, n_tiles * (n + 4) * TILE_PX)``: the padded per-pixel tables of ``wob`` in tiles of
    ``TILE_PX`` consecutive (raster) pixels, each tile node by node: entry ``k`` of pixel ``p``
    is at ``((p // TILE_PX) * (n + 4) + k) * TILE_PX + p % TILE_PX`` (the last tile padded with
    NaN). The same float32 nodes as the pixel-major ``wob.padded_nodes`` (bit for bit), laid out so
    that pixels of similar phase read the same cache lines; built once per table (a transpose,
    and one more copy of the tables) and kept as long as the table."""
    tiles = _TILES.get(wob)
    if tiles is None:
        from tofeval.pipeline.flood_kernel import TILE_PX

        n_freq = len(wob.frequencies_hz)
        stride = wob.n_nodes + 4
        rows = wob.padded_nodes.reshape(n_freq, -1, stride)  # (F, H * W, n + 4)
        n_px = rows.shape[1]
        full = n_px // TILE_PX
        tiles = _cache_line_aligned((n_freq, -(-n_px // TILE_PX), stride, TILE_PX), np.float32)
        step = 4096  # tiles per chunk: no second full-size temporary
        for k in range(n_freq):
            for t in range(0, full, step):
                stop = min(t + step, full)
                part = rows[k, t * TILE_PX : stop * TILE_PX]
                tiles[k, t:stop] = part.reshape(-1, TILE_PX, stride).transpose(0, 2, 1)
            if full < tiles.shape[1]:  # the last, partial tile
                tiles[k, full] = np.nan
                tiles[k, full, :, : n_px - full * TILE_PX] = rows[k, full * TILE_PX :].T
        tiles = tiles.reshape(n_freq, -1)
        tiles.setflags(write=False)
        _TILES[wob] = tiles
    return tiles


def _cache_line_aligned(shape: tuple[int, ...], dtype) -> NDArray:
    """An empty array whose first element starts a 64-byte cache line. numpy aligns large
    arrays to 16 bytes only; a tile's line of 16 float32 nodes then straddles two cache lines
    (twice the lines read per tile)."""
    dtype = np.dtype(dtype)
    n_bytes = int(np.prod(shape)) * dtype.itemsize
    buf = np.empty(n_bytes + 64, dtype=np.uint8)
    start = -buf.ctypes.data % 64
    return buf[start : start + n_bytes].view(dtype).reshape(shape)


@functools.lru_cache(maxsize=8)
def _cell_coefficients(wob: GlobalWobbleTable) -> NDArray[np.float64]:
    """``(F, 4 * (n_nodes + 1))``: per cell of a global table, the coefficients ``c0..c3`` of
    its piece ``e = c0 + f (c1 + f (c2 + f c3))`` (``f`` the fraction of the cell), in float64
    from the float32 nodes ``p0..p3`` around it: Catmull-Rom ``c0 = p1``, ``c1 = (p2 - p0) / 2``,
    ``c2 = (2 p0 - 5 p1 + 4 p2 - p3) / 2``, ``c3 = (3 (p1 - p2) + p3 - p0) / 2``; linear
    ``c0 = p1``, ``c1 = p2 - p1``. The same function as :meth:`GlobalWobbleTable.error_at`
    (to float64 rounding). Cell ``n_nodes`` repeats cell 0 (the padded nodes are periodic): a
    phase one ulp below 2 pi lands there for some ``n_nodes`` (``floor(p n / 2 pi) == n``)."""
    n = wob.n_nodes + 1
    nodes = wob.padded_nodes.astype(np.float64)  # n_nodes + 4 padded nodes per table
    p0, p1, p2, p3 = (nodes[:, j : j + n] for j in range(4))
    if wob.interpolation == "linear":
        zero = np.zeros_like(p1)
        c = (p1, p2 - p1, zero, zero)
    else:
        c = (p1, 0.5 * (p2 - p0), 0.5 * (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3),
             0.5 * (3.0 * (p1 - p2) + p3 - p0))  # fmt: skip
    out = np.stack(c, axis=-1).reshape(len(nodes), 4 * n)
    out.setflags(write=False)
    return out


def _unwrap_args(freqs, config: PipelineConfig) -> tuple:
    """``one_freq_scale, n1, n2, c_min, offsets, r1_2pi, r2_2pi, combine, f1sq, f2sq``."""
    return _unwrap_args_of(tuple(freqs), config.unwrap_combine)


@functools.lru_cache(maxsize=16)
def _unwrap_args_of(freqs: tuple[float, ...], unwrap_combine: str) -> tuple:
    """:func:`_unwrap_args` of a frequency pair and combine rule, kept between frames (its
    look-up table is built once per pair, not per frame)."""
    if len(freqs) == 1:
        return (SPEED_OF_LIGHT_M_PER_S / (4.0 * np.pi * freqs[0]), 1, 1, 0, _NO_OFFSETS,
                0.0, 0.0, 0, 0.0, 0.0)  # fmt: skip
    f1, f2 = freqs
    n1, n2 = coprime_ratio(f1, f2)
    r1 = SPEED_OF_LIGHT_M_PER_S / (2.0 * f1)
    r2 = SPEED_OF_LIGHT_M_PER_S / (2.0 * f2)
    c_min = pair_table(n1, n2)[0]
    # per cell its two distances side by side (the kernel copies both at once)
    offsets = np.ascontiguousarray(np.stack(pair_distance_table(n1, n2, r1, r2)).T).ravel()
    # the kernel's rule: 0 keeps d1, 1 takes d2 (the higher frequency's), 2 the weighted mean
    higher = 0 if f1 >= f2 else 1
    combine = higher if unwrap_combine == "high" else 2
    return (0.0, n1, n2, c_min, offsets, r1 / TWO_PI, r2 / TWO_PI, combine, f1**2, f2**2)


def _geometry_args(intrinsics: Intrinsics, e: NDArray) -> tuple:
    """``has_e, ray_dot_e, ee`` of the kernel: the bistatic range needs ``r . e`` per pixel
    (``r`` its unit ray), a property of the camera, kept between frames."""
    ee = float(e @ e)
    if ee == 0.0:
        return False, _NO_F64, 0.0
    return True, _ray_dot_emitter(intrinsics, tuple(float(x) for x in e)), ee


@functools.lru_cache(maxsize=8)
def _ray_dot_emitter(intrinsics: Intrinsics, e: tuple[float, float, float]) -> NDArray:
    """``r . e`` of every pixel's unit ray, ``(H * W,)`` (in the order of the spot mode's
    ``_dot3``: ``r0 e0 + r1 e1 + r2 e2``)."""
    r = intrinsics.pixel_rays.reshape(-1, 3)
    out = r[:, 0] * e[0]
    out += r[:, 1] * e[1]
    out += r[:, 2] * e[2]
    out.setflags(write=False)
    return out


def _full_scale(full_scale_dn: float | None, config: PipelineConfig, dtype: np.dtype):
    """The saturation level as the kernel compares it with the samples (NaN: no test), in the
    type of that comparison: float32 samples with the level rounded to float32 (as numpy
    compares them with a Python float); 16-bit integers with ``ceil(level)`` in float32 (an
    integer sample is ``>= level`` exactly when it is ``>= ceil(level)``, and both are exact in
    float32 up to 2^24, far above 65535); float64 samples in float64."""
    on = full_scale_dn is not None and config.reject_saturated
    level = float(full_scale_dn) if on else np.nan
    if dtype == np.float64:
        return level
    if dtype.kind in "iu":
        level = np.ceil(level)
    with np.errstate(over="ignore"):  # a level beyond float32: inf, as numpy compares it
        return np.float32(level)


__all__ = ["FloodDepth", "process_flood"]
