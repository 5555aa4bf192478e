"""Parallax-assisted unwrapping: a spot's position tells a coarse distance, its phase the fine one.

The emitter sits at ``e`` beside the lens (baseline |e|), so spot j of the DOE lattice, leaving
along the known direction ``d_j``, is seen at an image position that moves with distance as
``f |e| / z`` along its epipolar line (the image of its emitter ray). Given a detected spot at
``(u, v)``, the lattice spot j whose emitter ray passes through the camera ray of ``(u, v)``
(within ``max_miss_px`` when the closest point of the emitter ray is projected back) gives by
triangulation the range ``t_j`` along the camera ray. Its precision is

    sigma_t ~ t^2 / (f_px |e_perp|) * sigma_u

(``sigma_u`` the spot-position noise, ``e_perp`` the baseline across the ray), coarse but free of
any wrap. A single-frequency phase gives the light path modulo ``c / f``: ``L_n = (phi / 2 pi + n)
c / f`` and, with the exact bistatic geometry, the range ``t(L_n)`` (``camera.bistatic_range``).
The wrap count n is the one whose range lies nearest ``t_j``.

The correspondence (which lattice spot it is) is itself ambiguous on a regular lattice: spots of
one row share the epipolar direction, and between ``min_distance_m`` and infinity the spot can be
several lattice pitches away from its position at infinity. For every candidate j the wrap counts
around the triangulated range are tried: the phase's path ``L_n`` fixes the lit point on emitter
ray j (``s + |e + s d_j| = L_n``), whose projection must fall on the detection; the pair is
scored by the reprojection error in pixels, ``-|p_jn - (u, v)|^2 / (2 sigma_u^2)`` (the same
sigma for every hypothesis, measured where the measurement lives), and the best pair wins (its
margin over the runner-up is kept: a small margin flags a doubtful point). A wrong pick is a
gross error.

Equal total exposure: one frequency at twice the integration time has the same frame time and
optical energy as two frequencies at the integration time, with sqrt(2) less phase noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.constants import c as SPEED_OF_LIGHT

from tofeval.camera import Intrinsics, bistatic_range
from tofeval.errors import InputError


@dataclass(frozen=True)
class ParallaxUnwrapped:
    """One entry per detected spot.

    Attributes
    ----------
    radial_m : ndarray of shape (N,)
        Range along the spot's ray from the unwrapped phase (m); NaN without a candidate.
    coarse_m : ndarray of shape (N,)
        Triangulated range of the chosen lattice spot (m).
    sigma_coarse_m : ndarray of shape (N,)
        Its expected precision (m).
    lattice_index : ndarray of int, shape (N,)
        Chosen lattice spot (row-major index into ``directions``); -1 without a candidate.
    wraps : ndarray of int, shape (N,)
        Chosen wrap count n.
    n_candidates : ndarray of int, shape (N,)
        Lattice spots whose emitter ray passes the detection within ``max_miss_px``.
    margin : ndarray of shape (N,)
        Log-likelihood of the best pair minus the runner-up's (inf with one candidate).
    """

    radial_m: NDArray[np.float64]
    coarse_m: NDArray[np.float64]
    sigma_coarse_m: NDArray[np.float64]
    lattice_index: NDArray[np.intp]
    wraps: NDArray[np.int64]
    n_candidates: NDArray[np.int64]
    margin: NDArray[np.float64]


def triangulate(rays: ArrayLike, directions: ArrayLike, emitter_offset_m: ArrayLike, /
                ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Closest approach of camera rays ``t r`` and emitter rays ``e + s d`` (broadcast).

    Parameters
    ----------
    rays : array_like of shape (..., 3)
        Unit camera rays.
    directions : array_like of shape (..., 3)
        Unit emitter directions.
    emitter_offset_m : array_like of shape (3,)

    Returns
    -------
    t : ndarray
        Range along the camera ray of its point closest to the emitter ray (m).
    s : ndarray
        Parameter of the emitter ray's closest point (m); ``e + s d`` is the lit point.

    Examples
    --------
    >>> e = np.array([0.02, 0.0, 0.0]); x = np.array([0.1, 0.05, 2.0])
    >>> r = x / np.linalg.norm(x); d = (x - e) / np.linalg.norm(x - e)
    >>> t, s = triangulate(r, d, e)
    >>> bool(abs(t - np.linalg.norm(x)) < 1e-9), bool(abs(s - np.linalg.norm(x - e)) < 1e-9)
    (True, True)
    """
    r = np.asarray(rays, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    e = np.asarray(emitter_offset_m, dtype=np.float64)
    b = np.einsum("...i,...i->...", r, d)
    re = r @ e
    de = d @ e
    cr = np.cross(r, d)
    den = np.einsum("...i,...i->...", cr, cr)  # 1 - (r.d)^2 without the cancellation
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (re - b * de) / den
        s = (b * re - de) / den
    return t, s


def parallax_unwrap(phase_rad: ArrayLike, u: ArrayLike, v: ArrayLike, /, *, frequency_hz: float,
                    intrinsics: Intrinsics, emitter_offset_m: ArrayLike, directions: ArrayLike,
                    position_sigma_px: float = 0.1, max_miss_px: float = 1.5,
                    min_distance_m: float = 0.1, max_distance_m: float = 50.0,
                    ray_uv: tuple[ArrayLike, ArrayLike] | None = None) -> ParallaxUnwrapped:
    """Unwrap single-frequency spot phases with the range triangulated from their positions.

    Parameters
    ----------
    phase_rad : array_like of shape (N,)
        Wrapped phase of each spot at ``frequency_hz`` (rad), corrected as the pipeline does.
    u, v : array_like of shape (N,)
        Sub-pixel spot positions (column, row).
    frequency_hz : float
    intrinsics : Intrinsics
    emitter_offset_m : array_like of shape (3,)
        Emitter position in the camera frame (m); it must not be 0 (no parallax).
    directions : array_like of shape (M, 3)
        Unit directions of the lattice (``light.spot_directions``), in the emitter frame
        (parallel to the camera's).
    position_sigma_px : float
        Noise of the spot positions (px), for the triangulation's sigma.
    max_miss_px : float
        A lattice spot is a candidate when its emitter ray passes the detection this closely.
    min_distance_m, max_distance_m : float
        Working range: candidates triangulating outside it are dropped.
    ray_uv : pair of array_like of shape (N,), optional
        The pixel coordinates of the ray the range lies along: the surface point the phase saw
        (``SpotCloud.ray_u, ray_v``, docs/physics.md section 5.1); ``u, v`` when not given. The
        triangulation always uses the spot's centre ``u, v``.

    Returns
    -------
    ParallaxUnwrapped
    """
    phase = np.asarray(phase_rad, dtype=np.float64).ravel()
    uu = np.asarray(u, dtype=np.float64).ravel()
    vv = np.asarray(v, dtype=np.float64).ravel()
    e = np.asarray(emitter_offset_m, dtype=np.float64)
    dirs = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    if not (phase.shape == uu.shape == vv.shape):
        raise InputError("parallax_unwrap", "shape",
                         f"phase {phase.shape}, u {uu.shape}, v {vv.shape} differ")
    if e.shape != (3,) or not np.all(np.isfinite(e)) or not np.any(e != 0):
        raise InputError("parallax_unwrap", "emitter_offset_m",
                         f"{e.tolist()}: a non-zero finite emitter offset is needed")
    if not (frequency_hz > 0 and position_sigma_px > 0 and max_miss_px > 0
            and 0 < min_distance_m < max_distance_m):
        raise InputError("parallax_unwrap", "options",
                         f"{frequency_hz=}, {position_sigma_px=}, {max_miss_px=}, "
                         f"{min_distance_m=}, {max_distance_m=} out of range")
    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    n = len(phase)
    rays = intrinsics.rays_at(uu, vv).reshape(-1, 3)
    range_rays = rays
    if ray_uv is not None:
        ru = np.asarray(ray_uv[0], dtype=np.float64).ravel()
        rv = np.asarray(ray_uv[1], dtype=np.float64).ravel()
        if not (ru.shape == rv.shape == uu.shape):
            raise InputError("parallax_unwrap", "ray_uv",
                             f"shapes {ru.shape}, {rv.shape} differ from u {uu.shape}")
        range_rays = intrinsics.rays_at(ru, rv).reshape(-1, 3)
    wrap_m = SPEED_OF_LIGHT / frequency_hz  # path per wrap
    f_px = 0.5 * (intrinsics.fx + intrinsics.fy)
    out = {k: np.full(n, np.nan) for k in ("radial", "coarse", "sigma", "margin")}
    lat = np.full(n, -1, dtype=np.intp)
    wraps = np.full(n, -1, dtype=np.int64)
    ncand = np.zeros(n, dtype=np.int64)
    chunk = max(1, 2_000_000 // max(len(dirs), 1))
    for start in range(0, n, chunk):
        sl = slice(start, min(start + chunk, n))
        r = rays[sl]  # (k, 3)
        t, s = triangulate(r[:, None, :], dirs[None, :, :], e)  # (k, M)
        lit = e + s[..., None] * dirs[None, :, :]
        pu, pv = intrinsics.project(lit)
        miss = np.hypot(pu - uu[sl, None], pv - vv[sl, None])
        with np.errstate(invalid="ignore"):
            cand = (miss <= max_miss_px) & (s > 0) & (t >= min_distance_m) & (t <= max_distance_m)
        ri, mj = np.nonzero(cand)
        gi = ri + start
        ncand[sl] = np.bincount(ri, minlength=sl.stop - sl.start)
        if len(ri) == 0 or not np.isfinite(phase[sl]).any():
            continue
        t_c = t[ri, mj]
        ray = rays[gi]
        # baseline across the ray sets the triangulation's leverage
        e_perp = np.linalg.norm(e - (ray @ e)[:, None] * ray, axis=1)
        sigma = t_c**2 / (f_px * e_perp) * position_sigma_px
        # the wrap count whose range lies nearest the triangulated one
        path_c = np.linalg.norm(t_c[:, None] * ray - e, axis=1) + t_c
        base = phase[gi] / (2.0 * np.pi) * wrap_m
        n_w = np.maximum(np.rint((path_c - base) / wrap_m), 0).astype(np.int64)
        best_t = np.full(len(ri), np.nan)
        best_ll = np.full(len(ri), -np.inf)
        best_n = n_w.copy()
        d_c = dirs[mj]
        ed = d_c @ e
        for dn in (-1, 0, 1):  # the nearest path need not be the nearest range: check both sides
            nn = np.maximum(n_w + dn, 0)
            path = base + nn * wrap_m
            with np.errstate(invalid="ignore", divide="ignore"):
                # the point of emitter ray j whose path |x - e| + |x| is this: s + |e + s d| = L
                s_j = (path**2 - e @ e) / (2.0 * (path + ed))
                ok = (s_j > 0) & (path - s_j > 0)
                pu_, pv_ = intrinsics.project(e + s_j[:, None] * d_c)
                reproj = np.hypot(pu_ - uu[gi], pv_ - vv[gi])
                ll = -0.5 * (reproj / position_sigma_px) ** 2
                t_p = bistatic_range(path, range_rays[gi], e)
            ll = np.where(ok & np.isfinite(ll) & (t_p > 0), ll, -np.inf)
            better = ll > best_ll
            best_ll = np.where(better, ll, best_ll)
            best_t = np.where(better, t_p, best_t)
            best_n = np.where(better, nn, best_n)
        # best and runner-up candidate per detection
        order = np.lexsort((-best_ll, gi))
        gi_o, ll_o = gi[order], best_ll[order]
        first = np.ones(len(order), dtype=bool)
        first[1:] = gi_o[1:] != gi_o[:-1]
        pick = order[first]
        second = np.full(n, -np.inf)
        has2 = np.flatnonzero(~first)
        if len(has2):
            # the element right after each first is its runner-up
            run_up = np.flatnonzero(first)[:-1] + 1
            run_up = run_up[run_up < len(order)]
            run_up = run_up[~first[run_up]]
            second[gi_o[run_up]] = ll_o[run_up]
        g = gi[pick]
        ok = np.isfinite(best_ll[pick])
        g, pk = g[ok], pick[ok]
        out["radial"][g] = best_t[pk]
        out["coarse"][g] = t_c[pk]
        out["sigma"][g] = sigma[pk]
        out["margin"][g] = best_ll[pk] - second[g]
        lat[g] = mj[pk]
        wraps[g] = best_n[pk]
    return ParallaxUnwrapped(out["radial"], out["coarse"], out["sigma"], lat, wraps, ncand,
                             out["margin"])


__all__ = ["ParallaxUnwrapped", "parallax_unwrap", "triangulate"]
