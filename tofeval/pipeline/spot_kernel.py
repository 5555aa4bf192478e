"""Spot finding in one pass over the raw frame (numba): amplitude image, Gaussian filter, maximum
filter and the candidate test, row by row.

:func:`spot_candidates` gives what ``cv2`` computes in
:func:`tofeval.pipeline.spots._select_spots` (``amplitude_image`` -> ``cv2.GaussianBlur`` ->
``cv2.dilate`` -> ``cv2.compare`` -> ``cv2.findNonZero``) to the last bit, without the four
whole-frame intermediate images: each raw row is read once, the filtered rows live in small ring
buffers, and only the candidates leave the kernel. The floating-point operations are those of
the libraries it replaces, in their order:

- amplitude (:func:`tofeval.pipeline.phasor.amplitude_image`, float32): ``I/2 = S1/2 - S3/2``,
  ``Q/2`` likewise, ``A = sqrt((I/2)^2 + (Q/2)^2)``, each operation rounded to float32 (no FMA);
  the sum over frequencies for ``spot_amplitude='sum'`` in frequency order. A non-finite
  amplitude becomes 0, as in ``_select_spots``.
- Gaussian filter (OpenCV's separable float32 filter, replicated border): the row pass is
  ``s = k_0 x_0``, then ``s = fma(x_j, k_j, s)`` for ``j = 1 .. n-1`` (left to right); the
  column pass of the symmetric kernel is ``s = k_c x_c``, then
  ``s = fma(x_{c-j} + x_{c+j}, k_{c+j}, s)`` for ``j = 1 .. n/2``. That is OpenCV's code
  (``RowFilter`` / ``SymmColumnFilter`` with their SIMD helpers) for kernels of 7 taps or more;
  :func:`blur_kernel` returns None for the shorter kernels, which OpenCV filters differently.
- candidate: ``filt >= float32(threshold)`` and ``filt >=`` every value of its window (the window
  clipped to the image, like ``cv2.dilate``'s default border).

Verified bit for bit against the OpenCV path on random images of many shapes (odd widths, a
single row or column) and sigmas in ``tests/pipeline/test_spot_kernel.py``.

Speed: each row passes through small vectorised loops whose buffers stay in L1; the row
helpers are inlined into the kernel (``inline="always"``: faster than calls). The Gaussian taps
are an array: as a tuple (the row filter's loop over them unrolled, its sum in a register) the
kernel was a little faster but compiled once per number of taps. Numba slice assignments
(``a[:] = b``) are several times slower than the explicit loops used here. The default 3 x 3
window is tested in two passes over the row (its vertical, then its horizontal maximum and the
comparisons) and the flags are read a set bit at a time (trailing zeros of each 8-byte word).
The candidates' phasor records (``gather``) are read in one loop over the band's candidates
after its last row (:func:`_gather_records`): their samples are then mostly out of cache again,
but a loop of nothing but independent reads keeps many of them in flight, which is faster than
reading each record when its row was found (the spot-finding frequency's samples still in
cache) or prefetching the candidates' samples ahead. The kernel reads the raw frame once and
holds no whole-frame intermediate image, so it is faster than the OpenCV path; timings are in
benchmarks/README.md. Compiling takes seconds of CPU for each raw dtype; ``cache=True`` keeps
the machine code on disk.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np
from numba import njit
from numba.cpython.unsafe.numbers import trailing_zeros

from tofeval.pipeline.kernel_math import fma
from tofeval.pipeline.thread_pool import pool

#: raw dtypes whose amplitude the kernel computes exactly as ``amplitude_image`` does (every
#: sample converts exactly to float32)
EXACT_DTYPES = frozenset(np.dtype(t) for t in (np.float32, np.uint8, np.int8, np.uint16, np.int16))


_FLOATS = (np.dtype(np.float32), np.dtype(np.float64))


def blur_kernel(sigma_px: float) -> np.ndarray | None:
    """The float32 taps of ``cv2.GaussianBlur(a, (0, 0), sigma_px)`` on a float32 image.

    Returns ``[1]`` for ``sigma_px == 0`` (no filter) and None when OpenCV would use its short
    symmetric filters (fewer than 7 taps, ``sigma_px`` below about 0.57 px), which round
    differently: the caller then keeps the OpenCV path. Cached: do not modify the taps.
    """
    if sigma_px == 0:
        return np.ones(1, dtype=np.float32)
    n_taps = int(np.rint(sigma_px * 8 + 1)) | 1  # OpenCV: cvRound(sigma * 4 * 2 + 1) | 1
    if n_taps < 7:
        return None
    return cv2.getGaussianKernel(n_taps, sigma_px, ktype=cv2.CV_32F).ravel()


@njit(cache=True, inline="always")
def _amplitude_row(s0, s1, s2, s3, out, accumulate, last, padded):
    """Float32 amplitude of one row of the four samples, written to (or added to) ``out``; in
    the ``last`` pass a non-finite value becomes 0 and the row is also written to the middle of
    ``padded``, its end values replicated into the margins."""
    half = np.float32(0.5)
    w = out.shape[0]
    kh = (padded.shape[0] - w) // 2
    middle = padded[kh : kh + w]
    for c in range(w):
        hi = np.float32(s0[c]) * half - np.float32(s2[c]) * half
        hq = np.float32(s1[c]) * half - np.float32(s3[c]) * half
        a = np.sqrt(hi * hi + hq * hq)
        if accumulate:
            a = out[c] + a
        if last and not np.isfinite(a):
            a = np.float32(0.0)
        out[c] = a
        if last:
            middle[c] = a
    if last:
        for c in range(kh):
            padded[c] = out[0]
            padded[kh + w + c] = out[w - 1]


@njit(cache=True, inline="always")
def _copy(src, dst):
    """``dst[:] = src`` (a numba slice assignment is several times slower than this loop)."""
    for c in range(src.shape[0]):
        dst[c] = src[c]


@njit(cache=True, inline="always")
def _row_filter(padded, taps, out):
    """OpenCV's float32 row filter: ``s = padded[c] k_0``, then ``s = fma(padded[c + j], k_j, s)``
    for ``j = 1 .. n - 1`` in order, one pass over the row per four taps."""
    w = out.shape[0]
    k0 = taps[0]
    for c in range(w):
        out[c] = padded[c] * k0
    n_taps = len(taps)
    j = 1
    while j + 3 < n_taps:  # four taps per pass (the same chain of FMAs, fewer loads/stores)
        k1, k2, k3, k4 = taps[j], taps[j + 1], taps[j + 2], taps[j + 3]
        x1 = padded[j : j + w]
        x2 = padded[j + 1 : j + 1 + w]
        x3 = padded[j + 2 : j + 2 + w]
        x4 = padded[j + 3 : j + 3 + w]
        for c in range(w):
            s = fma(x2[c], k2, fma(x1[c], k1, out[c]))
            out[c] = fma(x4[c], k4, fma(x3[c], k3, s))
        j += 4
    while j < n_taps:
        kj = taps[j]
        x = padded[j : j + w]
        for c in range(w):
            out[c] = fma(x[c], kj, out[c])
        j += 1


@njit(cache=True, inline="always")
def _column_filter(ring, ring_row, taps, out):
    """OpenCV's symmetric float32 column filter: ``s = x_0 k_c``, then
    ``s = fma(x_{-j} + x_{+j}, k_{c+j}, s)`` for ``j = 1 .. kh`` in order; the row at offset
    ``j`` is ``ring[ring_row[kh + j]]``."""
    kh = len(taps) // 2
    w = out.shape[0]
    mid = ring[ring_row[kh]]
    centre = taps[kh]
    for c in range(w):
        out[c] = mid[c] * centre
    j = 1
    while j + 1 <= kh:  # two tap pairs per pass (the same chain of FMAs)
        lo1 = ring[ring_row[kh - j]]
        hi1 = ring[ring_row[kh + j]]
        lo2 = ring[ring_row[kh - j - 1]]
        hi2 = ring[ring_row[kh + j + 1]]
        k1 = taps[kh + j]
        k2 = taps[kh + j + 1]
        for c in range(w):
            out[c] = fma(lo2[c] + hi2[c], k2, fma(lo1[c] + hi1[c], k1, out[c]))
        j += 2
    if j == kh:
        lo = ring[ring_row[0]]
        hi = ring[ring_row[2 * kh]]
        kj = taps[2 * kh]
        for c in range(w):
            out[c] = fma(lo[c] + hi[c], kj, out[c])


@njit(cache=True, inline="always")
def _window_flags(ring, ring_row, n_rows, padded_max, window_max, threshold, flag):
    """Flags of row ``ring[ring_row[0]]``, into ``flag[1 : w + 1]``: ``x >= threshold`` and
    ``x >=`` the maximum of its window, whose rows inside the image are
    ``ring[ring_row[:n_rows]]``. ``padded_max`` holds ``hw`` cells of -inf on each side (the
    window's columns outside the image); the window is ``2 hw + 1`` wide. The values are
    finite (a maximum without NaN handling)."""
    w = window_max.shape[0]
    hw = (padded_max.shape[0] - w) // 2
    vmax = padded_max[hw : hw + w]
    cur = ring[ring_row[0]]
    out = flag[1 : w + 1]
    if n_rows == 3 and hw == 1:  # the default 3 x 3 window inside the image: two passes
        up = ring[ring_row[1]]
        down = ring[ring_row[2]]
        for c in range(w):
            m = cur[c] if cur[c] > up[c] else up[c]
            vmax[c] = m if m > down[c] else down[c]
        right = padded_max[2 : 2 + w]
        for c in range(w):
            m = padded_max[c] if padded_max[c] > vmax[c] else vmax[c]
            m = m if m > right[c] else right[c]
            out[c] = (cur[c] >= m) & (cur[c] >= threshold)
        return
    if n_rows == 1:
        _copy(cur, vmax)
    else:
        other = ring[ring_row[1]]
        for c in range(w):
            vmax[c] = cur[c] if cur[c] > other[c] else other[c]
    for r in range(2, n_rows):
        other = ring[ring_row[r]]
        for c in range(w):
            vmax[c] = vmax[c] if vmax[c] > other[c] else other[c]
    if hw == 0:
        _copy(vmax, window_max)
    else:
        right = padded_max[1 : 1 + w]
        for c in range(w):
            window_max[c] = padded_max[c] if padded_max[c] > right[c] else right[c]
    for j in range(2, 2 * hw + 1):
        x = padded_max[j : j + w]
        for c in range(w):
            window_max[c] = window_max[c] if window_max[c] > x[c] else x[c]
    for c in range(w):
        out[c] = (cur[c] >= window_max[c]) & (cur[c] >= threshold)


@njit(cache=True, inline="always")
def _gather_record(raw, r, c, full_scale, check_saturation, record):
    """The phasor of pixel ``(r, c)`` at every frequency into ``record``: ``I, Q, A`` of
    frequency ``k`` at ``3 k .. 3 k + 2`` (float64: ``I = S1 - S3``, ``Q = S2 - S4``,
    ``A = sqrt(I^2 + Q^2) / 2``), then 1.0 if a sample is ``>= full_scale`` (with
    ``check_saturation``), else 0.0: the operations of ``process_spots``' numpy gather."""
    n_freq = raw.shape[0]
    bad = False
    for k in range(n_freq):
        s0 = raw[k, 0, r, c]
        s1 = raw[k, 1, r, c]
        s2 = raw[k, 2, r, c]
        s3 = raw[k, 3, r, c]
        ij = np.float64(s0) - np.float64(s2)
        qj = np.float64(s1) - np.float64(s3)
        a = ij * ij
        a += qj * qj
        record[3 * k] = ij
        record[3 * k + 1] = qj
        record[3 * k + 2] = np.sqrt(a) * 0.5
        if check_saturation:
            bad |= (s0 >= full_scale) | (s1 >= full_scale) | (s2 >= full_scale)
            bad |= s3 >= full_scale
    record[3 * n_freq] = 1.0 if bad else 0.0


@njit(cache=True, inline="always")
def _gather_records(raw, candidates, n, full_scale, check_saturation, records):
    """The phasor records (:func:`_gather_record`) of ``candidates[:n]`` (raster indices) into
    ``records[:n]``."""
    w = raw.shape[3]
    for i in range(n):
        r = candidates[i] // w
        _gather_record(raw, r, candidates[i] - r * w, full_scale, check_saturation, records[i])


@njit(cache=True, inline="always")
def _append_flags(flag, prev, base, candidates, n):
    """Append the raster indices ``base + c`` of the set flags (``flag[c + 1]``) to
    ``candidates[n:]``; also whether one touches another: its left neighbour, or one of the
    three above it in the previous row's ``prev`` (same layout). ``flag`` is zero outside
    ``1 .. w`` and a whole number of 8-byte words long: it is scanned a word at a time."""
    touch = False
    words = flag.view(np.uint64)
    for i in range(words.shape[0]):
        word = words[i]
        while word != 0:  # a flag is byte 0 or 1: one bit per set byte (little-endian)
            b = 8 * i + (trailing_zeros(word) >> 3)
            word &= word - np.uint64(1)
            candidates[n] = base + b - 1
            n += 1
            touch |= (flag[b - 1] | prev[b - 1] | prev[b] | prev[b + 1]) != 0
    return n, touch


@njit(cache=True, nogil=True)
def _candidate_rows(raw, freq_index, taps, threshold, window, gather, full_scale,
                    check_saturation, amplitude, candidates, records, t0, t1):  # fmt: skip
    """Amplitude rows ``t0 .. t1 - 1`` of a raw frame and the spot candidates in them (see the
    module docstring), reading the raw rows that their filters reach.

    Parameters
    ----------
    raw : ndarray of shape (n_freq, 4, H, W)
        C-contiguous samples (a dtype of ``EXACT_DTYPES``).
    freq_index : ndarray of int64, shape (n,)
        Frequencies whose amplitudes are summed (in this order).
    taps : ndarray of float32, shape (n_taps,)
        Gaussian taps (odd ``n_taps``; ``[1]``: no filter).
    threshold : float32
    window : int
        Odd side of the maximum filter.
    amplitude : ndarray of float32, shape (H, W)
        Output, rows ``t0 .. t1 - 1``: the amplitude image (non-finite values as 0).
    candidates : ndarray of int64, shape (>= (t1 - t0) * W,)
        Output: raster indices of the candidates, ascending, in ``candidates[:n]``.
    gather, full_scale, check_saturation
        With ``gather``, each candidate's phasor record (:func:`_gather_record`) goes to
        ``records``, ndarray of float64, shape (>= (t1 - t0) * W, 3 n_freq + 1), in the order of
        ``candidates``.
    t0, t1 : int
        Rows of this band.

    Returns
    -------
    n : int
        Number of candidates.
    touch : bool
        Whether two candidates are 8-neighbours (plateaus to merge); row ``t0``'s are tested
        against row ``t0 - 1`` too.
    """
    h, w = amplitude.shape
    n_taps = len(taps)
    kh = n_taps // 2
    hw = window // 2
    padded = np.empty(w + 2 * kh, dtype=np.float32)
    halo = np.empty(w, dtype=np.float32)  # amplitude rows outside t0 .. t1 - 1
    smooth = np.empty((n_taps, w), dtype=np.float32)  # row-filtered rows, ring: row % n_taps
    filt = np.empty((window, w), dtype=np.float32)  # filtered rows, ring: row % window
    smooth_row = np.empty(n_taps, dtype=np.int64)
    filt_row = np.empty(window, dtype=np.int64)
    padded_max = np.full(w + 2 * hw, -np.inf, dtype=np.float32)
    window_max = np.empty(w, dtype=np.float32)
    # candidate flags of this row and of the previous one (swapped), column c at c + 1, zero
    # around, a whole number of 8-byte words
    flags = np.zeros((2, 8 * ((w + 2 + 7) // 8)), dtype=np.uint8)
    n = 0
    touch = False
    first = max(t0 - 1, 0)  # first row tested (flags only, before t0)
    next_filt = max(first - hw, 0)  # next row to filter
    next_amp = max(next_filt - kh, 0)  # next raw row to read
    for t in range(first, t1):
        while next_filt <= min(t + hw, h - 1):
            while next_amp <= min(next_filt + kh, h - 1):
                r = next_amp
                row = amplitude[r] if t0 <= r < t1 else halo
                n_freq = freq_index.shape[0]
                for j in range(n_freq):
                    k = freq_index[j]
                    s0, s1, s2, s3 = raw[k, 0, r], raw[k, 1, r], raw[k, 2, r], raw[k, 3, r]
                    _amplitude_row(s0, s1, s2, s3, row, j > 0, j == n_freq - 1, padded)
                _row_filter(padded, taps, smooth[r % n_taps])
                next_amp += 1
            f = next_filt
            for j in range(n_taps):
                smooth_row[j] = min(max(f + j - kh, 0), h - 1) % n_taps
            _column_filter(smooth, smooth_row, taps, filt[f % window])
            next_filt += 1
        # the tested row first, then the other rows of its window inside the image
        filt_row[0] = t % window
        n_rows = 1
        for r in range(max(t - hw, 0), min(t + hw, h - 1) + 1):
            if r != t:
                filt_row[n_rows] = r % window
                n_rows += 1
        flag, prev = flags[t % 2], flags[(t + 1) % 2]
        _window_flags(filt, filt_row, n_rows, padded_max, window_max, threshold, flag)
        if t >= t0:  # (counting the flags first costs more than the word scan)
            n, touch_row = _append_flags(flag, prev, t * w, candidates, n)
            touch |= touch_row
    if gather:
        _gather_records(raw, candidates, n, full_scale, check_saturation, records)
    return n, touch


def spot_candidates(
    raw: np.ndarray, freq_index: tuple[int, ...], /, *, sigma_px: float, threshold_dn: float,
    window_px: int,
    threads: int = 1,
    gather: bool = False,
    full_scale_dn: float | None = None,
) -> tuple | None:
    """Amplitude image and spot candidates of ``raw`` as ``_select_spots`` finds them.

    Parameters
    ----------
    raw : ndarray of shape (n_freq, 4, H, W)
        Checked raw frame.
    freq_index : tuple of int
        Frequencies whose amplitude images are summed (one: that frequency's).
    sigma_px, threshold_dn, window_px
        As in :func:`tofeval.pipeline.spots.select_spots`.
    threads : int, optional
        Bands of rows run in parallel (at most one per 32 rows): the calling thread and
        ``threads - 1`` pool threads.
    gather : bool, optional
        Also read each candidate's phasor at every frequency (in the same pass, after each
        band's rows).
    full_scale_dn : float, optional
        With ``gather``: the saturation level (a sample ``>=`` it, compared in numpy's
        promoted dtype); None: no test.

    Returns
    -------
    (amplitude, flat, touch) or, with ``gather``, (amplitude, flat, touch, records); or None
        ``amplitude`` ndarray of float32, shape (H, W): the summed amplitude image with
        non-finite values as 0; ``flat`` ndarray of int, shape (n,): the candidates' raster
        indices, ascending; ``touch``: whether two candidates are 8-neighbours; ``records``
        ndarray of float64, shape (n, 3 n_freq + 1): per candidate ``I, Q, A`` of each
        frequency (as :func:`peak_phasors`), then 1.0 where saturated (0.0 without
        ``full_scale_dn``). None when the kernel does not reproduce the OpenCV path bit for bit
        (a raw dtype outside ``EXACT_DTYPES``, a non-contiguous frame, a Gaussian of fewer
        than 7 taps, a saturation level the dtype cannot compare with): use
        ``amplitude_image`` and ``_select_spots`` then.
    """
    taps = blur_kernel(sigma_px)
    if taps is None or raw.dtype not in EXACT_DTYPES or not raw.flags.c_contiguous:
        return None
    level = _saturation_level(raw.dtype, full_scale_dn if gather else None)
    if level is None:
        return None
    h, w = raw.shape[-2:]
    n_bands = max(1, min(int(threads), h // 32))  # bands of at least 32 rows
    bands = [b * h // n_bands for b in range(n_bands + 1)]  # (any split gives the same result)
    amplitude = np.empty((h, w), dtype=np.float32)
    candidates = np.empty(h * w, dtype=np.intp)
    n_rec = 3 * raw.shape[0] + 1
    records = np.empty((h * w if gather else 1, n_rec))  # pages touched only where written
    args = (raw, np.asarray(freq_index, dtype=np.int64), taps, np.float32(threshold_dn),
            window_px | 1, bool(gather), level, full_scale_dn is not None, amplitude)
    if n_bands == 1:
        n, touch = _candidate_rows(*args, candidates, records, 0, h)
        if gather:
            return amplitude, candidates[:n], bool(touch), records[:n]
        return amplitude, candidates[:n], bool(touch)
    # band b writes its amplitude rows and its candidates from candidates[bands[b] * w] on;
    # the kernel releases the GIL, so the bands run in parallel in a small thread pool
    def band(b):
        t0, t1 = int(bands[b]), int(bands[b + 1])
        return _candidate_rows(*args, candidates[t0 * w :],
                               records[t0 * w :] if gather else records, t0, t1)  # fmt: skip

    others = [pool(n_bands - 1, "tofeval-spots").submit(band, b) for b in range(1, n_bands)]
    results = [band(0), *(f.result() for f in others)]
    count = [n for n, _ in results]
    touch = any(t for _, t in results)
    starts = [t0 * w for t0 in bands[:-1]]
    flat = np.concatenate([candidates[a : a + n] for a, n in zip(starts, count, strict=True)])
    if gather:
        rec = np.concatenate([records[a : a + n] for a, n in zip(starts, count, strict=True)])
        return amplitude, flat, bool(touch), rec
    return amplitude, flat, bool(touch)


@functools.lru_cache(maxsize=64)
def _saturation_level(dtype: np.dtype, full_scale_dn: float | None):
    """The saturation level as numpy compares it with samples of ``dtype`` (float32 with a
    Python float, float64 with an integer); 0 in that type without a level; None if numpy
    cannot compare them (an overflow)."""
    try:
        kind = np.result_type(dtype, 0.0 if full_scale_dn is None else full_scale_dn).type
        return kind(0.0 if full_scale_dn is None else full_scale_dn)
    except (OverflowError, TypeError, ValueError):
        return None


@njit(cache=True, nogil=True)
def _peak_phasor_kernel(samples, flat, full_scale, check_saturation, i, q, amplitude, saturated):
    """``I``, ``Q`` (float64), amplitude and saturation of the pixels ``flat`` of ``samples``
    ``(n_freq, 4, H * W)``: the operations of ``process_spots``' numpy gather, in its order."""
    n_freq = samples.shape[0]
    for j in range(flat.shape[0]):
        p = flat[j]
        bad = False
        for k in range(n_freq):
            s0 = samples[k, 0, p]
            s1 = samples[k, 1, p]
            s2 = samples[k, 2, p]
            s3 = samples[k, 3, p]
            ij = np.float64(s0) - np.float64(s2)
            qj = np.float64(s1) - np.float64(s3)
            i[k, j] = ij
            q[k, j] = qj
            a = ij * ij
            a += qj * qj
            amplitude[k, j] = np.sqrt(a) * 0.5
            if check_saturation:
                bad |= (s0 >= full_scale) | (s1 >= full_scale) | (s2 >= full_scale)
                bad |= s3 >= full_scale
        saturated[j] = bad


def peak_phasors(
    raw: np.ndarray, flat: np.ndarray, /, *, full_scale_dn: float | None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None] | None:
    """Phasor of each spot's peak pixel in one pass over its samples.

    Parameters
    ----------
    raw : ndarray of shape (n_freq, 4, H, W)
        C-contiguous raw frame of integers or float32/64 in native byte order (else None is
        returned: gather with numpy).
    flat : ndarray of int, shape (N,)
        Raster indices of the pixels (in range).
    full_scale_dn : float or None
        Saturation level (a sample ``>=`` it, compared in numpy's promoted dtype); None: no test.

    Returns
    -------
    (i, q, amplitude, saturated) or None
        ``I = S1 - S3`` and ``Q = S2 - S4`` (float64, shape (n_freq, N)), the amplitude
        ``sqrt(I^2 + Q^2) / 2`` and, with ``full_scale_dn``, ``saturated`` (bool, shape (N,)).
    """
    kind_ok = raw.dtype.isnative and (raw.dtype.kind in "iu" or raw.dtype in _FLOATS)
    if not raw.flags.c_contiguous or not kind_ok:
        return None
    n_freq = raw.shape[0]
    n = len(flat)
    check = full_scale_dn is not None
    full_scale = _saturation_level(raw.dtype, full_scale_dn)
    if full_scale is None:
        return None
    i = np.empty((n_freq, n))
    q = np.empty((n_freq, n))
    amplitude = np.empty((n_freq, n))
    saturated = np.empty(n, dtype=np.bool_)
    _peak_phasor_kernel(
        raw.reshape(n_freq, 4, -1), np.asarray(flat, dtype=np.intp), full_scale, check,
        i, q, amplitude, saturated,
    )
    return i, q, amplitude, saturated if check else None
