"""The flood pipeline as one fused numba kernel: raw samples to depth in one pass over memory.

The pixels run in blocks of ``BLOCK_PX`` (raster order); each step is one short loop over the
block, whose temporaries stay in L1/L2, so the raw samples are read once and every result is
written once. The arithmetic loops vectorise (LLVM, AVX2 width 4 here); the table reads
(gathers: wobble nodes, unwrapping distances) are scalar loops of their own, because numba
cannot tell LLVM that the tables do not alias the outputs.

Per pixel and frequency: ``I = S1 - S3``, ``Q = S2 - S4``, ``A = sqrt(I^2 + Q^2) / 2``,
``phi = atan2(Q, I)`` wrapped to ``[0, 2 pi)``, the wobble correction at the measured phase (the
pixel's own table, or the global table plus the pixel's offset), the temperature offset and the
wrap; then the dual-frequency unwrapping (the look-up of
:func:`tofeval.pipeline.unwrap._pair_table`, the same cells as :func:`tofeval.pipeline.unwrap._unwrap_wrapped`), the bistatic range, the
validity rules and ``xyz = t * ray``. The order of every floating-point operation is the one of
the numpy pipeline it replaces (:mod:`tofeval.pipeline.process`), so that results agree to the
last bit except where noted:

- ``atan2`` is :func:`_atan2`, a vectorisable float64 form without a library call: octant
  reduction to ``t in [0, tan(pi/8)]`` and ``atan t = t + t^3 P(t^2)``, ``P`` a degree-10 polynomial (Chebyshev
  fit of the Taylor series; its own error < 1e-17 rad). Its total error is a few units in the last
  place of the result: measured < 1e-15 rad against ``numpy.arctan2`` over 10^7 phasors
  (tests/pipeline/test_flood_kernel.py), i.e. < 3e-16 m of distance at 100 MHz.
- the wobble cubic is evaluated in float64 from the float32 table nodes (the numpy path evaluates
  it in float32): closer to the float64 formula of :meth:`WobbleTable.error_at`.

No fastmath: the NaN tests (no signal, NaN samples) and the exact rounding of ``I^2 + Q^2`` (an
FMA would change amplitudes at threshold ties) must stay as written.

Threads: :func:`flood_kernel` splits the pixels into runs of whole chunks, one per thread, and
runs the (GIL-free) kernel on each from a small thread pool; ``threads`` chooses how many
(results identical for any number).
"""

from __future__ import annotations

import functools
import itertools
import math
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from numba import njit
from scipy.constants import c as SPEED_OF_LIGHT

TWO_PI = 2.0 * math.pi
HALF_PI = 0.5 * math.pi
QUARTER_PI = 0.25 * math.pi
TAN_PI_8 = math.sqrt(2.0) - 1.0

# atan(t) = t + t^3 P(t^2) on 0 <= t <= tan(pi/8): Chebyshev fit (degree 10 in z = t^2) of
# the Taylor series (atan t - t) / t^3 = -1/3 + z/5 - z^2/7 + ...; max |error| of t^3 P 8e-18.
_P0 = -0.3333333333333333
_P1 = 0.1999999999999502
_P2 = -0.14285714284610704
_P3 = 0.11111111012533093
_P4 = -0.0909090450557536
_P5 = 0.07692182038862705
_P6 = -0.06664500336555067
_P7 = 0.05858085894190755
_P8 = -0.05085262191673112
_P9 = 0.0392297356127924
_P10 = -0.019178279436638367

#: pixels per chunk of the threads' split (about 100 kB of float32 samples)
CHUNK_PX = 4096
#: pixels per block of the serial loop: the block's phases and amplitudes stay in L1
BLOCK_PX = 2048


@njit(cache=True, error_model="numpy")
def _atan2(y: float, x: float) -> float:
    """``atan2(y, x)`` in ``[-pi, pi]`` without a library call (vectorisable); NaN in, NaN out.

    Signed zeros and infinities as in C99: ``atan2(+-0, -0) = +-pi``, ``atan2(+-inf, +-inf)``
    the odd multiples of pi/4.
    """
    ax = abs(x)
    ay = abs(y)
    swap = ay > ax
    mx = ay if swap else ax
    mn = ax if swap else ay
    a = mn / mx
    if mx == 0.0:
        a = 0.0
    if mn == math.inf:
        a = 1.0
    big = a > TAN_PI_8
    t = (a - 1.0) / (a + 1.0) if big else a
    z = t * t
    p = _P10
    p = p * z + _P9
    p = p * z + _P8
    p = p * z + _P7
    p = p * z + _P6
    p = p * z + _P5
    p = p * z + _P4
    p = p * z + _P3
    p = p * z + _P2
    p = p * z + _P1
    p = p * z + _P0
    r = t + t * z * p
    if big:
        r = QUARTER_PI + r
    if swap:
        r = HALF_PI - r
    if math.copysign(1.0, x) < 0.0:
        r = math.pi - r
    if math.copysign(1.0, y) < 0.0:
        r = -r
    if x != x or y != y:
        r = math.nan
    return r


@njit(cache=True, error_model="numpy")
def _wrap(x: float) -> float:
    """:func:`tofeval.pipeline.phasor.wrap_phase` of one value (the same operations)."""
    p = x - TWO_PI * np.floor(x * (1.0 / TWO_PI))
    if p < 0.0:
        p += TWO_PI
    if p >= TWO_PI:
        p = 0.0
    return p


@njit(cache=True, error_model="numpy", nogil=True)
def _demodulate(samples, k, lo, hi, amplitude, phase):
    """``A`` and the wrapped ``atan2`` phase of pixels ``lo:hi`` of frequency ``k``."""
    for px in range(lo, hi):
        i = np.float64(samples[k, 0, px]) - np.float64(samples[k, 2, px])
        q = np.float64(samples[k, 1, px]) - np.float64(samples[k, 3, px])
        a = i * i
        a += q * q
        amplitude[k, px] = math.sqrt(a) * 0.5
        p = _atan2(q, i)
        p += TWO_PI if p < 0.0 else 0.0
        phase[k, px] = 0.0 if p >= TWO_PI else p


@njit(cache=True, error_model="numpy", nogil=True)
def _saturation(samples, k, lo, hi, full_scale, sat):
    """``sat[px - lo] |= any sample of frequency k >= full_scale`` (NaN: not saturated)."""
    for px in range(lo, hi):
        hit = np.float64(samples[k, 0, px]) >= full_scale
        hit |= np.float64(samples[k, 1, px]) >= full_scale
        hit |= np.float64(samples[k, 2, px]) >= full_scale
        hit |= np.float64(samples[k, 3, px]) >= full_scale
        sat[px - lo] |= np.uint8(hit)


@njit(cache=True, error_model="numpy", nogil=True)
def _cells(phase, k, lo, m, n_nodes, cell, frac):
    """Grid cell and fraction of the table read at the block's phases (NaN: cell 0, frac 0)."""
    scale = n_nodes / TWO_PI
    for j in range(m):
        p = phase[k, lo + j]
        p = p if p == p else 0.0
        pos = p * scale
        c = np.floor(pos)
        frac[j] = pos - c
        cell[j] = int(c)


@njit(cache=True, error_model="numpy", nogil=True)
def _gather(table, k, base, stride, cell, m, nodes):
    """``nodes[:, j]``: the four padded-table entries of cell ``cell[j]`` of row
    ``base + j * stride`` (``stride`` 0: one global table row) (a scalar loop: a gather)."""
    for j in range(m):
        i = (base + j) * stride + cell[j]
        nodes[0, j] = table[k, i]
        nodes[1, j] = table[k, i + 1]
        nodes[2, j] = table[k, i + 2]
        nodes[3, j] = table[k, i + 3]


@njit(cache=True, error_model="numpy", nogil=True)
def _apply(phase, nodes0, nodes1, nodes2, nodes3, frac, m, linear, offset):
    """In place on the block's phases ``phase[:m]`` (1-D views): ``phi - e(phi)``, ``e`` the
    Catmull-Rom (or linear) read of the gathered nodes in float64 plus the pixel's offset (a
    global table; zeros for per-pixel tables). NaN phases stay NaN."""
    if linear:
        for j in range(m):
            p1 = np.float64(nodes1[j])
            e = p1 + frac[j] * (np.float64(nodes2[j]) - p1)
            phase[j] -= np.float64(offset[j]) + e
    else:
        for j in range(m):
            f = frac[j]
            p0 = np.float64(nodes0[j])
            p1 = np.float64(nodes1[j])
            p2 = np.float64(nodes2[j])
            p3 = np.float64(nodes3[j])
            c3 = 3.0 * (p1 - p2) + p3 - p0
            e = p1 + 0.5 * f * (p2 - p0 + f * (2.0 * p0 - 5.0 * p1 + 4.0 * p2 - p3 + f * c3))
            phase[j] -= np.float64(offset[j]) + e


@njit(cache=True, error_model="numpy", nogil=True)
def _temperature_only(phase, m, temp_kind, temp_off, temp_k, temp_dt, four_pi_f):
    """In place on the block's phases ``phase[:m]`` (1-D): ``wrap(phi - drift)``: after the wobble
    (the order of :func:`tofeval.pipeline.process._correct_phases`), or alone."""
    for j in range(m):
        p = phase[j]
        if temp_kind == 1:
            p -= temp_off
        elif temp_kind == 2:
            p -= four_pi_f * (temp_k[j] * temp_dt) / SPEED_OF_LIGHT
        phase[j] = _wrap(p)


@njit(cache=True, error_model="numpy", nogil=True)
def _unwrap_cells(phase, lo, m, n1, n2, c_min, n_cells, cell):
    """Cell of :func:`tofeval.pipeline.unwrap._pair_table` of the block's phase pairs (the
    operations of ``_wrap_cells``, clipped like ``take(mode="clip")``; NaN: entry 0)."""
    for j in range(m):
        p1 = phase[0, lo + j]
        p2 = phase[1, lo + j]
        u = p2 * n1
        u -= p1 * n2
        u /= math.pi
        u = np.ceil(u) - c_min
        u = min(max(u, 0.0), n_cells - 1.0)
        cell[j] = int(u) if u == u else 0


@njit(cache=True, error_model="numpy", nogil=True)
def _unwrap_offsets(offsets, cell, m, pair):
    """``pair[:, j] = offsets[:, cell[j]]``: the distances ``r_i n_i`` of the chosen pair."""
    for j in range(m):
        pair[0, j] = offsets[0, cell[j]]
        pair[1, j] = offsets[1, cell[j]]


@njit(cache=True, error_model="numpy", nogil=True)
def _unwrap(phase, amplitude, lo, m, pair, r1_2pi, r2_2pi, combine, f1sq, f2sq, out):
    """``out[0] = d``, ``out[1] = d1 - d2`` of the block (``_unwrap_wrapped``)."""
    for j in range(m):
        px = lo + j
        d1 = phase[0, px] * r1_2pi + pair[0, j]
        d2 = phase[1, px] * r2_2pi + pair[1, j]
        out[1, j] = d1 - d2
        if combine == 0:
            d = d1
        elif combine == 1:
            d = d2
        else:
            a1 = amplitude[0, px]
            a2 = amplitude[1, px]
            w1 = (a1 * a1) * f1sq
            w2 = (a2 * a2) * f2sq
            d = (w1 * d1 + w2 * d2) / (w1 + w2)
        out[0, j] = d


@njit(cache=True, error_model="numpy", nogil=True)
def _geometry(lo, m, dist, e0, e1, e2, ee, has_e, rays_kind, rays, fx, fy, cx, cy, width,
              ray_out):  # fmt: skip
    """Range ``t`` (into ``dist``, in place) along the pixel's ray (exact bistatic geometry),
    and the ray into ``ray_out[0:3]``: computed without distortion (``Intrinsics.rays_at``'s
    formula), else read."""
    for j in range(m):
        px = lo + j
        if rays_kind == 0:
            row = np.floor((px + 0.5) / width)  # exact: px < 2^52
            x = (px - row * width - cx) / fx
            y = (row - cy) / fy
            norm = math.sqrt(x * x + y * y + 1.0)
            rx = x / norm
            ry = y / norm
            rz = 1.0 / norm
        else:
            rx = rays[px, 0]
            ry = rays[px, 1]
            rz = rays[px, 2]
        ray_out[0, j] = rx
        ray_out[1, j] = ry
        ray_out[2, j] = rz
        if has_e:
            d = dist[0, j]
            rde = rx * e0
            rde += ry * e1
            rde += rz * e2
            path = d * 2.0
            den = (path - rde) * 2.0
            dist[0, j] = (path * path - ee) / den


@njit(cache=True, error_model="numpy", nogil=True)
def _validity(amplitude, lo, m, dist, sat, threshold, max_residual, ok_out):
    """The rules of :func:`tofeval.pipeline.process._validity`; invalid ranges become NaN."""
    n_freq = amplitude.shape[0]
    check_residual = max_residual == max_residual  # NaN: no limit
    for j in range(m):
        t = dist[0, j]
        ok = (t > 0.0) & (t < math.inf) & (sat[j] == 0)
        for k in range(n_freq):
            ok &= amplitude[k, lo + j] >= threshold
        if check_residual:
            ok &= not (abs(dist[1, j]) > max_residual)
        ok_out[j] = ok
        dist[0, j] = t if ok else math.nan


@njit(cache=True, error_model="numpy", nogil=True)
def _store(m, dist, ray, ok, radial, residual, valid, xyz):
    """Write the block's results (1-D views from the block's first pixel; ``xyz`` flat):
    range, residual, validity, ``xyz = t ray``."""
    for j in range(m):
        radial[j] = dist[0, j]
        residual[j] = dist[1, j]
        valid[j] = ok[j]
    for j in range(m):
        t = dist[0, j]
        xyz[3 * j] = t * ray[0, j]
        xyz[3 * j + 1] = t * ray[1, j]
        xyz[3 * j + 2] = t * ray[2, j]


@njit(cache=True, error_model="numpy", nogil=True)
def _flood_range(
    start, stop, samples, wob_kind, wob_table, wob_stride, wob_nodes, wob_linear,
    wob_offset, temp_kind, temp_off, temp_k, temp_dt, four_pi_f, one_freq_scale,
    n1, n2, c_min, offsets, r1_2pi, r2_2pi, combine, f1sq, f2sq,
    e0, e1, e2, ee, has_e, rays_kind, rays, fx, fy, cx, cy, width,
    threshold, max_residual, full_scale, amplitude, phase, radial, residual, valid, xyz,
    block_px,
):  # fmt: skip
    """Pixels ``start:stop`` (raster order), in blocks of ``block_px`` whose temporaries stay
    in L1/L2; each step is one short loop over the block: the arithmetic loops vectorise, the
    table reads (gathers) run as scalar loops of their own."""
    n_freq = samples.shape[0]
    check_saturation = full_scale == full_scale
    sat = np.zeros(block_px, dtype=np.uint8)
    ok = np.zeros(block_px, dtype=np.bool_)
    cell = np.zeros(block_px, dtype=np.int64)
    frac = np.zeros(block_px)
    nodes = np.zeros((4, block_px), dtype=np.float32)
    pair = np.zeros((2, block_px))
    dist = np.zeros((2, block_px))
    ray = np.zeros((3, block_px))
    zeros = np.zeros(block_px, dtype=np.float32)
    xyz_flat = xyz.reshape(-1)
    for lo in range(start, stop, block_px):
        m = min(block_px, stop - lo)
        sat[:] = 0
        for k in range(n_freq):
            _demodulate(samples, k, lo, lo + m, amplitude, phase)
            if check_saturation:
                _saturation(samples, k, lo, lo + m, full_scale, sat)
            if wob_kind != 0:
                _cells(phase, k, lo, m, wob_nodes, cell, frac)
                if wob_kind == 1:
                    _gather(wob_table, k, lo, wob_stride, cell, m, nodes)
                else:
                    _gather(wob_table, k, 0, 0, cell, m, nodes)
                _apply(phase[k, lo:], nodes[0], nodes[1], nodes[2], nodes[3], frac, m, wob_linear,
                       wob_offset[k, lo:] if wob_kind == 2 else zeros)  # fmt: skip
            if wob_kind != 0 or temp_kind != 0:  # the temperature drift, then the wrap
                _temperature_only(phase[k, lo:], m, temp_kind, temp_off[k],
                                  temp_k[lo:] if temp_kind == 2 else temp_k, temp_dt,
                                  four_pi_f[k])  # fmt: skip
        if n_freq == 1:
            for j in range(m):
                dist[0, j] = phase[0, lo + j] * one_freq_scale
                dist[1, j] = math.nan
        else:
            _unwrap_cells(phase, lo, m, n1, n2, c_min, offsets.shape[1], cell)
            _unwrap_offsets(offsets, cell, m, pair)
            _unwrap(phase, amplitude, lo, m, pair, r1_2pi, r2_2pi, combine, f1sq, f2sq, dist)
        _geometry(lo, m, dist, e0, e1, e2, ee, has_e, rays_kind, rays, fx, fy, cx, cy, width,
                  ray)  # fmt: skip
        _validity(amplitude, lo, m, dist, sat, threshold, max_residual, ok)
        _store(m, dist, ray, ok, radial[lo:], residual[lo:], valid[lo:], xyz_flat[3 * lo :])


def flood_kernel(*args, threads: int = 1) -> None:
    """Run the fused kernel on every pixel, writing the output arrays in place.

    ``threads``: 1 runs the kernel in the calling thread (no thread pool). The positional arguments are those of :func:`_flood_range` without ``start, stop``;
    :func:`tofeval.pipeline.flood.process_flood` prepares them.
    """
    n = int(threads)
    n_px = args[0].shape[2]
    if n <= 1 or n_px <= CHUNK_PX:
        _flood_range(0, n_px, *args, BLOCK_PX)
        return
    # the kernel releases the GIL: n Python threads share the chunks, each a contiguous run
    # of whole chunks (no compile of a parallel variant, no second thread pool)
    chunks = -(-n_px // CHUNK_PX)
    bounds = [min(n_px, CHUNK_PX * (chunks * i // n)) for i in range(n + 1)]
    pool = _pool(n)
    jobs = [pool.submit(_flood_range, lo, hi, *args, BLOCK_PX)
            for lo, hi in itertools.pairwise(bounds) if hi > lo]
    for job in jobs:
        job.result()


@functools.lru_cache(maxsize=4)
def _pool(n: int) -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=n, thread_name_prefix="tofeval-flood")


def atan2(y, x):
    """:func:`_atan2` on arrays (for tests and measurements): ``ndarray`` of float64."""
    y, x = np.broadcast_arrays(np.asarray(y, dtype=np.float64), np.asarray(x, dtype=np.float64))
    out = np.empty(y.shape)
    _atan2_array(y.ravel(), x.ravel(), out.reshape(-1))
    return out


@njit(cache=True, error_model="numpy")
def _atan2_array(y, x, out):
    for j in range(len(out)):
        out[j] = _atan2(y[j], x[j])


__all__ = ["CHUNK_PX", "atan2", "flood_kernel"]
