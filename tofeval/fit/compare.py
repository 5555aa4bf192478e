"""Model versus measurement: point table, noise floor, model fit, residuals, failing bins.

``tofeval compare SET --effects a,b`` (issue 5). The *model* of a capture is its ideal geometry
(the capture's scene ray cast along each point's ray: a plane from ``distance_m`` and the tilts,
or the mesh) plus the listed effects plus nuisance terms (a global offset and a scale per
frequency). The effects enter through their signature (``Effect.basis`` columns and
``Effect.groups`` fixed offsets, ``tofeval.effects.base``): the model is linear(ised) in their
parameters and fitted by weighted least squares to the measured distances of every point.

Steps, each a pure function:

1. :func:`points_table`: every frame of the set goes through the same pipeline as everything
   else (``tofeval.pipeline.frame.process_frame``, no calibration applied) and gives one row per
   point (spot or pixel) and frequency: the measured wrapped phase of THAT frequency, unwrapped
   with the model's distance (so frequency-dependent effects show and unwrapping errors cannot
   occur), the ideal distance, the residual (measured minus ideal, m of half path ~ radial) and
   every condition of the capture.
2. :func:`noise_floor`: the per-point noise sigma from the repeated frames (rows of captures.csv
   equal but ``frame``): within-repeat deviations, pooled in amplitude bins per frequency (a
   smooth curve sigma(amplitude)), times a factor per condition (ambient light and dark current
   add noise at the same amplitude). Without repeats, neighbouring points of the same frame are
   differenced instead (documented fallback: any bias that changes from one point to the next,
   such as a per-pixel pattern, inflates it).
3. :func:`fit_model`: weighted least squares with the measured sigmas (fixed effects absorbed by
   weighted demeaning, dense columns by normal equations on unit-scaled columns). The wobble's
   basis is a function of the phase the demodulator sees, which the fitted delays (temperature,
   integration time, FPPN, intensity bias, the nuisance offset and scale) move: the fit is
   repeated with that phase until it stops moving.
4. :func:`residual_bins`: the fitted residual binned against every condition the set varies,
   amplitude, frequency, row and column; a bin *fails* when its weighted mean exceeds three
   standard errors (the standard error from the noise floor).

Effects are fitted through their linear signatures only; none is refined by simulation (the
built-in bases are flexible: per-frequency Fourier series, polynomials, per-pixel offsets).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import types
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from numpy.typing import NDArray
from scipy.constants import c as SPEED_OF_LIGHT

from tofeval.effects import Effect, build_effects
from tofeval.effects.base import DEMOD_PHASE_COLUMN
from tofeval.errors import InputError

__all__ = [
    "Comparison",
    "Fit",
    "NoiseFloor",
    "Term",
    "absorb",
    "compare",
    "compare_points",
    "delay_bias_m",
    "demod_phase_column",
    "effect_terms",
    "fit_model",
    "noise_floor",
    "nuisance_term",
    "open_set",
    "points_table",
    "residual_bins",
    "resolve_effects",
    "screen",
    "sensor_map",
    "term_bias_m",
    "user_call",
]

#: capture conditions a residual is shown against (captures.csv column names)
CONDITION_VARIABLES = ("distance_m", "tilt_x_deg", "tilt_y_deg", "temperature_c",
                       "integration_time_us", "reflectivity", "ambient_w_m2", "delay_ns",
                       "material", "scene")
#: the point-level variables besides the conditions
POINT_VARIABLES = ("amplitude", "frequency", "row", "col")

_FAIL_SE = 3.0  # a bin fails when |mean| > 3 standard errors (issue 5)
_MAX_CATEGORIES = 12  # numeric variables with at most this many values are binned per value
_N_QUANTILE_BINS = 10


# ------------------------------------------------------------------------------------------------
# BLAS threads
# ------------------------------------------------------------------------------------------------

@contextlib.contextmanager
def blas_threads(n: int = 1):
    """Limit numpy's BLAS to ``n`` threads inside the block.

    The fits here multiply tall, narrow matrices; on a small machine shared with other work,
    OpenBLAS's spinning threads make those products 20-30x slower than one thread (measured:
    a 57600 x 73 Gram matrix in 1.6 s with the default threads under load, 0.07 s with one).
    Uses ``threadpoolctl`` when installed, else OpenBLAS's own setter through ctypes; does
    nothing when neither is available.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        threadpool_limits = None
    if threadpool_limits is not None:
        with threadpool_limits(limits=n, user_api="blas"):
            yield
        return
    libs = _openblas_libs()
    before = [int(lib.get()) for lib in libs]
    for lib in libs:
        lib.set(int(n))
    try:
        yield
    finally:
        for lib, b in zip(libs, before, strict=True):
            lib.set(b)


@functools.cache
def _openblas_libs() -> tuple:
    """The OpenBLAS builds that numpy and scipy wheels bundle (numpy.libs, scipy.libs)."""
    import ctypes
    import glob
    import os

    site = os.path.dirname(os.path.dirname(np.__file__))
    out = []
    for sub in ("numpy.libs", "scipy.libs"):
        for path in glob.glob(os.path.join(site, sub, "libscipy_openblas*.so*")):
            try:
                so = ctypes.CDLL(path)
            except OSError:
                continue
            for suffix in ("64_", "_64_", ""):
                get = getattr(so, f"scipy_openblas_get_num_threads{suffix}", None)
                setter = getattr(so, f"scipy_openblas_set_num_threads{suffix}", None)
                if get is not None and setter is not None:
                    setter.argtypes = [ctypes.c_int]
                    out.append(types.SimpleNamespace(get=get, set=setter))
                    break
    return tuple(out)


# ------------------------------------------------------------------------------------------------
# 1. the point table
# ------------------------------------------------------------------------------------------------

def open_set(source: Any, /):
    """A MeasurementSet from a path (read lazily) or the set itself."""
    from tofeval.sets.format import MeasurementSet, read_set

    if isinstance(source, MeasurementSet):
        return source
    return read_set(Path(source))


def _depth_step(radial: NDArray[np.float64]) -> NDArray[np.float64]:
    """Largest |ideal distance step| to any of the 8 neighbours (m, ``(H, W)``); a neighbour
    that sees nothing is a step of 1e3 m; beyond the image edge the geometry is extrapolated."""
    h, w = radial.shape
    pad = np.pad(radial, 1, mode="reflect", reflect_type="odd")
    out = np.zeros((h, w))
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if dr or dc:
                step = np.abs(pad[1 + dr:1 + dr + h, 1 + dc:1 + dc + w] - radial)
                out = np.maximum(out, np.where(np.isfinite(step), step, 1e3))
    return out


def _neighbour_delta(radial: NDArray[np.float64]) -> NDArray[np.float64]:
    """Mean ideal distance of the (finite) 8 neighbours minus the pixel's own, ``(H, W)``
    (pixels that see nothing are left out of the mean)."""
    h, w = radial.shape
    # odd reflection at the image edge: a linear extrapolation, no one-sided gradient term
    pad = np.pad(radial, 1, mode="reflect", reflect_type="odd")
    total = np.zeros((h, w))
    count = np.zeros((h, w))
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if dr == 0 and dc == 0:
                continue
            nb = pad[1 + dr:1 + dr + h, 1 + dc:1 + dc + w]
            ok = np.isfinite(nb)
            total += np.where(ok, nb, 0.0)
            count += ok
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = total / count
    out = mean - radial
    return np.where(np.isfinite(out), out, 0.0)


def halo_widths_px(shape: tuple[int, int]) -> tuple[float, ...]:
    """Gaussian sigmas (px) of the halo columns: 1 %, 4 %, 15 % and 50 % of the image diagonal
    (at least 1 px)."""
    diag = math.hypot(*shape)
    return tuple(max(1.0, q * diag) for q in (0.01, 0.04, 0.15, 0.5))


def _blur(img: NDArray[np.float32], sigma_px: float) -> NDArray[np.float32]:
    """Gaussian blur with a zero border (light beyond the sensor is lost); wide kernels on a
    downsampled image (a shrink by ``sigma / 4`` keeps the kernel >= 4 px wide)."""
    import cv2

    h, w = img.shape
    factor = int(sigma_px // 4)
    if factor < 2 or min(h, w) // factor < 4:
        return cv2.GaussianBlur(img, (0, 0), sigma_px, borderType=cv2.BORDER_CONSTANT)
    small = cv2.resize(img, (max(1, w // factor), max(1, h // factor)),
                       interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigma_px / factor, borderType=cv2.BORDER_CONSTANT)
    return cv2.resize(small, (w, h), interpolation=cv2.INTER_LINEAR)


def _halo_at(raw: NDArray[np.float64], rows: NDArray[np.intp], cols: NDArray[np.intp],
             sigmas: Sequence[float]):
    """The frame's I + iQ light around the pixels ``[rows, cols]`` (full-resolution ``raw``).

    Returns ``(ring, halos)``: ``ring`` ``(F, N)`` the mean over each pixel's 8 neighbours, and
    per width ``(blurred (F, N), own-pixel weight, own I + iQ (F, N))``.
    """
    import cv2

    n_f = raw.shape[0]
    re = [np.ascontiguousarray(raw[j, 0] - raw[j, 2], dtype=np.float32) for j in range(n_f)]
    im = [np.ascontiguousarray(raw[j, 1] - raw[j, 3], dtype=np.float32) for j in range(n_f)]
    own = np.array([re[j][rows, cols] + 1j * im[j][rows, cols] for j in range(n_f)])
    kernel = np.ones((3, 3), np.float32)
    kernel[1, 1] = 0.0

    def at(img):
        return img[rows, cols].astype(np.float64)

    ring = np.array([(at(cv2.filter2D(re[j], -1, kernel, borderType=cv2.BORDER_REFLECT_101))
                      + 1j * at(cv2.filter2D(im[j], -1, kernel,
                                             borderType=cv2.BORDER_REFLECT_101))) / 8.0
                     for j in range(n_f)])
    halos = []
    for sg in sigmas:
        blurred = np.array([at(_blur(re[j], sg)) + 1j * at(_blur(im[j], sg)) for j in range(n_f)])
        weight = 1.0 / (2.0 * math.pi * sg * sg) if sg >= 1.5 else _centre_weight(sg)
        halos.append((blurred, weight, own))
    return ring, halos


def _centre_weight(sigma_px: float) -> float:
    """Centre weight of OpenCV's discrete Gaussian kernel (separable, normalised)."""
    import cv2

    k = cv2.getGaussianKernel(2 * int(np.ceil(3 * sigma_px)) + 1, sigma_px)
    return float(k[len(k) // 2, 0] ** 2)


def _neighbour_phasor(radial: NDArray[np.float64], intrinsics, emitter, frequencies_hz):
    """Ideal phasor of the 8 neighbours over the pixel's own, ``(F, H, W)`` complex.

    ``R = mean_k (t / t_k)^2 exp(i (phi_k - phi))`` from the ideal geometry (neighbours that see
    nothing count as zero light; amplitudes by the 1/t^2 of a Lambertian target of one albedo):
    what a pixel whose footprint reaches into its neighbours mixes in (``flying_pixels``).
    """
    t = np.where(np.isfinite(radial), radial, np.nan)
    rays = intrinsics.pixel_rays
    path = np.linalg.norm(t[..., None] * rays - emitter, axis=-1) + t
    h, w = t.shape
    # beyond the image edge the geometry is extrapolated linearly (odd reflection), so that a
    # smooth surface gives R = 1 to first order there too
    path_p = np.pad(path, 1, mode="reflect", reflect_type="odd")
    t_p = np.pad(t, 1, mode="reflect", reflect_type="odd")
    out = np.zeros((len(frequencies_hz), h, w), dtype=np.complex128)
    for j, f in enumerate(frequencies_hz):
        with np.errstate(invalid="ignore", divide="ignore"):
            pad = np.exp(2j * np.pi * f * path_p / SPEED_OF_LIGHT) / t_p ** 2
        pad = np.where(np.isfinite(pad), pad, 0.0)
        z = pad[1:-1, 1:-1]
        acc = np.zeros((h, w), dtype=np.complex128)
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if dr or dc:
                    acc += pad[1 + dr:1 + dr + h, 1 + dc:1 + dc + w]
        with np.errstate(invalid="ignore", divide="ignore"):
            out[j] = np.where(z != 0, acc / 8.0 / z, 1.0)
    return np.where(np.isfinite(out), out, 1.0)


def _flood_grid(shape: tuple[int, int], max_points: int | None) -> tuple[int, int, int]:
    """(step, first row, first column) of the regular pixel grid kept per flood frame: every
    pixel, or at most ``max_points`` (the same pixels in every frame, so per-pixel effects
    stay identifiable)."""
    h, w = shape
    if max_points is None or h * w <= max_points:
        return 1, 0, 0
    step = max(1, math.ceil(math.sqrt(h * w / max_points)))
    return step, step // 2, step // 2


def _strided_intrinsics(intr, step: int, r0: int, c0: int):
    """Intrinsics of the sub-image ``[r0::step, c0::step]``: pixel (i, j) has the ray of the
    full image's pixel (r0 + step i, c0 + step j) (distortion acts on normalised coordinates,
    which do not change)."""
    from tofeval.camera import Intrinsics

    if step == 1 and r0 == 0 and c0 == 0:
        return intr
    h = len(range(r0, intr.height, step))
    w = len(range(c0, intr.width, step))
    return Intrinsics(w, h, intr.fx / step, intr.fy / step, (intr.cx - c0) / step,
                      (intr.cy - r0) / step, tuple(intr.distortion))


def _capture_offset_m(result, spots: bool, where, ok, path, e0, wrap_m: float | None) -> float:
    """Median of (pipeline half path - model half path) over a frame's valid points; with a
    single frequency (``wrap_m``: its unambiguous range) the difference is taken modulo it."""
    if spots:
        xyz = np.asarray(result.xyz)[where][ok]
    else:
        rr, cc = where
        xyz = np.asarray(result.xyz)[rr, cc][ok]
    if xyz.size == 0:
        return 0.0
    meas = 0.5 * (np.linalg.norm(xyz - e0, axis=1) + np.linalg.norm(xyz, axis=1))
    diff = meas - 0.5 * path
    diff = diff[np.isfinite(diff)]
    if wrap_m is not None:
        diff = diff - wrap_m * np.round(diff / wrap_m)
    return float(np.median(diff)) if diff.size else 0.0


def _consistent_offset_m(guess_m: float, phase: NDArray[np.float64], path: NDArray[np.float64],
                         freqs: NDArray[np.float64]) -> float:
    """The frame's common offset (m) that agrees with every frequency's wrapped phases.

    Per frequency j the circular mean of (wrapped distance - ideal half path) fixes the offset
    modulo that frequency's unambiguous range; of the offsets within 16 unambiguous ranges of
    the pipeline's ``guess_m``, the one that agrees best with all frequencies is kept (near-ties:
    the one nearest the guess). A frame where most points' dual-frequency unwrapping failed alike
    (strong wobble pushes the frequencies apart) cannot move it by a wrap.
    """
    if len(freqs) < 2 or phase.shape[1] == 0:
        return guess_m
    d_amb = SPEED_OF_LIGHT / (2.0 * freqs)
    delta = []
    for j, f in enumerate(freqs):
        x = SPEED_OF_LIGHT * phase[j] / (4.0 * np.pi * f) - 0.5 * path
        mean = np.mean(np.exp(2j * np.pi * x / d_amb[j]))
        delta.append(float(d_amb[j] / (2 * np.pi) * np.angle(mean)))
    span = 16.0 * float(d_amb.max())
    n_max = int(np.ceil(span / d_amb[0]))
    nearest = delta[0] + d_amb[0] * np.round((guess_m - delta[0]) / d_amb[0])
    cand = nearest + d_amb[0] * np.arange(-n_max, n_max + 1)
    cand = cand[np.abs(cand - guess_m) <= span]
    cost = np.zeros(cand.size)
    for j in range(len(freqs)):
        r = cand - delta[j]
        cost += np.abs(r - d_amb[j] * np.round(r / d_amb[j]))
    best = cost.min()
    near = cand[cost <= best + 0.02 * float(d_amb.min())]
    return float(near[np.argmin(np.abs(near - guess_m))])


def _smooth_amplitude(amplitude: NDArray[np.float64], valid: NDArray[np.bool_],
                      rows: NDArray[np.intp], cols: NDArray[np.intp], /, *,
                      sigma_px: float = 1.5) -> NDArray[np.float64]:
    """Amplitude ``(F, N)`` at the pixels ``[rows, cols]`` of the images ``(F, H, W)`` with its
    noise averaged down: a local quadratic fit of log amplitude over the valid pixels of a
    Gaussian window (sigma 1.5 px).

    A quadratic is exact for the smooth falloff of a flood image (vignetting, cos^n, 1/d^2 in
    log) and unbiased at the image edge and next to invalid pixels, where a plain blur is not;
    signatures that depend on the signal level would otherwise fit a noisy or biased covariate.
    """
    import cv2

    r = int(np.ceil(2.0 * sigma_px))
    dy, dx = np.mgrid[-r:r + 1, -r:r + 1].astype(np.float64)
    g = np.exp(-(dx ** 2 + dy ** 2) / (2 * sigma_px ** 2))
    mono = [np.ones_like(dx), dx, dy, dx * dx, dx * dy, dy * dy]
    k = len(mono)

    def filt(img, kern):
        # correlation (cv2.filter2D does not flip the kernel); zero outside the image
        return cv2.filter2D(img, cv2.CV_64F, kern, borderType=cv2.BORDER_CONSTANT)

    m = valid.astype(np.float64)
    n = len(rows)
    mat = np.empty((n, k, k))
    for a in range(k):
        for b in range(a, k):
            mat[:, a, b] = mat[:, b, a] = filt(m, g * mono[a] * mono[b])[rows, cols]
    ok = mat[:, 0, 0] >= 0.5 * g.sum()  # enough valid neighbours for six coefficients
    mat[~ok] = np.eye(k)
    mat += 1e-9 * np.eye(k)
    out = np.array(amplitude[:, rows, cols], dtype=np.float64, copy=True)
    for j in range(amplitude.shape[0]):
        with np.errstate(divide="ignore", invalid="ignore"):
            la = np.log(amplitude[j], dtype=np.float64)  # float32 images: filtered in float64
        good = valid & np.isfinite(la)
        la = np.where(good, la, 0.0)
        rhs = np.stack([filt(la, g * mono[a])[rows, cols] for a in range(k)], -1)
        try:
            coef = np.linalg.solve(mat, rhs[..., None])[:, 0, 0]
        except np.linalg.LinAlgError:
            continue
        sm = np.exp(coef)
        keep = ok & good[rows, cols] & np.isfinite(sm)
        out[j] = np.where(keep, sm, out[j])
    return out


class _Scenes:
    """Scenes of a set and their per-pixel ideal distance maps, cached by geometry."""

    def __init__(self, mset, intrinsics, emitter, frequencies_hz) -> None:
        self.mset = mset
        self.intrinsics = intrinsics
        self.emitter = emitter
        self.frequencies_hz = frequencies_hz
        self._meshes: dict[str, Any] = {}
        self._maps: dict[tuple, tuple[Any, NDArray, NDArray]] = {}

    def get(self, i: int, row: pd.Series):
        from tofeval.sim.scene import Mesh, Plane, ground_truth

        spec = str(row["scene"])
        if spec == "plane":
            key = ("plane", float(row["distance_m"]), float(row["tilt_x_deg"]),
                   float(row["tilt_y_deg"]))
        else:
            key = ("mesh", spec)
        hit = self._maps.get(key)
        if hit is None:
            if spec == "plane":
                scene = Plane(key[1], key[2], key[3])
            else:
                if spec not in self._meshes:
                    self._meshes[spec] = Mesh.from_file(self.mset.scene_path(i))
                scene = self._meshes[spec]
            radial = ground_truth(scene, self.intrinsics).radial_m
            if len(self._maps) > 64:
                self._maps.clear()
            hit = (scene, radial, _neighbour_delta(radial), _depth_step(radial),
                   _neighbour_phasor(radial, self.intrinsics, self.emitter, self.frequencies_hz))
            self._maps[key] = hit
        return hit


def points_table(source: Any, /, *, pipeline: Any = None,
                 max_points_per_frame: int | None = 4096) -> pd.DataFrame:
    """One row per valid point (spot or pixel) and frequency of every frame of a set.

    Parameters
    ----------
    source : MeasurementSet or path
        The set; frames are read one at a time.
    pipeline : PipelineConfig, optional
        Options of ``tofeval.pipeline.frame.process_frame`` (defaults: ``PipelineConfig()``). No
        calibration is applied: the model's effects stand in for it.
    max_points_per_frame : int or None
        Flood sets keep a regular grid of at most this many pixels per frame, the same pixels in
        every frame; spot sets with more spots keep those on a fixed pseudo-random subset of
        pixels (None: every pixel or spot).

    Returns
    -------
    pandas.DataFrame
        Columns: ``capture_index``, ``capture_id``, ``repeat_group``, ``frame``, ``row``, ``col``
        (representative pixel), ``u``, ``v`` (sub-pixel position), ``ray_x``, ``ray_y``,
        ``ray_z`` (unit ray of the point), ``frequency_hz``, ``frequency_index``, ``phase_rad``
        (measured wrapped phase of this frequency), ``amplitude_dn`` (of this frequency),
        ``depth_step_m`` (largest ideal distance step to a neighbouring pixel: depth edges),
        spot sets only: ``global_re``, ``global_im`` (the light between the spots, per pixel,
        times the pixels the spot phasor sums, over the spot's own phasor:
        ``tofeval.pipeline.separation.Separation.global_ratio``; NaN where too few pixels lie between
        spots; the ``multipath`` signature reads it),
        ``neighbour_phasor_re``, ``neighbour_phasor_im`` (ideal phasor of the 8 neighbouring
        pixels over the point's own, this frequency: depth edges), ``halo<k>_re``,
        ``halo<k>_im`` for k = 0..3 (the frame's measured I + iQ image blurred by a Gaussian of
        ``halo_widths_px`` sigma k, own pixel left out, over the point's phasor ``2 A exp(i
        phi_n)`` with phi_n the phase of its 8 neighbours' light: what stray light of that width
        adds, for ``lens_scatter``),
        ``amplitude_smooth_dn`` (the amplitude averaged over the point's repeats and, flood,
        over neighbouring valid pixels: its noise averaged down),
        ``model_distance_m`` (ideal radial distance along the ray), ``model_path_m`` (ideal path
        ``|x - e| + |x|`` plus ``c * delay``), ``model_phase_rad`` (its wrapped phase at this
        frequency), ``distance_m`` (measured radial distance of this frequency, unwrapped with
        the model, the known internal delay removed), ``residual_m`` (measured minus ideal
        half path, m), ``neighbour_delta_m``,
        ``emitter_x_m``, ``emitter_y_m``, ``emitter_z_m`` (as declared by camera.json), and the
        capture's conditions ``capture_distance_m`` (captures.csv ``distance_m``), ``tilt_x_deg``,
        ``tilt_y_deg``, ``temperature_c``, ``integration_time_us``, ``reflectivity``,
        ``ambient_w_m2``, ``delay_ns``, ``scene``, ``material``.

    Raises
    ------
    InputError
        A frame or scene file the format refuses (from the reader), or a set without any valid
        point.
    """
    from tofeval.camera import bistatic_range
    from tofeval.device import Device
    from tofeval.pipeline.options import PipelineConfig
    from tofeval.pipeline.frame import process_frame
    from tofeval.pipeline.separation import separate

    mset = open_set(source)
    cam = mset.camera
    device = Device.from_camera_info(cam)
    intr = device.intrinsics
    freqs = np.asarray(cam.frequencies_hz, dtype=np.float64)
    order = np.argsort(-freqs, kind="stable")
    f_index = np.empty(len(freqs), dtype=np.int64)
    f_index[order] = np.arange(len(freqs))
    e0 = device.emitter
    config = pipeline or PipelineConfig()
    groups = mset.repeat_groups().to_numpy()
    caps = mset.captures
    scenes = _Scenes(mset, intr, e0, freqs)
    spots = cam.illumination == "spots"
    if not spots:
        # flood: the pipeline on a strided sub-image (pixels are processed independently, and
        # the sub-image's intrinsics give every kept pixel its own ray): the same numbers as
        # the full frame at the kept pixels, at a fraction of the cost
        step, r0, c0 = _flood_grid(intr.shape, max_points_per_frame)
        sub_device = dataclasses.replace(device, intrinsics=_strided_intrinsics(intr, step, r0, c0))
        sub_shape = sub_device.intrinsics.shape
        sub_r, sub_c = np.mgrid[0:sub_shape[0], 0:sub_shape[1]]
        fl_rows = (r0 + step * sub_r).ravel()
        fl_cols = (c0 + step * sub_c).ravel()
        sub_r, sub_c = sub_r.ravel(), sub_c.ravel()
        fl_rays = intr.pixel_rays[fl_rows, fl_cols]
    parts: dict[str, list[NDArray]] = {}
    per_capture: list[int] = []
    halo_sigmas = halo_widths_px(intr.shape)
    halo_weights: tuple[float, ...] = (0.0,) * len(halo_sigmas)

    def add(name: str, value: NDArray) -> None:
        parts.setdefault(name, []).append(value)

    for i in range(len(mset)):
        row = caps.iloc[i]
        raw = mset.frame(i)
        raw_full = raw  # the halo columns use the full-resolution frame
        if spots:
            result = process_frame(raw, device, config=config)
        else:
            raw = np.ascontiguousarray(
                raw[:, :, r0::step, c0::step][:, :, :sub_shape[0], :sub_shape[1]])
            result = process_frame(raw, sub_device, config=config)
        scene, radial_map, nb_map, step_map, nb_phasor = scenes.get(i, row)
        if spots:
            sel = np.flatnonzero(result.valid)
            if max_points_per_frame is not None and len(sel) > max_points_per_frame:
                # a fixed pseudo-random subset of the sensor's pixels: the same spot keeps
                # its place in every frame, so per-pixel effects stay identifiable
                m = -(-len(sel) // max_points_per_frame)
                key = (np.asarray(result.row)[sel].astype(np.int64) * 7919
                       + np.asarray(result.col)[sel].astype(np.int64) * 104729)
                sel = sel[key % m == 0]
            rows_i = np.asarray(result.row)[sel].astype(np.int64)
            cols_i = np.asarray(result.col)[sel].astype(np.int64)
            u, v = np.asarray(result.u)[sel], np.asarray(result.v)[sel]
            rays = intr.rays_at(u, v).reshape(-1, 3)
            t = scene.cast(np.zeros(3), rays).t if len(sel) else np.zeros(0)
            phase = np.asarray(result.phase_rad)[:, sel]
            amp = np.asarray(result.amplitude_dn)[:, sel]
            amp_s = amp
        else:
            valid = np.asarray(result.valid)
            keep = valid[sub_r, sub_c]
            rows_i, cols_i = fl_rows[keep].astype(np.int64), fl_cols[keep].astype(np.int64)
            sr, sc = sub_r[keep], sub_c[keep]
            u, v = cols_i.astype(np.float64), rows_i.astype(np.float64)
            rays = fl_rays[keep]
            t = radial_map[rows_i, cols_i]
            phase = np.asarray(result.phase_rad, dtype=np.float64)[:, sr, sc]  # float32 images
            amp_full = np.asarray(result.amplitude_dn, dtype=np.float64)
            amp = amp_full[:, sr, sc]
            amp_s = _smooth_amplitude(amp_full, valid, sr, sc)
            sel = (sr, sc)
        ok = np.isfinite(t) & (t > 0) & np.all(np.isfinite(phase), axis=0) \
            & np.all(np.isfinite(amp) & (amp > 0), axis=0)
        rows_i, cols_i, u, v, rays, t = rows_i[ok], cols_i[ok], u[ok], v[ok], rays[ok], t[ok]
        phase, amp, amp_s = phase[:, ok], amp[:, ok], amp_s[:, ok]
        n = len(t)
        per_capture.append(n * len(freqs))
        if n == 0:
            continue
        x = t[:, None] * rays
        delay_m = SPEED_OF_LIGHT * float(row["delay_ns"]) * 1e-9
        path = np.linalg.norm(x - e0, axis=1) + t + delay_m
        nb = nb_map[rows_i, cols_i]
        nb_step = step_map[rows_i, cols_i]
        nb_z = nb_phasor[:, rows_i, cols_i]
        ring_at, halo_at = _halo_at(raw_full, rows_i, cols_i, halo_sigmas)
        if spots:  # the between-spot (global) light over each spot's own phasor
            rho = separate(raw_full, rows_i, cols_i, mode=config.spot_phasor).global_ratio
        halo_weights = tuple(wk for _, wk, _ in halo_at)
        # unwrap each frequency next to the model shifted by the capture's median bias as the
        # pipeline measured it (its own multi-frequency unwrapping): large global offsets
        # (temperature drift, delays) stay unwrapped, gross unwrapping errors of single points
        # cannot move a median
        ref = _capture_offset_m(result, spots, sel, ok, path, e0,
                                SPEED_OF_LIGHT / (2.0 * freqs.min()) if len(freqs) == 1 else None)
        ref = _consistent_offset_m(ref, phase, path, freqs)
        for j, f in enumerate(freqs):
            d_amb = SPEED_OF_LIGHT / (2.0 * f)
            half = 0.5 * path
            wrapped = SPEED_OF_LIGHT * phase[j] / (4.0 * np.pi * f)
            wraps = np.round((half + ref - wrapped) / d_amb)
            meas_half = wrapped + wraps * d_amb
            add("capture_index", np.full(n, i, np.int64))
            add("repeat_group", np.full(n, groups[i], np.int64))
            add("frame", np.full(n, int(row["frame"]), np.int64))
            add("row", rows_i)
            add("col", cols_i)
            add("u", u)
            add("v", v)
            add("ray_x", rays[:, 0])
            add("ray_y", rays[:, 1])
            add("ray_z", rays[:, 2])
            add("frequency_hz", np.full(n, f))
            add("frequency_index", np.full(n, f_index[j], np.int64))
            add("phase_rad", phase[j])
            add("amplitude_dn", amp[j])
            add("amplitude_smooth_dn", amp_s[j])
            add("model_distance_m", t)
            add("model_path_m", path)
            add("model_phase_rad", np.mod(2.0 * np.pi * f * path / SPEED_OF_LIGHT, 2.0 * np.pi))
            add("distance_m", bistatic_range(2.0 * meas_half - delay_m, rays, e0))
            add("residual_m", meas_half - half)
            add("neighbour_delta_m", nb)
            add("depth_step_m", nb_step)
            add("neighbour_phasor_re", nb_z[j].real)
            add("neighbour_phasor_im", nb_z[j].imag)
            if spots:
                add("global_re", rho[j].real)
                add("global_im", rho[j].imag)
            # the halo of the frame's own light at several widths, over the point's phasor:
            # its amplitude (noise averaged down) and the phase of its 8 neighbours' light
            # (which shares every smooth bias of the point, not its noise: the point's own
            # pixel is also left out of the halo)
            # (at a depth edge the neighbours see another surface: their measured light is
            # turned back by the ideal geometry's neighbour/own phasor ratio)
            own = 2.0 * amp_s[j] * np.exp(1j * np.angle(ring_at[j] / nb_z[j]))
            for k, (hk, own_w, iq) in enumerate(halo_at):
                ratio = (hk[j] - own_w * iq[j]) / own
                add(f"halo{k}_re", ratio.real)
                add(f"halo{k}_im", ratio.imag)
    n_total = sum(per_capture)
    if n_total == 0:
        raise InputError(str(mset.path), "raw", "no valid point in any frame (no signal above "
                         "the pipeline's amplitude threshold, or nothing of the scene in view)")
    table = pd.DataFrame({k: np.concatenate(v) for k, v in parts.items()})
    cap_idx = table["capture_index"].to_numpy()
    table.insert(1, "capture_id", pd.Categorical.from_codes(
        cap_idx, categories=pd.Index(caps["capture_id"].astype(str))))
    for name, value in zip(("emitter_x_m", "emitter_y_m", "emitter_z_m"), e0, strict=True):
        table[name] = float(value)
    table["capture_distance_m"] = caps["distance_m"].to_numpy(dtype=np.float64)[cap_idx]
    for name in ("tilt_x_deg", "tilt_y_deg", "temperature_c", "integration_time_us",
                 "reflectivity", "ambient_w_m2", "delay_ns"):
        table[name] = caps[name].to_numpy(dtype=np.float64)[cap_idx]
    for name in ("scene", "material"):
        values = caps[name].fillna("").astype(str)
        cats = pd.Index(pd.unique(values))
        table[name] = pd.Categorical.from_codes(cats.get_indexer(values)[cap_idx], categories=cats)
    # the amplitude with its noise averaged down: over repeats (and, flood, neighbouring pixels)
    cells = cell_labels(table)
    cnt = np.bincount(cells)
    table["amplitude_smooth_dn"] = (np.bincount(cells, weights=table["amplitude_smooth_dn"])
                                    / cnt)[cells]
    table.attrs["halo_sigmas_px"] = tuple(halo_sigmas)
    table.attrs["halo_own_weights"] = halo_weights
    table.attrs["set"] = str(mset.path)
    table.attrs["n_frames"] = len(mset)
    table.attrs["illumination"] = cam.illumination
    table.attrs["shape"] = intr.shape
    table.attrs["frequencies_hz"] = tuple(float(f) for f in freqs)
    return table


# ------------------------------------------------------------------------------------------------
# 2. the noise floor
# ------------------------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class NoiseFloor:
    """Per-point noise sigma of one frame's measured distance, and how it was estimated.

    Attributes
    ----------
    sigma_m : ndarray of shape (n,)
        Noise sigma (m) of each row of the point table.
    source : {"repeats", "neighbours"}
        From repeated frames, or (no repeats in the set) from differences of neighbouring
        points of the same frame.
    cells : ndarray of int, shape (n,)
        Cell of each row: rows of one cell measure the same thing (same condition, pixel and
        frequency) in repeated frames.
    n_cells : int
    within_dof : int
        Degrees of freedom of the within-cell deviations (0 without repeats).
    curve : pandas.DataFrame
        The pooled estimates: ``frequency_index, amplitude_dn, sigma_m, dof``.
    group_factor : pandas.DataFrame
        ``repeat_group, frequency_index, factor`` (variance ratio to the amplitude curve).
    """

    sigma_m: NDArray[np.float64]
    source: str
    cells: NDArray[np.int64]
    n_cells: int
    within_dof: int
    curve: pd.DataFrame
    group_factor: pd.DataFrame

    @property
    def rms_m(self) -> float:
        """The noise floor: RMS of the per-point sigmas (m)."""
        return float(np.sqrt(np.mean(self.sigma_m ** 2)))

    @property
    def note(self) -> str:
        if self.source == "repeats":
            return (f"noise floor from {self.within_dof} degrees of freedom of repeated frames "
                    "(within-repeat deviations, pooled by amplitude and condition)")
        return ("no repeated frames in the set: noise floor from differences of neighbouring "
                "points of the same frame (an upper estimate: point-to-point biases such as a "
                "per-pixel pattern add to it); consistency tests are less reliable")


def cell_labels(points: pd.DataFrame) -> NDArray[np.int64]:
    """Label of the (condition, pixel, frequency) cell of every row of the point table."""
    w = int(points["col"].max()) + 1
    h = int(points["row"].max()) + 1
    n_f = int(points["frequency_index"].max()) + 1
    key = ((points["repeat_group"].to_numpy(np.int64) * (h * w)
            + points["row"].to_numpy(np.int64) * w + points["col"].to_numpy(np.int64)) * n_f
           + points["frequency_index"].to_numpy(np.int64))
    codes, _ = pd.factorize(key)
    return codes.astype(np.int64)


def _trimmed_mean(values: NDArray[np.float64]) -> float:
    """Mean of squared deviations after dropping gross outliers (> 6 robust sigmas)."""
    if values.size == 0:
        return float("nan")
    robust = np.median(values) / 0.4549  # median of chi2(1) is 0.4549
    keep = values <= 36.0 * robust if robust > 0 else np.ones(values.size, bool)
    return float(np.mean(values[keep]))


def _curve(log_a: NDArray, var: NDArray, weight: NDArray, n_bins: int):
    """Pooled variance in amplitude-quantile bins: (bin centres, variances, dof)."""
    edges = np.unique(np.quantile(log_a, np.linspace(0, 1, n_bins + 1)))
    if edges.size < 2:
        return (np.array([np.median(log_a)]), np.array([_trimmed_mean(var)]),
                np.array([weight.sum()]))
    idx = np.clip(np.searchsorted(edges, log_a, side="right") - 1, 0, edges.size - 2)
    centres, variances, dofs = [], [], []
    for b in range(edges.size - 1):
        sel = idx == b
        if sel.sum() < 8:
            continue
        centres.append(float(np.median(log_a[sel])))
        variances.append(_trimmed_mean(var[sel]))
        dofs.append(float(weight[sel].sum()))
    return np.array(centres), np.array(variances), np.array(dofs)


def _interp_log(x: NDArray, xc: NDArray, yc: NDArray) -> NDArray:
    """Piecewise-linear interpolation of log variance in log amplitude, linear extrapolation
    with the end slopes (clipped to the physical range: variance ~ A^-3 .. A^+1)."""
    ly = np.log(np.maximum(yc, 1e-300))
    if xc.size == 1:
        return np.full(x.shape, yc[0])
    out = np.interp(x, xc, ly)
    s_lo = np.clip((ly[1] - ly[0]) / max(xc[1] - xc[0], 1e-12), -3.0 * np.log(10), np.log(10))
    s_hi = np.clip((ly[-1] - ly[-2]) / max(xc[-1] - xc[-2], 1e-12), -3.0 * np.log(10), np.log(10))
    lo, hi = x < xc[0], x > xc[-1]
    out[lo] = ly[0] + s_lo * (x[lo] - xc[0])
    out[hi] = ly[-1] + s_hi * (x[hi] - xc[-1])
    return np.exp(out)


def noise_floor(points: pd.DataFrame, /, *, residual: str = "residual_m") -> NoiseFloor:
    """Estimate each point's single-frame noise sigma (see the module docstring).

    Parameters
    ----------
    points : pandas.DataFrame
        A point table (:func:`points_table`).
    residual : str
        The column whose frame-to-frame scatter is the noise (measured minus ideal distance).

    Returns
    -------
    NoiseFloor
    """
    r = points[residual].to_numpy(np.float64)
    fi = points["frequency_index"].to_numpy(np.int64)
    log_a = np.log10(points["amplitude_dn"].to_numpy(np.float64))
    grp = points["repeat_group"].to_numpy(np.int64)
    cells = cell_labels(points)
    n_cells = int(cells.max()) + 1
    count = np.bincount(cells, minlength=n_cells)
    mean = np.bincount(cells, weights=r, minlength=n_cells) / np.maximum(count, 1)
    multi = count[cells] >= 2
    if multi.sum() >= 20:
        source = "repeats"
        nc = count[cells[multi]].astype(np.float64)
        var_pt = (r[multi] - mean[cells[multi]]) ** 2 * nc / (nc - 1.0)
        dof_pt = (nc - 1.0) / nc
        sel_rows = np.flatnonzero(multi)
        within_dof = int(np.sum(count[count >= 2] - 1))
    else:
        source = "neighbours"
        sel_rows, var_pt = _neighbour_pairs(points, r)
        dof_pt = np.full(var_pt.size, 0.5)
        within_dof = 0
    if var_pt.size < 8:
        raise InputError(points.attrs.get("set", "points"), "raw",
                         "too few points to estimate the noise floor (need repeated frames or "
                         "several points per frame)")
    sigma2 = np.empty(len(r))
    curve_rows = []
    n_f = int(fi.max()) + 1
    for j in range(n_f):
        sel = fi[sel_rows] == j
        if not sel.any():
            sel = np.ones(sel_rows.size, bool)
        n_bins = int(np.clip(sel.sum() // 2000, 4, 16))
        xc, yc, dc = _curve(log_a[sel_rows][sel], var_pt[sel], dof_pt[sel], n_bins)
        rows_j = fi == j
        sigma2[rows_j] = _interp_log(log_a[rows_j], xc, yc)
        curve_rows += [{"frequency_index": j, "amplitude_dn": float(10 ** x),
                        "sigma_m": float(np.sqrt(y)), "dof": float(d)}
                       for x, y, d in zip(xc, yc, dc, strict=True)]
    # condition factor: the variance ratio of each (condition, frequency) to the amplitude
    # curve, shrunk toward 1 with a prior weight of 20 degrees of freedom
    key = grp * n_f + fi
    k_sel = key[sel_rows]
    ratio_num = np.bincount(k_sel, weights=var_pt * dof_pt, minlength=int(key.max()) + 1)
    ratio_den = np.bincount(k_sel, weights=sigma2[sel_rows] * dof_pt, minlength=int(key.max()) + 1)
    dof_k = np.bincount(k_sel, weights=dof_pt, minlength=int(key.max()) + 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(ratio_den > 0, ratio_num / ratio_den, 1.0)
    prior = 20.0
    factor = np.clip((dof_k * ratio + prior) / (dof_k + prior), 0.05, 50.0)
    sigma2 = sigma2 * factor[key]
    sigma = np.sqrt(sigma2)
    present = np.flatnonzero(dof_k > 0)
    gf = pd.DataFrame({"repeat_group": present // n_f, "frequency_index": present % n_f,
                       "factor": factor[present], "dof": dof_k[present]})
    return NoiseFloor(sigma, source, cells, n_cells, within_dof, pd.DataFrame(curve_rows), gf)


def screen(points: pd.DataFrame, noise: NoiseFloor, /, *,
           max_phase_noise_rad: float = 0.5) -> tuple[pd.DataFrame, NoiseFloor]:
    """Drop the points too dim to measure a phase: single-frame phase noise above
    ``max_phase_noise_rad`` (there the phase error is far from Gaussian and wraps, and such
    points carry almost no weight anyway). Returns the kept rows and their noise floor."""
    f = points["frequency_hz"].to_numpy(np.float64)
    sigma_rad = noise.sigma_m * 4.0 * np.pi * f / SPEED_OF_LIGHT
    keep = np.isfinite(sigma_rad) & (sigma_rad <= max_phase_noise_rad)
    if keep.all():
        return points, noise
    if not keep.any():
        raise InputError(points.attrs.get("set", "points"), "raw",
                         f"no point with a phase noise below {max_phase_noise_rad} rad (too dim)")
    attrs = dict(points.attrs)
    kept = points[keep].reset_index(drop=True)
    kept.attrs.update(attrs)
    cells = pd.factorize(noise.cells[keep])[0].astype(np.int64)
    return kept, dataclasses.replace(noise, sigma_m=noise.sigma_m[keep], cells=cells,
                                     n_cells=int(cells.max()) + 1)


def _neighbour_pairs(points: pd.DataFrame, r: NDArray[np.float64]):
    """Rows and half squared differences to the nearest point of the same frame and frequency."""
    from scipy.spatial import cKDTree

    key = (points["capture_index"].to_numpy(np.int64) * 64
           + points["frequency_index"].to_numpy(np.int64))
    u = points["u"].to_numpy(np.float64)
    v = points["v"].to_numpy(np.float64)
    rows_out, var_out = [], []
    order = np.argsort(key, kind="stable")
    bounds = np.flatnonzero(np.diff(key[order])) + 1
    for idx in np.split(order, bounds):
        if idx.size < 2:
            continue
        tree = cKDTree(np.column_stack([u[idx], v[idx]]))
        _, nn = tree.query(np.column_stack([u[idx], v[idx]]), k=2)
        j = idx[nn[:, 1]]
        first = idx < j  # each pair once
        rows_out.append(idx[first])
        var_out.append(0.5 * (r[idx[first]] - r[j[first]]) ** 2)
    if not rows_out:
        return np.zeros(0, np.int64), np.zeros(0)
    return np.concatenate(rows_out), np.concatenate(var_out)


# ------------------------------------------------------------------------------------------------
# 3. the model and its fit
# ------------------------------------------------------------------------------------------------

@dataclass(eq=False)
class Term:
    """One part of the model: dense columns (m per unit coefficient) and/or fixed offsets."""

    name: str
    columns: NDArray[np.float64]  # (n, k), k may be 0
    labels: NDArray[np.int64] | None = None  # fixed-effect labels (< 0: none)
    effect: Effect | None = None
    column_names: tuple[str, ...] = ()

    @property
    def k(self) -> int:
        return int(self.columns.shape[1])


def nuisance_term(points: pd.DataFrame, /) -> Term:
    """Global offset and scale per frequency: ``offset_f + scale_f * model_distance_m``."""
    fi = points["frequency_index"].to_numpy(np.int64)
    d = points["model_distance_m"].to_numpy(np.float64)
    n_f = int(fi.max()) + 1
    cols, names = [], []
    for j in range(n_f):
        sel = (fi == j).astype(np.float64)
        cols += [sel, sel * d]
        names += [f"offset_m_f{j}", f"scale_f{j}"]
    return Term("nuisance", np.column_stack(cols), None, None, tuple(names))


def user_call(effect: Effect, method: str, /, *args: Any) -> Any:
    """``effect.method(*args)``. An effect of the user's own (a class outside tofeval) that
    raises is bad input, not a bug of tofeval: its error becomes an :class:`InputError` that
    names the class and the method (one line, exit code 2 on the command line)."""
    try:
        return getattr(effect, method)(*args)
    except InputError:
        raise
    except Exception as exc:
        cls = type(effect)
        if cls.__module__.partition(".")[0] == "tofeval":
            raise
        raise InputError(f"{cls.__module__}:{cls.__qualname__}", method,
                         f"raised {type(exc).__name__}: {exc}") from exc


def effect_terms(points: pd.DataFrame, effects: Sequence[Effect], /) -> list[Term]:
    """The signature of every effect as a Term (effects without a signature are skipped)."""
    out = []
    n = len(points)
    for eff in effects:
        cols = user_call(eff, "basis", points)
        labels = user_call(eff, "groups", points)
        if cols is None and labels is None:
            continue
        cols = np.zeros((n, 0)) if cols is None else np.asarray(cols, dtype=np.float64)
        if cols.ndim == 1:
            cols = cols[:, None]
        if cols.shape[0] != n:
            raise InputError(eff.name, "basis", f"returned {cols.shape[0]} rows for {n} points")
        cols = np.where(np.isfinite(cols), cols, 0.0)
        if labels is not None:
            labels = np.asarray(labels, dtype=np.int64)
            if labels.shape != (n,):
                raise InputError(eff.name, "groups", f"returned shape {labels.shape}, not ({n},)")
        out.append(Term(eff.name, cols, labels, eff))
    return out


def absorb(matrix: NDArray[np.float64], weight: NDArray[np.float64],
           label_sets: Sequence[NDArray[np.int64]], /, *, tol: float = 1e-10,
           max_iter: int = 200) -> NDArray[np.float64]:
    """Project out fixed effects: ``M - P M`` with P the weighted projection on the labels.

    In standardised space (rows divided by sigma) a fixed offset of label g is the column
    ``weight * [label == g]`` with ``weight = 1 / sigma``; its projection of a column y is
    ``weight * sum_g(weight y) / sum_g(weight^2)``. Several label sets are absorbed by
    alternating projections (converging to the projection on their joint span).

    Parameters
    ----------
    matrix : ndarray of shape (n,) or (n, m)
    weight : ndarray of shape (n,)
    label_sets : sequence of ndarray of int, shape (n,)
        Labels < 0 have no offset.
    """
    m = np.array(matrix, dtype=np.float64, copy=True)
    one_d = m.ndim == 1
    if one_d:
        m = m[:, None]
    if not label_sets:
        return m[:, 0] if one_d else m
    ops = [_projector(lab, weight) for lab in label_sets]
    for it in range(max_iter if len(ops) > 1 else 1):
        change = 0.0
        for proj in ops:
            delta = proj(m)
            m -= delta
            change = max(change, float(np.max(np.abs(delta))) if delta.size else 0.0)
        scale = float(np.max(np.abs(m))) if m.size else 0.0
        if len(ops) == 1 or change <= tol * max(scale, 1e-300) or it == max_iter - 1:
            break
    return m[:, 0] if one_d else m


def _label_codes(labels: NDArray[np.int64]) -> NDArray[np.int64]:
    """Each row's fixed offset: labels numbered 0, 1, ... in order of appearance (-1: none)."""
    labels = np.asarray(labels, dtype=np.int64)
    ok = labels >= 0
    codes = np.full(labels.shape, -1, np.int64)
    if ok.any():
        codes[ok] = pd.factorize(labels[ok])[0]
    return codes


def _projector(labels: NDArray[np.int64], weight: NDArray[np.float64]):
    """The weighted projection on the fixed offsets of ``labels`` (see :func:`absorb`)."""
    codes = _label_codes(labels)
    ok = codes >= 0
    g = int(codes.max()) + 1 if ok.any() else 0
    rows = np.flatnonzero(ok)
    c_ok = codes[rows]
    w_ok = weight[rows]
    denom = np.bincount(c_ok, weights=w_ok * w_ok, minlength=g)
    inv = np.where(denom > 0, 1.0 / np.maximum(denom, 1e-300), 0.0)

    def coef(m: NDArray[np.float64]) -> NDArray[np.float64]:
        out = np.empty((g, m.shape[1]))
        for c in range(m.shape[1]):
            out[:, c] = np.bincount(c_ok, weights=w_ok * m[rows, c], minlength=g)
        return out * inv[:, None]

    def proj(m: NDArray[np.float64]) -> NDArray[np.float64]:
        out = np.zeros_like(m)
        out[rows] = w_ok[:, None] * coef(m)[c_ok]
        return out

    proj.n_groups = g  # type: ignore[attr-defined]
    proj.coef = coef  # type: ignore[attr-defined]
    proj.codes = codes  # type: ignore[attr-defined]
    return proj


def drop_absorbed(before: NDArray[np.float64], after: NDArray[np.float64], /, *,
                  rtol: float = 1e-6) -> NDArray[np.float64]:
    """Zero the columns that the fixed effects absorbed (norm fell below ``rtol`` of its own):
    they are collinear with the offsets (a global offset beside per-pixel offsets)."""
    n0 = np.linalg.norm(before, axis=0)
    n1 = np.linalg.norm(after, axis=0)
    gone = n1 <= rtol * np.maximum(n0, 1e-300)
    if gone.any():
        after = after.copy()
        after[:, gone] = 0.0
    return after


def solve_gram(gram: NDArray[np.float64], rhs: NDArray[np.float64], /, *,
               rtol: float = 1e-10, inverse: bool = True,
               ) -> tuple[NDArray[np.float64], NDArray[np.float64], int]:
    """Least squares from normal equations: ``(beta, inverse, rank)``.

    Columns are scaled to unit norm, then a pivoted Cholesky factorisation (LAPACK ``dpstrf``)
    keeps the columns whose remaining variance exceeds ``rtol`` (rank-deficient designs: the
    others get a zero coefficient and zero rows/columns in the inverse). ``inverse=False``
    skips the inverse (zeros are returned).
    """
    from scipy.linalg import cho_solve, lapack

    gram = np.asarray(gram, dtype=np.float64)
    rhs = np.asarray(rhs, dtype=np.float64)
    k = gram.shape[0]
    beta = np.zeros((k, *rhs.shape[1:]))
    out = np.zeros((k, k))
    if k == 0:
        return beta, out, 0
    d = np.sqrt(np.clip(np.diag(gram), 0.0, None))
    live = np.flatnonzero(d > 0)
    if live.size == 0:
        return beta, out, 0
    inv_d = 1.0 / d[live]
    g = gram[np.ix_(live, live)] * inv_d[:, None] * inv_d[None, :]
    c, piv, rank, info = lapack.dpstrf(g, lower=1, tol=rtol)
    if info < 0 or rank == 0:
        return beta, out, 0
    sel = piv[:rank] - 1
    chol = np.tril(c[:rank, :rank])
    scale = inv_d[sel]
    b = rhs[live][sel] * (scale if rhs.ndim == 1 else scale[:, None])
    x = cho_solve((chol, True), b)
    cols = live[sel]
    beta[cols] = x * (scale if rhs.ndim == 1 else scale[:, None])
    if inverse:
        inv = cho_solve((chol, True), np.eye(rank))
        out[np.ix_(cols, cols)] = inv * scale[:, None] * scale[None, :]
    return beta, out, int(rank)


@dataclass(eq=False)
class Fit:
    """A fitted model.

    Attributes
    ----------
    terms : list of Term
    coef : dict of str to ndarray
        Dense coefficients per term.
    offsets : dict of str to ndarray
        Fitted fixed offsets (m) per term with labels, one per distinct label.
    cov : ndarray
        Covariance of all dense coefficients (scaled by max(1, chi2/dof)).
    residual_m : ndarray of shape (n,)
        Measured minus model (m).
    chi2, dof : float
    rank : int
        Rank of the dense design plus the number of fixed offsets.
    """

    terms: list[Term]
    coef: dict[str, NDArray[np.float64]]
    offsets: dict[str, NDArray[np.float64]]
    cov: NDArray[np.float64]
    residual_m: NDArray[np.float64]
    chi2: float
    dof: float
    rank: int
    slices: dict[str, slice] = field(default_factory=dict)
    target_m: NDArray[np.float64] | None = None  # what the (linearised) terms fit
    #: the fitted bias (m) of the terms that delay the light (the nuisance terms and every
    #: ``Effect.delays_light``), per row: what moves the phase the demodulator sees
    delay_m: NDArray[np.float64] | None = None

    @property
    def chi2_per_dof(self) -> float:
        return self.chi2 / self.dof if self.dof > 0 else float("nan")

    def parameters(self) -> tuple[dict[str, dict[str, float]], dict[str, dict[str, float]]]:
        """Named parameters and their standard uncertainties, per term."""
        params: dict[str, dict[str, float]] = {}
        sigmas: dict[str, dict[str, float]] = {}
        for term in self.terms:
            beta = self.coef[term.name]
            sl = self.slices[term.name]
            cov = self.cov[sl, sl]
            if term.effect is None:
                names = term.column_names
                params[term.name] = {n: float(b) for n, b in zip(names, beta, strict=True)}
                sigmas[term.name] = {n: float(np.sqrt(max(cov[i, i], 0.0)))
                                     for i, n in enumerate(names)}
                continue
            p: dict[str, float] = {}
            s: dict[str, float] = {}
            if term.k:
                p = dict(user_call(term.effect, "parameters_from_fit", beta))
                s = _propagate(term.effect, beta, cov, p)
            if term.labels is not None and term.name in self.offsets:
                p.update(user_call(term.effect, "group_parameters", self.offsets[term.name]))
            params[term.name] = p
            sigmas[term.name] = s
        return params, sigmas


def _propagate(effect: Effect, beta, cov, p0: dict[str, float]) -> dict[str, float]:
    """Standard uncertainty of each named parameter (numerical Jacobian of parameters_from_fit)."""
    names = list(p0)
    base = np.array([p0[n] for n in names], dtype=np.float64)
    k = len(beta)
    jac = np.zeros((len(names), k))
    step = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    step = np.where(step > 0, step, 1e-9 * np.maximum(np.abs(beta), 1.0))
    for i in range(k):
        b = beta.copy()
        b[i] += step[i]
        p = user_call(effect, "parameters_from_fit", b)
        jac[:, i] = (np.array([p.get(n, np.nan) for n in names]) - base) / step[i]
    var = np.einsum("ij,jk,ik->i", jac, cov, jac)
    return {n: float(np.sqrt(v)) if np.isfinite(v) and v >= 0 else float("nan")
            for n, v in zip(names, var, strict=True)}


def fit_model(points: pd.DataFrame, sigma_m: NDArray[np.float64], terms: Sequence[Term], /, *,
              residual: str = "residual_m", max_iter: int = 30) -> Fit:
    """Weighted least squares of the residual on the terms (see :func:`absorb`, :func:`solve_gram`).

    Parameters
    ----------
    points : pandas.DataFrame
        The point table.
    sigma_m : ndarray of shape (n,)
        Noise sigma of each row (the weights are 1 / sigma^2).
    terms : sequence of Term
    residual : str
        The column fitted (measured minus ideal, m).

    max_iter : int
        Gauss-Newton iterations for nonlinear effects (``Effect.nonlinear``).

    Returns
    -------
    Fit
        Its ``terms`` are linearised at the fitted parameters and ``target_m`` is the residual
        they fit (the measured residual minus the nonlinear effects' exact bias plus their
        linearisation), so that other fits (the diagnosis) can extend the model linearly.
    """
    r = points[residual].to_numpy(np.float64)
    w = 1.0 / np.asarray(sigma_m, dtype=np.float64)
    terms = list(terms)
    fit = _fit_nonlinear(points, r, w, terms, max_iter)
    fit.delay_m = delay_bias_m(fit)
    demod = [i for i, t in enumerate(terms) if t.effect is not None and t.effect.reads_demod_phase]
    if not demod or "model_phase_rad" not in points:
        return fit
    # The wobble acts on the phase the demodulator receives, which the fitted delays move:
    # evaluate its basis there and fit again, until that phase stops moving. A fixed point of
    # contraction |dw/dphi| (a few %), so a few passes.
    to_rad = 4.0 * np.pi * points["frequency_hz"].to_numpy(np.float64) / SPEED_OF_LIGHT
    moved = np.zeros(len(r))
    for _ in range(DEMOD_MAX_PASSES):
        if float(np.max(np.abs((fit.delay_m - moved) * to_rad), initial=0.0)) <= DEMOD_TOL_RAD:
            break
        moved = fit.delay_m
        with demod_phase_column(points, moved):
            for i in demod:
                terms[i] = _rebuilt(points, terms[i])
        fit = _fit_nonlinear(points, r, w, terms, max_iter)
        fit.delay_m = delay_bias_m(fit)
    return fit


#: the phase the demodulator sees has converged when a pass moves it by less than this: the
#: wobble's slope |dw/dphi| is at most ~0.1 rad/rad, so the fitted wobble is then within 1e-6
#: rad (0.24 um of distance at 100 MHz) of the fixed point's, far below any noise floor
DEMOD_TOL_RAD = 1e-5
#: at most this many fits of the demodulator's phase (|dw/dphi| of a few % converges in ~5)
DEMOD_MAX_PASSES = 20


@contextlib.contextmanager
def demod_phase_column(points: pd.DataFrame, delay_m: NDArray[np.float64] | None, /):
    """``points[DEMOD_PHASE_COLUMN]`` while the block runs: the ideal phase ``model_phase_rad``
    plus the phase of ``delay_m`` (m of distance per row; None: no delay), wrapped to
    ``[0, 2 pi)``; any earlier column of that name is restored afterwards."""
    before = points[DEMOD_PHASE_COLUMN].copy() if DEMOD_PHASE_COLUMN in points else None
    phase = points["model_phase_rad"].to_numpy(np.float64)
    if delay_m is not None:
        f = points["frequency_hz"].to_numpy(np.float64)
        phase = phase + 4.0 * np.pi * f * np.asarray(delay_m, dtype=np.float64) / SPEED_OF_LIGHT
    points[DEMOD_PHASE_COLUMN] = np.mod(phase, 2.0 * np.pi)
    try:
        yield points
    finally:
        if before is None:
            del points[DEMOD_PHASE_COLUMN]
        else:
            points[DEMOD_PHASE_COLUMN] = before


def _rebuilt(points: pd.DataFrame, term: Term) -> Term:
    """``term`` with its effect's signature evaluated again on ``points``."""
    new = effect_terms(points, [term.effect])
    return new[0] if new else Term(term.name, np.zeros((len(points), 0)), None, term.effect)


def term_bias_m(fit: Fit, term: Term) -> NDArray[np.float64]:
    """The fitted bias (m) of one term at every row: its columns times its coefficients plus its
    fixed offsets."""
    n = len(fit.residual_m)
    bias = term.columns @ fit.coef[term.name] if term.k else np.zeros(n)
    if term.labels is not None and term.name in fit.offsets:
        codes = _label_codes(term.labels)
        off = fit.offsets[term.name]
        bias = bias + np.where(codes >= 0, off[np.maximum(codes, 0)], 0.0)
    return bias


def delay_bias_m(fit: Fit) -> NDArray[np.float64]:
    """The summed fitted bias (m) of the terms that delay the light: the nuisance terms (the
    camera's fixed delay, its clock's scale) and every ``Effect.delays_light``."""
    total = np.zeros(len(fit.residual_m))
    for term in fit.terms:
        if term.effect is None or term.effect.delays_light:
            total += term_bias_m(fit, term)
    return total


def _fit_nonlinear(points: pd.DataFrame, r: NDArray[np.float64], w: NDArray[np.float64],
                   terms: list[Term], max_iter: int) -> Fit:
    """The linear fit, then Gauss-Newton for the nonlinear effects (``Effect.nonlinear``)."""
    fit = _fit_linear(r, w, terms)
    nl = [i for i, t in enumerate(terms) if t.effect is not None and t.effect.nonlinear and t.k]
    if not nl:
        return fit
    theta = {i: fit.coef[terms[i].name] for i in nl}
    for _ in range(max_iter):
        target = r.copy()
        new_terms = list(terms)
        for i in nl:
            t = terms[i]
            jac = np.asarray(user_call(t.effect, "basis_at", points, theta[i]), dtype=np.float64)
            th = np.asarray(theta[i], dtype=np.float64)[:jac.shape[1]]
            target -= user_call(t.effect, "predict", points, th) - jac @ th
            new_terms[i] = Term(t.name, jac, t.labels, t.effect, t.column_names)
        fit = _fit_linear(target, w, new_terms)
        step = max(float(np.max(np.abs(fit.coef[terms[i].name] - theta[i][:new_terms[i].k])))
                   for i in nl)
        theta = {i: fit.coef[terms[i].name] for i in nl}
        scale = max(float(np.max(np.abs(theta[i]))) for i in nl)
        if step <= 1e-9 * max(scale, 1e-6):
            break
    return fit


def _fit_linear(r: NDArray[np.float64], w: NDArray[np.float64], terms: list[Term]) -> Fit:
    slices, start = {}, 0
    for t in terms:
        slices[t.name] = slice(start, start + t.k)
        start += t.k
    x = np.column_stack([t.columns for t in terms]) if start else np.zeros((len(r), 0))
    ys = r * w
    xs = x * w[:, None]
    label_sets = [t.labels for t in terms if t.labels is not None]
    both = absorb(np.column_stack([ys, xs]), w, label_sets)
    ya, xa = both[:, 0], both[:, 1:]
    if label_sets:
        xa = drop_absorbed(xs, xa)
    beta, pinv, rank = solve_gram(xa.T @ xa, xa.T @ ya)
    e = ya - xa @ beta
    chi2 = float(e @ e)
    n_fe = 0
    offsets: dict[str, NDArray[np.float64]] = {}
    if label_sets:
        # the fixed offsets, from the residual of the dense part
        rest = (ys - xs @ beta)
        comps = _fe_components(rest, w, [t for t in terms if t.labels is not None])
        offsets = comps
        n_fe = sum(int(v.size) for v in comps.values())
    dof = float(len(r) - rank - n_fe)
    scale = max(1.0, chi2 / dof) if dof > 0 else 1.0
    coef = {t.name: beta[slices[t.name]] for t in terms}
    return Fit(terms, coef, offsets, pinv * scale, e / w, chi2, dof, rank + n_fe, slices, r)


def _fe_components(rest: NDArray[np.float64], w: NDArray[np.float64], terms: list[Term]):
    """Offsets (m) of each fixed-effect term, by alternating weighted means of ``rest``."""
    ops = [_projector(t.labels, w) for t in terms]
    coefs = [np.zeros(op.n_groups) for op in ops]
    y = rest.copy()
    for it in range(200 if len(ops) > 1 else 1):
        change = 0.0
        for i, op in enumerate(ops):
            c = op.coef(y[:, None])[:, 0]
            coefs[i] += c
            delta = w * np.where(op.codes >= 0, c[np.maximum(op.codes, 0)], 0.0)
            y -= delta
            change = max(change, float(np.max(np.abs(delta))) if delta.size else 0.0)
        if len(ops) == 1 or change < 1e-12 or it == 199:
            break
    return {t.name: c for t, c in zip(terms, coefs, strict=True)}


# ------------------------------------------------------------------------------------------------
# 4. residuals against the conditions
# ------------------------------------------------------------------------------------------------

def _variable_values(points: pd.DataFrame, variable: str):
    """(values, kind) of a named variable; kind: category, values, quantile, log or linear."""
    if variable == "distance_m":
        d = points["capture_distance_m"].to_numpy(np.float64)
        if np.all(np.isfinite(d)) and np.unique(d).size <= _MAX_CATEGORIES:
            return d, "values"
        return points["model_distance_m"].to_numpy(np.float64), "quantile"
    if variable == "amplitude":
        return points["amplitude_dn"].to_numpy(np.float64), "log"
    if variable == "frequency":
        return points["frequency_hz"].to_numpy(np.float64), "values"
    if variable in ("row", "col"):
        return points[variable].to_numpy(np.float64), "linear"
    col = points[variable]
    if isinstance(col.dtype, pd.CategoricalDtype):
        return col, "category"
    if col.dtype == object or pd.api.types.is_string_dtype(col.dtype):
        return col.astype(str).to_numpy(), "category"
    vals = col.to_numpy(np.float64)
    if np.unique(vals[np.isfinite(vals)]).size <= _MAX_CATEGORIES:
        return vals, "values"
    return vals, "quantile"


def varying_variables(points: pd.DataFrame, /) -> list[str]:
    """Condition variables the set varies, then amplitude, frequency (if several), row, col."""
    out = []
    for v in CONDITION_VARIABLES:
        vals, _ = _variable_values(points, v)
        if pd.Series(vals).nunique(dropna=True) > 1 if not isinstance(vals, pd.Series) \
                else vals.nunique(dropna=True) > 1:
            out.append(v)
    out.append("amplitude")
    if points["frequency_hz"].nunique() > 1:
        out.append("frequency")
    out += ["row", "col"]
    return out


def bin_codes(points: pd.DataFrame, variable: str, /) -> tuple[NDArray[np.int64], list[tuple]]:
    """Bin of every row for a variable, and each bin's (label, low, high)."""
    vals, kind = _variable_values(points, variable)
    if kind == "category" and isinstance(getattr(vals, "dtype", None), pd.CategoricalDtype):
        cats = vals.cat.categories
        codes = vals.cat.codes.to_numpy(np.int64)
        used = np.unique(codes)
        remap = np.full(len(cats), -1, np.int64)
        remap[used] = np.arange(used.size)
        return remap[codes], [(str(cats[u]), float("nan"), float("nan")) for u in used]
    if kind in ("category", "values"):
        codes, uniq = pd.factorize(vals, sort=True)
        bins = [(str(u), float(u) if kind == "values" else float("nan"),
                 float(u) if kind == "values" else float("nan")) for u in uniq]
        return codes.astype(np.int64), bins
    x = np.log10(np.maximum(vals, 1e-300)) if kind == "log" else vals
    if kind == "linear":
        lo, hi = float(np.nanmin(x)), float(np.nanmax(x))
        edges = np.linspace(lo, hi + 1e-9, 9)
    else:
        edges = np.unique(np.nanquantile(x, np.linspace(0, 1, _N_QUANTILE_BINS + 1)))
    if edges.size < 2:
        edges = np.array([np.nanmin(x), np.nanmax(x) + 1e-9])
    codes = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, edges.size - 2)
    conv = (lambda e: float(10 ** e)) if kind == "log" else float
    bins = [(f"{conv(edges[b]):.6g}..{conv(edges[b + 1]):.6g}", conv(edges[b]), conv(edges[b + 1]))
            for b in range(edges.size - 1)]
    return codes.astype(np.int64), bins


def residual_bins(points: pd.DataFrame, residual_m: NDArray[np.float64],
                  sigma_m: NDArray[np.float64], /, *, variables: Iterable[str] | None = None,
                  per_frequency: bool = True) -> pd.DataFrame:
    """Weighted mean residual per bin of every variable, with its standard error.

    Each bin's mean is weighted by 1 / sigma^2 and its standard error is ``1 / sqrt(sum w)``
    (noise only). A bin *fails* when ``|mean| > 3`` standard errors.

    Returns
    -------
    pandas.DataFrame
        ``variable, frequency_hz (NaN: all frequencies), bin, low, high, n, mean_residual_m,
        standard_error_m, z, failing``.
    """
    r = np.asarray(residual_m, dtype=np.float64)
    w = 1.0 / np.asarray(sigma_m, dtype=np.float64) ** 2
    variables = list(varying_variables(points) if variables is None else variables)
    freqs = points["frequency_hz"].to_numpy(np.float64)
    uniq_f = np.unique(freqs)[::-1]
    rows = []
    for var in variables:
        codes, bins = bin_codes(points, var)
        splits = [(np.nan, np.ones(len(r), bool))]
        if per_frequency and var != "frequency" and uniq_f.size > 1:
            splits = [(float(f), freqs == f) for f in uniq_f]
        for f, fsel in splits:
            c = codes[fsel]
            nb = len(bins)
            sw = np.bincount(c, weights=w[fsel], minlength=nb)
            swr = np.bincount(c, weights=w[fsel] * r[fsel], minlength=nb)
            cnt = np.bincount(c, minlength=nb)
            for b in range(nb):
                if cnt[b] < 3 or sw[b] <= 0:
                    continue
                mean = swr[b] / sw[b]
                se = 1.0 / math.sqrt(sw[b])
                label, lo, hi = bins[b]
                rows.append({"variable": var, "frequency_hz": f, "bin": label, "low": lo,
                             "high": hi, "n": int(cnt[b]), "mean_residual_m": float(mean),
                             "standard_error_m": float(se), "z": float(mean / se),
                             "failing": bool(abs(mean) > _FAIL_SE * se)})
    return pd.DataFrame(rows, columns=["variable", "frequency_hz", "bin", "low", "high", "n",
                                       "mean_residual_m", "standard_error_m", "z", "failing"])


def sensor_map(points: pd.DataFrame, residual_m: NDArray[np.float64], /, *,
               tile_px: int | None = None) -> NDArray[np.float64]:
    """Mean residual (m) over the sensor in square tiles, ``(H / tile, W / tile)`` (NaN: empty)."""
    h, w = points.attrs.get("shape", (int(points["row"].max()) + 1, int(points["col"].max()) + 1))
    if tile_px is None:
        # h, w may be NumPy integers, and round() of a NumPy float may not give an int (NumPy 1.x)
        tile_px = max(1, int(round(max(h, w) / 32)))  # noqa: RUF046
    th, tw = -(-h // tile_px), -(-w // tile_px)
    idx = ((points["row"].to_numpy(np.int64) // tile_px) * tw
           + points["col"].to_numpy(np.int64) // tile_px)
    s = np.bincount(idx, weights=np.asarray(residual_m, np.float64), minlength=th * tw)
    n = np.bincount(idx, minlength=th * tw)
    with np.errstate(invalid="ignore", divide="ignore"):
        out = s / n
    return np.where(n > 0, out, np.nan).reshape(th, tw)


# ------------------------------------------------------------------------------------------------
# the comparison
# ------------------------------------------------------------------------------------------------

def resolve_effects(effects: Iterable[Any] | str | None, params: dict | None = None, /, *,
                    source: object = "--effects") -> list[Effect]:
    """Effect objects from names (catalog or ``package.module:Class``), objects or a comma list."""
    if effects is None:
        return []
    if isinstance(effects, str):
        effects = [e.strip() for e in effects.split(",") if e.strip()]
    effects = list(effects)
    names = [e for e in effects if isinstance(e, str)]
    built = iter(build_effects(names, {k: v for k, v in (params or {}).items() if k in names},
                               source=source))
    out = []
    for e in effects:
        if isinstance(e, Effect):
            out.append(e)
        elif isinstance(e, type) and issubclass(e, Effect):
            out.append(e())
        else:
            out.append(next(built))
    seen = set()
    for e in out:
        if e.name in seen:
            raise InputError(source, e.name, "effect listed twice")
        seen.add(e.name)
        cls = type(e)
        if not any(getattr(cls, m) is not getattr(Effect, m) for m in _EFFECT_METHODS):
            raise InputError(source, f"{cls.__module__}:{cls.__qualname__}",
                             "defines no basis, groups or forward hook: it would add nothing "
                             "to the model")
    return out


#: what an effect may define (tofeval.effects.base): one of them at least, or it does nothing
_EFFECT_METHODS = ("basis", "groups", "emitter", "correlation", "returns", "delay", "phasors",
                   "background", "taps", "raw")


@dataclass(eq=False)
class Comparison:
    """The model fitted to a set: parameters, residuals, noise floor and failing bins."""

    set_name: str
    model_effects: list[str]
    fit: Fit
    noise: NoiseFloor
    points: pd.DataFrame
    parameters: dict[str, dict[str, float]]
    uncertainties: dict[str, dict[str, float]]
    _bins: pd.DataFrame | None = None

    @property
    def bins(self) -> pd.DataFrame:
        """Every bin of :func:`residual_bins` (computed on first use)."""
        if self._bins is None:
            self._bins = residual_bins(self.points, self.fit.residual_m, self.noise.sigma_m)
        return self._bins

    @property
    def residual_m(self) -> NDArray[np.float64]:
        return self.fit.residual_m

    @property
    def residual_rms_m(self) -> float:
        return float(np.sqrt(np.mean(self.fit.residual_m ** 2)))

    @property
    def noise_floor_m(self) -> float:
        return self.noise.rms_m

    @property
    def chi2_per_dof(self) -> float:
        return float(self.fit.chi2_per_dof)

    @property
    def failing_bins(self) -> pd.DataFrame:
        return self.bins[self.bins["failing"]].sort_values("z", key=np.abs, ascending=False)

    @property
    def n_points(self) -> int:
        return len(self.points)

    @property
    def n_frames(self) -> int:
        return int(self.points.attrs.get("n_frames", self.points["capture_index"].nunique()))

    def to_json(self) -> dict[str, Any]:
        """The ``compare --json`` document (issue 5 keys, then ``uncertainties`` and counts)."""
        fb = [{k: _json_value(v) for k, v in row.items()}
              for row in self.failing_bins.drop(columns="failing").to_dict("records")]
        return {
            "set": self.set_name,
            "model_effects": list(self.model_effects),
            "parameters": _json_value(self.parameters),
            "residual_rms_m": self.residual_rms_m,
            "noise_floor_m": self.noise_floor_m,
            "chi2_per_dof": self.chi2_per_dof,
            "failing_bins": fb,
            "uncertainties": _json_value(self.uncertainties),
            "n_frames": self.n_frames,
            "n_points": self.n_points,
            "noise_source": self.noise.source,
        }


def _json_value(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _json_value(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_json_value(x) for x in v]
    if isinstance(v, np.integer | int) and not isinstance(v, bool):
        return int(v)
    if isinstance(v, np.floating | float):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.bool_):
        return bool(v)
    return v


def compare_points(points: pd.DataFrame, noise: NoiseFloor, effects: Sequence[Effect], /, *,
                   set_name: str | None = None) -> Comparison:
    """Fit nuisance + ``effects`` to a point table with a known noise floor."""
    terms = [nuisance_term(points), *effect_terms(points, effects)]
    with blas_threads(1):
        fit = fit_model(points, noise.sigma_m, terms)
    params, sig = fit.parameters()
    return Comparison(set_name or points.attrs.get("set", ""), [e.name for e in effects], fit,
                      noise, points, params, sig)


def compare(source: Any, /, *, effects: Iterable[Any] | str | None = (), params: dict | None = None,
            pipeline: Any = None, max_points_per_frame: int | None = 4096,
            points: pd.DataFrame | None = None, noise: NoiseFloor | None = None) -> Comparison:
    """Compare the model (ideal geometry + ``effects`` + nuisance) with a measurement set.

    Parameters
    ----------
    source : MeasurementSet or path
    effects : names, Effect objects, or a comma-separated string
        Built-in names (physics.md section 9) or ``package.module:Class``.
    params : dict, optional
        Parameters per effect name (for effects whose signature depends on them).
    pipeline : PipelineConfig, optional
    max_points_per_frame : int or None
        See :func:`points_table`.
    points, noise : optional
        A point table and noise floor already computed for this set (reused by ``--before``).

    Returns
    -------
    Comparison
    """
    eff = resolve_effects(effects, params)
    if points is None:
        points = points_table(source, pipeline=pipeline, max_points_per_frame=max_points_per_frame)
    if noise is None:
        points, noise = screen(points, noise_floor(points))
    return compare_points(points, noise, eff)
