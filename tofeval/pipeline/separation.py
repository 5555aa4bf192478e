"""Direct/global separation in spot mode: the pixels between the spots measure the global light.

A DOE spot projector lights the scene only at the spots, so a pixel between spot images receives
no direct light: whatever modulated signal it has is global light (multipath, lens scatter),
the principle of Nayar et al. (SIGGRAPH 2006) with high-frequency illumination, applied to ToF
by Naik et al. (CVPR 2015) and, for a spot projector, by Liu, Huo and Yan (SPIE 2022). The
global light varies slowly over the image (it is an integral over the whole lit scene), so its
phasor at a spot is estimated, per frequency, from the between-spot pixels around it, and
subtracted from the spot's phasor:

    Z_direct(spot) = Z(spot) - n_px * G(spot)

``Z = I + i Q`` (DN) with ``I = S1 - S3``, ``Q = S2 - S4`` (docs/physics.md section 2), ``G`` the
global phasor per pixel, ``n_px`` the number of pixels summed into the spot's phasor (1 for the
representative pixel, up to 9 for ``sum3x3``).

Between-spot pixels are those farther than ``exclusion_px`` from every spot's representative
pixel (``cv2.distanceTransform``). The spot image's own tail must have died out there: with a
Gaussian spot image of sigma s, the direct leakage at distance r is ``exp(-r^2 / 2 s^2)`` of
the peak; r = 4 s leaves 3e-4. That needs a lattice pitch of more than about 8 s (a sparse
projector); on a dense lattice (pitch 4 - 5 px for s ~ 1 px) no pixel is free of direct light
and the estimate carries the neighbours' direct light with it. (Direct leakage of the spot's
own phase only lowers the corrected amplitude; leakage from neighbours at other distances
biases it: ``GlobalEstimate.n_pixels`` and the study report show how many pixels were used.)

Estimators of ``G`` at a spot, from the between-spot pixels within ``radius_px`` of it:
``median`` (component-wise median of I and Q: robust to leftover spot tails), ``mean``, and
``plane`` (least-squares plane in (row, col) of I and of Q, evaluated at the spot: unbiased
where the global light has a gradient, as it does near a concave corner).

Everything is per frequency and per frame; no calibration is needed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from tofeval.errors import InputError

Estimator = Literal["median", "mean", "plane"]


@dataclass(frozen=True)
class GlobalEstimate:
    """The global phasor per pixel at each spot.

    Attributes
    ----------
    phasor : ndarray of complex128, shape (F, N)
        Estimated global ``I + iQ`` per pixel (DN) at each spot's representative pixel; NaN where
        fewer than ``min_pixels`` between-spot pixels were found.
    n_pixels : ndarray of int, shape (N,)
        Between-spot pixels that entered each estimate.
    pitch_px : float
        Spot pitch used for the default radii (median nearest-neighbour distance).
    exclusion_px, radius_px : float
        The radii used.
    """

    phasor: NDArray[np.complex128]
    n_pixels: NDArray[np.int64]
    pitch_px: float
    exclusion_px: float
    radius_px: float


@dataclass(frozen=True)
class Separation:
    """Spot phasors before and after removing the global light, ``(F, N)`` complex each (DN).

    ``direct`` is NaN where the global estimate is (too few between-spot pixels).
    """

    measured: NDArray[np.complex128]
    direct: NDArray[np.complex128]
    estimate: GlobalEstimate
    n_summed_px: NDArray[np.int64]

    @property
    def global_ratio(self) -> NDArray[np.complex128]:
        """``n_px G / Z``: the global light relative to the spot's phasor (the diagnosis channel:
        columns ``global_re``, ``global_im`` of a point table)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.n_summed_px * self.estimate.phasor / self.measured


def phasor_image(raw: ArrayLike, /) -> NDArray[np.complex128]:
    """``I + iQ`` of every pixel: ``(F, H, W)`` complex from raw ``(F, 4, H, W)``."""
    raw = np.asarray(raw)
    if raw.ndim != 4 or raw.shape[1] != 4:
        raise InputError("raw", "shape", f"{raw.shape} is not (n_freq, 4, H, W)")
    s = raw.astype(np.float64, copy=False)
    return (s[:, 0] - s[:, 2]) + 1j * (s[:, 1] - s[:, 3])


def spot_pitch_px(rows: ArrayLike, cols: ArrayLike, /) -> float:
    """Median distance (px) from each spot to its nearest neighbour; NaN for fewer than 2."""
    from scipy.spatial import cKDTree

    pts = np.column_stack([np.asarray(rows, np.float64), np.asarray(cols, np.float64)])
    if len(pts) < 2:
        return float("nan")
    d, _ = cKDTree(pts).query(pts, k=2)
    return float(np.median(d[:, 1]))


def between_spot_mask(shape: tuple[int, int], rows: ArrayLike, cols: ArrayLike, /, *,
                      exclusion_px: float) -> NDArray[np.bool_]:
    """Pixels farther than ``exclusion_px`` from every spot pixel ``(rows[j], cols[j])``.

    Returns
    -------
    ndarray of bool, shape (H, W)
    """
    h, w = shape
    seeds = np.full((h, w), 255, dtype=np.uint8)
    r = np.asarray(rows, dtype=np.intp)
    c = np.asarray(cols, dtype=np.intp)
    if len(r) == 0:
        return np.ones((h, w), dtype=bool)
    seeds[r, c] = 0
    dist = cv2.distanceTransform(seeds, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return dist > exclusion_px


def estimate_global(raw: ArrayLike, rows: ArrayLike, cols: ArrayLike, /, *,
                    exclusion_px: float | None = None, radius_px: float | None = None,
                    estimator: Estimator = "plane", min_pixels: int = 6,
                    valid: ArrayLike | None = None) -> GlobalEstimate:
    """Estimate the global phasor per pixel at each spot from the between-spot pixels around it.

    Parameters
    ----------
    raw : array_like of shape (F, 4, H, W)
        One raw frame (DN).
    rows, cols : array_like of int, shape (N,)
        The spots' representative pixels (``pipeline.spots.select_spots``).
    exclusion_px : float, optional
        Pixels nearer than this to any spot are not used. Default ``0.4 * pitch``.
    radius_px : float, optional
        Pixels within this distance of the spot are used. Default ``0.75 * pitch``: local
        enough not to reach across depth edges and into crowded parts of the lattice (1.25
        pitches tripled the residual error in the floor/wall scene), wide enough for ~150
        pixels with a 14 px pitch.
    estimator : {'plane', 'median', 'mean'}
        See the module notes.
    min_pixels : int
        Fewer between-spot pixels (4 for 'plane' at the least) give NaN.
    valid : array_like of bool, shape (H, W), optional
        Pixels allowed to enter (e.g. not saturated); default all.

    Returns
    -------
    GlobalEstimate
    """
    z = phasor_image(raw)
    n_f, h, w = z.shape
    r = np.asarray(rows, dtype=np.intp).ravel()
    c = np.asarray(cols, dtype=np.intp).ravel()
    if r.shape != c.shape:
        raise InputError("rows/cols", "shape", f"{r.shape} != {c.shape}")
    if len(r) and (r.min() < 0 or r.max() >= h or c.min() < 0 or c.max() >= w):
        raise InputError("rows/cols", "range", f"pixel indices outside the image {(h, w)}")
    if estimator not in ("plane", "median", "mean"):
        raise InputError("estimate_global", "estimator", f"{estimator!r} is not plane|median|mean")
    pitch = spot_pitch_px(r, c)
    if (exclusion_px is None or radius_px is None) and not np.isfinite(pitch):
        raise InputError("estimate_global", "exclusion_px",
                         "fewer than two spots: give exclusion_px and radius_px")
    excl = 0.4 * pitch if exclusion_px is None else float(exclusion_px)
    rad = 0.75 * pitch if radius_px is None else float(radius_px)
    if not (excl >= 0 and rad > excl):
        raise InputError("estimate_global", "radius_px",
                         f"need radius_px > exclusion_px >= 0 (got {rad}, {excl})")
    mask = between_spot_mask((h, w), r, c, exclusion_px=excl)
    if valid is not None:
        mask &= np.asarray(valid, dtype=bool)
    mask &= np.all(np.isfinite(z), axis=0)
    k = int(np.ceil(rad))
    dy, dx = np.mgrid[-k:k + 1, -k:k + 1]
    inside_disc = dy**2 + dx**2 <= rad**2
    dy, dx = dy[inside_disc], dx[inside_disc]
    n = len(r)
    out = np.full((n_f, n), np.nan + 1j * np.nan)
    used = np.zeros(n, dtype=np.int64)
    for start in range(0, n, 512):
        sl = slice(start, min(start + 512, n))
        rr = r[sl, None] + dy[None, :]
        cc = c[sl, None] + dx[None, :]
        inb = (rr >= 0) & (rr < h) & (cc >= 0) & (cc < w)
        rr_c, cc_c = np.clip(rr, 0, h - 1), np.clip(cc, 0, w - 1)
        take = inb & mask[rr_c, cc_c]
        cnt = take.sum(axis=1)
        used[sl] = cnt
        vals = z[:, rr_c, cc_c]  # (F, n_sl, K)
        need = 4 if estimator == "plane" else 1
        enough = cnt >= max(min_pixels, need)
        if estimator == "median":
            re = np.where(take[None], vals.real, np.nan)
            im = np.where(take[None], vals.imag, np.nan)
            with np.errstate(invalid="ignore"), _quiet_nanmedian():
                est = np.nanmedian(re, axis=2) + 1j * np.nanmedian(im, axis=2)
        elif estimator == "mean":
            wgt = take.astype(np.float64)
            with np.errstate(invalid="ignore", divide="ignore"):
                est = np.sum(np.where(take[None], vals, 0), axis=2) / wgt.sum(axis=1)[None]
        else:
            est = _plane_at_centre(vals, take, dy, dx)
        out[:, sl] = np.where(enough[None], est, np.nan + 1j * np.nan)
    return GlobalEstimate(out, used, pitch, excl, rad)


class _quiet_nanmedian:
    """nanmedian of an all-NaN slice warns; here that case is handled (NaN out)."""

    def __enter__(self):
        import warnings

        self._w = warnings.catch_warnings()
        self._w.__enter__()
        warnings.filterwarnings("ignore", message="All-NaN slice encountered")
        return self

    def __exit__(self, *exc):
        return self._w.__exit__(*exc)


def _plane_at_centre(vals, take, dy, dx):
    """Least-squares plane ``a + b dy + c dx`` through the taken samples; returns ``a``."""
    wgt = take.astype(np.float64)  # (n, K)
    basis = np.stack([np.ones_like(dy, dtype=np.float64), dy.astype(np.float64),
                      dx.astype(np.float64)], axis=1)  # (K, 3)
    ata = np.einsum("nk,ki,kj->nij", wgt, basis, basis)
    ata += 1e-9 * np.eye(3)[None]
    atb = np.einsum("nk,ki,fnk->fni", wgt, basis, np.where(take[None], vals, 0))
    sol = np.linalg.solve(np.broadcast_to(ata, (vals.shape[0], *ata.shape)), atb[..., None])
    return sol[..., 0, 0]


def separate(raw: ArrayLike, rows: ArrayLike, cols: ArrayLike, /, *,
             mode: Literal["peak", "sum3x3"] = "peak", exclusion_px: float | None = None,
             radius_px: float | None = None, estimator: Estimator = "plane",
             min_pixels: int = 6, valid: ArrayLike | None = None) -> Separation:
    """Spot phasors with the global light removed.

    Parameters
    ----------
    raw : array_like of shape (F, 4, H, W)
    rows, cols : array_like of int, shape (N,)
        Representative pixels of the spots.
    mode : {'peak', 'sum3x3'}
        How the spot phasor is formed (as ``pipeline.spots.spot_phasor``); the global light is
        subtracted once per summed pixel.
    exclusion_px, radius_px, estimator, min_pixels, valid
        As ``estimate_global``.

    Returns
    -------
    Separation
        ``direct`` has the phase of the direct light alone: ``angle(direct)`` replaces the
        measured phase in the rest of the pipeline.

    Examples
    --------
    A spot (phase 1 rad) on a uniform global background (phase 2 rad):

    >>> h = w = 31; yy, xx = np.mgrid[0:h, 0:w]
    >>> spot = 200 * np.exp(-((yy - 15) ** 2 + (xx - 15) ** 2) / 2.0)
    >>> z = spot * np.exp(1j) + 5 * np.exp(2j)
    >>> raw = np.stack([z.real, z.imag, -z.real, -z.imag])[None] / 2
    >>> s = separate(raw, [15], [15], exclusion_px=6, radius_px=14)
    >>> round(float(np.angle(s.direct[0, 0])), 9), round(float(abs(s.direct[0, 0])), 6)
    (1.0, 200.0)
    """
    from tofeval.pipeline.spots import spot_phasor

    raw = np.asarray(raw)
    r = np.asarray(rows, dtype=np.intp).ravel()
    c = np.asarray(cols, dtype=np.intp).ravel()
    measured = spot_phasor(raw, r, c, mode=mode)
    est = estimate_global(raw, r, c, exclusion_px=exclusion_px, radius_px=radius_px,
                          estimator=estimator, min_pixels=min_pixels, valid=valid)
    h, w = raw.shape[-2:]
    if mode == "peak":
        n_px = np.ones(len(r), dtype=np.int64)
    else:
        nr = np.minimum(r + 1, h - 1) - np.maximum(r - 1, 0) + 1
        nc = np.minimum(c + 1, w - 1) - np.maximum(c - 1, 0) + 1
        n_px = (nr * nc).astype(np.int64)
    direct = measured - n_px[None, :] * est.phasor
    return Separation(measured, direct, est, n_px)


def ranges_from_phasors(z: ArrayLike, u: ArrayLike, v: ArrayLike, /, *, intrinsics,
                        frequencies_hz, emitter_offset_m: ArrayLike = (0.0, 0.0, 0.0),
                        combine: Literal["high", "weighted"] = "high") -> NDArray[np.float64]:
    """Range along each spot's ray from its phasors, as the spot pipeline computes it.

    Phase ``angle(z)`` per frequency, dual-frequency unwrapping (``pipeline.unwrap``; one
    frequency: the wrapped distance), light path ``2 d``, exact bistatic range along the ray of
    ``(u, v)``. Use it on ``Separation.direct`` to get the corrected ranges.

    Parameters
    ----------
    z : array_like of complex, shape (F, N)
    u, v : array_like of shape (N,)
        Sub-pixel spot positions (column, row).
    intrinsics : Intrinsics
    frequencies_hz : sequence of F float
    emitter_offset_m : array_like of shape (3,)
    combine : {'high', 'weighted'}
        As ``PipelineConfig.unwrap_combine``.

    Returns
    -------
    ndarray of shape (N,)
        Range (m); NaN where a phasor is NaN.
    """
    from tofeval.camera import bistatic_range
    from tofeval.pipeline.phasor import phase_from_iq, phase_to_distance_m
    from tofeval.pipeline.unwrap import unwrap_two_frequency

    z = np.atleast_2d(np.asarray(z, dtype=np.complex128))
    f = [float(x) for x in np.atleast_1d(frequencies_hz)]
    if z.shape[0] != len(f) or len(f) not in (1, 2):
        raise InputError("ranges_from_phasors", "z",
                         f"{z.shape} does not match {len(f)} frequencies")
    phase = phase_from_iq(z.real, z.imag)
    if len(f) == 1:
        d = phase_to_distance_m(phase[0], f[0])
    else:
        amp = 0.5 * np.abs(z)
        d = unwrap_two_frequency(phase[0], phase[1], f[0], f[1], combine=combine,
                                 weight1=amp[0] ** 2 * f[0] ** 2,
                                 weight2=amp[1] ** 2 * f[1] ** 2).distance_m
    rays = intrinsics.rays_at(np.asarray(u, np.float64), np.asarray(v, np.float64)).reshape(-1, 3)
    return bistatic_range(2.0 * d, rays, np.asarray(emitter_offset_m, dtype=np.float64))


__all__ = ["GlobalEstimate", "Separation", "between_spot_mask", "estimate_global",
           "phasor_image", "ranges_from_phasors", "separate", "spot_pitch_px"]
