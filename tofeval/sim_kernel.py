"""Compiled kernels of the simulator's hot path (numba, ``@njit(cache=True)``).

Each kernel does one elementwise job over flat arrays and computes exactly the floating-point
operations, in the same order, of the numpy expression its docstring gives, so the fast paths
stay bit for bit equal to the effects' own hooks (``benchmarks/bench_simulator.py`` and
``tests/sim/test_sim_kernel.py`` check it). None of them uses ``fastmath``: no reassociation,
no fused multiply-add contraction. All release the GIL (``nogil``) so a second thread can draw
the frame's random numbers meanwhile.

- :func:`waveform`: the correlation waveform of every light path, from the cubic Hermite table
  of :func:`tofeval.sensor._correlation_table`, at the path's phase;
- :func:`tap_a32`: expected tap A electrons of every sample, float32, clamped at 0;
- :func:`readout32`: shot and read noise, full well, gain, rounding and ADC clipping, float32.

Compile time (first call ever; later processes load the cache from ``__pycache__``) is about a
second per kernel; ``tests/sim/test_sim_kernel.py`` reports it.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: pixels per block of :func:`tap_a32` (the block's mean and modulated rows stay in cache)
_BLOCK = 4096



@njit(cache=True, nogil=True, inline="always")
def _cubic(coef, i, k, t):  # pragma: no cover - compiled
    """``((c3 t + c2) t + c1) t + c0`` of cell ``i``, offset ``k``."""
    return ((coef[i, 3, k] * t + coef[i, 2, k]) * t + coef[i, 1, k]) * t + coef[i, 0, k]


@njit(cache=True, nogil=True)
def waveform(path_m, common_m, step, coef, scale, out):  # pragma: no cover - compiled
    """``out[j, k] = g_k(x_j) * scale[j]`` with ``x_j = (path_m[j] + common_m) * step`` in cells.

    ``coef`` ``(n, 4, K)`` float64 (n a power of two, K = 2 or 4 offsets): cell
    ``i = floor(x) mod n`` holds ``g = c0 + t (c1 + t (c2 + t c3))``, ``t = x - floor(x)``;
    evaluated as ``((c3 t + c2) t + c1) t + c0``, then times ``scale[j]``. ``out``
    ``(len(path_m), K)``, pixel-major like the taps' ``mod``. The offsets are written out (a
    loop over them runs 4x slower).
    """
    mask = coef.shape[0] - 1
    four = coef.shape[2] == 4
    for j in range(path_m.shape[0]):
        x = (path_m[j] + common_m) * step
        fl = np.floor(x)
        t = x - fl
        i = np.int64(fl) & mask
        s = scale[j]
        out[j, 0] = _cubic(coef, i, 0, t) * s
        out[j, 1] = _cubic(coef, i, 1, t) * s
        if four:
            out[j, 2] = _cubic(coef, i, 2, t) * s
            out[j, 3] = _cubic(coef, i, 3, t) * s


@njit(cache=True, nogil=True)
def tap_a32(mean, mod, plane_row, plane_add, well_e, out):  # pragma: no cover - compiled
    """Expected tap A electrons of every sample as float32, clamped at 0.

    ``out[p, i] = max(float32(min(mean[i] +/- mod[i, plane_row[p]], well_e)), 0)`` with ``+``
    where ``plane_add[p]`` (``mod`` pixel-major ``(n_pixels, J)``): what ``mean + mod`` (or
    ``mean - mod``) in float64, ``np.minimum`` by the full well (``inf``: none) and
    ``tofeval.effects.noise.clamp32`` compute (NaN stays NaN). Pixel blocks outermost, so a
    block's ``mean`` and ``mod`` are read from cache by every plane.
    """
    n_planes, n_pix = out.shape
    zero = np.float32(0.0)
    for i0 in range(0, n_pix, _BLOCK):
        i1 = min(i0 + _BLOCK, n_pix)
        for p in range(n_planes):
            r = plane_row[p]
            o = out[p]
            if plane_add[p]:
                for i in range(i0, i1):
                    a = mean[i] + mod[i, r]
                    x = np.float32(well_e if a > well_e else a)
                    o[i] = zero if x < zero else x
            else:
                for i in range(i0, i1):
                    a = mean[i] - mod[i, r]
                    x = np.float32(well_e if a > well_e else a)
                    o[i] = zero if x < zero else x


@njit(cache=True, nogil=True)
def readout32(m32, normal32, shot, read_e, read_e2, well_e, gain, round_before, lo, hi,
              round_after, out):  # pragma: no cover - compiled
    """One chunk of the fused readout in float32, in ``out`` (all 1-D, the same length).

    Per sample, in order, as the effects' hooks do on float32 arrays: the noise
    ``m + sqrt(m + r2) n`` (``shot``, ``r2 = read_e2`` the float32 of the square) or
    ``m + r n`` (``r = read_e``; ``tofeval.effects.noise.gaussian_part``); ``np.minimum`` by
    the full well (``inf``: none); ``/ gain``; ``np.round`` (half to even) if ``round_before``;
    ``np.clip(x, lo, hi)`` (``-inf, inf``: none); ``np.round`` if ``round_after``. All scalars
    float32 (numpy turns the hooks' Python floats into float32 too). NaN stays NaN.
    """
    for i in range(out.shape[0]):
        m = m32[i]
        sigma = np.sqrt(m + read_e2) if shot else read_e
        x = sigma * normal32[i] + m
        if x > well_e:
            x = well_e
        x = x / gain
        if round_before:
            x = np.rint(x)
        if x < lo:
            x = lo
        if x > hi:
            x = hi
        if round_after:
            x = np.rint(x)
        out[i] = x
