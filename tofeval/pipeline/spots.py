"""Spot selection for a multi-point (DOE) projector: one pixel per spot (paper Fig. 5).

The paper's recipe: Gaussian filter of the amplitude image, amplitude threshold, maximum filter.
Here a pixel is a spot candidate when its filtered amplitude is at least the threshold and equal to
the maximum of its ``window x window`` neighbourhood. Connected candidates (8-neighbourhood) form a
plateau - a noise-free spot centred between pixels, or a clipped flat top - and give ONE detection.
Sub-pixel positions and the spot's phasor are read from the UNFILTERED data.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from tofeval.errors import InputError


@dataclass(frozen=True)
class Spots:
    """Detected spots, one entry per spot, in raster order of their representative pixel.

    Attributes
    ----------
    rows, cols : ndarray of int, shape (N,)
        Representative pixel ``[row, col]`` (the filtered maximum).
    u, v : ndarray of float64, shape (N,)
        Sub-pixel position: ``u = col + du`` (column), ``v = row + dv`` (row); integer values are
        pixel centres (OpenCV convention).
    peak_amplitude : ndarray of float32, shape (N,)
        Unfiltered amplitude (DN) at the representative pixel.
    """

    rows: NDArray[np.intp]
    cols: NDArray[np.intp]
    u: NDArray[np.float64]
    v: NDArray[np.float64]
    peak_amplitude: NDArray[np.float32]

    def __len__(self) -> int:
        return len(self.rows)


def _candidates_touch(
    flat: NDArray[np.intp], cand: NDArray[np.uint8], rows: NDArray[np.intp], cols: NDArray[np.intp]
) -> bool:
    """Whether a candidate has a candidate among its 8 neighbours (read at the candidates only)."""
    h, w = cand.shape
    m = cand.ravel()
    right = cols < w - 1
    down = rows < h - 1
    for offset, ok in ((1, right), (w - 1, down & (cols > 0)), (w, down), (w + 1, down & right)):
        if np.logical_and(m.take(flat + offset, mode="clip"), ok).any():
            return True
    return False


def one_per_plateau(
    flat: NDArray[np.intp],
    cand: NDArray[np.uint8] | None,
    amp: NDArray[np.float32],
    *,
    touch: bool | None = None,
) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """One pixel per 8-connected group of candidates: highest amplitude, then nearest the middle.

    ``flat`` are the candidates' raster indices (ascending), ``cand`` the candidate mask (non-zero;
    None: built from ``flat`` when needed), ``touch`` whether two candidates are 8-neighbours
    (None: tested here).
    """
    rows, cols = np.divmod(flat, amp.shape[1])
    if touch is None:
        touch = len(rows) > 0 and _candidates_touch(flat, cand, rows, cols)
    if not touch:
        return rows, cols  # the usual case with noise: no candidate touches another
    if cand is None:
        cand = np.zeros(amp.shape, dtype=np.uint8)
        cand.ravel()[flat] = 255
    _, labels = cv2.connectedComponents(cand, connectivity=8)
    lab = labels.ravel()[flat]
    count = np.bincount(lab)
    mid_r = np.bincount(lab, rows) / np.maximum(count, 1)
    mid_c = np.bincount(lab, cols) / np.maximum(count, 1)
    dist2 = (rows - mid_r[lab]) ** 2 + (cols - mid_c[lab]) ** 2
    order = np.lexsort((dist2, -amp.ravel()[flat], lab))
    first = np.ones(len(order), dtype=bool)
    first[1:] = lab[order][1:] != lab[order][:-1]
    keep = np.sort(order[first])  # back to raster order
    return rows[keep], cols[keep]


def _window_offsets(radius: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    d = np.arange(-radius, radius + 1, dtype=np.intp)
    dy, dx = np.meshgrid(d, d, indexing="ij")
    return dy.ravel(), dx.ravel()


def _centroid(
    amp: NDArray[np.float32], rows: NDArray[np.intp], cols: NDArray[np.intp], radius: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    h, w = amp.shape
    du = np.zeros(len(rows))
    dv = np.zeros(len(rows))
    dy, dx = _window_offsets(radius)
    inner = (rows >= radius) & (rows < h - radius) & (cols >= radius) & (cols < w - radius)
    # Fully inside: flat gather of the whole window.
    ii = np.flatnonzero(inner)
    if len(ii):
        flat = rows[ii] * w + cols[ii]
        vals = np.take(amp.ravel(), (dy * w + dx)[:, None] + flat[None, :])  # (K, n) float32
        # sum((a - min) dx) = sum(a dx) because sum(dx) = 0 over the symmetric window
        total = vals.sum(axis=0, dtype=np.float64) - len(dy) * vals.min(axis=0).astype(np.float64)
        ok = total > 0
        safe = np.where(ok, total, 1.0)
        vals = vals.astype(np.float64)
        # weighted sums without BLAS (its threads spin for milliseconds on a busy machine)
        du[ii] = np.where(ok, (dx[:, None] * vals).sum(axis=0) / safe, 0.0)
        dv[ii] = np.where(ok, (dy[:, None] * vals).sum(axis=0) / safe, 0.0)
    # Near the edge: the window shrinks symmetrically to what fits.
    jj = np.flatnonzero(~inner)
    if len(jj):
        r, c = rows[jj], cols[jj]
        r_eff = np.minimum.reduce([np.full(len(jj), radius), r, h - 1 - r, c, w - 1 - c])
        inside = (np.abs(dy)[None, :] <= r_eff[:, None]) & (np.abs(dx)[None, :] <= r_eff[:, None])
        vals = amp[np.clip(r[:, None] + dy, 0, h - 1), np.clip(c[:, None] + dx, 0, w - 1)]
        vals = vals.astype(np.float64)
        floor = np.where(inside, vals, np.inf).min(axis=1, keepdims=True)
        wgt = np.where(inside, vals - floor, 0.0)
        total = wgt.sum(axis=1)
        ok = total > 0
        safe = np.where(ok, total, 1.0)
        du[jj] = np.where(ok, (wgt * dx).sum(axis=1) / safe, 0.0)
        dv[jj] = np.where(ok, (wgt * dy).sum(axis=1) / safe, 0.0)
    return du, dv


def _log_parabola(
    amp: NDArray[np.float32], rows: NDArray[np.intp], cols: NDArray[np.intp]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    h, w = amp.shape
    # peak, left, up, right, down (clipped at the edge) in one gather; both axes at once
    idx = np.empty((5, len(rows)), dtype=np.intp)
    base = idx[0]
    np.multiply(rows, w, out=base)
    base += cols
    np.subtract(base, cols > 0, out=idx[1])
    np.subtract(base, np.multiply(rows > 0, w), out=idx[2])
    np.add(base, cols < w - 1, out=idx[3])
    np.add(base, np.multiply(rows < h - 1, w), out=idx[4])
    vals = amp.ravel().take(idx).astype(np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        logs = np.log(vals)
        lo, hi = logs[1:3], logs[3:5]  # (u, v) rows
        curv = lo - 2.0 * logs[0] + hi
        off = 0.5 * (lo - hi) / curv
    positive = vals > 0
    good = np.empty((2, len(rows)), dtype=bool)
    np.logical_and(cols >= 1, cols <= w - 2, out=good[0])
    np.logical_and(rows >= 1, rows <= h - 2, out=good[1])
    good &= positive[1:3]
    good &= positive[3:5]
    good &= positive[0]
    good &= curv < 0
    np.maximum(off, -1.0, out=off)  # a clip to +-1 px (NaN where not good: replaced below)
    np.minimum(off, 1.0, out=off)
    duv = np.where(good, off, 0.0)
    return duv[0], duv[1]


def select_spots(
    amplitude: ArrayLike,
    /,
    *,
    sigma_px: float,
    threshold_dn: float,
    window_px: int,
    border_px: int = 1,
    subpixel: Literal["none", "centroid", "gaussian"] = "centroid",
    centroid_radius_px: int = 2,
) -> Spots:
    """Find one representative pixel per projected spot, with an optional sub-pixel position.

    Parameters
    ----------
    amplitude : array_like of shape (H, W)
        Amplitude image (DN). NaN (no signal) is treated as 0.
    sigma_px : float
        Sigma of the Gaussian pre-filter (``cv2.GaussianBlur``, float32, replicated edges); 0
        switches it off.
    threshold_dn : float
        Candidates need a filtered amplitude ``>= threshold_dn``.
    window_px : int
        Side of the square maximum filter, about half the spot pitch. An even value is widened by
        one so that the window stays centred.
    border_px : int, optional
        Representative pixels with ``row < border_px``, ``row >= H - border_px`` (same for
        columns) are rejected: the spot's peak may lie outside the image.
    subpixel : {'none', 'centroid', 'gaussian'}, optional
        Sub-pixel position estimator, from the unfiltered amplitude.
    centroid_radius_px : int, optional
        Half-width r of the centroid window.

    Returns
    -------
    Spots

    Notes
    -----
    ``'centroid'``: over the ``(2r+1)^2`` window centred on the representative pixel, weights
    ``w = a - min(window)`` (the window minimum removes the pedestal of background and neighbour
    tails), ``du = sum(w dx) / sum(w)``, same for ``dv``. Near the image edge the window shrinks
    symmetrically (never truncated on one side only). It is exact for any blob symmetric about a
    pixel centre. For a Gaussian blob the truncated window pulls the estimate towards the pixel
    centre: measured (point-sampled blob, offsets over the whole pixel) maximum bias for
    r = 1: 0.11 / 0.16 / 0.21 px at sigma 0.8 / 1.0 / 1.5 px; for r = 2: 0.01 / 0.04 / 0.14 px
    (0.02 / 0.07 / 0.31 px on a 6 px lattice, whose neighbour tails reach the 5 x 5 window).

    ``'gaussian'``: per axis ``du = (ln a[-1] - ln a[+1]) / (2 (ln a[-1] - 2 ln a[0] + ln a[+1]))``,
    exact for a point-sampled Gaussian of any sigma (< 1e-3 px for pixel-integrated Gaussians of
    sigma >= 0.8 px); falls back to 0 where a neighbour is not positive or not a peak, clipped to
    +-1 px. It is the best choice at high SNR (peak 500, noise 3 DN: 0.008 px rms at sigma 1,
    against 0.022 for r = 2 and 0.054 for r = 1) but the noisiest for wide, dim spots (peak 40:
    0.23 px rms at sigma 1.5, against 0.13 for either centroid).

    Examples
    --------
    >>> yy, xx = np.mgrid[0:15, 0:15]
    >>> img = 100 * np.exp(-((xx - 7.3) ** 2 + (yy - 6.0) ** 2) / 2)
    >>> s = select_spots(img, sigma_px=1, threshold_dn=10, window_px=3, subpixel="gaussian")
    >>> (s.rows.tolist(), s.cols.tolist(), round(float(s.u[0]), 6), round(float(s.v[0]), 6))
    ([6], [7], 7.3, 6.0)
    """
    a = np.ascontiguousarray(amplitude, dtype=np.float32)  # never modified
    if a.ndim != 2:
        raise InputError("amplitude", "shape", f"{a.shape} is not (H, W)")
    if window_px < 1 or centroid_radius_px < 1 or border_px < 0 or sigma_px < 0:
        msg = f"{window_px=}, {centroid_radius_px=} must be >= 1; {border_px=}, {sigma_px=} >= 0"
        raise InputError("select_spots", "options", msg)
    if subpixel not in ("none", "centroid", "gaussian"):
        raise InputError("select_spots", "subpixel", f"{subpixel!r} is not none|centroid|gaussian")
    return _select_spots(
        a,
        sigma_px=sigma_px,
        threshold_dn=threshold_dn,
        window_px=window_px,
        border_px=border_px,
        subpixel=subpixel,
        centroid_radius_px=centroid_radius_px,
        finite=False,
    )


def _select_spots(
    a: NDArray[np.float32],
    *,
    sigma_px: float,
    threshold_dn: float,
    window_px: int,
    border_px: int,
    subpixel: str,
    centroid_radius_px: int,
    finite: bool,
) -> Spots:
    """:func:`select_spots` on a checked C-contiguous float32 image; ``finite``: no NaN/inf."""
    a, flat, cand = candidate_pixels(
        a, sigma_px=sigma_px, threshold_dn=threshold_dn, window_px=window_px, finite=finite
    )
    return spots_from_candidates(
        a,
        flat,
        cand,
        border_px=border_px,
        subpixel=subpixel,
        centroid_radius_px=centroid_radius_px,
    )


def candidate_pixels(
    a: NDArray[np.float32], *, sigma_px: float, threshold_dn: float, window_px: int, finite: bool
) -> tuple[NDArray[np.float32], NDArray[np.intp], NDArray[np.uint8]]:
    """The candidates of :func:`_select_spots` (OpenCV): the image with non-finite values as 0,
    the candidates' raster indices (ascending) and the candidate mask (255 where one)."""
    if not finite and not np.isfinite(a).all():
        a = np.where(np.isfinite(a), a, np.float32(0.0))
    # replicated edges: a reflected border would mirror a spot near the edge onto itself and move
    # its filtered maximum onto the edge row
    filt = (
        cv2.GaussianBlur(a, (0, 0), sigma_px, borderType=cv2.BORDER_REPLICATE)
        if sigma_px > 0
        else a
    )
    win = window_px | 1
    # candidate: filt >= its window maximum and >= the threshold, i.e. filt >= max(both)
    bound = cv2.dilate(filt, np.ones((win, win), np.uint8))
    np.maximum(bound, np.float32(threshold_dn), out=bound)
    cand = cv2.compare(filt, bound, cv2.CMP_GE)  # uint8, 255 where a candidate
    w = a.shape[1]
    found = cv2.findNonZero(cand)  # int32 (x, y) in raster order, None if empty; 8x flatnonzero
    if found is None:
        flat = np.empty(0, dtype=np.intp)
    else:
        xy = found.reshape(-1, 2)
        flat = xy[:, 1] * np.intp(w) + xy[:, 0]
    return a, flat, cand


def spots_from_candidates(
    a: NDArray[np.float32],
    flat: NDArray[np.intp],
    cand: NDArray[np.uint8] | None,
    *,
    touch: bool | None = None,
    border_px: int,
    subpixel: str,
    centroid_radius_px: int,
) -> Spots:
    """The rest of :func:`_select_spots` from the candidates (raster indices ``flat``, ascending;
    ``cand`` and ``touch`` as in :func:`one_per_plateau`) on the amplitude image ``a`` (finite)."""
    h, w = a.shape
    rows, cols = one_per_plateau(flat, cand, a, touch=touch)
    if border_px > 0:
        keep = (
            (rows >= border_px)
            & (rows < h - border_px)
            & (cols >= border_px)
            & (cols < w - border_px)
        )
        rows, cols = rows[keep], cols[keep]
    if subpixel == "centroid":
        du, dv = _centroid(a, rows, cols, centroid_radius_px)
    elif subpixel == "gaussian":
        du, dv = _log_parabola(a, rows, cols)
    else:
        du = dv = np.zeros(len(rows))
    peak = a.ravel().take(rows * w + cols)
    return Spots(rows=rows, cols=cols, u=cols + du, v=rows + dv, peak_amplitude=peak)


def _gather_window(
    raw: NDArray, rows: NDArray[np.intp], cols: NDArray[np.intp], radius: int
) -> tuple[NDArray, NDArray[np.bool_]]:
    """Samples ``(n_freq, 4, N, K)`` of the ``(2 radius + 1)^2`` window, and which lie inside."""
    h, w = raw.shape[-2:]
    dy, dx = _window_offsets(radius)
    rr = rows[:, None] + dy[None, :]
    cc = cols[:, None] + dx[None, :]
    inside = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
    vals = raw[:, :, np.clip(rr, 0, h - 1), np.clip(cc, 0, w - 1)]
    return vals, inside


def _check_raw_and_pixels(raw, rows, cols):
    raw = np.asarray(raw)
    if raw.ndim != 4 or raw.shape[1] != 4:
        raise InputError("raw", "shape", f"{raw.shape} is not (n_freq, 4, H, W)")
    rows = np.asarray(rows, dtype=np.intp).ravel()
    cols = np.asarray(cols, dtype=np.intp).ravel()
    h, w = raw.shape[-2:]
    if rows.shape != cols.shape:
        raise InputError("rows/cols", "shape", f"{rows.shape} != {cols.shape}")
    if len(rows) and (rows.min() < 0 or rows.max() >= h or cols.min() < 0 or cols.max() >= w):
        raise InputError("rows/cols", "range", f"pixel indices outside the image {(h, w)}")
    return raw, rows, cols


def spot_phasor(
    raw: ArrayLike, rows: ArrayLike, cols: ArrayLike, *, mode: Literal["peak", "sum3x3"] = "peak"
) -> NDArray[np.complex128]:
    """The phasor ``I + iQ`` of each spot at every frequency.

    Parameters
    ----------
    raw : array_like of shape (n_freq, 4, H, W)
    rows, cols : array_like of int, shape (N,)
        Representative pixels of the spots.
    mode : {'peak', 'sum3x3'}
        'peak': the representative pixel alone (the paper). 'sum3x3': the sum of the phasors of
        the 3 x 3 pixels around it (pixels outside the image are left out). For one surface the
        phasors add coherently: more signal, so less phase noise, and an amplitude ``|z| / 2``
        that is the sum of the pixel amplitudes.

    Returns
    -------
    ndarray of complex128, shape (n_freq, N)
        ``I = S1 - S3`` real part, ``Q = S2 - S4`` imaginary part (DN); phase ``angle(z)``.
    """
    raw, rows, cols = _check_raw_and_pixels(raw, rows, cols)
    if mode == "peak":
        s = raw[:, :, rows, cols].astype(np.float64, copy=False)
        return (s[:, 0] - s[:, 2]) + 1j * (s[:, 1] - s[:, 3])
    if mode != "sum3x3":
        raise InputError("spot_phasor", "mode", f"{mode!r} is not peak|sum3x3")
    vals, inside = _gather_window(raw, rows, cols, 1)
    vals = vals.astype(np.float64, copy=False)
    i = np.where(inside, vals[:, 0] - vals[:, 2], 0.0).sum(axis=-1)
    q = np.where(inside, vals[:, 1] - vals[:, 3], 0.0).sum(axis=-1)
    return i + 1j * q


def spot_saturated(
    raw: ArrayLike,
    rows: ArrayLike,
    cols: ArrayLike,
    *,
    full_scale_dn: float,
    mode: Literal["peak", "sum3x3"] = "peak",
) -> NDArray[np.bool_]:
    """Spots of which any sample used by :func:`spot_phasor` (same ``mode``) is at full scale.

    Returns
    -------
    ndarray of bool, shape (N,)
    """
    raw, rows, cols = _check_raw_and_pixels(raw, rows, cols)
    if mode == "peak":
        return np.any(raw[:, :, rows, cols] >= full_scale_dn, axis=(0, 1))
    vals, inside = _gather_window(raw, rows, cols, 1)
    return np.any((vals >= full_scale_dn) & inside, axis=(0, 1, 3))


__all__ = ["Spots", "select_spots", "spot_phasor", "spot_saturated"]
