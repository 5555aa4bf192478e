"""Figures of a fused result that need no ground truth: angle plausibility, density, accuracy.

- :func:`check_angle_corrections`: are the fitted stage angles consistent with the encoder's
  error? If not, which captures, and is the pattern that of angles in radians or in the wrong
  order?
- :func:`median_nn_spacing_m`: the density of a cloud (median nearest-neighbour distance).
- :func:`surface_rms_leave_one_out` and :func:`surface_rms`: the RMS point-to-plane distance of
  points to the local surface of *other* points, an accuracy figure without ground truth.
- :func:`normals_facing_origin` (any cloud: PCA of nearest neighbours) and :func:`grid_normals`
  (an organised cloud, one point per pixel: box-filtered covariance over a pixel window sized
  to the range noise), both turned toward the camera.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from ._checks import as_angles, as_cloud, as_clouds, as_poses

__all__ = [
    "AngleCheck",
    "SurfaceRms",
    "check_angle_corrections",
    "grid_normals",
    "median_nn_spacing_m",
    "normals_facing",
    "normals_facing_origin",
    "surface_rms",
    "surface_rms_leave_one_out",
]

# An encoder error is Gaussian with the prior's sigma; a correction beyond 5 sigma has a chance
# of 5.7e-7 per capture (2e-5 for 36 captures, 6e-4 for 1000), so a flag is a misread angle,
# not bad luck. At the 0.2 deg of a typical stage that is 1 deg: 17 mm at 1 m, far above any
# ToF noise, so a real misplacement of that size is never hidden below the threshold either.
N_SIGMA = 5.0


def _wrap_deg(a: NDArray[np.float64]) -> NDArray[np.float64]:
    return (a + 180.0) % 360.0 - 180.0


def _centred(c: NDArray[np.float64]) -> NDArray[np.float64]:
    """Corrections less their median: the reference capture's own encoder error (which every
    correction carries when capture 0 is held at its nominal angle) is removed, robustly."""
    return c - np.median(c)


@dataclass(frozen=True, eq=False)
class AngleCheck:
    """The fitted stage angles against the encoder prior.

    Attributes
    ----------
    sigma_deg : float
        The encoder's error (prior sigma) assumed.
    threshold_deg : float
        ``N_SIGMA * sigma_deg``: a correction beyond it is flagged.
    corrections_deg : ndarray
        Fitted minus nominal angles, less their median (see ``_centred``).
    flagged : list of int
        Indices of the captures whose correction exceeds the threshold.
    cause : str or None
        ``"radians"`` (the angles were given in radians), ``"order"`` (the angles belong to other
        captures: rows swapped or files misnamed) or None (no pattern recognised / nothing
        flagged).
    hint : str
        One sentence on the likely cause ("" when nothing is flagged).
    reordered : list of int
        For ``"order"``: the captures whose nominal angle is another capture's.
    """

    sigma_deg: float
    threshold_deg: float
    corrections_deg: NDArray[np.float64]
    flagged: list[int]
    cause: str | None
    hint: str
    reordered: list[int] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.flagged

    @property
    def max_sigma(self) -> float:
        """The largest |correction| in units of the prior sigma."""
        if self.corrections_deg.size == 0:
            return 0.0
        return float(np.abs(self.corrections_deg).max() / self.sigma_deg)


def check_angle_corrections(
    nominal_deg: ArrayLike, fitted_deg: ArrayLike, sigma_deg: float, /, *,
    n_sigma: float = N_SIGMA,
) -> AngleCheck:
    """Flag fitted angle corrections that the encoder prior cannot explain, and name the cause.

    Parameters
    ----------
    nominal_deg, fitted_deg : array_like of shape (n,)
        The encoder angles given and the angles the registration found (same reference).
    sigma_deg : float
        The encoder's error (standard deviation, deg).
    n_sigma : float
        Threshold in units of ``sigma_deg`` (default :data:`N_SIGMA`).

    Returns
    -------
    AngleCheck
        Two patterns are tested when something is flagged, each by asking whether it explains
        every correction within the same threshold: the nominal angles read as radians
        (every ``|angle| <= 2 pi``; the corrections then grow as ``angle * (180/pi - 1)``), and
        the nominal angles assigned to the captures in the order of the fitted angles (swapped
        rows, misnamed files).
    """
    nominal = as_angles(nominal_deg, "nominal_deg")
    fitted = as_angles(fitted_deg, "fitted_deg", nominal.shape[0])
    if not (np.isfinite(sigma_deg) and sigma_deg > 0):
        msg = f"sigma_deg must be finite and > 0, got {sigma_deg!r}"
        raise ValueError(msg)
    thr = float(n_sigma * sigma_deg)
    corr = _centred(_wrap_deg(fitted - nominal))
    flagged = [int(i) for i in np.flatnonzero(np.abs(corr) > thr)]
    if not flagged:
        return AngleCheck(float(sigma_deg), thr, corr, [], None, "")
    rad = np.rad2deg(nominal)
    if np.abs(nominal).max() <= 2.0 * np.pi * (1 + 1e-9) and \
            np.abs(_centred(_wrap_deg(fitted - rad))).max() <= thr:
        span = float(np.ptp(nominal))
        return AngleCheck(float(sigma_deg), thr, corr, flagged, "radians",
                          f"the angles look like radians: all within +-2 pi (span {span:.3g}), "
                          f"and the fitted angles are the nominal ones times 180/pi within "
                          f"{thr:.2g} deg; give the angles in degrees")
    rank = np.empty(nominal.shape[0], dtype=int)
    rank[np.argsort(fitted, kind="stable")] = np.arange(nominal.shape[0])
    reassigned = np.sort(nominal)[rank]
    moved = [int(i) for i in np.flatnonzero(reassigned != nominal)]
    if moved and np.abs(_centred(_wrap_deg(fitted - reassigned))).max() <= thr:
        return AngleCheck(float(sigma_deg), thr, corr, flagged, "order",
                          "the angles fit the captures in another order: with the nominal "
                          "angles sorted into the order of the fitted ones every correction is "
                          f"within {thr:.2g} deg; check the order of the angle rows or the "
                          "file names", moved)
    return AngleCheck(float(sigma_deg), thr, corr, flagged, None,
                      "no simple pattern (radians, order) explains them: check the encoder, "
                      "the angle file and the stage axis")


def median_nn_spacing_m(points: ArrayLike, /) -> float:
    """Median distance from each point to its nearest other point (m): the cloud's density
    scale (NaN for fewer than two points)."""
    pts = as_cloud(points, "points")
    if pts.shape[0] < 2:
        return float("nan")
    d, _ = cKDTree(pts).query(pts, k=2)
    return float(np.median(d[:, 1]))


@dataclass(frozen=True, eq=False)
class SurfaceRms:
    """RMS point-to-plane distances to a local surface.

    Attributes
    ----------
    rms_m : ndarray
        One RMS per capture (leave-one-out) or a single value (a cloud against itself).
    robust_sigma_m : ndarray
        The same from the median distance, ``median(|d|) / 0.6745`` (the sigma of a Gaussian
        error whose absolute values have that median): the points' noise, insensitive to the
        few points whose plane spans a crease of the surface or that are outliers.
    n_points : ndarray of int
        Points that had a local surface (``k`` neighbours within ``radius_m``).
    k : int
        Neighbours of each local plane.
    radius_m : float
        Largest neighbour distance accepted (a point beyond the others' coverage is skipped).
    """

    rms_m: NDArray[np.float64]
    robust_sigma_m: NDArray[np.float64]
    n_points: NDArray[np.int64]
    k: int
    radius_m: float


# Candidates per point: the plane's k neighbours are the k nearest of CANDIDATES * k (nearest in
# 3-D) measured ALONG the surface. Chosen by their 3-D distance, the neighbours would favour
# points whose noise puts them near the query: the plane is drawn towards it, and the figure
# falls below the noise (by 4 % at a noise of 0.15 of the neighbourhood's radius, more beyond).
CANDIDATES = 3


def normals_facing(normals: ArrayLike, points: ArrayLike, viewpoints: ArrayLike, /,
                   ) -> NDArray[np.float64]:
    """The normals turned toward each point's own viewpoint (the centre of the camera that saw
    it, ``(N, 3)`` or one ``(3,)`` for all): ``n . (c - p) >= 0``. NaN rows stay NaN.

    A fused cloud's point faces the capture it came from, not capture 0's camera: on a turntable
    the views from behind see the far side of the object, whose normals point away from
    capture 0.

    Examples
    --------
    >>> normals_facing([[0.0, 0.0, 1.0]], [[0.0, 0.0, 1.0]], [0.0, 0.0, 0.0]) + 0.0
    array([[ 0.,  0., -1.]])
    """
    n = np.array(normals, dtype=np.float64).reshape(-1, 3)
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    c = np.broadcast_to(np.asarray(viewpoints, dtype=np.float64), p.shape)
    if n.shape != p.shape:
        msg = f"normals {n.shape} and points {p.shape} must have the same shape"
        raise ValueError(msg)
    away = np.einsum("ij,ij->i", n, c - p) < 0
    n[away] *= -1.0
    return n


def normals_facing_origin(points: ArrayLike, /, *, neighbours: int = 16) -> NDArray[np.float64]:
    """PCA surface normals of a cloud, turned to face a camera at the origin.

    A point's patch is its ``neighbours`` nearest points within 8 median point spacings; NaN
    where the patch is too small or not planar (``capture_normals``), and for clouds of fewer
    than ``neighbours`` points.
    """
    from .stage_constrained import capture_normals

    if np.size(points) == 0:
        return np.empty((0, 3))
    pts = as_cloud(points, "points", drop_nonfinite=False)
    out = np.full(pts.shape, np.nan)
    ok = np.isfinite(pts).all(axis=1)  # a non-finite row keeps NaN; the others keep their rows
    if np.count_nonzero(ok) < neighbours:
        return out
    good = pts[ok]
    normals = capture_normals(good, neighbours=neighbours,
                              radius_m=8.0 * median_nn_spacing_m(good))
    flip = np.einsum("ij,ij->i", normals, good) > 0
    normals[flip] *= -1.0
    out[ok] = normals
    return out


# grid_normals: the per-axis standard error (rad) each normal is aimed at (1 deg: 95 % of the
# normals of a plane within 2.4 deg), and the windows (pixels) it chooses from, smallest first
GRID_TARGET_SIGMA_RAD = float(np.deg2rad(1.0))
GRID_WINDOWS_PX = (5, 7, 9, 13, 17, 23, 31, 41, 55, 75)
# a window whose RMS distance to its own plane exceeds this many noise sigmas is not a plane: it
# spans a depth discontinuity (or a crease much sharper than the window)
GRID_RESIDUAL_SIGMAS = 3.0
# a depth step between neighbouring pixels: a range difference beyond this many sigmas of the
# difference's noise plus what a surface at this angle to the ray gives over one pixel
GRID_JUMP_SIGMAS = 6.0
# the largest standard error (times the target) of a normal that is kept: beside a step, where
# only small windows stay on one side, a pixel's normal is NaN rather than tens of degrees off
GRID_MAX_SIGMA_FACTOR = 3.0
GRID_JUMP_GRAZING_DEG = 80.0
# the local range noise is the mean |second difference| over this window (pixels), each clipped
# at GRID_CLIP_SIGMAS of the frame's robust noise so that a depth step does not inflate it
GRID_NOISE_WINDOW_PX = 15
GRID_CLIP_SIGMAS = 5.0


def grid_range_noise_m(xyz: ArrayLike, valid: ArrayLike, /) -> float:
    """Robust range noise (m) of an organised cloud from second differences of the range along
    the rows: ``1.4826 MAD(d2) / sqrt(6)`` (the second difference of independent noise of sigma s
    has the sigma ``sqrt(6) s``; a smooth surface adds micrometres at a pixel's pitch). NaN when
    no three valid pixels are adjacent in a row."""
    d2 = _second_differences(*_organised(xyz, valid))
    d2 = d2[np.isfinite(d2)]
    if d2.size == 0:
        return float("nan")
    return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / np.sqrt(6.0))


def _organised(xyz: ArrayLike, valid: ArrayLike | None) -> tuple[NDArray[np.float64],
                                                                NDArray[np.bool_]]:
    pts = np.asarray(xyz, dtype=np.float64)
    if pts.ndim != 3 or pts.shape[2] != 3:
        msg = f"xyz must have shape (H, W, 3), got {pts.shape}"
        raise ValueError(msg)
    ok = np.isfinite(pts).all(axis=2)
    if valid is not None:
        v = np.asarray(valid, dtype=bool)
        if v.shape != ok.shape:
            msg = f"valid must have shape {ok.shape}, got {v.shape}"
            raise ValueError(msg)
        ok &= v
    return pts, ok


def _second_differences(pts: NDArray[np.float64], ok: NDArray[np.bool_]) -> NDArray[np.float64]:
    """Second difference of the range along each row (H, W - 2), NaN unless all three valid."""
    r = np.where(ok, np.linalg.norm(np.where(ok[..., None], pts, 0.0), axis=-1), np.nan)
    return r[:, :-2] - 2.0 * r[:, 1:-1] + r[:, 2:]


def _smallest_eigen(xx: NDArray[np.float64], xy: NDArray[np.float64], xz: NDArray[np.float64],
                    yy: NDArray[np.float64], yz: NDArray[np.float64], zz: NDArray[np.float64],
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Smallest and middle eigenvalue, and the smallest one's unit eigenvector (n, 3), of the
    symmetric 3x3 matrices with these entries, in closed form: the trigonometric solution of
    the characteristic cubic, and the vector as the longest cross product of two rows of
    ``C - lambda I`` (several times faster than ``numpy.linalg.eigh`` on a VGA frame)."""
    m = (xx + yy + zz) / 3.0
    a, d, f = xx - m, yy - m, zz - m
    p = np.sqrt((a * a + d * d + f * f + 2.0 * (xy * xy + xz * xz + yz * yz)) / 6.0)
    det = a * (d * f - yz * yz) - xy * (xy * f - yz * xz) + xz * (xy * yz - d * xz)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = np.nan_to_num(det / (2.0 * p**3))
    phi = np.arccos(np.clip(q, -1.0, 1.0)) / 3.0
    lam_min = m + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    lam_mid = m + 2.0 * p * np.cos(phi + 4.0 * np.pi / 3.0)
    r0 = np.stack([xx - lam_min, xy, xz], axis=1)
    r1 = np.stack([xy, yy - lam_min, yz], axis=1)
    r2 = np.stack([xz, yz, zz - lam_min], axis=1)
    cands = [np.cross(r0, r1), np.cross(r0, r2), np.cross(r1, r2)]
    norms = np.stack([np.einsum("ij,ij->i", c, c) for c in cands], axis=1)
    best = np.argmax(norms, axis=1)
    vec = np.choose(best[:, None], cands)
    with np.errstate(invalid="ignore", divide="ignore"):
        vec = vec / np.sqrt(norms[np.arange(best.size), best])[:, None]
    return lam_min, lam_mid, vec


def _integral(a: NDArray[np.float64]) -> NDArray[np.float64]:
    """Integral image (H + 1, W + 1): ``out[r, c]`` is the sum of ``a[:r, :c]``."""
    out = np.zeros((a.shape[0] + 1, a.shape[1] + 1))
    np.cumsum(np.cumsum(a, axis=0), axis=1, out=out[1:, 1:])
    return out


class _Window:
    """The w x w windows centred on some pixels, clipped to the image: sums from integral
    images (zero outside the image) and the number of their pixels inside it."""

    def __init__(self, rows: NDArray[np.intp], cols: NDArray[np.intp], w: int,
                 shape: tuple[int, ...]) -> None:
        h = w // 2
        self.r0, self.r1 = np.maximum(rows - h, 0), np.minimum(rows + h + 1, shape[0])
        self.c0, self.c1 = np.maximum(cols - h, 0), np.minimum(cols + h + 1, shape[1])
        self.inside = ((self.r1 - self.r0) * (self.c1 - self.c0)).astype(np.float64)

    def sum(self, integral: NDArray[np.float64]) -> NDArray[np.float64]:
        return (integral[self.r1, self.c1] - integral[self.r0, self.c1]
                - integral[self.r1, self.c0] + integral[self.r0, self.c0])


def _pixel_angle(pts: NDArray[np.float64], ok: NDArray[np.bool_]) -> float:
    """Median angle (rad) between the rays of neighbouring pixels in a row (the noise is along
    the rays, so their directions are exact)."""
    pair = ok[:, 1:] & ok[:, :-1]
    if not pair.any():
        return float("nan")
    a, b = pts[:, 1:][pair], pts[:, :-1][pair]
    cos = np.einsum("ij,ij->i", a, b) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))
    return float(np.median(np.arccos(np.clip(cos, -1.0, 1.0))))


def grid_normals(xyz: ArrayLike, valid: ArrayLike | None = None, /, *,
                 windows_px: Sequence[int] = GRID_WINDOWS_PX, noise_m: float | None = None,
                 target_sigma_rad: float = GRID_TARGET_SIGMA_RAD,
                 min_fraction: float = 0.3) -> NDArray[np.float64]:
    """Normals of an organised cloud (one point per pixel of an image), toward the camera.

    A pixel's normal is the smallest principal axis of the covariance of the valid points in a
    square window around it (sums from integral images, so every point of the window counts
    fully and a window costs four look-ups at any size).
    The window is sized to the noise, pixel by pixel: the smallest of ``windows_px`` whose
    normal has a standard error below ``target_sigma_rad`` per axis, from the least-squares
    formula ``sigma / sqrt(n lambda_mid)`` (local range noise sigma, n valid points, lambda_mid
    the window's middle eigenvalue: its spread along the surface's narrower direction, which
    shrinks at the image border and grows on a tilted surface), else the largest that is a
    plane. A window is a plane when its RMS distance to its own plane is within
    ``GRID_RESIDUAL_SIGMAS`` noise sigmas (a depth step or an edge inside it is not) and at least
    ``min_fraction`` of its pixels are valid; near a depth step a pixel falls back to a smaller
    window that stays on its own side. The range noise lies along each pixel's ray, not along
    the normal: its covariance ``sigma^2 u u^T`` is taken off the window's before the axis is
    found (errors in variables), else the normal leans away from the ray by
    ``sigma^2 sin(2 a) / (2 lambda_mid)`` at an angle ``a`` between ray and normal (5 deg at the
    border of a VGA frame with a 17-pixel window).

    NaN where the pixel is invalid or no window around it is a plane: a depth discontinuity
    closer than the smallest window's half width (a step between neighbours beyond
    ``GRID_JUMP_SIGMAS`` of the noise plus what a surface at ``GRID_JUMP_GRAZING_DEG`` to the
    ray gives; no window may hold one) that leaves no window with a standard error within
    ``GRID_MAX_SIGMA_FACTOR`` times the target, or too few valid neighbours (``min_fraction``
    of the window's pixels inside the image).

    Parameters
    ----------
    xyz : array_like of shape (H, W, 3)
        Points in the camera frame (m), anything where not ``valid``.
    valid : array_like of bool, shape (H, W), optional
        Valid pixels (default: the finite points).
    noise_m : float, optional
        The range noise (m); default: local, from second differences of the range
        (:func:`grid_range_noise_m`, averaged over ``GRID_NOISE_WINDOW_PX``).

    Returns
    -------
    ndarray of shape (H, W, 3)
        Unit normals with ``n . p < 0`` (facing the camera at the origin), or NaN.
    """
    from scipy.ndimage import uniform_filter

    pts, ok = _organised(xyz, valid)
    sizes = sorted({int(w) for w in windows_px})
    if not sizes or sizes[0] < 3 or any(w % 2 == 0 for w in sizes):
        msg = f"windows_px must be odd sizes >= 3, got {windows_px!r}"
        raise ValueError(msg)
    out = np.full(pts.shape, np.nan)
    if np.count_nonzero(ok) < 3:
        return out
    f64 = np.float64

    def box(a: NDArray[np.float64], w: int) -> NDArray[np.float64]:
        """Sum over the w x w window, zero outside the image (running sums along each axis)."""
        return uniform_filter(np.asarray(a, dtype=f64), size=w, mode="constant", cval=0.0) \
            * float(w * w)

    sigma0 = grid_range_noise_m(pts, ok) if noise_m is None else float(noise_m)
    if noise_m is not None or not np.isfinite(sigma0):
        sigma = np.full(ok.shape, sigma0)
    else:  # local: mean |d2| (clipped) * sqrt(pi / 2) / sqrt(6), over the noise window
        d2 = np.abs(_second_differences(pts, ok))
        has = np.isfinite(d2)
        d2 = np.where(has, np.minimum(d2, GRID_CLIP_SIGMAS * np.sqrt(6.0) * sigma0), 0.0)
        full = np.zeros(ok.shape)
        cnt = np.zeros(ok.shape)
        full[:, 1:-1], cnt[:, 1:-1] = d2, has
        wn = GRID_NOISE_WINDOW_PX
        with np.errstate(invalid="ignore", divide="ignore"):
            sigma = box(full, wn) / box(cnt, wn) * np.sqrt(np.pi / 2.0) / np.sqrt(6.0)
        sigma = np.where(np.isfinite(sigma), sigma, sigma0)
    ref = np.median(pts[ok], axis=0)  # sums about a reference point: less cancellation
    p = np.where(ok[..., None], pts - ref, 0.0)
    m = ok.astype(f64)
    products = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    # integral images: a window's sum in four look-ups, at the pixels that need it only
    integral_m = _integral(m)
    integral_p = [_integral(p[..., i]) for i in range(3)]
    integral_prod = [_integral(p[..., i] * p[..., j]) for i, j in products]
    # the window a full square would need (a plane facing the camera): where to start looking
    r = np.linalg.norm(pts, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        ray = pts / r[..., None]
    alpha = _pixel_angle(pts, ok)
    pitch = np.where(ok, r, np.nan) * alpha
    with np.errstate(invalid="ignore", divide="ignore"):
        need = np.sqrt(np.sqrt(12.0) * sigma / (pitch * target_sigma_rad))
    start = np.searchsorted(np.asarray(sizes, dtype=f64), np.nan_to_num(need, nan=sizes[-1]))
    start = np.minimum(start, len(sizes) - 1)
    # depth steps: neighbours whose ranges differ by more than noise (GRID_JUMP_SIGMAS) and a
    # surface at GRID_JUMP_GRAZING_DEG to the ray can explain; no window may contain one
    step = np.zeros(ok.shape, dtype=bool)
    rr = np.where(ok, r, np.nan)
    for axis in (0, 1):
        a = rr[1:] if axis == 0 else rr[:, 1:]
        b = rr[:-1] if axis == 0 else rr[:, :-1]
        sa = sigma[1:] if axis == 0 else sigma[:, 1:]
        limit = GRID_JUMP_SIGMAS * np.sqrt(2.0) * sa + np.fmin(a, b) * alpha * np.tan(
            np.deg2rad(GRID_JUMP_GRAZING_DEG))
        with np.errstate(invalid="ignore"):
            jump = np.abs(a - b) > limit
        if axis == 0:
            step[1:] |= jump
            step[:-1] |= jump
        else:
            step[:, 1:] |= jump
            step[:, :-1] |= jump
    integral_steps = _integral(step.astype(f64))
    best_err = np.full(ok.shape, np.inf)  # the error of the normal kept so far (plane windows)
    done = ~ok  # a pixel is done when a window meets the target (or it is invalid)

    def try_size(k: int, cand: NDArray[np.bool_]) -> NDArray[np.bool_]:
        """Fit the windows of size sizes[k] at the candidate pixels; True where a plane."""
        w = sizes[k]
        rows, cols = np.nonzero(cand)
        window = _Window(rows, cols, w, ok.shape)
        nn = window.sum(integral_m)
        keep = (nn >= np.maximum(3.0, min_fraction * window.inside)) & \
            (window.sum(integral_steps) < 0.5)
        rows, cols, nn = rows[keep], cols[keep], nn[keep]
        window = _Window(rows, cols, w, ok.shape)
        cand = np.zeros(ok.shape, dtype=bool)
        cand[rows, cols] = True
        if rows.size == 0:
            return cand
        mu = [window.sum(integral_p[i]) / nn for i in range(3)]
        s = sigma[rows, cols]
        u = ray[rows, cols]
        # less the noise's own covariance, sigma^2 u u^T along the pixel's ray: uncorrected, it
        # turns the normal toward the ray's normal plane (5 deg at 35 deg off-axis, 17 px)
        ent = [window.sum(a) / nn - mu[i] * mu[j] - s**2 * u[:, i] * u[:, j]
               for (i, j), a in zip(products, integral_prod, strict=True)]
        lam_min, lam_mid, vec = _smallest_eigen(*ent)
        with np.errstate(invalid="ignore", divide="ignore"):
            plane = np.isfinite(vec).all(axis=1) & (lam_min <= (GRID_RESIDUAL_SIGMAS * s) ** 2)
            err = np.where(plane, s / np.sqrt(nn * np.maximum(lam_mid, 0.0)), np.inf)
        better = plane & (err <= GRID_MAX_SIGMA_FACTOR * target_sigma_rad) & \
            (err < best_err[rows, cols])
        out[rows[better], cols[better]] = vec[better]
        best_err[rows[better], cols[better]] = err[better]
        met = plane & (err <= target_sigma_rad)
        plane &= err <= GRID_MAX_SIGMA_FACTOR * target_sigma_rad
        done[rows[met], cols[met]] = True
        found = np.zeros(ok.shape, dtype=bool)
        found[rows[plane], cols[plane]] = True
        return found

    # up from the window each pixel needs until one meets the target (the border, a tilt)
    for k in range(len(sizes)):
        try_size(k, ~done & (start <= k))
    # down where no window was a plane (a depth step nearby): the largest smaller one that is
    lost = ok & ~np.isfinite(best_err)
    for k in range(len(sizes) - 2, -1, -1):
        cand = lost & (start > k)
        if cand.any():
            lost &= ~try_size(k, cand)
    flip = np.einsum("ijk,ijk->ij", np.nan_to_num(out), np.where(ok[..., None], pts, 0.0)) > 0
    out[flip] *= -1.0
    return out


def _normals(nbrs: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Centroid and unit normal (smallest principal axis) of each (m, 3) neighbourhood."""
    centroid = nbrs.mean(axis=1)
    d = nbrs - centroid[:, None, :]
    _, vec = np.linalg.eigh(np.einsum("nki,nkj->nij", d, d))
    return centroid, vec[:, :, 0]  # eigh sorts the eigenvalues in ascending order


def _plane_distances(query: NDArray[np.float64], cand: NDArray[np.float64], k: int,
                     ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """|distance| of each query point to the least-squares plane of its ``k`` candidates nearest
    along the surface (the tangent plane of all its (K, 3) candidates), and the tangential
    distance of the k-th of them."""
    _, n0 = _normals(cand)
    rel = cand - query[:, None, :]
    along = np.einsum("nki,ni->nk", rel, n0)
    tang = np.linalg.norm(rel - along[:, :, None] * n0[:, None, :], axis=2)
    pick = np.argsort(tang, axis=1)[:, :k]
    nbrs = np.take_along_axis(cand, pick[:, :, None], axis=1)
    centroid, normal = _normals(nbrs)
    dist = np.abs(np.einsum("ni,ni->n", query - centroid, normal))
    return dist, np.take_along_axis(tang, pick[:, -1:], axis=1)[:, 0]


# Where the surface is sampled evenly the distance to the k-th neighbour varies little (about
# 1/sqrt(4k) = 12 % at k = 16 for random sampling); a neighbourhood three times the median size
# reaches across a gap (the edge of the others' coverage, a hole) and is not a local plane.
RADIUS_OVER_MEDIAN = 3.0


def _rms(d: NDArray[np.float64]) -> float:
    return float(np.sqrt(np.mean(d**2))) if d.size else float("nan")


def _robust(d: NDArray[np.float64]) -> float:
    # |N(0, s^2)| has the median 0.6745 s
    return float(np.median(d) / 0.6745) if d.size else float("nan")


def _radius(kth: NDArray[np.float64], radius_m: float | None) -> float:
    if radius_m is not None:
        return float(radius_m)
    return float(RADIUS_OVER_MEDIAN * np.median(kth)) if kth.size else float("inf")


def surface_rms_leave_one_out(
    clouds: Sequence[ArrayLike], poses: ArrayLike, /, *, k: int = 16,
    radius_m: float | None = None, max_points: int = 5000, seed: int = 0,
) -> SurfaceRms:
    """RMS distance of each capture's points to the local surface of the *other* captures.

    Every capture is placed with its pose; for each of its points (at most ``max_points``, a
    seeded random subset) a plane is fitted to the ``k`` nearest points of the other captures,
    and the point's distance to it taken; a point whose ``k``-th such neighbour is beyond
    ``radius_m`` (default: 3 times the median of that distance; the point lies outside the
    others' coverage) is skipped. No ground truth is needed: the figure
    is the capture's own error along the surface normal (noise and any misplacement of the
    capture), combined in quadrature with the local plane's error (about 1/k of the others'
    noise variance, +3 % in RMS at k = 16) and the surface's curvature over the neighbourhood.
    """
    checked = as_clouds(clouds, "clouds")
    tr = as_poses(poses, "poses", len(checked))
    if len(checked) < 2:
        msg = "clouds: leave-one-capture-out needs at least two captures"
        raise ValueError(msg)
    placed = [c @ t[:3, :3].T + t[:3, 3] for c, t in zip(checked, tr, strict=True)]
    allpts = np.concatenate(placed)
    label = np.concatenate([np.full(c.shape[0], i) for i, c in enumerate(placed)])
    tree = cKDTree(allpts)
    rng = np.random.default_rng(seed)
    per: list[tuple[NDArray[np.float64], NDArray[np.float64]]] = []  # (plane distance, k-th)
    for i, q in enumerate(placed):
        if q.shape[0] > max_points:
            q = q[rng.choice(q.shape[0], max_points, replace=False)]
        dist, kth = np.empty(0), np.empty(0)
        todo = np.arange(q.shape[0])
        n_cand = CANDIDATES * k
        for kq in (2 * n_cand, 8 * n_cand):  # others among the nearest; more if own is dense
            kq = min(kq, allpts.shape[0])
            if todo.size == 0 or kq < n_cand:
                break
            _, ii = tree.query(q[todo], k=kq)
            other = label[ii] != i
            enough = other.sum(axis=1) >= n_cand
            rows = np.flatnonzero(enough)
            if rows.size:
                # the first n_cand others of each row, in distance order
                order = np.argsort(~other[rows], axis=1, kind="stable")[:, :n_cand]
                sel_i = np.take_along_axis(ii[rows], order, axis=1)
                dd, tk = _plane_distances(q[todo[rows]], allpts[sel_i], k)
                dist, kth = np.concatenate([dist, dd]), np.concatenate([kth, tk])
            todo = todo[~enough]
        per.append((dist, kth))
    radius = _radius(np.concatenate([kth for _, kth in per]), radius_m)
    rms, rob, used = [], [], []
    for dist, kth in per:
        d = dist[kth <= radius]
        rms.append(_rms(d))
        rob.append(_robust(d))
        used.append(int(d.size))
    return SurfaceRms(np.array(rms), np.array(rob), np.array(used, dtype=np.int64), int(k),
                      radius)


def surface_rms(points: ArrayLike, /, *, k: int = 16, radius_m: float | None = None,
                max_points: int = 50000, seed: int = 0) -> SurfaceRms:
    """RMS distance of a cloud's points to the plane of their ``k`` nearest *other* points.

    The scatter of a (fused) cloud about its own local surface: its points' error along the
    normal (noise left after averaging, and layers of misregistered captures), with the same
    plane-fit and curvature terms as :func:`surface_rms_leave_one_out`.
    """
    pts = as_cloud(points, "points")
    if pts.shape[0] <= CANDIDATES * k:
        return SurfaceRms(np.array([np.nan]), np.array([np.nan]), np.array([0]), int(k),
                          float("nan"))
    q = pts
    if q.shape[0] > max_points:
        q = q[np.random.default_rng(seed).choice(q.shape[0], max_points, replace=False)]
    _, ii = cKDTree(pts).query(q, k=min(CANDIDATES * k + 1, pts.shape[0]))
    dist, kth = _plane_distances(q, pts[ii[:, 1:]], k)  # column 0 is the point itself
    radius = _radius(kth, radius_m)
    dist = dist[kth <= radius]
    return SurfaceRms(np.array([_rms(dist)]), np.array([_robust(dist)]), np.array([dist.size]),
                      int(k), radius)
