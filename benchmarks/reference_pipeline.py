"""Straightforward reference implementations of the raw-to-points pipeline (the oracles).

The obvious way to write the pipeline: demodulate every pixel of every frequency, correct every
pixel (wobble table read over the whole frame, temperature), unwrap every pixel by trying all
``N1 x N2`` wrap pairs, and only then pick the spots with ``scipy.ndimage`` filters and label the
plateaus one by one. It follows docs/physics.md and the documented conventions of
``tofeval.pipeline`` (threshold, plateau rule, sub-pixel log-parabola, validity), written
independently, so ``tofeval.pipeline.process_spots`` / ``process_flood`` must agree with it on
the same input: the same spots, the same points to floating-point rounding (both find spots on a
float32 amplitude image, but OpenCV filters in float32 and ``scipy.ndimage`` in float64: a spot
within rounding of a tie or of the threshold may differ, and is counted).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.constants import c as SPEED_OF_LIGHT

TWO_PI = 2.0 * np.pi


@dataclass
class ReferenceSpots:
    rows: np.ndarray
    cols: np.ndarray
    u: np.ndarray
    v: np.ndarray
    xyz: np.ndarray
    radial_m: np.ndarray
    valid: np.ndarray


def demodulate_all(raw: np.ndarray):
    """Phase in [0, 2 pi) and amplitude of every pixel, ``(F, H, W)`` float64 each."""
    s = raw.astype(np.float64)
    i = s[:, 0] - s[:, 2]
    q = s[:, 1] - s[:, 3]
    phase = np.mod(np.arctan2(q, i), TWO_PI)
    phase = np.where(phase >= TWO_PI, 0.0, phase)
    return phase, 0.5 * np.hypot(i, q)


def wobble_error_all(table: np.ndarray, phase: np.ndarray, interpolation: str) -> np.ndarray:
    """Periodic interpolation of a per-pixel table ``(n_nodes, H, W)`` at every pixel's phase."""
    n = table.shape[0]
    pos = np.mod(phase, TWO_PI) * (n / TWO_PI)
    k = np.minimum(np.floor(pos).astype(np.intp), n - 1)
    f = pos - k

    def node(j):
        return np.take_along_axis(table, ((k + j) % n)[None], axis=0)[0].astype(np.float64)

    p0, p1, p2, p3 = node(-1), node(0), node(1), node(2)
    if interpolation == "linear":
        return p1 + f * (p2 - p1)
    # Catmull-Rom through p0..p3 at fraction f between p1 and p2
    return 0.5 * ((2 * p1) + (-p0 + p2) * f + (2 * p0 - 5 * p1 + 4 * p2 - p3) * f**2
                  + (-p0 + 3 * p1 - 3 * p2 + p3) * f**3)


def correct_all(phase: np.ndarray, freqs, calibration, temperature_c) -> np.ndarray:
    """Wobble (each pixel's own table, at the measured phase), then temperature, every pixel."""
    if calibration is None:
        return phase
    out = np.empty_like(phase)
    for k, f in enumerate(freqs):
        p = phase[k]
        if calibration.wobble is not None:
            w = calibration.wobble
            p = np.mod(p - wobble_error_all(w.error_rad[k], p, w.interpolation), TWO_PI)
        if calibration.temperature is not None:
            t = calibration.temperature
            drift = np.asarray(t.k_t_m_per_c) * (temperature_c - t.t_ref_c)
            p = np.mod(p - 4 * np.pi * f * drift / SPEED_OF_LIGHT, TWO_PI)
        out[k] = p
    return out


def unwrap_all(phase1, phase2, f1, f2):
    """Try every wrap pair (n1, n2) in [0, N1) x [0, N2); keep the one whose distances agree."""
    g = math.gcd(round(f1), round(f2))
    n1_max, n2_max = round(f1) // g, round(f2) // g
    r1, r2 = SPEED_OF_LIGHT / (2 * f1), SPEED_OF_LIGHT / (2 * f2)
    best = np.full(phase1.shape, np.inf)
    dist = np.full(phase1.shape, np.nan)
    resid = np.full(phase1.shape, np.nan)
    for n1 in range(n1_max):
        d1 = r1 * (phase1 / TWO_PI + n1)
        for n2 in range(n2_max):
            d2 = r2 * (phase2 / TWO_PI + n2)
            err = np.abs(d1 - d2)
            better = err < best
            best = np.where(better, err, best)
            dist = np.where(better, d1 if f1 >= f2 else d2, dist)
            resid = np.where(better, d1 - d2, resid)
    return dist, resid


def bistatic(path_m, rays, e):
    e = np.asarray(e, dtype=np.float64)
    ee = float(e @ e)
    if ee == 0.0:
        return path_m / 2.0
    return (path_m**2 - ee) / (2.0 * (path_m - rays @ e))


def _log_parabola(a: np.ndarray, rows, cols):
    h, w = a.shape
    du, dv = np.zeros(len(rows)), np.zeros(len(rows))
    for j, (r, c) in enumerate(zip(rows, cols, strict=True)):
        for axis in (0, 1):
            if axis == 0 and 1 <= c <= w - 2:
                lo, mid, hi = a[r, c - 1], a[r, c], a[r, c + 1]
            elif axis == 1 and 1 <= r <= h - 2:
                lo, mid, hi = a[r - 1, c], a[r, c], a[r + 1, c]
            else:
                continue
            if lo > 0 and mid > 0 and hi > 0:
                l0, l1, l2 = math.log(lo), math.log(mid), math.log(hi)
                curv = l0 - 2 * l1 + l2
                if curv < 0:
                    off = min(1.0, max(-1.0, 0.5 * (l0 - l2) / curv))
                    if axis == 0:
                        du[j] = off
                    else:
                        dv[j] = off
    return du, dv


def find_spots(amplitude: np.ndarray, config):
    """The paper's recipe with scipy.ndimage: Gaussian filter, maximum filter, threshold; one
    pixel per 8-connected plateau (highest amplitude, then nearest the plateau's middle).

    On a float32 amplitude image, as the pipeline documents (its filters run in float32).
    """
    a = np.where(np.isfinite(amplitude), amplitude, 0.0).astype(np.float32)
    filt = (ndimage.gaussian_filter(a, config.gaussian_sigma_px, mode="nearest", truncate=4.0)
            if config.gaussian_sigma_px > 0 else a)
    win = config.max_filter_window_px | 1
    local_max = ndimage.maximum_filter(filt, size=win, mode="nearest")
    cand = (filt >= local_max) & (filt >= config.amplitude_threshold_dn)
    labels, _n = ndimage.label(cand, structure=np.ones((3, 3), dtype=bool))
    rows, cols = [], []
    for obj, sl in enumerate(ndimage.find_objects(labels), start=1):
        rr, cc = np.nonzero(labels[sl] == obj)
        rr, cc = rr + sl[0].start, cc + sl[1].start
        if len(rr) == 1:
            rows.append(rr[0])
            cols.append(cc[0])
            continue
        mid_r, mid_c = rr.mean(), cc.mean()
        order = np.lexsort(((rr - mid_r) ** 2 + (cc - mid_c) ** 2, -a[rr, cc]))
        rows.append(rr[order[0]])
        cols.append(cc[order[0]])
    rows, cols = np.asarray(rows, dtype=np.intp), np.asarray(cols, dtype=np.intp)
    order = np.lexsort((cols, rows))
    rows, cols = rows[order], cols[order]
    h, w = a.shape
    b = config.border_px
    keep = (rows >= b) & (rows < h - b) & (cols >= b) & (cols < w - b)
    return rows[keep], cols[keep], a


def distances_all(raw, freqs, calibration, temperature_c):
    """Every pixel: amplitude ``(F, H, W)``, corrected and unwrapped distance and residual."""
    phase, amp = demodulate_all(raw)
    phase = correct_all(phase, freqs, calibration, temperature_c)
    if len(freqs) == 2:
        dist, resid = unwrap_all(phase[0], phase[1], freqs[0], freqs[1])
    else:
        dist = SPEED_OF_LIGHT * phase[0] / (4 * np.pi * freqs[0])
        resid = np.full(dist.shape, np.nan)
    return amp, dist, resid


def process_spots(raw, *, intrinsics, frequencies_hz, emitter_offset_m, calibration,
                  temperature_c, config, full_scale_dn, psf_sigma_px=0.0) -> ReferenceSpots:
    """Spot mode, the obvious way: everything for every pixel, then the spots."""
    freqs = [float(f) for f in frequencies_hz]
    amp, dist, _ = distances_all(raw, freqs, calibration, temperature_c)
    spot_amp = amp[int(np.argmax(freqs))] if config.spot_amplitude == "highest_frequency" \
        else amp.sum(axis=0)
    rows, cols, a = find_spots(spot_amp, config)
    if config.subpixel != "gaussian":
        msg = "the reference implements the default sub-pixel method ('gaussian') only"
        raise ValueError(msg)
    du, dv = _log_parabola(a, rows, cols)
    u, v = cols + du, rows + dv
    valid = np.all(amp[:, rows, cols] >= config.amplitude_threshold_dn, axis=0)
    rays0 = intrinsics.rays_at(u, v).reshape(-1, 3)
    valid &= np.isfinite(bistatic(2.0 * dist[rows, cols], rays0, emitter_offset_m))
    if config.reject_saturated and full_scale_dn is not None:
        valid &= ~np.any(raw[:, :, rows, cols] >= full_scale_dn, axis=(0, 1))
    ray_u, ray_v = _surface_rays(a, u, v, rows, cols, valid, psf_sigma_px)
    rays = intrinsics.rays_at(ray_u, ray_v).reshape(-1, 3)
    radial = bistatic(2.0 * dist[rows, cols], rays, emitter_offset_m)
    valid &= np.isfinite(radial) & (radial > 0)
    return ReferenceSpots(rows, cols, u, v, radial[:, None] * rays, radial, valid)


def _surface_rays(a, u, v, rows, cols, valid, psf_sigma_px):
    """docs/physics.md section 5.1: the spots' image variance (median over the valid spots, at
    most 512 of them, and both axes of the log-parabola's -1 / curvature - 1/12), the
    footprint's share
    w = 1 - psf^2 / s^2, and q = c + w (x_bar - c) with x_bar the truncated normal's mean over
    the representative pixel."""
    from scipy.stats import norm

    h, w = a.shape
    s2 = []
    usable = [j for j, (r, c, ok) in enumerate(zip(rows, cols, valid, strict=True))
              if ok and 1 <= r <= h - 2 and 1 <= c <= w - 2]
    if len(usable) > 512:  # the documented 512 evenly spaced in raster order
        usable = [usable[i] for i in np.linspace(0, len(usable) - 1, 512).astype(int)]
    for j in usable:
        r, c = rows[j], cols[j]
        for lo, mid, hi in ((a[r, c - 1], a[r, c], a[r, c + 1]),
                            (a[r - 1, c], a[r, c], a[r + 1, c])):
            if lo > 0 and mid > 0 and hi > 0:
                curv = math.log(lo) - 2 * math.log(mid) + math.log(hi)
                if curv < 0:
                    s2.append(-1.0 / curv - 1.0 / 12.0)
    if not s2 or not np.median(s2) > 0:
        return u, v
    s2 = float(np.median(s2))
    s = math.sqrt(s2)
    weight = max(0.0, 1.0 - psf_sigma_px**2 / s2)
    out = []
    for c0, cells in ((u, cols), (v, rows)):
        lo, hi = (cells - 0.5 - c0) / s, (cells + 0.5 - c0) / s
        mean = c0 + s * (norm.pdf(lo) - norm.pdf(hi)) / (norm.cdf(hi) - norm.cdf(lo))
        out.append(c0 + weight * (np.clip(mean, cells - 0.5, cells + 0.5) - c0))
    return out[0], out[1]


def correct_all_global(phase: np.ndarray, freqs, calibration, temperature_c) -> np.ndarray:
    """:func:`correct_all` for a ``GlobalWobbleTable``: each pixel's error is its offset plus the
    one table of its frequency, read at the measured phase."""
    w = calibration.wobble
    out = np.empty_like(phase)
    for k, f in enumerate(freqs):
        p = phase[k]
        g = w.table_rad[k].astype(np.float64)[:, None, None]  # (n_nodes, 1, 1): every pixel
        err = w.offset_rad[k].astype(np.float64) + wobble_error_all(g, p, w.interpolation)
        p = np.mod(p - err, TWO_PI)
        if calibration.temperature is not None:
            t = calibration.temperature
            drift = np.asarray(t.k_t_m_per_c) * (temperature_c - t.t_ref_c)
            p = np.mod(p - 4 * np.pi * f * drift / SPEED_OF_LIGHT, TWO_PI)
        out[k] = p
    return out


def flood_distances_all(raw, freqs, calibration, temperature_c):
    """:func:`distances_all` with either kind of wobble table (per pixel, or global + offsets)."""
    if calibration is None or not hasattr(calibration.wobble, "table_rad"):
        return distances_all(raw, freqs, calibration, temperature_c)
    phase, amp = demodulate_all(raw)
    phase = correct_all_global(phase, freqs, calibration, temperature_c)
    if len(freqs) == 2:
        dist, resid = unwrap_all(phase[0], phase[1], freqs[0], freqs[1])
    else:
        dist = SPEED_OF_LIGHT * phase[0] / (4 * np.pi * freqs[0])
        resid = np.full(dist.shape, np.nan)
    return amp, dist, resid


def process_flood(raw, *, intrinsics, frequencies_hz, emitter_offset_m, calibration,
                  temperature_c, config, full_scale_dn):
    """Flood mode, plainly: ``(radial_m (H, W) NaN where invalid, valid)``."""
    freqs = [float(f) for f in frequencies_hz]
    amp, dist, resid = flood_distances_all(raw, freqs, calibration, temperature_c)
    rays = intrinsics.pixel_rays
    radial = bistatic(2.0 * dist, rays, emitter_offset_m)
    valid = np.all(amp >= config.amplitude_threshold_dn, axis=0)
    valid &= np.isfinite(radial) & (radial > 0)
    if config.max_unwrap_residual_m is not None:
        valid &= ~(np.abs(resid) > config.max_unwrap_residual_m)
    if config.reject_saturated and full_scale_dn is not None:
        valid &= ~np.any(raw.reshape(-1, *raw.shape[-2:]) >= full_scale_dn, axis=0)
    return np.where(valid, radial, np.nan), valid
