"""The flood pipeline as one fused numba kernel: raw samples to depth in one pass over memory.

The pixels run in blocks of ``BLOCK_PX`` (raster order); each step is one short loop over the
block, whose float64 temporaries stay in L1/L2, so the raw samples are read once and every
result is written once. A loop touches few arrays: LLVM vectorises it (AVX2 here) only when its
run-time alias checks between them stay within a limit (a loop with the validity test and every
store, xyz included, stays scalar); within that limit, fewer passes are faster (the amplitude
and the float32 images are each stored in the pass that computes them; the saturation test has
a pass of its own: see :func:`_saturation`). The table reads (gathers: wobble
nodes or coefficients, unwrapping distances) are scalar loops of their own, because numba
cannot tell LLVM that the tables do not alias the outputs; per-pixel wobble tables (hundreds of
MB) are read in tiles of ``TILE_PX`` pixels stored node by node (neighbours share cache lines),
prefetched a few tiles ahead, and their cubic evaluated in the gather's pass.

Per pixel and frequency: ``I = S1 - S3``, ``Q = S2 - S4``, ``A = sqrt(I^2 + Q^2) / 2``,
``phi = atan2(Q, I)`` wrapped to ``[0, 2 pi)``, the wobble correction at the measured phase (the
pixel's own table, or the global table plus the pixel's offset), the temperature offset and the
wrap; then the dual-frequency unwrapping (the look-up of
:func:`tofeval.pipeline.unwrap.pair_table`, the same cells as
:func:`tofeval.pipeline.unwrap.unwrap_wrapped`), the bistatic range and the validity rules.
Everything is computed in float64, in the order of the numpy operations of
:mod:`tofeval.pipeline.spot_mode` (the spot mode's), except where noted:

- ``atan2`` is :func:`tofeval.pipeline.kernel_math.atan2`: a vectorisable float64 form (a
  polynomial, no library call) within 1e-15 rad of ``numpy.arctan2``, i.e. < 3e-16 m of
  distance at 100 MHz (for float32 and 16-bit samples its ``atan2_moderate``, the same values
  without the halving of arguments above 2^1022).
- the saturation test compares in float32 for float32 and 16-bit samples (exact: see
  :func:`tofeval.pipeline.flood_mode._full_scale`).
- a per-pixel table's cubic is evaluated in float64 from the float32 nodes (the numpy path
  evaluates it in float32): closer to the float64 formula of :meth:`WobbleTable.error_at`; a
  global table's cells are read as float64 polynomial coefficients computed once per table
  (:func:`tofeval.pipeline.flood_mode._cell_coefficients`), the same function to float64 rounding.
- the amplitude test is ``I^2 + Q^2 >= (2 A_min)^2`` (no square root in float64; the amplitude
  image is the float32 square root), and the weights of ``unwrap_combine = "weighted"`` are
  ``(I^2 + Q^2) / 4 f^2``: the same decisions except at ties within an ulp.

What is written: the range (float64), the validity, and the per-frequency amplitude and
corrected phase and the unwrap residual rounded to float32 (diagnostic images: 6e-8 relative,
2.4e-7 rad, far below any noise), 25 bytes per pixel at two frequencies. The points ``xyz`` are
not: :class:`tofeval.pipeline.flood_mode.FloodDepth` forms them from the range and the pixel rays
when asked (24 bytes per pixel more).

No fastmath: the NaN tests (no signal, NaN samples) and the exact rounding of ``I^2 + Q^2`` (an
FMA would change amplitudes at threshold ties) must stay as written; the only FMAs are those of
the ``atan2`` polynomial and of the wobble tables' cubics, written out.

Threads: :func:`flood_kernel` runs the (GIL-free) kernel in the calling thread and
``threads - 1`` threads of a small pool, which take chunks of ``CHUNK_PX`` pixels from a shared
atomic counter until none is left (results identical for any number: every pixel is computed
alone).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from scipy.constants import c as SPEED_OF_LIGHT

from tofeval.pipeline.kernel_math import (
    atan2,
    atan2_moderate,
    bistatic_t,
    copy2,
    copy4,
    fetch_add,
    fma,
    load,
    prefetch,
    wrap,
)
from tofeval.pipeline.thread_pool import pool

TWO_PI = 2.0 * math.pi

#: pixels per chunk of the threads' split (37.5 chunks per 640 x 480 frame)
CHUNK_PX = 8192
#: pixels per block of the serial loop: the block's temporaries (360-450 kB) stay in L2. With
#: per-pixel tables a block's first ``PREFETCH_PX`` pixels read their table lines unprefetched,
#: so fewer, longer blocks pay (``python -m benchmarks.ab_flood`` measures such changes).
BLOCK_PX = 4096
#: pixels per tile of the per-pixel wobble tables (one cache line of float32 nodes)
TILE_PX = 16
#: how far ahead (pixels) the per-pixel wobble tables are prefetched
PREFETCH_PX = 64


# Every loop below is one short pass over the block with few arrays (1-D views, at most about
# 8), so that LLVM vectorises it: with many arrays in one loop its run-time alias checks exceed
# their limit and the loop stays scalar.


@njit(cache=True, error_model="numpy")
def _phasor(s0, s1, s2, s3):
    """``I = S1 - S3``, ``Q = S2 - S4`` and ``I^2 + Q^2`` of one pixel, in float64."""
    i = np.float64(s0) - np.float64(s2)
    q = np.float64(s1) - np.float64(s3)
    a = i * i
    a += q * q
    return i, q, a


@njit(cache=True, error_model="numpy")
def _zero_to_two_pi(p):
    """An ``atan2`` result in ``[-pi, pi]`` as a phase in ``[0, 2 pi)`` (``wrap_atan2``)."""
    p += TWO_PI if p < 0.0 else 0.0
    return 0.0 if p >= TWO_PI else p


@njit(cache=True, error_model="numpy")
def _any_saturated(s0, s1, s2, s3, full_scale):
    """Whether one of a pixel's four samples is ``>= full_scale``, compared in the type of
    ``full_scale`` (float32 for float32 and 16-bit samples: see
    :func:`tofeval.pipeline.flood_mode._full_scale`; NaN: none is)."""
    hit = s0 >= full_scale
    hit |= s1 >= full_scale
    hit |= s2 >= full_scale
    hit |= s3 >= full_scale
    return hit


@njit(cache=True, error_model="numpy", nogil=True)
def _demodulate(s0, s1, s2, s3, m, power, phase, amplitude):
    """``I^2 + Q^2``, the amplitude ``sqrt(I^2 + Q^2) / 2`` (float32: the square root of the
    power rounded to float32) and the wrapped ``atan2`` phase of the block (samples: 1-D
    views)."""
    for j in range(m):
        i, q, a = _phasor(s0[j], s1[j], s2[j], s3[j])
        power[j] = a
        amplitude[j] = np.sqrt(np.float32(a)) * np.float32(0.5)
        phase[j] = _zero_to_two_pi(atan2(q, i))


@njit(cache=True, error_model="numpy", nogil=True)
def _demodulate_moderate(s0, s1, s2, s3, m, power, phase, amplitude):
    """:func:`_demodulate` of float32 or 16-bit samples (``I``, ``Q`` far below ``2^1022``:
    :func:`~tofeval.pipeline.kernel_math.atan2_moderate`, the same values). (With the ``atan2``
    passed as an argument numba does not cache the kernel: "dynamic globals".)"""
    for j in range(m):
        i, q, a = _phasor(s0[j], s1[j], s2[j], s3[j])
        power[j] = a
        amplitude[j] = np.sqrt(np.float32(a)) * np.float32(0.5)
        phase[j] = _zero_to_two_pi(atan2_moderate(q, i))


@njit(cache=True, error_model="numpy", nogil=True)
def _saturation(s0, s1, s2, s3, m, full_scale, sat):
    """``sat[j] |= any of the pixel's four samples >= full_scale`` (:func:`_any_saturated`).

    A pass of its own, not in the demodulation's: there the samples are loaded for ``I, Q``
    already, and the test read them again from L1 where the helper was compiled alone. But
    the kernel loaded from numba's disk cache runs its own copies of the helpers, which LLVM
    optimised a second time inside the kernel's module: that second pass kept the four sample
    vectors in registers through the ``atan2`` (more spills), and the cached kernel was slower
    than the same code compiled in the process. Apart, both copies are the same code, and the
    kernel as the product runs it (loaded from the cache) is no slower than with the fused
    pass (``python -m benchmarks.ab_flood``; figures in benchmarks/README.md)."""
    for j in range(m):
        sat[j] |= np.int64(_any_saturated(s0[j], s1[j], s2[j], s3[j], full_scale))


@njit(cache=True, error_model="numpy", nogil=True)
def _to_float32(src, m, dst):
    for j in range(m):
        dst[j] = np.float32(src[j])


@njit(cache=True, error_model="numpy")
def _phase32(p):
    """A phase in ``[0, 2 pi)`` as float32, still in ``[0, 2 pi)``: a phase that rounds up to
    2 pi (within 2.4e-7 rad below it) is stored as 0, the same angle (NaN stays NaN)."""
    x = np.float32(p)
    return np.float32(0.0) if np.float64(x) >= TWO_PI else x


@njit(cache=True, error_model="numpy", nogil=True)
def _phase_to_float32(src, m, dst):
    """:func:`_phase32` of the block's phases (when no correction pass stored them)."""
    for j in range(m):
        dst[j] = _phase32(src[j])


@njit(cache=True, error_model="numpy", nogil=True)
def _cells(phase, m, n_nodes, base, step, index, frac):
    """Grid cell ``c`` and fraction of the table read at the block's phases (NaN: cell 0,
    fraction 0) into ``frac``, and ``index[j] = base[j] + c * step``: for per-pixel tables in
    tiles (``step = TILE_PX``) the position of the cell's first node relative to the block's
    first tile (``base``: that of node 0 of the block's pixel ``j``, see :func:`_flood_range`);
    for a global table (``step = 4``, ``base`` zero) that of the cell's coefficients.

    A vectorised pass of its own, so that the gathers' scalar loops only read the index, and
    in int32: AVX2 has no vector conversion from float64 to int64 and no int64 product, so an
    int64 index would be converted lane by lane."""
    scale = n_nodes / TWO_PI
    for j in range(m):
        p = phase[j]
        p = p if p == p else 0.0
        pos = p * scale
        c = np.floor(pos)
        frac[j] = pos - c
        index[j] = np.int32(base[j] + np.int32(c) * step)


@njit(cache=True, error_model="numpy", nogil=True)
def _table_error(table, origin, index, frac, m, linear, err):
    """``err[j]``: the wobble error of per-pixel tables in tiles (``table``: 1-D, see
    :func:`tofeval.pipeline.flood_mode._tiled_tables`) at the block's phases, the Catmull-Rom (or
    linear) read in float64 of the four float32 nodes from ``origin + index[j]`` on (see
    :func:`_cells`) at fraction ``frac[j]``. A scalar loop: a gather, with the cubic in
    the same pass rather than the nodes stored for a vectorised one (the same values and the
    same time, one block buffer and one pass fewer).

    The cubic is written with fused multiply-adds. As plain products and sums its 11 additions
    (and, probably, the 4 float32 conversions) queue for Zen 3's two floating-point add pipes,
    about 7.5 cycles per pixel, while the two multiply pipes idle; FMAs run on the latter. The
    same function to float64 rounding: ranges within 7e-16 m of the unfused form's.

    A tile holds ``TILE_PX`` consecutive pixels node by node, so node ``i`` of the tile's
    pixels is one cache line: neighbours of similar phase share the lines of their cells (about
    25 bytes per pixel on a smooth scene instead of the 64-76 of the pixel's own row). The four
    lines of the cell of the pixel ``PREFETCH_PX`` ahead are prefetched (the table, hundreds of
    MB, is far beyond any cache; all four rather than the first and last); ``index`` holds
    ``PREFETCH_PX`` more entries, the block's last cell repeated, so that no read ahead needs a
    bound (no ``min`` per pixel). The reads skip numba's negative-index handling
    (``kernel_math.load``): a cell is in ``[0, n_nodes]`` and its four nodes within the padded
    ``n_nodes + 4``."""
    for j in range(m):
        first = origin + index[j + PREFETCH_PX]
        prefetch(table, first)
        prefetch(table, first + TILE_PX)
        prefetch(table, first + 2 * TILE_PX)
        prefetch(table, first + 3 * TILE_PX)
        i = origin + index[j]
        f = frac[j]
        p1 = np.float64(load(table, i + TILE_PX))
        p2 = np.float64(load(table, i + 2 * TILE_PX))
        if linear:
            e = fma(f, p2 - p1, p1)
        else:
            p0 = np.float64(load(table, i))
            p3 = np.float64(load(table, i + 3 * TILE_PX))
            c3 = fma(3.0, p1 - p2, p3 - p0)
            c2 = fma(2.0, p0, fma(-5.0, p1, fma(4.0, p2, -p3)))
            e = fma(0.5 * f, fma(f, fma(f, c3, c2), p2 - p0), p1)
        err[j] = e


@njit(cache=True, error_model="numpy", nogil=True)
def _wobble(phase, err, m, drift, last, out):
    """In place on the block's phases: ``phi - e(phi)`` (``err``: :func:`_table_error`); with
    ``last``, then :func:`_temperature`'s step in the same pass: ``- drift`` (the temperature's
    phase offset, 0: none), the wrap, and the phase in float32 into ``out``. NaN phases stay
    NaN."""
    for j in range(m):
        p = phase[j] - err[j]
        if last:
            p -= drift
            p = wrap(p)
            out[j] = _phase32(p)
        phase[j] = p


@njit(cache=True, error_model="numpy", nogil=True)
def _cell_coefficients(coefs, index, m, coef):
    """The four polynomial coefficients of each pixel's cell in a global table (from
    ``index[j]`` on, :func:`_cells`) into ``coef[4 j : 4 j + 4]`` (``coefs``: 1-D, four per
    cell; one 32-byte copy per pixel instead of four scalar loads and stores: a scalar loop all
    the same, a gather)."""
    for j in range(m):
        copy4(coefs, index[j], coef, 4 * j)


@njit(cache=True, error_model="numpy", nogil=True)
def _wobble_global(phase, coef, frac, offset, m, drift, last, out):
    """In place on the block's phases: ``phi - (offset + e(phi))``, ``e`` the cell's cubic
    ``c0 + f (c1 + f (c2 + f c3))`` (``coef[4 j : 4 j + 4]``: the Catmull-Rom or linear piece
    of a global table); with ``last``, then :func:`_temperature`'s step in the same pass:
    ``- drift`` (the temperature's phase offset, 0: none), the wrap, and the phase in float32
    into ``out``. Horner's scheme with fused multiply-adds (ranges within 7e-16 m of those of
    plain products and sums)."""
    if last:
        for j in range(m):
            f = frac[j]
            c = 4 * j
            e = fma(f, fma(f, fma(f, coef[c + 3], coef[c + 2]), coef[c + 1]), coef[c])
            p = phase[j] - (np.float64(offset[j]) + e)
            p -= drift
            p = wrap(p)
            phase[j] = p
            out[j] = _phase32(p)
    else:
        for j in range(m):
            f = frac[j]
            c = 4 * j
            e = fma(f, fma(f, fma(f, coef[c + 3], coef[c + 2]), coef[c + 1]), coef[c])
            phase[j] -= np.float64(offset[j]) + e


@njit(cache=True, error_model="numpy", nogil=True)
def _temperature(phase, m, temp_kind, temp_off, temp_k, temp_dt, four_pi_f, out):
    """In place on the block's phases: ``wrap(phi - drift)``: after the wobble (the order of
    :func:`tofeval.pipeline.spot_mode._correct_phases`), or alone; and the phase in float32 into
    ``out``. Kind 3 (fitted delays, :mod:`tofeval.pipeline.delays`): ``temp_off`` the frame's
    phase offset of this frequency, ``temp_k`` the block's per-pixel offsets (rad) of it."""
    for j in range(m):
        p = phase[j]
        if temp_kind == 1:
            p -= temp_off
        elif temp_kind == 2:
            p -= four_pi_f * (temp_k[j] * temp_dt) / SPEED_OF_LIGHT
        elif temp_kind == 3:
            p -= temp_off
            p -= temp_k[j]
        p = wrap(p)
        phase[j] = p
        out[j] = _phase32(p)


@njit(cache=True, error_model="numpy", nogil=True)
def _unwrap_cells(p1, p2, m, n1, n2, c_min, n_cells, cell):
    """The cell of :func:`tofeval.pipeline.unwrap.pair_table` of each of the block's phase
    pairs (the operations of ``_wrap_cells``, clipped like ``take(mode="clip")``; NaN: entry
    0), in int32: a vectorised pass, split from the scalar loop of :func:`_unwrap_offsets`'s
    gather, which would otherwise do a scalar division and conversion per pixel."""
    for j in range(m):
        u = p2[j] * n1
        u -= p1[j] * n2
        u /= math.pi
        u = np.ceil(u) - c_min
        u = min(max(u, 0.0), n_cells - 1.0)
        cell[j] = np.int32(u) if u == u else np.int32(0)


@njit(cache=True, error_model="numpy", nogil=True)
def _unwrap_offsets(cell, m, offsets, pair):
    """The distances ``r_1 n_1, r_2 n_2`` of each pixel's pair (``cell``: :func:`_unwrap_cells`)
    into ``pair[2 j : 2 j + 2]`` (``offsets``: 1-D, two per cell; one 16-byte copy per pixel: a
    scalar loop, a gather)."""
    for j in range(m):
        copy2(offsets, 2 * cell[j], pair, 2 * j)


@njit(cache=True, error_model="numpy", nogil=True)
def _unwrap(p1, p2, pair, m, r1_2pi, r2_2pi, d1_out, residual_out, residual32):
    """``d1`` (into ``d1_out``) and the residual ``d1 - d2`` of the block (``unwrap_wrapped``),
    also in float32 into ``residual32`` (the image)."""
    for j in range(m):
        d1 = p1[j] * r1_2pi + pair[2 * j]
        d2 = p2[j] * r2_2pi + pair[2 * j + 1]
        d1_out[j] = d1
        r = d1 - d2
        residual_out[j] = r
        residual32[j] = np.float32(r)


@njit(cache=True, error_model="numpy", nogil=True)
def _combine(d, residual, power1, power2, m, combine, f1sq, f2sq):
    """In place: ``d`` from ``d1`` (``d``) and ``d2 = d1 - residual``: the one of the higher
    frequency, or the amplitude-weighted mean ``(w1 d1 + w2 d2) / (w1 + w2)``,
    ``w = A^2 f^2 = (I^2 + Q^2) f^2 / 4``."""
    if combine == 0:
        return
    for j in range(m):
        d1 = d[j]
        d2 = d1 - residual[j]
        if combine == 1:
            d[j] = d2
        else:
            w1 = (power1[j] * 0.25) * f1sq
            w2 = (power2[j] * 0.25) * f2sq
            d[j] = (w1 * d1 + w2 * d2) / (w1 + w2)


@njit(cache=True, error_model="numpy", nogil=True)
def _validity(d, residual, sat, power1, power2, m, power_threshold, max_residual, radial,
              valid, has_e, ray_dot_e, ee):  # fmt: skip
    """With ``has_e``, first the range ``t`` along the pixel's unit ray ``r`` from the half
    path ``d`` by the exact bistatic geometry ``|t r - e| + t = 2 d``:
    ``t = ((2 d)^2 - e.e) / (2 (2 d - r.e))``; then the rules
    of :func:`tofeval.pipeline.spot_mode._validity`, the amplitude test as
    ``I^2 + Q^2 >= (2 A_min)^2`` (``power2 is power1`` with one frequency), into ``valid`` (a
    uint8 view), and the range (NaN where invalid) into ``radial``."""
    check_residual = max_residual == max_residual  # NaN: no limit
    for j in range(m):
        t = d[j]
        if has_e:
            t = bistatic_t(t * 2.0, ray_dot_e[j], ee)
        good = (t > 0.0) & (t < math.inf) & (sat[j] == 0) & (power1[j] >= power_threshold)
        good &= power2[j] >= power_threshold
        if check_residual:
            good &= not (abs(residual[j]) > max_residual)
        valid[j] = good
        radial[j] = t if good else math.nan


@njit(cache=True, error_model="numpy", nogil=True)
def _flood_range(
    start, stop, samples, wob_kind, wob_table, wob_stride, wob_nodes, wob_linear,
    wob_offset, temp_kind, temp_off, temp_k, temp_dt, four_pi_f, one_freq_scale,
    n1, n2, c_min, offsets, r1_2pi, r2_2pi, combine, f1sq, f2sq, has_e, ray_dot_e, ee,
    power_threshold, max_residual, full_scale, amplitude, phase_out, residual, radial, valid,
    block_px, chunk_px, chunk_counter,
):  # fmt: skip
    """Pixels ``start:stop`` (raster order), in blocks of ``block_px`` whose temporaries stay
    in L1/L2; each step is one short loop over the block. With a ``chunk_counter`` (a
    one-element int64 array shared by the threads; empty: none) the pixels go in chunks of
    ``chunk_px``, each taken by whichever thread is free (an atomic increment of the counter),
    so that a thread slowed down by another program on its core does fewer of them.
    ``wob_kind``: 0 none, 1 per-pixel tables (``wob_table``: their padded nodes in tiles,
    :func:`tofeval.pipeline.flood_mode._tiled_tables`), 2 a global table (``wob_table``: the
    coefficients of its cells, ``wob_offset``: the pixels' offsets). ``temp_kind``: 0 none, 1
    a phase offset per frequency (``temp_off``), 2 a temperature coefficient per pixel
    (``temp_k``, times ``temp_dt``), 3 a phase offset per frequency plus one per pixel and
    frequency (``temp_k``: ``(n_freq * H * W,)``, frequency by frequency; the fitted delays)."""
    n_freq = samples.shape[0]
    n_px = samples.shape[2]
    moderate = samples.itemsize <= 4  # float32 or 16-bit samples: no argument near 2^1022
    check_saturation = full_scale == full_scale
    power = np.zeros((n_freq, block_px))
    phase = np.zeros((n_freq, block_px))
    # int64, not uint8: the validity test's other conditions are float64 lanes, and a byte
    # flag makes LLVM narrow every mask to 32 bits (shuffles)
    sat = np.zeros(block_px, dtype=np.int64)
    # the position of a pixel's wobble cell (per-pixel tables: relative to its block's first
    # tile; global table: of its coefficients), then of its unwrapping cell
    # (PREFETCH_PX more: the per-pixel tables' read ahead past the block, see _table_error)
    cell = np.zeros(block_px + PREFETCH_PX, dtype=np.int32)
    # per-pixel tables: the position of node 0 of the block's pixel j, from the block's first
    # tile on (a block may start inside a tile); global table: zero
    tile_base = np.zeros(block_px + TILE_PX if wob_kind == 1 else 0, dtype=np.int32)
    zero_base = np.zeros(block_px if wob_kind == 2 else 0, dtype=np.int32)
    for j in range(tile_base.size):
        tile_base[j] = (j // TILE_PX) * wob_stride * TILE_PX + j % TILE_PX
    frac = np.zeros(block_px)
    err = np.zeros(block_px)  # per-pixel tables: the wobble error at the phase
    coef = np.zeros(4 * block_px)  # per pixel its cell's four coefficients (global table)
    pair = np.zeros(2 * block_px)  # per pixel its pair's two unwrapping distances
    d = np.zeros(block_px)
    res = np.full(block_px, np.nan)
    valid_u8 = valid.view(np.uint8)
    dynamic = chunk_counter.size > 0
    n_cells = offsets.shape[0] // 2  # of the unwrapping table
    first = start
    while first < stop:
        if dynamic:  # the next chunk no thread has taken yet
            first = start + fetch_add(chunk_counter, 0, 1) * chunk_px
            if first >= stop:
                break
            last = min(first + chunk_px, stop)
        else:
            last = stop
        for lo in range(first, last, block_px):
            m = min(block_px, last - lo)
            hi = lo + m
            sat[:m] = 0
            for k in range(n_freq):
                s0 = samples[k, 0, lo:hi]
                s1 = samples[k, 1, lo:hi]
                s2 = samples[k, 2, lo:hi]
                s3 = samples[k, 3, lo:hi]
                ph = phase[k]
                amp = amplitude[k, lo:hi]
                if check_saturation:
                    _saturation(s0, s1, s2, s3, m, full_scale, sat)
                if moderate:
                    _demodulate_moderate(s0, s1, s2, s3, m, power[k], ph, amp)
                else:
                    _demodulate(s0, s1, s2, s3, m, power[k], ph, amp)
                # the drift, then the wrap: in the wobble's pass for a constant drift; the last
                # pass also stores the phase image
                out = phase_out[k, lo:hi]
                temp_now = temp_kind != 0 or wob_kind != 0
                if wob_kind == 1:
                    r = lo % TILE_PX  # the block's first tile starts at pixel lo - r
                    origin = (lo - r) * wob_stride
                    _cells(ph, m, wob_nodes, tile_base[r : r + m], TILE_PX, cell, frac)
                    cell[m : m + PREFETCH_PX] = cell[m - 1]
                    _table_error(wob_table[k], origin, cell, frac, m, wob_linear, err)
                    _wobble(ph, err, m, temp_off[k], temp_kind < 2, out)
                    temp_now = temp_kind >= 2
                elif wob_kind == 2:
                    _cells(ph, m, wob_nodes, zero_base, 4, cell, frac)
                    _cell_coefficients(wob_table[k], cell, m, coef)
                    _wobble_global(ph, coef, frac, wob_offset[k, lo:hi], m, temp_off[k],
                                   temp_kind < 2, out)  # fmt: skip
                    temp_now = temp_kind >= 2
                if temp_now:
                    # kind 2: a coefficient per pixel; kind 3: per-pixel offsets per frequency
                    # (raster order, frequency by frequency)
                    if temp_kind == 2:
                        tk = temp_k[lo:hi]
                    elif temp_kind == 3:
                        tk = temp_k[k * n_px + lo:k * n_px + hi]
                    else:
                        tk = temp_k
                    _temperature(ph, m, temp_kind, temp_off[k], tk, temp_dt, four_pi_f[k],
                                 out)  # fmt: skip
                elif wob_kind == 0:  # no correction pass
                    _phase_to_float32(ph, m, out)
            if n_freq == 1:
                for j in range(m):
                    d[j] = phase[0, j] * one_freq_scale
            else:
                _unwrap_cells(phase[0], phase[1], m, n1, n2, c_min, n_cells, cell)
                _unwrap_offsets(cell, m, offsets, pair)
                _unwrap(phase[0], phase[1], pair, m, r1_2pi, r2_2pi, d, res, residual[lo:hi])
                _combine(d, res, power[0], power[1], m, combine, f1sq, f2sq)
            _validity(d, res, sat, power[0], power[n_freq - 1], m, power_threshold,
                      max_residual, radial[lo:hi], valid_u8[lo:hi], has_e,
                      ray_dot_e[lo:hi] if has_e else ray_dot_e, ee)  # fmt: skip
            if n_freq == 1:
                _to_float32(res, m, residual[lo:hi])  # NaN

        first = last


#: positions, in the arguments of :func:`flood_kernel`, of the arrays the kernel only reads
#: (samples, wobble table and offsets, temperature offsets and coefficients, 4 pi f, unwrap
#: offsets, ray . e)
_INPUT_ARRAYS = (0, 2, 6, 8, 9, 11, 16, 23)


def _read_only_inputs(args: tuple) -> tuple:
    """``args`` with every input array as a read-only view: numba compiles (and caches) one
    variant per type signature and whether an array is writeable is part of it, so the same
    call from a writeable or a read-only table would compile the kernel twice (seconds each)."""
    out = list(args)
    for i in _INPUT_ARRAYS:
        a = out[i]
        if isinstance(a, np.ndarray) and a.flags.writeable:
            a = a.view()
            a.setflags(write=False)
            out[i] = a
    return tuple(out)


def flood_kernel(*args, threads: int = 1) -> None:
    """Run the fused kernel on every pixel, writing the output arrays in place.

    ``threads``: 1 runs the kernel in the calling thread (no thread pool). The positional
    arguments are those of :func:`_flood_range` without ``start, stop`` and the last three
    (``block_px, chunk_px, chunk_counter``);
    :func:`tofeval.pipeline.flood_mode.process_flood` prepares them.
    """
    args = _read_only_inputs(args)
    n = int(threads)
    n_px = args[0].shape[2]
    if n <= 1 or n_px <= CHUNK_PX:
        _flood_range(0, n_px, *args, BLOCK_PX, CHUNK_PX, _NO_COUNTER)
        return
    # the kernel releases the GIL: the calling thread and n - 1 pool threads take chunks from a
    # shared counter until none is left (no compile of a parallel variant, no second thread
    # pool; a fixed split in halves waited for the slower core whenever another program ran on
    # it). The caller works rather than waits, as the spot kernel does: one thread fewer to
    # wake per frame.
    counter = np.zeros(1, dtype=np.int64)
    threads_pool = pool(n - 1, "tofeval-flood")
    jobs = [threads_pool.submit(_flood_range, 0, n_px, *args, BLOCK_PX, CHUNK_PX, counter)
            for _ in range(n - 1)]
    try:
        _flood_range(0, n_px, *args, BLOCK_PX, CHUNK_PX, counter)
    finally:  # never return while a pool thread still writes the outputs
        for job in jobs:
            job.result()


#: no chunk counter: one pass over the pixels in the calling thread
_NO_COUNTER = np.zeros(0, dtype=np.int64)


__all__ = ["BLOCK_PX", "CHUNK_PX", "TILE_PX", "flood_kernel"]
